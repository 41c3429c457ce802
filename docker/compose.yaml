# The vslam service with a named volume for its data (job store, uploads, results, keys).
# One admin token:
#   VSLAM_API_TOKEN=$(openssl rand -hex 32) docker compose -f docker/compose.yaml up --build
# or one key per tenant, hashed in the volume's keys file (picked up without a restart):
#   docker compose -f docker/compose.yaml run --rm vslam vslam keys add alice
# Clients then send `Authorization: Bearer <key>` to http://127.0.0.1:8000. With neither a
# token nor a key, `vslam serve --host 0.0.0.0` refuses to start.
services:
  vslam:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: vslam:0.1.0
    init: true
    environment:
      VSLAM_API_TOKEN: ${VSLAM_API_TOKEN:-}
      VSLAM_API_KEYS: ${VSLAM_API_KEYS:-}
      VSLAM_WORKERS: ${VSLAM_WORKERS:-2}
      VSLAM_MAX_UPLOAD_MB: ${VSLAM_MAX_UPLOAD_MB:-1024}
    ports:
      # Published on the host's loopback only; use "8000:8000" to expose it to the network.
      - "${VSLAM_PUBLISH:-127.0.0.1:8000}:8000"
    volumes:
      - vslam-data:/data
    restart: unless-stopped
    stop_grace_period: 30s

volumes:
  vslam-data:

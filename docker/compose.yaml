# The vslam service with a named volume for its data (job store, uploads, results).
#   VSLAM_API_TOKEN=$(openssl rand -hex 32) docker compose -f docker/compose.yaml up --build
# Clients then send `Authorization: Bearer $VSLAM_API_TOKEN` to http://127.0.0.1:8000.
services:
  vslam:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: vslam:0.1.0
    init: true
    environment:
      VSLAM_API_TOKEN: ${VSLAM_API_TOKEN:?set VSLAM_API_TOKEN (the bearer token clients send)}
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

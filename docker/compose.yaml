# The vslam service with a named volume for its data (job store, uploads, results, keys), and a
# Ray cluster for its jobs: a head node and worker nodes (VSLAM_EXECUTOR=ray, the default here).
# One admin token, and the Ray cluster's own token:
#   export VSLAM_API_TOKEN=$(openssl rand -hex 32) RAY_AUTH_TOKEN=$(openssl rand -hex 32)
#   docker compose -f docker/compose.yaml up --build --scale ray-worker=3
# or one key per tenant, hashed in the volume's keys file (picked up without a restart):
#   docker compose -f docker/compose.yaml run --rm vslam vslam keys add alice
# Clients then send `Authorization: Bearer <key>` to http://127.0.0.1:8000. With neither a
# token nor a key, `vslam serve --host 0.0.0.0` refuses to start. VSLAM_EXECUTOR=local runs the
# jobs in the API container's own worker processes instead (the Ray services then idle).
x-ray-env: &ray-env
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN, e.g. to $(openssl rand -hex 32)}
  RAY_USAGE_STATS_ENABLED: "0"

services:
  ray-head:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: vslam:0.1.0
    init: true
    # The head schedules and keeps the object directory; it runs jobs too unless
    # VSLAM_HEAD_CPUS=0.
    command:
      - sh
      - -c
      - >-
        exec ray start --head --block --port=6379 --include-dashboard=false
        --num-cpus=$${VSLAM_HEAD_CPUS:-1} --disable-usage-stats
    environment:
      <<: *ray-env
      VSLAM_HEAD_CPUS: ${VSLAM_HEAD_CPUS:-1}
    # The object store lives in shared memory: inputs and results of the jobs in flight.
    shm_size: ${VSLAM_RAY_SHM:-2gb}
    restart: unless-stopped

  ray-worker:
    image: vslam:0.1.0
    init: true
    command: ["ray", "start", "--block", "--address=ray-head:6379", "--disable-usage-stats"]
    environment: *ray-env
    shm_size: ${VSLAM_RAY_SHM:-2gb}
    depends_on: [ray-head]
    restart: unless-stopped

  vslam:
    image: vslam:0.1.0
    init: true
    # With the Ray executor the API container joins the cluster as a node with no CPUs (a Ray
    # driver needs a node of its own), then serves; jobs run on the head and workers.
    command:
      - sh
      - -c
      - >-
        if [ "$${VSLAM_EXECUTOR}" = ray ]; then
        ray start --address=ray-head:6379 --num-cpus=0 --disable-usage-stats || exit 1;
        fi;
        exec vslam serve --host 0.0.0.0
    environment:
      <<: *ray-env
      VSLAM_API_TOKEN: ${VSLAM_API_TOKEN:-}
      VSLAM_API_KEYS: ${VSLAM_API_KEYS:-}
      VSLAM_EXECUTOR: ${VSLAM_EXECUTOR:-ray}
      VSLAM_RAY_ADDRESS: auto
      VSLAM_RAY_NUM_CPUS: ${VSLAM_RAY_NUM_CPUS:-1}
      VSLAM_RAY_MAX_JOBS: ${VSLAM_RAY_MAX_JOBS:-0}
      VSLAM_WORKERS: ${VSLAM_WORKERS:-2}
      VSLAM_MAX_UPLOAD_MB: ${VSLAM_MAX_UPLOAD_MB:-1024}
    ports:
      # Published on the host's loopback only; use "8000:8000" to expose it to the network.
      - "${VSLAM_PUBLISH:-127.0.0.1:8000}:8000"
    volumes:
      - vslam-data:/data
    shm_size: ${VSLAM_RAY_SHM:-2gb}
    depends_on: [ray-head]
    restart: unless-stopped
    stop_grace_period: 30s

volumes:
  vslam-data:

# The vslam service image. Build from the repository root:
#   docker build -f docker/Dockerfile -t vslam .
#   docker run -e VSLAM_API_TOKEN=... -p 8000:8000 -v vslam-data:/data vslam
#   docker run --rm vslam vslam demo          # the demo, on the sample rendered at build time
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# OpenMP / GLib runtime libraries that binary wheels (OpenCV, GTSAM) may load.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/vslam
COPY pyproject.toml constraints.txt README.md ./
COPY vslam ./vslam
COPY server ./server
RUN pip install -c constraints.txt ".[ray]" && rm -rf build

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin vslam \
    && mkdir -p /data \
    && chown vslam:vslam /data

USER vslam
WORKDIR /home/vslam
# The demo runs once at build time: the image is known to run it, and its sample is rendered
# into ~/.cache/vslam already (the package ships no images; `vslam demo` renders on first use).
RUN vslam demo --out /tmp/vslam-demo && rm -rf /tmp/vslam-demo
ENV VSLAM_DATA_DIR=/data \
    VSLAM_PORT=8000
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]

# Listening on every interface: `vslam serve` refuses to start without an API token or key.
CMD ["vslam", "serve", "--host", "0.0.0.0"]

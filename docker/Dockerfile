# Layerscan station image: the daemon (`station serve`) and workers (`station worker`) alike.
#
#   docker build -f docker/Dockerfile -t layerscan-station .
#   docker compose -f docker/compose.booth.yml up        # one booth PC, embedded SQLite + queue
#   docker compose -f docker/compose.scaled.yml up       # PostgreSQL, Redis, separate workers
#
# The build context is the repository root; docker/Dockerfile.dockerignore keeps it small.
FROM python:3.11-slim-bookworm

# libusb: open3d and the OAK-D; libgomp: open3d's OpenMP; tini: signals reach the station.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 tini \
 && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 1000 station
WORKDIR /opt/layerscan

# Locked dependencies first (a layer that changes only with the lock file).
COPY requirements.lock ./
RUN pip install --no-cache-dir --disable-pip-version-check -r requirements.lock

COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY drivers ./drivers
COPY station ./station
RUN pip install --no-cache-dir --disable-pip-version-check --no-deps . \
 && python -c "import station.service.api, station.service.worker"

ENV LAYERSCAN_DATA_DIR=/data \
    LAYERSCAN_HOST=0.0.0.0 \
    LAYERSCAN_PORT=8470 \
    PYTHONUNBUFFERED=1
RUN mkdir -p /data && chown station:station /data
VOLUME ["/data"]
USER station
EXPOSE 8470

HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
  CMD python -c "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8470/api/v1/health', timeout=4).status == 200 else 1)"

ENTRYPOINT ["/usr/bin/tini", "--", "station"]
CMD ["serve"]

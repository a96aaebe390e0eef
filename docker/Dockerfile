# Layerscan station image: the daemon (`station serve`) and workers (`station worker`) alike.
#
#   tools/image.sh build                                  # = make image: podman, any registry or none
#   docker build -f docker/Dockerfile --build-context mocap=../shared/data/mocap -t layerscan-station .
#   docker compose -f docker/compose.booth.yml up         # one booth PC, embedded SQLite + queue
#   docker compose -f docker/compose.scaled.yml up        # PostgreSQL, Redis, separate workers
#
# The build context is the repository root (docker/Dockerfile.dockerignore keeps it small) with the
# front end built (web/dist: tools/bootstrap.sh or web/build.sh); the build context `mocap` is the
# clip library the animation preview offers.  BASE picks the base: the official Python image
# normally, any Debian bookworm with apt-get (tools/image.sh makes one with debootstrap where no
# registry is reachable).  Only the runtime lock is installed (requirements.lock: the station with
# its oakd, usd and scaled extras), no test tools.
ARG BASE=docker.io/library/python:3.11-slim-bookworm
FROM ${BASE}

# libusb, libudev: the OAK-D; libGL, libEGL, libX11, libgomp: open3d (it links them even headless);
# tini: signals reach the station.  A base without Python (plain Debian) gets Debian's 3.11.
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      ca-certificates libusb-1.0-0 libudev1 libgl1 libegl1 libx11-6 libgomp1 tini \
      $(command -v python3 >/dev/null || echo python3 python3-venv) \
 && rm -rf /var/lib/apt/lists/*

# The turntable's serial port belongs to group dialout (the README's udev rule); compose adds the
# group as well (group_add), for images run with another user.
RUN useradd --create-home --uid 1000 --groups dialout station
WORKDIR /opt/layerscan

# Locked dependencies first (a layer that changes only with the lock file), hashes checked.
ENV VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH
COPY requirements.lock ./
RUN python3 -m venv /opt/venv \
 && pip install --no-cache-dir --disable-pip-version-check --require-hashes -r requirements.lock

# The code stays at /opt/layerscan (an editable install, without build downloads: setuptools is in
# the lock) so the station finds web/dist beside it as in a checkout.
COPY pyproject.toml README.md ./
COPY pipeline ./pipeline
COPY drivers ./drivers
COPY station ./station
COPY web/dist ./web/dist
COPY --from=mocap . ./mocap
RUN pip install --no-cache-dir --disable-pip-version-check --no-deps --no-build-isolation -e . \
 && python -c "import open3d, cv2, warp, pxr, depthai, usb, rtree, pyinstantmeshes, psycopg, redis, station.service.api, station.service.worker, pipeline.animation.cloth" \
 && test -f web/dist/index.html && ls mocap/*.bvh >/dev/null

ENV LAYERSCAN_DATA_DIR=/data \
    LAYERSCAN_MOCAP_DIR=/opt/layerscan/mocap \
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

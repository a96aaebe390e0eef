# Scaled out: PostgreSQL for the metadata, Redis for the queue, the daemon (devices + API) and as
# many workers as wanted on a shared artifact volume.  PostgreSQL and Redis are built from Debian's
# packages (Dockerfile.postgres, Dockerfile.redis) on LAYERSCAN_IMAGE_BASE, so nothing comes from a
# container registry when that is a local image (tools/image.sh makes one).
#
#   tools/image.sh build && LAYERSCAN_IMAGE_BASE=localhost/layerscan-base:bookworm \
#       tools/image.sh compose -f docker/compose.scaled.yml up -d                 # podman
#   docker compose -f docker/compose.scaled.yml up -d --build --scale worker=3   # docker
#
# As in compose.booth.yml, the real booth is LAYERSCAN_CAMERA and LAYERSCAN_TURNTABLE (and the
# devices passed through to `station`); LAYERSCAN_TIME_SCALE only speeds up the simulated turntable.
name: layerscan-scaled
x-station: &station
  build:
    context: ..
    dockerfile: docker/Dockerfile
    additional_contexts:
      mocap: ../../shared/data/mocap
  image: localhost/layerscan-station:latest
  environment: &env
    LAYERSCAN_DATABASE_URL: postgresql://layerscan:layerscan@postgres:5432/layerscan
    LAYERSCAN_QUEUE_URL: redis://redis:6379/0
    LAYERSCAN_EMBEDDED_WORKER: "false"
    LAYERSCAN_CAMERA: ${LAYERSCAN_CAMERA:-virtual}
    LAYERSCAN_TURNTABLE: ${LAYERSCAN_TURNTABLE:-simulated}
    LAYERSCAN_TIME_SCALE: ${LAYERSCAN_TIME_SCALE:-1}
    LAYERSCAN_FPS: ${LAYERSCAN_FPS:-30}
    # Passed on from the host's environment when set there (lsk_<8>_<32>).
    LAYERSCAN_BOOTSTRAP_ADMIN_TOKEN:
  volumes:
    - artifacts:/data
  depends_on:
    postgres:
      condition: service_healthy
    redis:
      condition: service_healthy
  stop_grace_period: 40s
  restart: unless-stopped

services:
  station:
    <<: *station
    command: ["serve"]
    group_add:
      - dialout
    ports:
      - "127.0.0.1:${LAYERSCAN_HOST_PORT:-8470}:8470"
  worker:
    <<: *station
    command: ["worker"]
    healthcheck:
      disable: true
    deploy:
      replicas: 2
  postgres:
    build:
      context: .
      dockerfile: Dockerfile.postgres
      args:
        BASE: ${LAYERSCAN_IMAGE_BASE:-docker.io/library/debian:bookworm-slim}
    image: localhost/layerscan-postgres:15
    environment:
      POSTGRES_USER: layerscan
      POSTGRES_PASSWORD: layerscan
      POSTGRES_DB: layerscan
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -h 127.0.0.1 -U layerscan"]
      interval: 5s
      retries: 20
  redis:
    build:
      context: .
      dockerfile: Dockerfile.redis
      args:
        BASE: ${LAYERSCAN_IMAGE_BASE:-docker.io/library/debian:bookworm-slim}
    image: localhost/layerscan-redis:7
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 20
volumes:
  artifacts:
  pg-data:
  redis-data:

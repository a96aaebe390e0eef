# Scaled out: PostgreSQL for the metadata, Redis for the queue, the daemon (devices + API) and as
# many workers as wanted on a shared artifact volume.
#
#   docker compose -f docker/compose.scaled.yml up -d --scale worker=3
name: layerscan-scaled
x-station: &station
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: layerscan-station
  environment: &env
    LAYERSCAN_DATABASE_URL: postgresql://layerscan:layerscan@postgres:5432/layerscan
    LAYERSCAN_QUEUE_URL: redis://redis:6379/0
    LAYERSCAN_EMBEDDED_WORKER: "false"
    LAYERSCAN_CAMERA: ${LAYERSCAN_CAMERA:-virtual}
    LAYERSCAN_TURNTABLE: ${LAYERSCAN_TURNTABLE:-simulated}
    LAYERSCAN_TIME_SCALE: ${LAYERSCAN_TIME_SCALE:-10}
    LAYERSCAN_FPS: ${LAYERSCAN_FPS:-10}
    LAYERSCAN_BOOTSTRAP_ADMIN_TOKEN: ${LAYERSCAN_BOOTSTRAP_ADMIN_TOKEN:-}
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
    ports:
      - "127.0.0.1:8470:8470"
  worker:
    <<: *station
    command: ["worker"]
    healthcheck:
      disable: true
    deploy:
      replicas: 2
  postgres:
    image: postgres:15
    environment:
      POSTGRES_USER: layerscan
      POSTGRES_PASSWORD: layerscan
      POSTGRES_DB: layerscan
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U layerscan"]
      interval: 5s
      retries: 20
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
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

# One booth PC: the daemon owns the devices, keeps its metadata in SQLite and its queue in Huey's
# SQLite storage under /data, and runs its own worker.  Virtual devices by default; the real booth
# is two variables, LAYERSCAN_CAMERA=oakd and LAYERSCAN_TURNTABLE=/dev/layerscan-turntable, with the
# devices passed through (the commented lines; the host's udev rules are in the README, "docker/").
#
#   tools/image.sh build && tools/image.sh compose -f docker/compose.booth.yml up -d     # podman
#   docker compose -f docker/compose.booth.yml up -d --build                             # docker
#   ... exec station station token create --name console --role operator
#
# LAYERSCAN_TIME_SCALE (simulated turntable only) speeds a virtual rotation up; leave it at 1 with
# a real turntable.  LAYERSCAN_HOST_PORT moves the loopback port the API and web UI publish on.
name: layerscan-booth
services:
  station:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      additional_contexts:
        mocap: ../../shared/data/mocap
    image: localhost/layerscan-station:latest
    command: ["serve"]
    ports:
      - "127.0.0.1:${LAYERSCAN_HOST_PORT:-8470}:8470"
    environment:
      LAYERSCAN_CAMERA: ${LAYERSCAN_CAMERA:-virtual}
      LAYERSCAN_TURNTABLE: ${LAYERSCAN_TURNTABLE:-simulated}
      LAYERSCAN_TIME_SCALE: ${LAYERSCAN_TIME_SCALE:-1}
      LAYERSCAN_FPS: ${LAYERSCAN_FPS:-30}
      # A fixed admin token for first contact (format lsk_<8>_<32>), passed on from the host's
      # environment when set there; remove once real tokens exist.
      LAYERSCAN_BOOTSTRAP_ADMIN_TOKEN:
    # The turntable's serial port is group dialout's (the udev rule).
    group_add:
      - dialout
    volumes:
      - station-data:/data
    stop_grace_period: 40s
    restart: unless-stopped
    # For the real devices (after the host's udev rules in the README, "docker/"):
    # devices:
    #   - /dev/layerscan-turntable:/dev/layerscan-turntable
    #   - /dev/bus/usb:/dev/bus/usb
    # device_cgroup_rules:
    #   - "c 189:* rmw"
volumes:
  station-data:

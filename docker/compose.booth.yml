# One booth PC: the daemon owns the devices, keeps its metadata in SQLite and its queue in Huey's
# SQLite storage under /data, and runs its own worker.  Virtual devices by default; for the real
# booth set LAYERSCAN_CAMERA=oakd and LAYERSCAN_TURNTABLE=/dev/layerscan-turntable and pass the devices through
# (see the commented lines).
#
#   docker compose -f docker/compose.booth.yml up -d
#   docker compose -f docker/compose.booth.yml exec station station token create --name console --role operator
name: layerscan-booth
services:
  station:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: layerscan-station
    command: ["serve"]
    ports:
      - "127.0.0.1:8470:8470"
    environment:
      LAYERSCAN_CAMERA: ${LAYERSCAN_CAMERA:-virtual}
      LAYERSCAN_TURNTABLE: ${LAYERSCAN_TURNTABLE:-simulated}
      LAYERSCAN_TIME_SCALE: ${LAYERSCAN_TIME_SCALE:-10}
      LAYERSCAN_FPS: ${LAYERSCAN_FPS:-10}
      # A fixed admin token for first contact (format lsk_<8>_<32>); remove once real tokens exist.
      LAYERSCAN_BOOTSTRAP_ADMIN_TOKEN: ${LAYERSCAN_BOOTSTRAP_ADMIN_TOKEN:-}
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

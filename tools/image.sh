#!/usr/bin/env bash
# Build the station image (docker/Dockerfile) with podman, also where no container registry is
# reachable:
#
#   tools/image.sh build    the front end (web/build.sh), then localhost/layerscan-station:latest
#   tools/image.sh services localhost/layerscan-postgres:15 and -redis:7 (compose.scaled.yml), same base
#   tools/image.sh base     only the base image (see BASE below); prints its name
#   tools/image.sh podman ARGS...          podman with the settings below (e.g. `images`)
#   tools/image.sh compose ARGS...         podman-compose with them (e.g. `-f docker/compose.booth.yml up -d`)
#
# BASE (environment; default auto):
#   official   docker.io/library/python:3.11-slim-bookworm, pulled from the registry
#   local      localhost/layerscan-base:bookworm, made here once with `debootstrap --variant=minbase
#              bookworm` from Debian's archive and `podman import`; this machine's extra CA
#              certificates (/usr/local/share/ca-certificates) are trusted inside it, as pip behind a
#              TLS-inspecting proxy needs
#   auto       local when that image exists already or the registry does not answer in 20 s
#   IMAGE:TAG  any other base with Debian's apt-get
#
# MOCAP_DIR: the clip library baked into the image (default ../shared/data/mocap beside the
# checkout, where the station looks in a checkout).
#
# podman runs with its own containers.conf (CONTAINERS_CONF, written under ~/.cache/layerscan):
# runc, cgroupfs, a file events log and ulimits no higher than this host's hard limits, which is
# what makes podman work inside an unprivileged container like this machine.  Needs podman, runc
# and, for the local base, debootstrap (root: apt-get install podman runc debootstrap podman-compose).
set -euo pipefail
cd "$(dirname "$0")/.."

log() { printf '\033[1m[image]\033[0m %s\n' "$*" >&2; }

IMAGE="${IMAGE:-localhost/layerscan-station:latest}"
OFFICIAL_BASE="docker.io/library/python:3.11-slim-bookworm"
LOCAL_BASE="localhost/layerscan-base:bookworm"
MOCAP_DIR="${MOCAP_DIR:-../shared/data/mocap}"
DEBIAN_MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"

podman_conf() {
    local dir="${XDG_CACHE_HOME:-$HOME/.cache}/layerscan"
    mkdir -p "$dir"
    local nofile nproc
    nofile="$(ulimit -Hn)"; [ "$nofile" = unlimited ] && nofile=1048576
    nproc="$(ulimit -Hu)"; [ "$nproc" = unlimited ] || [ "$nproc" -gt 32768 ] && nproc=32768
    cat > "$dir/containers.conf" <<EOF
# Written by tools/image.sh.
[containers]
default_ulimits = ["nofile=$nofile:$nofile", "nproc=$nproc:$nproc"]

[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
events_logger = "file"
EOF
    export CONTAINERS_CONF="$dir/containers.conf"
}

need() {
    local missing=()
    for c in "$@"; do command -v "$c" >/dev/null || missing+=("$c"); done
    if [ "${#missing[@]}" -gt 0 ]; then
        log "missing: ${missing[*]} (Debian: apt-get install -y podman runc debootstrap podman-compose)"
        exit 3
    fi
}

make_local_base() {
    need debootstrap podman
    if [ "$(id -u)" != 0 ]; then log "debootstrap needs root"; exit 3; fi
    local root
    root="$(mktemp -d /var/tmp/layerscan-rootfs.XXXXXX)"
    log "debootstrap --variant=minbase bookworm (Debian's archive: $DEBIAN_MIRROR)"
    local t0=$SECONDS
    debootstrap --variant=minbase --include=ca-certificates bookworm "$root" "$DEBIAN_MIRROR" >"$root.log" 2>&1 \
        || { tail -20 "$root.log" >&2; rm -rf "$root" "$root.log"; exit 1; }
    rm -f "$root.log"
    cat > "$root/etc/apt/sources.list" <<EOF
deb $DEBIAN_MIRROR bookworm main
deb $DEBIAN_MIRROR bookworm-updates main
deb ${DEBIAN_MIRROR%/debian}/debian-security bookworm-security main
EOF
    if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
        cp /usr/local/share/ca-certificates/*.crt "$root/usr/local/share/ca-certificates/"
        chroot "$root" update-ca-certificates >/dev/null 2>&1
        # pip trusts its own bundle unless told otherwise.
        printf '[global]\ncert = /etc/ssl/certs/ca-certificates.crt\n' > "$root/etc/pip.conf"
    fi
    rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
    tar -C "$root" -c . | podman import -q - "$LOCAL_BASE" >/dev/null
    rm -rf "$root"
    log "base image $LOCAL_BASE made in $((SECONDS - t0)) s"
}

pick_base() {
    local want="${BASE:-auto}"
    case "$want" in
        local)
            podman image exists "$LOCAL_BASE" || make_local_base
            echo "$LOCAL_BASE" ;;
        official)
            podman image exists "$OFFICIAL_BASE" || podman pull -q "$OFFICIAL_BASE" >/dev/null
            echo "$OFFICIAL_BASE" ;;
        auto)
            if podman image exists "$OFFICIAL_BASE"; then echo "$OFFICIAL_BASE"
            elif podman image exists "$LOCAL_BASE"; then echo "$LOCAL_BASE"
            elif timeout 20 podman pull -q "$OFFICIAL_BASE" >/dev/null 2>&1; then echo "$OFFICIAL_BASE"
            else
                log "no registry answered for $OFFICIAL_BASE: making a local base"
                make_local_base
                echo "$LOCAL_BASE"
            fi ;;
        *) echo "$want" ;;
    esac
}

build() {
    need podman
    if [ ! -d "$MOCAP_DIR" ]; then log "no clip library at $MOCAP_DIR (set MOCAP_DIR)"; exit 1; fi
    if [ -x .venv/bin/python ]; then web/build.sh; fi
    if [ ! -f web/dist/index.html ]; then log "web/dist is not built: run tools/bootstrap.sh (or web/build.sh) first"; exit 1; fi
    local base t0=$SECONDS
    base="$(pick_base)"
    log "building $IMAGE on $base"
    podman build --pull=never --network=host -f docker/Dockerfile \
        --build-arg "BASE=$base" --build-context "mocap=$MOCAP_DIR" -t "$IMAGE" . 
    log "built $IMAGE in $((SECONDS - t0)) s ($(podman image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1 / 1e6}'))"
}

# PostgreSQL and Redis from Debian's packages on the same base (compose.scaled.yml's images).
build_services() {
    need podman
    local base t0=$SECONDS
    base="$(pick_base)"
    podman build -q --pull=never --network=host -f docker/Dockerfile.postgres --build-arg "BASE=$base" -t localhost/layerscan-postgres:15 docker >/dev/null
    podman build -q --pull=never --network=host -f docker/Dockerfile.redis --build-arg "BASE=$base" -t localhost/layerscan-redis:7 docker >/dev/null
    log "built localhost/layerscan-postgres:15 and localhost/layerscan-redis:7 on $base in $((SECONDS - t0)) s"
}

podman_conf
case "${1:-build}" in
    build) build ;;
    services) build_services ;;
    base) need podman; pick_base ;;
    podman) shift; exec podman "$@" ;;
    compose) shift; need podman-compose; exec podman-compose "$@" ;;
    *) sed -n '2,25p' "$0" >&2; exit 2 ;;
esac

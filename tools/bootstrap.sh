#!/usr/bin/env bash
# Set up what Layerscan needs on a fresh Debian machine, idempotently:
#   - system libraries (libusb for open3d and the OAK-D camera) through apt-get when missing,
#   - a Python 3.11 virtualenv in .venv with the locked dependencies (requirements.lock),
#   - the project itself, editable, so `station` is on .venv/bin.
# Re-running it does nothing when nothing changed (a stamp holds the lock file's hash).
set -euo pipefail
cd "$(dirname "$0")/.."

log() { printf '\033[1m[setup]\033[0m %s\n' "$*" >&2; }

apt_install() {
    if [ "$(id -u)" != 0 ]; then
        log "missing system packages: $*; install them with: sudo apt-get install -y $*"
        exit 1
    fi
    log "installing system packages: $*"
    if [ ! -f /var/lib/apt/.layerscan-updated ]; then
        apt-get update -qq && touch /var/lib/apt/.layerscan-updated
    fi
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null
}

need=()
ldconfig -p | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
ldconfig -p | grep -q 'libgomp.so.1' || need+=(libgomp1)
if [ "${#need[@]}" -gt 0 ]; then apt_install "${need[@]}"; fi

# Node and npm build the browser front end (web/dist, which the station serves).
if ! command -v npm >/dev/null || ! command -v node >/dev/null; then apt_install nodejs npm; fi
web/build.sh

# The test tools: the Khronos glTF validator (on node), Blender (headless) to check exported files
# open in a DCC, Chromium for the browser tests.  Only with --test (make test); the main job needs none.
if [ "${1:-}" = "--test" ]; then
    tneed=()
    command -v blender >/dev/null || tneed+=(blender)
    [ -x /usr/bin/chromium ] || tneed+=(chromium)
    dpkg -s python3-numpy >/dev/null 2>&1 || tneed+=(python3-numpy)  # Debian's blender imports glTF with it but does not depend on it
    if [ "${#tneed[@]}" -gt 0 ]; then apt_install "${tneed[@]}"; fi
    if [ ! -f tools/gltf-validator/node_modules/gltf-validator/package.json ]; then
        log "installing the glTF validator (tools/gltf-validator, locked)"
        (cd tools/gltf-validator && npm ci --no-audit --no-fund --loglevel=error)
    fi
fi

PY="${PYTHON:-}"
if [ -z "$PY" ]; then
    for c in python3.11 python3; do
        if command -v "$c" >/dev/null && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
            PY="$c"; break
        fi
    done
fi
if [ -z "$PY" ]; then
    log "Python 3.11 not found; install it (apt-get install python3.11 python3.11-venv) or set PYTHON=/path/to/python3.11"
    exit 1
fi

stamp=".venv/.layerscan-$(cat requirements.lock pyproject.toml | sha256sum | cut -c1-16)"
if [ -f "$stamp" ]; then exit 0; fi

if [ ! -x .venv/bin/python ]; then
    log "creating .venv with $PY"
    "$PY" -m venv .venv
fi
log "installing locked Python dependencies (requirements.lock)"
.venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.lock
.venv/bin/python -m pip install -q --disable-pip-version-check --no-deps -e .
rm -f .venv/.layerscan-*
touch "$stamp"
log "ready: .venv/bin/station"

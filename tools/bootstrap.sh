#!/usr/bin/env bash
# Set up what Layerscan needs on a fresh Debian machine, idempotently:
#   - system libraries (libusb for open3d and the OAK-D camera) through apt-get when missing,
#   - a Python 3.11-3.13 virtualenv in .venv with the locked dependencies, checked by hash
#     (requirements.lock: the station with its extras; --test: requirements-test.lock, which adds
#     the test tools), and the project itself, editable, so `station` is on .venv/bin,
#   - the web front end (web/build.sh), with the system's Node when it is new enough, else a pinned
#     Node from PyPI inside .venv (tools/node.sh).
# Re-running it does nothing when nothing changed (stamps hold the lock files' hashes).
# PYTHON=/path/to/python3.x picks the interpreter for a new .venv.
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

PY="${PYTHON:-}"
if [ -z "$PY" ]; then
    for c in python3.11 python3.12 python3.13 python3; do
        if command -v "$c" >/dev/null && "$c" -c 'import sys; sys.exit(not ((3, 11) <= sys.version_info[:2] <= (3, 13)))'; then
            PY="$c"; break
        fi
    done
fi
if [ ! -x .venv/bin/python ] && [ -z "$PY" ]; then
    log "Python 3.11, 3.12 or 3.13 not found (Debian 12 and 13: apt-get install python3 python3-venv), or set PYTHON=/path/to/python3.x"
    exit 1
fi

if [ ! -x .venv/bin/python ]; then
    log "creating .venv with $PY ($("$PY" --version))"
    if ! "$PY" -m venv .venv; then
        rm -rf .venv
        log "$PY could not make a virtualenv: apt-get install python3-venv (Debian), then re-run"
        exit 1
    fi
fi

# One lock per kind of install; a stamp named for the lock, pyproject.toml and the interpreter.
install_lock() {  # LOCK NAME
    local stamp=".venv/.layerscan-$2-$(cat "$1" pyproject.toml | sha256sum | cut -c1-16)"
    if [ -f "$stamp" ]; then return 0; fi
    log "installing the locked Python dependencies ($1, hashes checked)"
    .venv/bin/python -m pip install -q --disable-pip-version-check --require-hashes -r "$1"
    .venv/bin/python -m pip install -q --disable-pip-version-check --no-deps -e .
    rm -f .venv/.layerscan-"$2"-*
    touch "$stamp"
}
install_lock requirements.lock station
if [ "${1:-}" = "--test" ]; then install_lock requirements-test.lock test; fi

# The browser front end (web/dist, which the station serves); Node from tools/node.sh.
web/build.sh

# The test tools: the Khronos glTF validator (on node), Blender (headless) to check exported files
# open in a DCC, Chromium for the browser tests, podman for the image.  Only with --test (make test); the main job needs none.
if [ "${1:-}" = "--test" ]; then
    tneed=()
    command -v blender >/dev/null || tneed+=(blender)
    [ -x /usr/bin/chromium ] || tneed+=(chromium)
    dpkg -s python3-numpy >/dev/null 2>&1 || tneed+=(python3-numpy)  # Debian's blender imports glTF with it but does not depend on it
    # The container test (tests/test_container.py): podman builds and runs the image, podman-compose
    # starts docker/compose.booth.yml, debootstrap makes a base where no registry answers.
    for t in podman runc debootstrap podman-compose; do command -v "$t" >/dev/null || tneed+=("$t"); done
    if [ "${#tneed[@]}" -gt 0 ]; then apt_install "${tneed[@]}"; fi
    if [ ! -f tools/gltf-validator/node_modules/gltf-validator/package.json ]; then
        log "installing the glTF validator (tools/gltf-validator, locked)"
        . tools/node.sh
        use_node
        (cd tools/gltf-validator && npm ci --no-audit --no-fund --loglevel=error)
    fi
fi
log "ready: .venv/bin/station"

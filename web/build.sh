#!/usr/bin/env bash
# Build the browser front end into web/dist, idempotently:
#   - `npm ci` when node_modules is missing or package-lock.json changed since the last install,
#   - `npm run build` (type check + Vite) when a source or config file changed since the last build.
# Re-running it does nothing when nothing changed.  --force rebuilds anyway.
# Needs Node 20+ and npm (Debian: apt-get install nodejs npm).
set -euo pipefail
cd "$(dirname "$0")"

log() { printf '\033[1m[web]\033[0m %s\n' "$*" >&2; }

if ! command -v npm >/dev/null || ! command -v node >/dev/null; then
    log "node and npm are needed to build the web front end: apt-get install -y nodejs npm"
    exit 1
fi
major="$(node -p 'process.versions.node.split(".")[0]')"
if [ "$major" -lt 20 ]; then
    log "Node $major is too old for Vite 8: Node 20 or newer is needed"
    exit 1
fi

hash_of() { sha256sum "$@" | sha256sum | cut -c1-16; }

lock_hash="$(hash_of package.json package-lock.json)"
if [ ! -f node_modules/.layerscan-lock ] || [ "$(cat node_modules/.layerscan-lock)" != "$lock_hash" ]; then
    log "installing the locked npm packages (npm ci)"
    npm ci --no-audit --no-fund --loglevel=error
    echo "$lock_hash" > node_modules/.layerscan-lock
fi

src_hash="$(hash_of package-lock.json index.html tsconfig.json vite.config.ts $(find src -type f | LC_ALL=C sort))"
if [ "${1:-}" != "--force" ] && [ -f dist/index.html ] && [ -f node_modules/.layerscan-build ] && [ "$(cat node_modules/.layerscan-build)" = "$src_hash" ]; then
    exit 0
fi
log "building the front end into web/dist"
npm run --silent build
echo "$src_hash" > node_modules/.layerscan-build
log "built: web/dist"

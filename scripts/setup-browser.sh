#!/usr/bin/env bash
# What the live-page test (crates/rafail-cli/tests/cli.rs, `live_page_in_a_browser_...`) needs:
# Debian's Chromium (the `chromium` package, /usr/bin/chromium) and playwright-core from the
# npm registry at the version pinned in crates/rafail-cli/tests/browser/package-lock.json
# (Apache-2.0; no browser download: it drives the system's Chromium). Idempotent. Installing
# Chromium needs root (or sudo); Node.js >= 20 must be on the machine.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ ! -x /usr/bin/chromium ]; then
  sudo_cmd=()
  if [ "$(id -u)" != 0 ]; then sudo_cmd=(sudo); fi
  "${sudo_cmd[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends chromium >/dev/null
fi
if ! command -v node >/dev/null 2>&1 || [ "$(node -p 'process.versions.node.split(".")[0]')" -lt 20 ]; then
  echo "setup-browser.sh: playwright-core needs Node.js >= 20 (found: $(node --version 2>/dev/null || echo none)); install it (https://nodejs.org or your distribution) and rerun" >&2
  exit 1
fi
(cd crates/rafail-cli/tests/browser && npm ci --ignore-scripts --no-audit --no-fund --loglevel=error)
echo "browser test deps: $(/usr/bin/chromium --version 2>/dev/null | head -1), node $(node --version), playwright-core $(node -p 'require("./crates/rafail-cli/tests/browser/node_modules/playwright-core/package.json").version')"

#!/usr/bin/env bash
# Renders a rigdata run's report.html to a PNG with headless Chromium (installs Debian's
# chromium if it is missing).   bash scripts/report_screenshot.sh OUT/report.html shot.png
set -euo pipefail
html=$(realpath "$1"); png=${2:-report.png}
if ! command -v chromium >/dev/null; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends chromium >/dev/null
fi
chromium --headless --no-sandbox --disable-gpu --hide-scrollbars --window-size=1400,1200 \
  --screenshot="$(realpath -m "$png")" "file://$html" 2>/dev/null
echo "screenshot: $png"

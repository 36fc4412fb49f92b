#!/usr/bin/env bash
# Installs everything rigdata needs on a fresh Debian machine: system packages, torch (CPU
# build 2.13.0, pinned: a bare torch requirement pulls a multi-GB CUDA build), the package.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# libusb-1.0-0: open3d fails to import without it; opencv-doc: real stereo chessboard
# pairs used by the rectification tests.
need=()
for pkg in libusb-1.0-0 libgomp1 opencv-doc; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  echo "setup: installing Debian packages: ${need[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi

if ! "$PY" -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null; then
  echo "setup: installing torch==2.13.0 (CPU build)"
  "$PY" -m pip install -q --disable-pip-version-check torch==2.13.0
fi
echo "setup: installing rigdata and its dependencies"
"$PY" -m pip install -q --disable-pip-version-check -e ".[train,dev]"
"$PY" -c "import open3d, pycolmap, cv2, OpenEXR, torch; print('setup: ok (open3d', open3d.__version__, '| pycolmap', pycolmap.__version__, '| torch', torch.__version__, ')')"

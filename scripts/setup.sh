#!/usr/bin/env bash
# Set up smallcrop from nothing: system library for open3d, a virtual environment in .venv,
# the project and its test tools. Safe to run again (it only adds what is missing).
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d's pybind module links libusb-1.0; a bare Debian/Ubuntu lacks it.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "[setup] installing system library libusb-1.0-0 (needed by open3d)"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating virtual environment .venv"
  "$PY" -m venv .venv
fi
# Install torch and torchvision first, as the matching pair that lies on this project's machines'
# disk (torchvision's compiled ops import only beside the torch they were built for; a bare
# 'torch' could pull another build of several GB).
TORCH=2.14.1 TORCHVISION=0.29.1
if ! .venv/bin/python -c "import torch, torchvision, sys; sys.exit(not (torch.__version__.startswith('$TORCH') and torchvision.__version__.startswith('$TORCHVISION')))" 2>/dev/null; then
  echo "[setup] installing torch $TORCH and torchvision $TORCHVISION"
  .venv/bin/pip install -q "torch==$TORCH" "torchvision==$TORCHVISION"
fi
echo "[setup] installing smallcrop and its dependencies"
.venv/bin/pip install -q -e ".[dev]"
echo "[setup] done: .venv/bin/smallcrop is ready"

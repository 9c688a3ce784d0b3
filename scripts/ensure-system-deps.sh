#!/usr/bin/env sh
# Installs the one system library Open3D needs at import time (libusb-1.0), when it is missing.
set -eu
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
if [ "$(uname -s)" != "Linux" ]; then
    exit 0
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then
    SUDO="sudo"
fi
if command -v apt-get >/dev/null 2>&1; then
    echo "pcreg: installing libusb-1.0-0 (needed by open3d) with apt-get"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
else
    echo "pcreg: libusb-1.0 is missing and apt-get is not available; install libusb-1.0 with your package manager" >&2
    exit 1
fi

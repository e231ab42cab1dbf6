#!/usr/bin/env bash
# Create the project environment: system library for open3d, chromium for the browser test, torch (CPU build),
# splatkit + dev extras.
set -euo pipefail
PY="${1:-python3}"
VENV="${2:-.venv}"

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "[setup] open3d needs libusb-1.0-0; installing it with apt-get"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "[setup] open3d needs the system library libusb-1.0-0. Install it with:" >&2
        echo "        sudo apt-get update && sudo apt-get install -y libusb-1.0-0" >&2
        exit 1
    fi
fi

# The viewer's browser test drives Debian's chromium (never Playwright's own browser download).
if [ ! -x /usr/bin/chromium ]; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "[setup] the viewer's browser test needs chromium; installing it with apt-get"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
    else
        echo "[setup] the browser test (tests/test_viewer.py) skips without /usr/bin/chromium. Install it with:" >&2
        echo "        sudo apt-get update && sudo apt-get install -y chromium" >&2
    fi
fi

if [ ! -x "$VENV/bin/python" ]; then
    echo "[setup] creating $VENV"
    "$PY" -m venv "$VENV"
fi
# torch first, pinned: an unpinned torch would pull a multi-GB CUDA build.
"$VENV/bin/pip" install -q --disable-pip-version-check torch==2.13.0
"$VENV/bin/pip" install -q --disable-pip-version-check -e ".[dev]"
"$VENV/bin/python" -c "import splatkit, open3d, numba, pycolmap; print('[setup] splatkit', splatkit.__version__, 'ready')"

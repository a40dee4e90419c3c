#!/usr/bin/env bash
# Creates .venv and installs sgetaichi with every extra into it.
#   TORCH_SPEC   the torch requirement to install first (default torch==2.13.0, the
#                CPU build that lies on this kind of machine). GPU users: set e.g.
#                TORCH_SPEC="torch --index-url https://download.pytorch.org/whl/cu124"
#                or TORCH_SPEC=skip to keep the torch already in the venv.
#   VENV         where the virtual environment goes (default .venv)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
export TI_SKIP_VERSION_CHECK=ON

if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
fi
PY="$VENV/bin/python"
"$PY" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
if [ "$TORCH_SPEC" != skip ]; then
    # shellcheck disable=SC2086
    "$PY" -m pip install -q $TORCH_SPEC
fi
# open3d imports only with the system's libusb-1.0; install it where we can.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
        (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null 2>&1 \
            || echo "setup: could not install libusb-1.0-0; open3d export will be unavailable" >&2
    else
        echo "setup: install the system library libusb-1.0 (Debian: libusb-1.0-0) for open3d export" >&2
    fi
fi
"$PY" -m pip install -q -e ".[all]"
"$PY" -c "import engine, sgetaichi; print('sgetaichi set up in $VENV')"

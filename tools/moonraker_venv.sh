#!/usr/bin/env bash
# The real Moonraker 0.11.0 in a venv of its own (it pins pyserial==3.4 and tornado<=6.5.8, which must not
# reach the project's environment), created once and reused. Prints the venv's path.
#   tools/moonraker_venv.sh [DIR]   (default: $CDPR_MOONRAKER_VENV or ~/.cache/cdpr-printer/moonraker-venv)
# Moonraker's authorization component needs the system libsodium (Debian: libsodium23).
set -euo pipefail
VERSION=0.11.0
DIR="${1:-${CDPR_MOONRAKER_VENV:-$HOME/.cache/cdpr-printer/moonraker-venv}}"
if [ -x "$DIR/bin/moonraker" ] && "$DIR/bin/python" -c "import importlib.metadata as m, sys; sys.exit(m.version('moonraker') != '$VERSION')" 2>/dev/null; then
    echo "$DIR"
    exit 0
fi
if ! ldconfig -p | grep -q 'libsodium\.so'; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "moonraker_venv: installing libsodium23 (needed by Moonraker's libnacl)" >&2
        (apt-get install -y -q libsodium23 || { apt-get update -q && apt-get install -y -q libsodium23; }) >&2
    else
        echo "moonraker_venv: the system libsodium is missing (Debian: apt-get install libsodium23)" >&2
        exit 1
    fi
fi
rm -rf "$DIR"
mkdir -p "$(dirname "$DIR")"
# the project's pip constraints would pin shared packages to the project's versions: not for this venv
PIP_CONSTRAINT= python3 -m venv "$DIR" >&2
PIP_CONSTRAINT= "$DIR/bin/python" -m pip install -q "moonraker==$VERSION" >&2
echo "$DIR"

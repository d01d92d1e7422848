#!/usr/bin/env bash
# scanrig's one entry point for a fresh machine: sets up what it needs, then runs.
#   ./run.sh demo [DIR]   the main job on the simulated rig
#   ./run.sh test [ARGS]  the test suite (pytest ARGS)
#   ./run.sh env          only set up .venv
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here"
venv="$here/.venv"

need_libusb() {
    # open3d dlopens libusb-1.0 at import time; Debian ships it as libusb-1.0-0.
    ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' && return 0
    echo "run.sh: installing Debian's libusb-1.0-0 (needed by open3d)" >&2
    local sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get update -qq >&2 && $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >&2
}

setup_venv() {
    need_libusb
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    # Reinstall only when the dependency list changed.
    local stamp="$venv/.scanrig-installed" want
    want="$(sha256sum pyproject.toml | cut -d' ' -f1)"
    if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
        "$venv/bin/python" -m pip install -q --upgrade pip >&2
        "$venv/bin/python" -m pip install -q -e ".[test]" >&2
        echo "$want" > "$stamp"
    fi
}

cmd="${1:-demo}"; shift || true
case "$cmd" in
    env)  setup_venv ;;
    demo) setup_venv; exec "$venv/bin/scanrig" demo --out "${1:-demo-out}" ;;
    test) setup_venv; exec "$venv/bin/python" -m pytest -n 2 "$@" ;;
    *)    echo "usage: ./run.sh demo [DIR] | test [pytest args] | env" >&2; exit 2 ;;
esac

#!/usr/bin/env bash
# Installs ssd_jax on a fresh Debian or Ubuntu machine with Python 3.11: the system packages the tests
# need (Chromium for the viewer's browser test, venv where Debian splits it off) with apt-get, then a
# virtual environment .venv beside this file holding the project and its extras (test, virdo, view).
# Run it as root or as a user who may sudo; it is safe to run again.
set -euo pipefail
cd "$(dirname "$0")"
missing=()
[ -x /usr/bin/chromium ] || missing+=(chromium)
python3.11 -c "import ensurepip, venv" 2>/dev/null || missing+=(python3.11-venv)
if [ "${#missing[@]}" -gt 0 ]; then
    sudo=""; [ "$(id -u)" -eq 0 ] || sudo="sudo"
    echo "setup.sh: apt-get install ${missing[*]}"
    $sudo apt-get update -qq
    $sudo apt-get install -y -qq "${missing[@]}"
fi
python3.11 -m venv .venv
.venv/bin/pip install --quiet --upgrade pip
.venv/bin/pip install --quiet -e '.[test,virdo,view]'
echo "setup.sh: installed into .venv (activate it with: . .venv/bin/activate)"

#!/usr/bin/env bash
# Installs what sbax needs on a fresh Debian machine, as root or through sudo:
# Debian packages (SuiteSparse/CHOLMOD, OpenBLAS, Ceres for the benchmark peer, a C++ toolchain,
# Chromium for the headless-browser test of `sbax view`)
# and the virtual environment .venv with sbax and its Python dependencies.
# Safe to run again: it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

PACKAGES=(libsuitesparse-dev libopenblas0-pthread libopenblas-pthread-dev libceres-dev cmake g++ python3-venv python3-dev pkg-config chromium)
missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "bootstrap: installing Debian packages: ${missing[*]}"
  if [ "$(id -u)" -eq 0 ]; then SUDO=""; elif command -v sudo >/dev/null; then SUDO="sudo"; else
    echo "bootstrap: need root or sudo to install: ${missing[*]}" >&2; exit 1; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.sbax-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/pip install -q --upgrade pip
  .venv/bin/pip install -q -e ".[test,cholmod,ray]"
  touch "$stamp"
fi

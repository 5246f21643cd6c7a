#!/usr/bin/env bash
# Installs what sbax needs on a fresh Debian machine, as root or through sudo, and no more:
#
#   scripts/bootstrap.sh demo   (make demo)  what `sbax solve` and `sbax demo` need: SuiteSparse
#                                            (CHOLMOD) and OpenBLAS, a C compiler for scikit-sparse,
#                                            the virtual environment .venv with sbax and its
#                                            runtime dependencies
#   scripts/bootstrap.sh test   (make test)  the above, plus what the tests need: Ceres, cmake and
#                                            g++ (the benchmark peer), Chromium (the browser test of
#                                            `sbax view`), GNU time (the memory benchmark), Ray, pytest
#
# Both end with `sbax warm-up`, which compiles every CPU kernel into numba's cache for this CPU and
# prints how long it took, so that no solve compiles inside its clock.
# Safe to run again: it installs only what is missing, and warm-up then only loads the cache.
set -euo pipefail
cd "$(dirname "$0")/.."

profile=${1:-demo}
case "$profile" in
  demo) PACKAGES=(libsuitesparse-dev libopenblas0-pthread gcc python3-venv python3-dev); EXTRAS="cholmod" ;;
  test) PACKAGES=(libsuitesparse-dev libopenblas0-pthread gcc python3-venv python3-dev
                  libopenblas-pthread-dev libceres-dev cmake g++ pkg-config chromium time); EXTRAS="test,cholmod,ray" ;;
  *) echo "usage: $0 [demo|test]" >&2; exit 2 ;;
esac

started=$(date +%s)
missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "bootstrap ($profile): installing Debian packages: ${missing[*]}"
  if [ "$(id -u)" -eq 0 ]; then SUDO=""; elif command -v sudo >/dev/null; then SUDO="sudo"; else
    echo "bootstrap: need root or sudo to install: ${missing[*]}" >&2; exit 1; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.sbax-installed-$profile
if [ "$profile" = demo ] && [ -f .venv/.sbax-installed-test ] && [ ! pyproject.toml -nt .venv/.sbax-installed-test ]; then
  :  # the test set-up holds the demo's
elif [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "bootstrap ($profile): installing sbax[$EXTRAS] into .venv"
  .venv/bin/pip install -q --upgrade pip
  .venv/bin/pip install -q -e ".[$EXTRAS]"
  touch "$stamp"
fi
.venv/bin/sbax warm-up --verbose 0
echo "bootstrap ($profile): ready in $(( $(date +%s) - started )) s; .venv is $(du -sh .venv | cut -f1)"

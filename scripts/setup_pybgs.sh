#!/usr/bin/env bash
# Optional: BGSLibrary's Python bindings (pybgs), for the C++ ViBe row of
# benchmarks/bench_lk_vibe.py. Not part of scripts/setup.sh: it compiles BGSLibrary
# against the system OpenCV (apt-get install libopencv-dev cmake) and takes several
# minutes. Run scripts/setup.sh first.
#
#   bash scripts/setup_pybgs.sh
#   PYBGS_JOBS=1 bash scripts/setup_pybgs.sh     # compile with one job (a busy machine)
set -euo pipefail
cd "$(dirname "$0")/.."

[ -x .venv/bin/python ] || { echo "[pybgs] no .venv: run scripts/setup.sh first" >&2; exit 1; }
if [ -z "${SEMSLAM_NO_APT:-}" ] && command -v apt-get >/dev/null 2>&1; then
  SUDO=""
  [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && SUDO="sudo"
  missing=""
  for p in libopencv-dev cmake g++; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
  if [ -n "$missing" ]; then
    echo "[pybgs] apt-get install$missing"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing
  fi
fi
.venv/bin/python -m pip install -q setuptools wheel
CMAKE_BUILD_PARALLEL_LEVEL=${PYBGS_JOBS:-$(nproc)} .venv/bin/python -m pip install --no-build-isolation "pybgs==3.3.1"
.venv/bin/python -c "import pybgs; pybgs.ViBe(); print('[pybgs] BGSLibrary ViBe available')"

#!/usr/bin/env bash
# The GPU check of the fused MC-GRU scan in one command, for a CUDA machine (< 5 min on an H100):
#
#   bash scripts/gpu_check.sh [OUT_DIR]        (default: $OUT if set, else gpu-check/)
#
# Needs a python3 with torch (CUDA), triton and lightning; mcgru itself runs from this checkout
# (no install). The bench's OpenSees column needs openseespy: where the environment lacks it,
# `bash scripts/gpu_carry.sh` (on a machine with PyPI) packs it into .gpu-carry/, which this
# script unpacks. See scripts/gpu_check.py for the phases; writes OUT_DIR/gpu_check.log,
# gpu_check.json and bench.json. Exit status: 0 all passed, 1 a correctness check failed,
# 2 only a speed criterion was missed, 3 no CUDA device.
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-${OUT:-gpu-check}}
mkdir -p "$out"
python=${PYTHON:-python3}
if ! "$python" -c "import openseespy.opensees" 2>/dev/null && [ -f .gpu-carry/opensees-site.tar.xz ]; then
    site=$(mktemp -d /tmp/mcgru-site.XXXXXX)
    tar -C "$site" -xJf .gpu-carry/opensees-site.tar.xz
    export PYTHONPATH="$site${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
"$python" scripts/gpu_check.py --out "$out" "${@:2}" 2>&1 | tee "$out/gpu_check.log"

#!/usr/bin/env bash
# Packs what scripts/gpu_check.sh needs beyond torch/triton/lightning for a GPU machine that
# reaches no package registry: openseespy (the bench's column simulator) for CPython 3.12 on
# Linux x86_64, into .gpu-carry/opensees-site.tar.xz (~13 MB; git ignores .gpu-carry/).
# The wheel's opensees.so is 254 MB with symbols; stripped it is 40 MB and imports the same.
# Run on a machine with PyPI:  bash scripts/gpu_carry.sh   (about a minute)
set -euo pipefail
cd "$(dirname "$0")/.."
work=$(mktemp -d /tmp/mcgru-carry.XXXXXX)
trap 'rm -rf "$work"' EXIT
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux1_x86_64 \
    -d "$work/wheels" "openseespy==3.8.0.0" "openseespylinux==3.8.0.0"
mkdir -p "$work/site" .gpu-carry
for wheel in "$work"/wheels/*.whl; do (cd "$work/site" && python3 -m zipfile -e "$wheel" .); done
strip --strip-unneeded "$work/site/openseespylinux/opensees.so"
tar -C "$work/site" -cJf .gpu-carry/opensees-site.tar.xz .
ls -la .gpu-carry/opensees-site.tar.xz

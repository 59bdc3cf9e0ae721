#!/usr/bin/env bash
# The CUDA check, run on a GPU machine lent through the `device` tool, from the repository root,
# with the wheels of `python tools/device_bundle.py` carried in .devcarry/ (carry: [".devcarry"]).
# That machine has Python 3.12 with numpy, scipy, PyYAML, rich and pytest, and no network.
#
# What it does, each step's output under $OUT (or ./out/cuda_check where OUT is unset):
#   1. the card (nvidia-smi);
#   2. the CUDA-parametrized tests: Dr.Jit on CUDA against the numpy reference, quads on CUDA;
#   3. `leafpipe bench sim --backend cuda` at 1M and 10M leaves (the issue's goal: 10M leaves
#      under 2 ms a frame), JSON each;
#   4. one small frame of the default shot path traced on CUDA (cuda_ad_rgb), to compare here
#      with the same frame rendered on LLVM (see benchmarks/README.md, "CUDA").
# Exits non-zero if a step fails; later steps still run so that one call gives every figure.
set -uo pipefail
OUT=${OUT:-out/cuda_check}
mkdir -p "$OUT" /tmp/site
cd "$(dirname "$0")/.."
export PYTHONUNBUFFERED=1 PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
PY=${PY:-python3}
status=0
step() { echo "== $*"; }

step unpack wheels
for w in .devcarry/*.whl; do "$PY" -m zipfile -e "$w" /tmp/site || status=1; done

step card
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>&1 | tee "$OUT/gpu.txt"

step CUDA tests
"$PY" -m pytest -q -p no:cacheprovider -k cuda tests/test_sim.py tests/test_quads.py 2>&1 \
    | tee "$OUT/tests.txt" || status=1

for n in 1000000 10000000; do
    step "bench sim --backend cuda --leaves $n"
    "$PY" -m leafpipe bench sim --backend cuda --leaves "$n" --frames 24 --numpy-leaves 20000 --json \
        > "$OUT/bench_sim_cuda_$n.json" 2> "$OUT/bench_sim_cuda_$n.err" || status=1
    cat "$OUT/bench_sim_cuda_$n.json" "$OUT/bench_sim_cuda_$n.err"
done

step "render one frame on CUDA"
# -D render.denoise=false: the device bundle does not carry mitsuba-oidn (48 MB; the carry is 64 MiB)
"$PY" -m leafpipe render scenes/default.yaml --backend cuda --frames 1040 --res 160x90 --spp 4 \
    -D render.denoise=false --out "$OUT/render_cuda" 2>&1 | tee "$OUT/render.txt" || status=1

echo "== status $status"
exit $status

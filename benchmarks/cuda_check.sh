#!/usr/bin/env bash
# The CUDA check, run on a GPU machine lent through the `device` tool, from the repository root,
# with what `python tools/device_bundle.py` writes carried in .devcarry/ (carry: [".devcarry"]):
# the wheels, and the LLVM side of the backend agreement test (that machine may have no libLLVM).
# That machine has Python 3.12 with numpy, scipy, PyYAML, rich, pillow, pytest and pytest-xdist,
# and no network. Give the call a timeout of about 540 s.
#
# What it does; its whole output in $OUT/log.txt (OUT unset: ./out/cuda_check), beside the bench
# JSON and the frame (the tool brings back at most 8 files):
#   1. the card (nvidia-smi);
#   2. LLVM and CUDA agree (tests/test_backends_agree.py: simulation states, a small frame);
#   3. `leafpipe bench sim --backend cuda` at 1M and 10M leaves (the issue's goal: 10M leaves
#      under 2 ms a frame), JSON each;
#   4. every per-backend test on CUDA (`pytest -m cuda`: the simulation, quad, integrator and
#      render tests that take the backend_name fixture), within TESTS_S seconds (default 240);
#      tests that need a package the bundle leaves out (USD, PyAV, OpenColorIO, OIDN, OpenJD) are
#      reported as skipped (LEAFPIPE_DEVICE_CHECK, tests/conftest.py);
#   5. one small frame of the default shot path traced on CUDA (cuda_ad_rgb).
# Exits non-zero if a step fails; later steps still run so that one call gives every figure.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out/cuda_check}
mkdir -p "$OUT" /tmp/site
export PYTHONUNBUFFERED=1 PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
PY=${PY:-python3}
status=0
step() { echo "== $*"; }
exec > >(tee "$OUT/log.txt") 2>&1

step unpack wheels
for w in .devcarry/*.whl; do "$PY" -m zipfile -e "$w" /tmp/site || status=1; done

step card
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv

export LEAFPIPE_DEVICE_CHECK=1 LEAFPIPE_LLVM_AGREE=$PWD/.devcarry/llvm_agree.npz
step "LLVM and CUDA agree"
"$PY" -m pytest -q -p no:cacheprovider -rs tests/test_backends_agree.py || status=1

for n in 1000000 10000000; do
    step "bench sim --backend cuda --leaves $n"
    "$PY" -m leafpipe bench sim --backend cuda --leaves "$n" --frames 24 --numpy-leaves 20000 --json \
        > "$OUT/bench_sim_cuda_$n.json" || status=1
    cat "$OUT/bench_sim_cuda_$n.json"
done

step "per-backend tests on CUDA"
# -m cuda: the [cuda] half of every backend_name test. Four workers, each module on one (its
# fixtures are built once per backend).
timeout "${TESTS_S:-240}" "$PY" -m pytest -q -p no:cacheprovider -rs -m cuda -n 4 --dist loadscope \
    --ignore tests/test_backends_agree.py tests/ || status=1

step "render one frame on CUDA"
# -D render.denoise=false: the device bundle does not carry mitsuba-oidn (48 MB; the carry is 64 MiB)
"$PY" -m leafpipe render scenes/default.yaml --backend cuda --frames 1040 --res 160x90 --spp 4 \
    -D render.denoise=false --out "$OUT/render_cuda" || status=1

echo "== status $status"
exit $status

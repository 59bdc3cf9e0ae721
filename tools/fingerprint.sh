#!/usr/bin/env bash
# Render, simulate and cache a few frames of the default shot single-threaded into OUT, then print
# the fingerprint of every channel, array and USD sample (tools/fingerprint.py) to OUT/fingerprint.txt.
# Run before and after a refactor and diff the two listings: they must be equal. FP_ARGS (e.g.
# "-D collision.enabled=false") is added to every command that reads a shot.
set -euo pipefail
out=${1:?usage: tools/fingerprint.sh OUT}
cd "$(dirname "$0")/.."
lp=.venv/bin/leafpipe
export DRJIT_NUM_THREADS=1
mkdir -p "$out"
run() { taskset -c 0 "$@"; }
read -r -a extra <<< "${FP_ARGS:-}"
run $lp render scenes/default.yaml --frames 1001,1040 --res 160x90 --spp 4 --leaves 20000 --out "$out/render" "${extra[@]}" >/dev/null
run $lp simulate scenes/default.yaml --frames 1001,1040,1072 --leaves 20000 -o "$out/sim/garden.npz" "${extra[@]}" >/dev/null
run $lp simulate scenes/windy_birch.yaml --frames 1:3 --leaves 5000 -o "$out/sim/windy.npz" "${extra[@]}" >/dev/null
run $lp cache scenes/default.yaml --frames 1001:1003 --leaves 20000 --out "$out/cache" --format usda "${extra[@]}" >/dev/null
run $lp cache --stitch "$out/cache" --frames 1001:1003 >/dev/null
rm -f "$out"/render/*.jsonl "$out"/cache/leafpipe_cache.json
.venv/bin/python tools/fingerprint.py "$out" > "$out/fingerprint.txt"
wc -l "$out/fingerprint.txt"

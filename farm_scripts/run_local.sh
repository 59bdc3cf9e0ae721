#!/usr/bin/env bash
# Run every step of a leafpipe job bundle on this machine with `openjd run`, in dependency order
# (Cache, Stitch, Render, Preview), with the bundle's parameter_values.yaml.
#
#   farm_scripts/run_local.sh BUNDLE_DIR [openjd run options, e.g. -p 'Overrides=--res 64x36']
#
# Exits non-zero (openjd's status) as soon as a task of a step fails. LEAFPIPE and OPENJD name the
# executables (default: leafpipe and openjd on PATH). No logic here: leafpipe lists the steps and
# the parameter values; openjd runs them.
set -euo pipefail
bundle=${1:?usage: run_local.sh BUNDLE_DIR [openjd run options]}
shift
leafpipe=${LEAFPIPE:-leafpipe}
openjd=${OPENJD:-openjd}

params=$("$leafpipe" farm params "$bundle")
steps=$("$leafpipe" farm steps "$bundle")
for step in $steps; do
    echo "run_local.sh: step $step" >&2
    "$openjd" run "$bundle/template.yaml" --step "$step" --no-run-dependencies -p "$params" "$@" \
        || { rc=$?; echo "run_local.sh: step $step failed (status $rc)" >&2; exit "$rc"; }
done
echo "run_local.sh: all steps done" >&2

#!/usr/bin/env bash
# Run the steps of a leafpipe job bundle on this machine with `openjd run`, in dependency order
# (Cache, Stitch, Render, Preview), with the bundle's parameter_values.yaml.
#
#   farm_scripts/run_local.sh BUNDLE_DIR [openjd run options, e.g. -p 'Overrides=--res 64x36']
#
# Like a farm: every step whose dependencies succeeded runs (Render runs when Stitch fails); a step
# whose dependency failed is skipped. The exit status is that of the first failed step's leafpipe
# task (2 bad input, 1 run-time failure; read from the task's farm_task_end line), 0 when all
# succeed. LEAFPIPE and OPENJD name the executables (default: leafpipe and openjd on PATH).
set -uo pipefail
bundle=${1:?usage: run_local.sh BUNDLE_DIR [openjd run options]}
shift
leafpipe=${LEAFPIPE:-leafpipe}
openjd=${OPENJD:-openjd}

params=$("$leafpipe" farm params "$bundle") || exit $?
steps=$("$leafpipe" farm steps --deps "$bundle") || exit $?
declare -A status
final=0
log=$(mktemp)
trap 'rm -f "$log"' EXIT
while read -r step deps; do
    failed_dep=""
    for d in ${deps//,/ }; do
        [[ $d != - && ${status[$d]:-1} != 0 ]] && failed_dep=$d
    done
    if [[ -n $failed_dep ]]; then
        echo "run_local.sh: step $step skipped: its dependency $failed_dep did not succeed" >&2
        status[$step]=skipped
        continue
    fi
    echo "run_local.sh: step $step" >&2
    if "$openjd" run "$bundle/template.yaml" --step "$step" --no-run-dependencies -p "$params" "$@" 2>&1 | tee "$log"; then
        status[$step]=0
    else
        rc=$(grep -o '"event": "farm_task_end", "status": [0-9]*' "$log" | tail -n 1 | grep -o '[0-9]*$')
        rc=${rc:-1}
        status[$step]=$rc
        echo "run_local.sh: step $step failed (status $rc)" >&2
        [[ $final == 0 ]] && final=$rc
    fi
done <<< "$steps"
[[ $final == 0 ]] && echo "run_local.sh: all steps done" >&2
exit "$final"

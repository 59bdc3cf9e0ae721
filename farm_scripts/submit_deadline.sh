#!/usr/bin/env bash
# Submit a leafpipe job bundle to AWS Deadline Cloud (needs the `deadline` CLI, a configured farm
# and queue: `deadline config set defaults.farm_id ...`, `... defaults.queue_id ...`).
#
#   farm_scripts/submit_deadline.sh BUNDLE_DIR [deadline bundle submit options]
#   e.g. farm_scripts/submit_deadline.sh bundle/ --name garden_lowres -p 'Overrides=--res 480x270 --spp 4'
#
# Deadline reads BUNDLE_DIR/template.yaml and BUNDLE_DIR/parameter_values.yaml itself; options
# given here (-p Name=Value, --priority, --max-retries-per-task, ...) are passed on unchanged.
set -euo pipefail
bundle=${1:?usage: submit_deadline.sh BUNDLE_DIR [deadline bundle submit options]}
shift
deadline=${DEADLINE:-deadline}
exec "$deadline" bundle submit "$bundle" "$@"

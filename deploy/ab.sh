#!/usr/bin/env bash
# A/B of load figures on a shared machine: runs deploy/load.sh's phases for each variant in
# turn, ROUNDS times, so that every variant meets the same spells of load from elsewhere.
# Usage: deploy/ab.sh ROUNDS PHASES VARIANT...
#   VARIANT = LABEL=BIN[,VAR=VALUE...]   (environment for the server, e.g.
#             ABLATION_PLANNER_SCHED=normal,ABLATION_PLANNER_NICE=0)
# Example: deploy/ab.sh 3 status3d base=/tmp/old-bin new=target/release/ablation-planner
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
rounds=$1 phases=$2
shift 2
for r in $(seq "$rounds"); do
  for v in "$@"; do
    label=${v%%=*} rest=${v#*=}
    IFS=, read -r -a parts <<<"$rest"
    bin=${parts[0]}
    echo "#### round $r: $label ($rest)"
    env "${parts[@]:1}" "$here/load.sh" "$bin" sqlite "$phases"
  done
done

#!/usr/bin/env bash
# Long behaviour-policy run, one core, resumable: re-running the same command continues from the checkpoint.
#   scripts/behaviour/train.sh TASK ALGO STEPS CORE [extra omiga args...]
# e.g. scripts/behaviour/train.sh Hopper-3x1 happo 3000000 0 --policy-every 20000
# Logs and checkpoints go to $OMIGA_RUNS/${OMIGA_RUN_NAME:-<task>-<algo>}/: the behaviour-runs root OMIGA_RUNS
# defaults to runs/behaviour in the checkout (ignored by git); selection.json names runs relative to it.
set -euo pipefail
TASK=$1; ALGO=$2; STEPS=$3; CORE=$4; shift 4
REPO=$(cd "$(dirname "$0")/../.." && pwd)
RUNS=${OMIGA_RUNS:-$REPO/runs/behaviour}
OUT="$RUNS/${OMIGA_RUN_NAME:-$(echo "$TASK" | tr 'A-Z' 'a-z')-$ALGO}"
mkdir -p "$OUT"
# taskset binds the run to one core: XLA sizes its thread pool by the CPUs a process may use.
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
RESUME=""
[ -f "$OUT/checkpoint.msgpack" ] && RESUME="--resume"
cd "$REPO"
exec taskset -c "$CORE" python -m omiga.cli.main behaviour train --task "$TASK" --algo "$ALGO" --steps "$STEPS" \
    --out "$OUT" $RESUME --quiet "$@"

#!/usr/bin/env bash
# The commands that made the committed behaviour policies and the registry (2 shared CPU cores).
# Each step is resumable / re-runnable; see docs/datasets/BEHAVIOUR.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
RUNS=${OMIGA_RUNS:-/work/runs_behaviour}

# 1. behaviour training (one core each; re-running continues from checkpoint.msgpack)
#    Hopper was stopped at 1.26M steps (checkpoint 1.2M), HalfCheetah at 3.33M (checkpoint 3.3M),
#    Ant at 1.0M (checkpoint + replay buffer at 1.0M); the same commands resume them.
scripts/behaviour/train.sh Hopper-3x1 happo 3000000 0 --policy-every 10000
scripts/behaviour/train.sh HalfCheetah-6x1 happo 4000000 1 --policy-every 20000
scripts/behaviour/train.sh Ant-2x4 matd3 1500000 0 --policy-every 25000

# 2. pick medium / expert policies and the medium-replay path, copy them into omiga/registry/checkpoints/<task>/
python scripts/behaviour/select_checkpoints.py hopper-3x1 "$RUNS/hopper-3x1-happo" --medium-target 724 \
    --max-step 1200128 --expert-step 970752
python scripts/behaviour/select_checkpoints.py halfcheetah-6x1 "$RUNS/halfcheetah-6x1-happo" --medium-target 1426 \
    --expert-target 2785 --max-step 3300000
#    Ant: expert chosen with --expert-target 2055 among late checkpoints (975000), medium from 40-episode
#    evaluations of 375k-525k (525000: 1386 +- 943)
python scripts/behaviour/select_checkpoints.py ant-2x4 "$RUNS/ant-2x4-matd3" --medium-target 1419 --medium-step 525000 \
    --expert-step 975000 --max-step 1000000

# 3. build every dataset, record checksums and statistics, write the cards (lite first)
python scripts/behaviour/make_registry.py hopper-3x1 --sizes lite full
python scripts/behaviour/make_registry.py halfcheetah-6x1 --sizes lite full
for q in expert medium medium-replay; do   # side by side, then medium-expert + references + cards
    python scripts/behaviour/make_registry.py ant-2x4 --sizes lite full --qualities $q --no-cards &
done; wait
python scripts/behaviour/make_registry.py ant-2x4 --sizes lite full --qualities medium-expert

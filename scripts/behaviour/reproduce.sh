#!/usr/bin/env bash
# The commands that made the committed behaviour policies and the registry (2 shared CPU cores).
# Each step is resumable / re-runnable; see docs/datasets/BEHAVIOUR.md.
set -euo pipefail
cd "$(dirname "$0")/../.."
# The behaviour-runs root (train.sh and select_checkpoints.py use the same default); selection.json records
# each run by its folder name under it.
export OMIGA_RUNS=${OMIGA_RUNS:-$PWD/runs/behaviour}
RUNS=$OMIGA_RUNS

# 1. behaviour training (one core each; re-running continues from checkpoint.msgpack)
#    Hopper was stopped at 1.26M steps (checkpoint 1.2M), HalfCheetah at 3.33M (checkpoint 3.3M),
#    Ant at 1.0M (checkpoint + replay buffer at 1.0M); the same commands resume them.
scripts/behaviour/train.sh Hopper-3x1 happo 3000000 0 --policy-every 10000
scripts/behaviour/train.sh HalfCheetah-6x1 happo 4000000 1 --policy-every 20000
scripts/behaviour/train.sh Ant-2x4 matd3 1500000 0 --policy-every 25000
#    Hopper's medium and medium-replay come from a second run that lingers near the medium level, as the
#    paper's did (its Hopper medium-replay holds 1.31M transitions up to medium; the run above passes medium
#    at 61k steps): 61,440 steps at the default actor lr held constant (stopped once at 40,960 and resumed:
#    a resume re-seeds the environments, so keep that stop), then actor lr 1e-5 (recorded in resumes.jsonl).
export OMIGA_RUN_NAME=hopper-3x1-happo-plateau
scripts/behaviour/train.sh Hopper-3x1 happo 40960 0 --policy-every 4096 --set lr_final_frac=1.0
scripts/behaviour/train.sh Hopper-3x1 happo 61440 0 --policy-every 4096 --set lr_final_frac=1.0
scripts/behaviour/train.sh Hopper-3x1 happo 1500000 0 --policy-every 10000 --set lr_final_frac=1.0 --set actor_lr=1e-5
unset OMIGA_RUN_NAME

# 2. pick medium / expert policies and the medium-replay path, copy them into omiga/registry/checkpoints/<task>/
python scripts/behaviour/select_checkpoints.py hopper-3x1 "$RUNS/hopper-3x1-happo" --medium-target 724 \
    --max-step 1200128 --expert-step 970752
#    Hopper: expert from the long run (first call), medium + medium-replay from the plateau run
python scripts/behaviour/select_checkpoints.py hopper-3x1 "$RUNS/hopper-3x1-happo-plateau" --keep-expert \
    --medium-target 724 --replay-target 746 --max-step 1500000 --max-replay 24 --dense-until 61440 \
    --episodes 48 --probe-episodes 48 --candidates 8
#    HalfCheetah's expert was chosen with --expert-target 2785 among the second half (2701312); the second call
#    keeps it and picks medium for the medium and medium-replay levels together
python scripts/behaviour/select_checkpoints.py halfcheetah-6x1 "$RUNS/halfcheetah-6x1-happo" --medium-target 1426 \
    --expert-step 2701312 --max-step 3300000
python scripts/behaviour/select_checkpoints.py halfcheetah-6x1 "$RUNS/halfcheetah-6x1-happo" --keep-expert \
    --medium-target 1426 --replay-target 656 --max-step 1200000 --episodes 24 --probe-episodes 16
#    Ant: expert chosen with --expert-target 2055 among late checkpoints (975000), medium from 40-episode
#    evaluations of 375k-525k (525000: 1386 +- 943)
python scripts/behaviour/select_checkpoints.py ant-2x4 "$RUNS/ant-2x4-matd3" --medium-target 1419 --medium-step 525000 \
    --expert-step 975000 --max-step 1000000 --shares start

# 3. build every dataset, record checksums and statistics, write the cards (lite first). The first builds
#    (every Ant dataset, the Hopper and HalfCheetah experts) kept episodes in finish order; the later ones use
#    the unbiased round-robin order (omiga/data/recipes.py)
python scripts/behaviour/make_registry.py hopper-3x1 --sizes lite full --qualities expert --episode-order finish --no-cards
python scripts/behaviour/make_registry.py hopper-3x1 --sizes lite full --qualities medium medium-replay medium-expert
python scripts/behaviour/make_registry.py halfcheetah-6x1 --sizes lite full --qualities expert --episode-order finish --no-cards
python scripts/behaviour/make_registry.py halfcheetah-6x1 --sizes lite full --qualities medium medium-replay medium-expert
for q in expert medium medium-replay; do   # side by side, then medium-expert + references + cards
    python scripts/behaviour/make_registry.py ant-2x4 --sizes lite full --qualities $q --no-cards --episode-order finish &
done; wait
python scripts/behaviour/make_registry.py ant-2x4 --sizes lite full --qualities medium-expert

# 4. the noise-free return of every dataset's behaviour policies (each policy once; entries that have it are
#    skipped, so rerun it with --force NAME ... after a dataset is rebuilt), into the registry and the cards
python scripts/behaviour/policy_returns.py

"""Keep the training record of a SMAX behaviour run that is not the one a map's datasets came from (a recipe
tried for a map whose medium or good level was not reached), and draw it like the datasets' own run.

    python scripts/behaviour/keep_training_curve.py smax-5m_vs_6m runs/behaviour/smax-5m_vs_6m-rmappo --trainer rMAPPO

The run's ``progress.csv`` is copied to ``omiga/registry/checkpoints/<task>/training-<run>.csv`` and drawn as
``docs/datasets/<run>_training.png`` (return and win rate per update against env steps).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from make_smax_registry import training_curve  # noqa: E402

from omiga.datasets import registry as reg  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("task", help="smax-<map>, a task of the registry")
    ap.add_argument("run", type=Path, help="the behaviour run folder (has progress.csv)")
    ap.add_argument("--trainer", default="MAPPO", help="the trainer's name in the figure's title")
    args = ap.parse_args()
    progress = args.run / "progress.csv"
    if not progress.is_file():
        raise SystemExit(f"{progress}: no such file (is {args.run} a behaviour run folder?)")
    target_dir = reg.CHECKPOINT_ROOT / args.task
    if not target_dir.is_dir():
        raise SystemExit(f"{args.task}: no registry checkpoints folder {target_dir.relative_to(REPO)}")
    kept = target_dir / f"training-{args.run.name}.csv"
    shutil.copyfile(progress, kept)
    png = REPO / "docs" / "datasets" / f"{args.run.name}_training.png"
    training_curve(args.task, kept, {}, png, trainer=args.trainer)
    print(f"kept {kept.relative_to(REPO)}, drew {png.relative_to(REPO)}")


if __name__ == "__main__":
    main()

"""Run records: one JSON file per run (one seed of one sweep cell), the unit every report is built from.

A record is written once, atomically, when its run has finished, at
``<records>/<suite>/<protocol>/<dataset>/<algo>[+overrides]/seed<k>.json``. Its fields (schema ``omiga.run/1``):

- ``schema``, ``suite``, ``protocol`` ("full" / "reduced" / "custom"), ``cell`` (the cell's slug, e.g.
  ``halfcheetah-6x1-medium-replay/omiga+alpha=2``), ``label`` (algorithm plus overrides, as a table shows it);
- ``algo``, ``overrides`` (the suite's algorithm overrides), ``algo_config`` (every field, as trained; its
  ``compute_dtype`` that of the last stretch), ``compute_dtypes`` (the matmul dtype of each stretch of training,
  ``[{"from_step", "dtype"}, ...]``: more than one where an 'auto' run was resumed on another kind of machine;
  records before 2026-12-22 lack it and trained in ``algo_config``'s dtype throughout), ``train_config``
  (``TrainConfig``'s fields);
- ``dataset``, ``task``, ``quality``, ``env``, ``dataset_checksum``, ``behaviour_return`` ({mean, std, ...}),
  ``behaviour_win_rate`` (SMAX/SMAC only, else null);
- ``seed``, ``seeds_in_batch`` (the seeds that trained together with it);
- ``evaluations``: a list of {``step``, ``return_mean``, ``return_std``, ``normalised_score``, ``win_rate``}
  (score and win rate null where they do not apply), the last one being ``final``;
- ``final``: the last evaluation;
- ``value_check``: whether the seed's critic diverged (:func:`omiga.train.health.value_checks`: the logged return
  estimates against the bounds the data's rewards allow, and the first step outside them), null for an algorithm
  without a critic; records before 2026-12-22 lack it;
- ``iterations_per_s`` (gradient steps per second of this seed's batch, training only: the median of the
  logged rates, robust to a suspended or briefly overloaded stretch),
  ``train_seconds``, ``wall_seconds`` (the cell's, all calls together; a call killed midway counts up
  to its last beat, at most 30 s short), ``commit`` (of the last call
  that trained it: a cell shared by suites may be recorded later, by other code), ``device`` (where it
  trained: JAX platform and kind, CPU model, whether the CPU has bf16 matrix units, the cores XLA could use;
  a run resumed on another machine names each, ``; ``-separated), ``finished`` (UTC ISO time).
"""

from __future__ import annotations

import importlib.metadata
import json
import re
import subprocess
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from omiga.errors import OmigaInputError
from omiga.fileio import write_atomic

SCHEMA = "omiga.run/1"
DEVICES_SEPARATOR = "; "
"""Between the devices of a record whose cell trained on more than one (resumed on another machine)."""
REQUIRED = ("suite", "cell", "label", "algo", "dataset", "task", "quality", "seed", "evaluations", "final",
            "behaviour_return", "commit")
_SEED_FILE = re.compile(r"^seed(\d+)\.json$")


def record_path(records_dir: str | Path, suite: str, protocol: str, cell_slug: str, seed: int) -> Path:
    """Where the record of ``seed`` of a cell lives."""
    return Path(records_dir) / suite / protocol / cell_slug / f"seed{seed}.json"


def code_version() -> str:
    """The commit of the checkout omiga runs from (``-dirty`` when ``omiga/`` has uncommitted changes), or
    the installed version where omiga is not a git checkout."""
    package = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=package, capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "."], cwd=package,
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        head = None
    if head is None or head.returncode != 0:
        return f"omiga {importlib.metadata.version('omiga')}"
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def write_record(path: str | Path, record: dict[str, Any]) -> None:
    """Write a record atomically (a reader never sees half of one)."""
    write_atomic(path, (json.dumps({"schema": SCHEMA, **record}, indent=1, sort_keys=False) + "\n").encode())


def read_record(path: str | Path) -> dict[str, Any]:
    """One record, checked: a file that is not a run record raises one line naming it."""
    path = Path(path)
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise OmigaInputError(path, f"not a readable JSON record ({error.__class__.__name__})") from None
    if not isinstance(record, dict) or record.get("schema") != SCHEMA:
        raise OmigaInputError(path, f"not an omiga run record (schema must be '{SCHEMA}')")
    missing = [k for k in REQUIRED if k not in record]
    if missing:
        raise OmigaInputError(path, f"run record lacks field(s) {', '.join(missing)}")
    from omiga.algos import ALGORITHMS, ALIASES

    if ALIASES.get(record["algo"], record["algo"]) not in ALGORITHMS:
        raise OmigaInputError(path, f"a run of algorithm '{record['algo']}', which this omiga does not have "
                                    f"(known: {', '.join(ALGORITHMS)})")
    return record


def trained_algo_config(record: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """The algorithm config a record's run trained with, as recorded ({} in a record from before configs were
    recorded), and whether its agents act discretely (its env family), which decides the fields that apply."""
    from omiga.envs import DISCRETE_ENV_FAMILIES

    return record.get("algo_config") or {}, record.get("env") in DISCRETE_ENV_FAMILIES


def load_records(paths: Iterable[str | Path]) -> list[dict[str, Any]]:
    """Every run record under the given files or folders (folders are searched for ``seed<k>.json``)."""
    records: list[dict[str, Any]] = []
    for given in paths:
        given = Path(given)
        if given.is_dir():
            files = sorted(p for p in given.rglob("*.json") if _SEED_FILE.match(p.name))
        elif given.is_file():
            files = [given]
        else:
            raise OmigaInputError(given, "no such file or folder")
        records += [read_record(p) for p in files]
    if not records:
        raise OmigaInputError(", ".join(str(p) for p in paths), "holds no run records (seed<k>.json)")
    return records

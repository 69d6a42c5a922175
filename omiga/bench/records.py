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

:class:`RunRecord` states these fields' types; :func:`read_record` checks every record against it.
"""

from __future__ import annotations

import importlib.metadata
import json
import re
import subprocess
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any

import pydantic
from annotated_types import Len

from omiga.errors import OmigaInputError
from omiga.fileio import write_atomic

SCHEMA = "omiga.run/1"
DEVICES_SEPARATOR = "; "
"""Between the devices of a record whose cell trained on more than one (resumed on another machine)."""
_SEED_FILE = re.compile(r"^seed(\d+)\.json$")


# ------------------------------------------------------------------------------------------ the schema
class _Part(pydantic.BaseModel):
    """A part of a record as JSON holds it: strict types (a number written as a string is an error, not a
    number), fields this schema does not name kept as they are (a record from a later omiga still reads)."""

    model_config = pydantic.ConfigDict(strict=True, extra="allow")


def _named_non_finite(value: Any) -> Any:
    """``value_check.value`` names a non-finite estimate ("nan", "inf", "-inf"; strict JSON has no such number)."""
    return float(value) if value in ("nan", "inf", "-inf") else value


class Evaluation(_Part):
    step: int
    return_mean: float
    return_std: float
    normalised_score: float | None = None
    win_rate: float | None = None


class DtypeStretch(_Part):
    from_step: int
    dtype: str


class BehaviourReturn(_Part):
    mean: float
    std: float | None = None
    min: float | None = None
    max: float | None = None


class ValueCheck(_Part):
    metrics: list[str]
    bounds: Annotated[list[float], Len(2, 2)]
    limits: Annotated[list[float], Len(2, 2)]
    diverged_at: int | None
    metric: str | None
    value: Annotated[float | None, pydantic.BeforeValidator(_named_non_finite)]


class RunRecord(_Part):
    """Schema ``omiga.run/1`` (the module docstring). Fields with a default are absent from older records."""

    suite: str
    cell: str
    label: str
    algo: str
    dataset: str
    task: str
    quality: str
    seed: int
    evaluations: Annotated[list[Evaluation], Len(1)]
    final: Evaluation
    behaviour_return: BehaviourReturn
    commit: str
    protocol: str | None = None
    env: str | None = None
    overrides: dict[str, Any] | None = None
    algo_config: dict[str, Any] | None = None
    compute_dtypes: list[DtypeStretch] | None = None
    train_config: dict[str, Any] | None = None
    dataset_checksum: str | None = None
    behaviour_win_rate: float | None = None
    seeds_in_batch: list[int] | None = None
    value_check: ValueCheck | None = None
    iterations_per_s: float | None = None
    train_seconds: float | None = None
    wall_seconds: float | None = None
    device: str | None = None
    finished: str | None = None


REQUIRED = tuple(name for name, field in RunRecord.model_fields.items() if field.is_required())
"""The fields every record has, older ones included."""
_JSON_KINDS = {str: "a string", bool: "a boolean", int: "a number", float: "a number", type(None): "null",
               list: "a list", dict: "an object"}
_EXPECTED = {"float_type": "a number", "int_type": "an integer", "string_type": "a string", "bool_type": "a boolean",
             "dict_type": "an object", "model_type": "an object", "list_type": "a list"}


def _type_error(error: pydantic.ValidationError) -> str:
    """The first wrong field of ``error`` in one line: where it is, what it must hold and what it holds."""
    first = error.errors(include_url=False)[0]
    where = "".join(f"[{part}]" if isinstance(part, int) else f".{part}" for part in first["loc"]).lstrip(".")
    found, kind = first["input"], first["type"]
    if kind == "missing":
        return f"run record lacks field {where}"
    if kind in ("too_short", "too_long"):
        context = first["ctx"]
        bound = f"at least {context['min_length']}" if kind == "too_short" else f"at most {context['max_length']}"
        return f"run record field {where}: expected a list of {bound} item(s), got {len(found)}"
    shown = json.dumps(found) if isinstance(found, (str, int, float, bool)) else ""
    shown = shown if len(shown) <= 40 else shown[:37] + "..."
    return (f"run record field {where}: expected {_EXPECTED.get(kind, first['msg'])}, got "
            f"{_JSON_KINDS.get(type(found), type(found).__name__)}" + (f" {shown}" if shown else ""))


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
    """One record, checked against :class:`RunRecord`: a file that is not a run record, or one with a field of the
    wrong type, raises one line naming the file and the field. The record is returned as read."""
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
    try:  # the report computes with these fields: a wrong type would stop it deep inside
        RunRecord.model_validate(record)
    except pydantic.ValidationError as error:
        raise OmigaInputError(path, _type_error(error)) from None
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


def dataset_rebuilt(record: dict[str, Any]) -> str | None:
    """Where a registered dataset was rebuilt since the run trained on it (its registry checksum is no longer
    the record's ``dataset_checksum``, e.g. SMAX's datasets after the reward became SMAC's), the difference in
    words; None where it is the same file, or the dataset is not the registry's."""
    from omiga.datasets.registry import load_registry

    entry = load_registry()["datasets"].get(str(record.get("dataset")))
    recorded, now = record.get("dataset_checksum"), (entry or {}).get("checksum")
    if recorded is None or now is None or recorded == now:
        return None
    return f"dataset rebuilt since (checksum {recorded[:12]}, now {now[:12]})"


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

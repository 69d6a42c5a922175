"""The report's cells: run records (:mod:`omiga.bench.records`) grouped into tables, rows and columns, in the
paper's order, with the flags a cell carries (stale config, diverged critic).

The unit of the report is a *table*: the records of one suite under one protocol. In a table a row is a
dataset and a column an algorithm plus the suite's overrides (its *column label*); overrides that a suite sets
for one dataset only (the paper's alpha 2 on 6h_vs_8z-poor) are listed under the table instead of making a
column of their own. A *cell* is the runs (one per seed) of one dataset and column.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable
from functools import cache
from pathlib import Path
from typing import Any

from omiga.bench.records import dataset_rebuilt, trained_algo_config
from omiga.errors import OmigaInputError

Record = dict[str, Any]
PUBLISHED = Path(__file__).with_name("published.json")
# The paper's row order: MaMuJoCo's qualities, then SMAC's (each task has one family), then mixes.
QUALITY_ORDER = ("expert", "good", "medium", "medium-replay", "medium-expert", "poor")
# The paper's column order; OMIGA and its variants come last (other algorithms before them).
ALGO_ORDER = ("bc", "bcq-ma", "cql-ma", "icq", "omar", "omiga", "omiga-w/o-w", "omiga-local-w")
DTYPES = ("float32", "bfloat16")

STALE_MARK = "†"   # a cell trained with an earlier config, or dataset, than it trains with now (:func:`stale_differences`)
DIVERGED_MARK = "‡"   # a cell with a seed whose critic diverged (:func:`diverged`)


@cache
def load_published() -> dict[str, Any]:
    """The paper's Table 1 (multi-agent MuJoCo) as ``published.json`` holds it."""
    return json.loads(PUBLISHED.read_text())


def prepare(records: Iterable[Record]) -> list[Record]:
    """The records, each once, with ``column`` (its column label) and ``settings`` (its per-dataset overrides).

    A run given twice (the same folder passed twice) counts once; two different records of one run raise.
    """
    runs: dict[tuple[Any, ...], Record] = {}
    for record in records:
        record = {**record, "protocol": record.get("protocol") or "unrecorded", "env": record.get("env") or "unrecorded",
                  "overrides": record.get("overrides") or {}}
        key = (record["suite"], record["protocol"], record["cell"], record["seed"])
        if runs.setdefault(key, record) != record:
            raise OmigaInputError("/".join(map(str, key)), "two different records of this run (give each sweep once)")
    records = list(runs.values())
    settings = _dataset_settings(records)
    return [{**r, "settings": settings[id(r)], "column": _column(r, settings[id(r)])} for r in records]


def _dataset_settings(records: list[Record]) -> dict[int, dict[str, Any]]:
    """Per record (by id), the overrides its suite sets for its dataset only: shared by every cell of its
    algorithm on its dataset and absent from that algorithm's cells on some other dataset of the table."""
    cells = group(records, "suite", "protocol", "algo", "dataset")
    lacking: dict[tuple[Any, ...], set[str]] = defaultdict(set)  # keys some dataset of an algorithm lacks
    keys: dict[tuple[Any, ...], set[str]] = defaultdict(set)
    for (suite, protocol, algo, _), runs in cells.items():
        keys[suite, protocol, algo] |= {k for r in runs for k in r["overrides"]}
    for (suite, protocol, algo, _), runs in cells.items():
        lacking[suite, protocol, algo] |= {k for r in runs for k in keys[suite, protocol, algo] - r["overrides"].keys()}
    settings = {}
    for (suite, protocol, algo, _), runs in cells.items():
        shared = {k: v for k, v in runs[0]["overrides"].items() if all(_same(r["overrides"].get(k), v) for r in runs)}
        fixed = {k: v for k, v in shared.items() if k in lacking[suite, protocol, algo]}
        settings.update({id(r): fixed for r in runs})
    return settings


def _same(a: Any, b: Any) -> bool:
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _column(record: Record, settings: dict[str, Any]) -> str:
    """The record's column label: its ``label`` without its per-dataset settings."""
    if not settings:
        return record["label"]
    return " ".join([record["algo"], *(f"{k}={v}" for k, v in record["overrides"].items() if k not in settings)])


def stale_differences(record: Record) -> tuple[str, ...]:
    """How the config ``record`` trained with differs from what its algorithm, dataset and overrides train now
    (:func:`omiga.bench.suites.config_differences`), e.g. ``policy_distribution tanh-gaussian (now gaussian)``,
    and whether its dataset was rebuilt since (:func:`omiga.bench.records.dataset_rebuilt`); empty where it is
    current. ``omiga bench`` trains a cell with such records again."""
    config, discrete = trained_algo_config(record)
    rebuilt = dataset_rebuilt(record)
    return _stale_differences(record["algo"], str(record["dataset"]), json.dumps(record["overrides"], sort_keys=True),
                              json.dumps(config, sort_keys=True), discrete) + ((rebuilt,) if rebuilt else ())


def is_stale(runs: Iterable[Record]) -> bool:
    """Whether any of a cell's runs trained with an earlier config than the cell trains with now."""
    return any(stale_differences(r) for r in runs)


@cache
def _stale_differences(algo: str, dataset: str, overrides: str, recorded: str, discrete: bool) -> tuple[str, ...]:
    from omiga.bench.suites import config_differences

    try:  # make_config takes a JSON list for a tuple field as it is
        return tuple(config_differences(algo, dataset, json.loads(overrides), json.loads(recorded), discrete))
    except OmigaInputError as error:  # an override the algorithm no longer takes, or a value now out of range
        return (f"overrides no longer valid ({error})",)


def diverged(record: Record) -> bool:
    """Whether the record's critic left the bounds its rewards allow (:mod:`omiga.train.health`)."""
    return (record.get("value_check") or {}).get("diverged_at") is not None


def trained_dtypes(record: Record) -> str | None:
    """The matmul dtype a run trained with (its config's compute_dtype as resolved), e.g. ``bfloat16``, or its
    stretches, e.g. ``bfloat16 to step 560,000, then float32`` for an 'auto' run resumed on another kind of
    machine; None where the record states none."""
    stretches = record.get("compute_dtypes")
    if not stretches:
        return (record.get("algo_config") or {}).get("compute_dtype")
    return ", then ".join(s["dtype"] + (f" to step {stretches[i + 1]['from_step']:,}" if i + 1 < len(stretches) else "")
                          for i, s in enumerate(stretches))


def group(records: Iterable[Record], *fields: str) -> dict[tuple[Any, ...], list[Record]]:
    """Records by the values of ``fields``, each group sorted by seed."""
    groups: dict[tuple[Any, ...], list[Record]] = defaultdict(list)
    for record in records:
        groups[tuple(record[f] for f in fields)].append(record)
    return {key: sorted(runs, key=lambda r: r["seed"]) for key, runs in groups.items()}


def dataset_order(records: Iterable[Record]) -> list[str]:
    """Datasets in the paper's order: tasks as in the published table (others after, by name), qualities as in
    :data:`QUALITY_ORDER` then mixes by name, a lite dataset after its full one."""
    tasks = list(load_published()["tasks"])
    first = {r["dataset"]: r for r in records}

    def key(dataset: str) -> tuple[Any, ...]:
        task, quality = first[dataset]["task"], first[dataset]["quality"]
        rank = QUALITY_ORDER.index(quality) if quality in QUALITY_ORDER else len(QUALITY_ORDER)
        return (tasks.index(task) if task in tasks else len(tasks), task, rank, quality, is_lite(dataset), dataset)

    return sorted(first, key=key)


def column_order(records: Iterable[Record]) -> list[str]:
    """Column labels in the paper's order: the baselines of :data:`ALGO_ORDER`, other algorithms, then OMIGA and
    its variants; within an algorithm, fewer overrides first, then by override value (numbers numerically)."""
    first = {r["column"]: r for r in records}

    def key(column: str) -> tuple[Any, ...]:
        algo = first[column]["algo"]
        family = 2 if algo.startswith("omiga") else 0 if algo in ALGO_ORDER else 1
        rank = ALGO_ORDER.index(algo) if algo in ALGO_ORDER else len(ALGO_ORDER)
        shown = [(k, _sortable(v)) for k, v in sorted(first[column]["overrides"].items())
                 if k not in first[column]["settings"]]
        return family, rank, algo, len(shown), shown, column

    return sorted(first, key=key)


def _sortable(value: Any) -> tuple[int, float, str]:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return 0, float(value), ""
    if value in DTYPES:
        return 1, DTYPES.index(value), ""  # the float32 reference before bfloat16
    return 2, 0.0, str(value)


def is_lite(dataset: str) -> bool:
    """Whether a dataset is a registry lite dataset (100k transitions, or 100 episodes on SMAX)."""
    return dataset.endswith("-lite")


def by_training_length(records: Iterable[Record]) -> dict[int, list[Record]]:
    """Records by the gradient step of their final evaluation, shortest training first: one table may hold cells
    of different protocols (5k-step lite cells beside 1M-step ones), which no statistic across cells may pool."""
    lengths: dict[int, list[Record]] = defaultdict(list)
    for record in records:
        lengths[record["final"]["step"]].append(record)
    return dict(sorted(lengths.items()))


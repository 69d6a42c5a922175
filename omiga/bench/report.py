"""The benchmark report: run records (:mod:`omiga.bench.records`) in, a folder of markdown, figures and JSON out.

Every number comes from the records, except the published table, which is read from ``published.json``
(the OMIGA paper's Table 1, transcribed). The unit of the report is a *table*: the records of one suite
under one protocol. In a table a row is a dataset and a column an algorithm plus the suite's overrides
(its *column label*); overrides that a suite sets for one dataset only (the paper's alpha 2 on
6h_vs_8z-poor) are listed under the table instead of making a column of their own.

``write_report`` writes::

    README.md                              the report (tables, verdicts, embedded figures)
    marl_eval.json                         every evaluation in marl-eval's raw-data layout
    <suite>-<protocol>/curves/<dataset>.png  learning curves
    <suite>-<protocol>/alpha.png           final score against alpha (cells that vary alpha)
    <suite>-<protocol>/ablation.png        the ablation of w (suite ablation-w)
    <suite>-<protocol>/aggregates.png      interval estimates across datasets

Seed statistics are over a cell's seeds: mean and sample standard deviation (ddof 1).
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats
from rliable import metrics

from omiga.bench import figures
from omiga.bench.records import DEVICES_SEPARATOR, trained_algo_config
from omiga.bench.speed_tables import algorithm_speed_table, eval_speed_table, seeds_batch_table, speed_table
from omiga.errors import OmigaInputError
from omiga.fileio import write_atomic

Record = dict[str, Any]
PUBLISHED = Path(__file__).with_name("published.json")
# The paper's row order: MaMuJoCo's qualities, then SMAC's (each task has one family), then mixes.
QUALITY_ORDER = ("expert", "good", "medium", "medium-replay", "medium-expert", "poor")
# The paper's column order; OMIGA and its variants come last (other algorithms before them).
ALGO_ORDER = ("bc", "bcq-ma", "cql-ma", "icq", "omar", "omiga", "omiga-w/o-w", "omiga-local-w")
ABLATION_SUITE = "ablation-w"
DTYPES = ("float32", "bfloat16")
SIGNIFICANCE = 0.05
STALE_MARK = "†"   # a cell trained with an earlier config than it trains with now (:func:`stale_differences`)
DIVERGED_MARK = "‡"   # a cell with a seed whose critic diverged (:func:`diverged`)
SETTLE_WINDOW = 3   # evaluations compared with the ones before them to tell whether returns have levelled off
# Aggregates of a [runs, datasets] matrix of normalised scores (0-100, so the optimality gap's threshold is 100).
AGGREGATES: dict[str, Callable[[np.ndarray], float]] = {
    "IQM": metrics.aggregate_iqm, "mean": metrics.aggregate_mean, "median": metrics.aggregate_median,
    "optimality gap": lambda scores: metrics.aggregate_optimality_gap(scores, gamma=100)}


# ------------------------------------------------------------------------------------------ grouping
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
    (:func:`omiga.bench.suites.config_differences`), e.g. ``policy_distribution tanh-gaussian (now gaussian)``;
    empty where it is current. ``omiga bench`` trains a cell with such records again."""
    config, discrete = trained_algo_config(record)
    return _stale_differences(record["algo"], str(record["dataset"]), json.dumps(record["overrides"], sort_keys=True),
                              json.dumps(config, sort_keys=True), discrete)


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


# ---------------------------------------------------------------------------------------- statistics
def finals(runs: list[Record], key: str = "return_mean") -> np.ndarray:
    """``final[key]`` of every run, as an array."""
    return np.array([r["final"][key] for r in runs], dtype=float)


def has_final(runs: Iterable[Record], key: str) -> bool:
    """Whether every run's final evaluation has ``key`` (normalised score, win rate), i.e. not null."""
    return all(r["final"].get(key) is not None for r in runs)


def mean_std(values: np.ndarray) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value)."""
    return float(np.mean(values)), (float(np.std(values, ddof=1)) if len(values) > 1 else 0.0)


def score_metric(records: Iterable[Record]) -> tuple[str, str]:
    """(final's key, its name): the normalised score where every record has one, else the return."""
    return ("normalised_score", "normalised score") if has_final(records, "normalised_score") else ("return_mean", "return")


def curve(runs: list[Record]) -> figures.Curve:
    """Mean and std over seeds of ``return_mean`` at every evaluation step (over the seeds evaluated there)."""
    at: dict[int, list[float]] = defaultdict(list)
    for run in runs:
        for evaluation in run["evaluations"]:
            at[evaluation["step"]].append(evaluation["return_mean"])
    steps = sorted(at)
    stats = np.array([mean_std(np.array(at[s])) for s in steps]).reshape(-1, 2)
    return np.array(steps), stats[:, 0], stats[:, 1]


# ------------------------------------------------------------------------------------------ markdown
def _pm(values: np.ndarray, digits: int = 1) -> str:
    mean, std = mean_std(values)
    return f"{mean:.{digits}f}" if len(values) == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _row(cells: Iterable[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def cell_text(runs: list[Record], expected: int) -> str:
    """A table cell: final return mean ± std over seeds, then (normalised score, win rate) where the records
    have them, then the seed count where it is below ``expected``."""
    text = _pm(finals(runs))
    extras = []
    if has_final(runs, "normalised_score"):
        extras.append(f"{finals(runs, 'normalised_score').mean():.1f}")
    if has_final(runs, "win_rate"):
        extras.append(f"{100 * finals(runs, 'win_rate').mean():.0f}% won")
    if extras:
        text += f" ({', '.join(extras)})"
    if len(runs) < expected:
        text += f" ({len(runs)} seed{'s' if len(runs) > 1 else ''})"
    if is_stale(runs):
        text += f" {STALE_MARK}"
    if any(diverged(r) for r in runs):
        text += f" {DIVERGED_MARK}"
    return text


def results_table(records: list[Record]) -> str:
    """One table's results, laid out like the paper's Table 1: a row per dataset, a column per column label,
    each cell :func:`cell_text`, the best mean return of a row in bold, ``-`` where no record exists."""
    columns, cells = column_order(records), group(records, "dataset", "column")
    rows = [_row(["dataset", "behaviour return", *columns]), "|---|---:|" + "---:|" * len(columns)]
    for dataset in dataset_order(records):
        present = {c: cells[dataset, c] for c in columns if (dataset, c) in cells}
        expected = max(max(len(runs), len(runs[0].get("seeds_in_batch") or ())) for runs in present.values())
        best = max(finals(runs).mean() for runs in present.values())
        first = next(iter(present.values()))[0]
        behaviour = f"{first['behaviour_return']['mean']:.1f}"
        if first.get("behaviour_win_rate") is not None:
            behaviour += f" ({100 * first['behaviour_win_rate']:.0f}% won)"
        row = [dataset, behaviour]
        for column in columns:
            runs = present.get(column)
            text = "-" if runs is None else cell_text(runs, expected)
            row.append(f"**{text}**" if runs is not None and finals(runs).mean() == best else text)
        rows.append(_row(row))
    return "\n".join(rows)


def stale_text(records: list[Record]) -> str | None:
    """The table's cells marked :data:`STALE_MARK`, each with how its runs' config differs from what the cell
    trains now (None when every record is current)."""
    cells = group(records, "dataset", "column")
    lines = []
    for dataset in dataset_order(records):
        for column in column_order(records):
            differences = sorted({d for r in cells.get((dataset, column), ()) for d in stale_differences(r)})
            if differences:
                lines.append(f"- {dataset}, {column}: {', '.join(differences)}")
    if not lines:
        return None
    return (f"{STALE_MARK} Stale: trained with another config than the cell trains with now (a default or a paper "
            "setting changed since), so the next `omiga bench` of the suite trains it again:\n\n" + "\n".join(lines))


def diverged(record: Record) -> bool:
    """Whether the record's critic left the bounds its rewards allow (:mod:`omiga.train.health`)."""
    return (record.get("value_check") or {}).get("diverged_at") is not None


def divergence_text(records: list[Record]) -> str | None:
    """Which seeds' critics diverged (:data:`DIVERGED_MARK`), with the step, estimate and bounds, out of how many
    were checked; None where no record of the table carries the check."""
    checked = [r for r in records if r.get("value_check")]
    if not checked:
        return None
    order, columns = dataset_order(records), column_order(records)
    flagged = sorted((r for r in checked if diverged(r)),
                     key=lambda r: (order.index(r["dataset"]), columns.index(r["column"]), r["seed"]))
    unchecked = len(records) - len(checked)
    margins = " or ".join(f"{m:.0%}" for m in sorted({_margin(r["value_check"]) for r in checked}))
    lines = [f"- {r['dataset']}, {r['column']}, seed {r['seed']}: mean {r['value_check']['metric']} "
             f"{_number(r['value_check']['value'])} at step {r['value_check']['diverged_at']:,}, bounds "
             f"[{r['value_check']['bounds'][0]:.1f}, {r['value_check']['bounds'][1]:.1f}]; final return "
             f"{r['final']['return_mean']:.1f}" for r in flagged]
    return (f"{DIVERGED_MARK} Diverged critics: a seed whose logged estimate of the team's discounted return of the "
            "data's actions left the bounds every such return lies in, [min(0, r_min), max(0, r_max)] / (1 - gamma) "
            f"for the data's rewards, by more than {margins} of their width (`omiga.train.health`). "
            f"{len(flagged)} of the {len(checked)} seeds checked diverged"
            + (f" ({unchecked} more have no check: no critic, or recorded before the check existed)"
               if unchecked else "")
            + (":\n\n" + "\n".join(lines) if lines else "."))


def _margin(check: dict[str, Any]) -> float:
    """How far, as a fraction of the bounds' width, the check's limits lie beyond its bounds."""
    (low, high), (_, limit) = check["bounds"], check["limits"]
    return round((limit - high) / (high - low), 6) if high > low else 0.0


def _number(value: float | str) -> str:
    return value if isinstance(value, str) else f"{value:.4g}"


def protocol_text(records: list[Record]) -> str:
    """The protocol the records were trained under: final step, seeds per cell, evaluation episodes, protocol,
    and the matmul dtype of the runs."""
    setups: dict[tuple[int, int, str], set[str]] = defaultdict(set)
    for (dataset, _), runs in group(records, "dataset", "column").items():
        episodes = str((runs[0].get("train_config") or {}).get("eval_episodes", "unrecorded"))
        planned = len(runs[0].get("seeds_in_batch") or runs)  # a cell short of seeds says so in the table
        setups[runs[0]["final"]["step"], planned, episodes].add(dataset)
    lines = {key: f"{key[0]:,} gradient steps (step of the final evaluation), {key[1]} seed{'s' if key[1] > 1 else ''} "
                  f"per cell, {key[2]} evaluation episodes per seed" for key in sorted(setups)}
    protocol = ", ".join(sorted({r["protocol"] for r in records}))
    dtypes = "\n\n".join(text for text in (dtype_text(records), policy_text(records)) if text)
    if len(lines) == 1:
        return f"Protocol `{protocol}`: {next(iter(lines.values()))}." + (f" {dtypes}" if dtypes else "")
    order = dataset_order(records)
    return f"Protocol `{protocol}`, which differs between cells:\n\n" + "\n".join(
        f"- {line}: {', '.join(sorted(setups[key], key=order.index))}" for key, line in lines.items()) + \
        (f"\n\n{dtypes}" if dtypes else "")


def trained_dtypes(record: Record) -> str | None:
    """The matmul dtype a run trained with (its config's compute_dtype as resolved), e.g. ``bfloat16``, or its
    stretches, e.g. ``bfloat16 to step 560,000, then float32`` for an 'auto' run resumed on another kind of
    machine; None where the record states none."""
    stretches = record.get("compute_dtypes")
    if not stretches:
        return (record.get("algo_config") or {}).get("compute_dtype")
    return ", then ".join(s["dtype"] + (f" to step {stretches[i + 1]['from_step']:,}" if i + 1 < len(stretches) else "")
                          for i, s in enumerate(stretches))


def dtype_text(records: list[Record]) -> str:
    """The matmul dtype each column's runs trained with (:func:`trained_dtypes`), or '' where no record states
    one: a column's label names it only where the suite sets it, while 'auto' is bfloat16 on some machines and
    float32 on others."""
    return _per_column_text(records, trained_dtypes, "Matmuls in {} in every run.", "Matmul dtype per column (runs)")


def policy_text(records: list[Record]) -> str:
    """The continuous policy distribution each column's runs fitted (``policy_distribution``; a record from before
    the field existed fitted what its config's ``BEHAVIOUR_BEFORE`` says), or '' where no run has one: SMAX runs
    and algorithms without the field."""
    from omiga.algos import algorithm_entry
    from omiga.algos.base import recorded_config

    def distribution(r: Record) -> str | None:
        config = algorithm_entry(r["algo"]).config
        if "policy_distribution" not in config.__dataclass_fields__:
            return None
        trained = recorded_config(config, *trained_algo_config(r))
        return trained.get("policy_distribution")

    return _per_column_text(records, distribution, "Continuous policies: {} in every run that has one.",
                            "Continuous policy distribution per column (runs; `policy_distribution`, docs/algorithms/policy.md)")


def _per_column_text(records: list[Record], value_of: Callable[[Record], str | None], same: str, header: str) -> str:
    """One line ``same`` when every record's value is the same, else ``header`` and the counts per column;
    '' when no record has a value."""
    used: dict[str, Counter[str]] = defaultdict(Counter)
    for r in records:
        value = value_of(r)
        if value is not None:
            used[r["column"]][value] += 1
    kinds = {value for counts in used.values() for value in counts}
    if len(kinds) <= 1:
        return same.format(kinds.pop()) if kinds else ""
    return f"{header}:\n\n" + "\n".join(
        f"- {column}: " + ", ".join(f"{value} ({n})" for value, n in sorted(counts.items())) for column, counts in used.items())


def settings_text(records: list[Record]) -> str:
    """The per-dataset overrides of a table (not part of any column label), one line per dataset, or ''."""
    found = {(r["dataset"], r["column"]): r["settings"] for r in records if r["settings"]}
    order = dataset_order(records)
    lines = [f"- {dataset}, {column}: " + ", ".join(f"{k}={v}" for k, v in settings.items())
             for (dataset, column), settings in sorted(found.items(), key=lambda kv: order.index(kv[0][0]))]
    return "Per-dataset settings of the suite (in these cells, not in the column label):\n\n" + "\n".join(lines) if lines else ""


def paper_settings_text(records: list[Record]) -> str:
    """Where the paper sets an option for a dataset (``PAPER_SETTINGS``, applied unless a suite overrides it):
    which cells trained with it and which did not (records from before the setting applied; the sweep trains
    them again), one line per dataset and column, or ''."""
    from omiga.datasets.registry import paper_settings

    found: dict[tuple[str, str], list[str]] = {}
    for (dataset, column), runs in group(records, "dataset", "column").items():
        config = runs[0].get("algo_config") or {}
        paper = {k: v for k, v in paper_settings(str(dataset), set(config)).items() if k not in runs[0]["overrides"]}
        if paper:
            found[dataset, column] = [f"{k}={v}" if config[k] == v else
                                      f"{k}={config[k]}, not the paper's {v} (recorded before that setting applied)"
                                      for k, v in paper.items()]
    order = dataset_order(records)
    lines = [f"- {dataset}, {column}: " + ", ".join(parts)
             for (dataset, column), parts in sorted(found.items(), key=lambda kv: order.index(kv[0][0]))]
    return "The paper's per-dataset settings (`PAPER_SETTINGS`, docs/bench.md):\n\n" + "\n".join(lines) if lines else ""


def published_table(records: list[Record]) -> str | None:
    """The paper's numbers for the table's datasets of the same task and quality, for a Table-1 suite (its name
    starts with ``table1``) or any table of 2 or more of the paper's algorithms; None otherwise (the alpha,
    ablation and precision tables would only repeat it)."""
    published = load_published()
    names = published["columns"]
    first = {r["dataset"]: r for r in records}
    matched = [d for d in dataset_order(records) if first[d]["quality"] in published["tasks"].get(first[d]["task"], {})]
    table1 = all(str(r["suite"]).startswith("table1") for r in records)
    if not matched or (not table1 and len(names.keys() & {r["algo"] for r in records}) < 2):
        return None
    rows = [_row(["paper's dataset", "ours", *names.values()]), "|---|---|" + "---:|" * len(names)]
    for dataset in matched:
        task, quality = first[dataset]["task"], first[dataset]["quality"]
        values = published["tasks"][task][quality]
        best = max(values[a]["mean"] for a in names)
        cells = [f"{values[a]['mean']:.2f} ± {values[a]['std']:.2f}" for a in names]
        cells = [f"**{c}**" if values[a]["mean"] == best else c for a, c in zip(names, cells)]
        rows.append(_row([f"{task} {quality}", dataset + (" (lite: a subset of the data)" if is_lite(dataset) else ""), *cells]))
    source, statistic = (text[0].upper() + text[1:] for text in (published["source"], published["statistic"]))
    return f"### Published (different simulator and data)\n\n{source}. {statistic}.\n\n" + "\n".join(rows)


# ------------------------------------------------------------------------------------ alpha, ablation
def alpha_lines(records: list[Record]) -> tuple[dict[str, list[tuple[float, float, float]]], str]:
    """A line per dataset and configuration (algorithm and overrides other than alpha) whose cells vary ``alpha``:
    the points (alpha, mean, std over seeds) of the final :func:`score_metric`; and the metric's name. A line is
    named by its dataset, plus its configuration where several configurations vary alpha."""
    varied: dict[tuple[str, str], dict[float, list[Record]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if "alpha" in r["overrides"]:
            config = " ".join([r["algo"], *(f"{k}={v}" for k, v in r["overrides"].items() if k != "alpha")])
            varied[r["dataset"], config][float(r["overrides"]["alpha"])].append(r)
    varied = {line: cells for line, cells in varied.items() if len(cells) > 1}
    key, metric = score_metric(r for cells in varied.values() for runs in cells.values() for r in runs)
    configs = {config for _, config in varied}
    order = dataset_order(records)
    lines = {}
    for (dataset, config), cells in sorted(varied.items(), key=lambda kv: (order.index(kv[0][0]), kv[0][1])):
        points = sorted((alpha, *mean_std(finals(runs, key))) for alpha, runs in cells.items())
        lines[dataset if len(configs) == 1 else f"{dataset} {config}"] = points
    return lines, metric


def ablation_bars(records: list[Record]) -> tuple[list[str], dict[str, list[tuple[float, float] | None]],
                                                  dict[str, list[bool]]]:
    """Datasets; per column, the (mean, std over seeds) of the final :func:`score_metric` on each dataset; per
    column, whether each of those cells is stale (:func:`stale_differences`)."""
    key, _ = score_metric(records)
    cells = group(records, "dataset", "column")
    datasets, columns = dataset_order(records), column_order(records)
    bars = {c: [mean_std(finals(cells[d, c], key)) if (d, c) in cells else None for d in datasets] for c in columns}
    stale = {c: [is_stale(cells.get((d, c), ())) for d in datasets] for c in columns}
    return datasets, bars, stale


# ------------------------------------------------------------------------------------------- tests
def welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """Welch's t-test of mean(a) - mean(b) (unequal variances, Welch–Satterthwaite df, two-sided): (t, p, df),
    NaN where a side has one value or neither varies."""
    if len(a) < 2 or len(b) < 2:
        return float("nan"), float("nan"), float("nan")
    test = scipy.stats.ttest_ind(a, b, equal_var=False)
    return float(test.statistic), float(test.pvalue), float(test.df)


def against(mean_difference: float, p: float, above: str, below: str, level: str) -> str:
    """A two-sided test's outcome in words: ``above``/``below`` when p < :data:`SIGNIFICANCE`, ``level`` otherwise."""
    if not np.isfinite(p):
        return "no test possible"
    if p >= SIGNIFICANCE:
        return f"{level} (p = {p:.3f})"
    return f"{above if mean_difference > 0 else below} (p = {p:.3g})"


# ------------------------------------------------------------------------------ OMIGA, its data and BC
def omiga_against_data_and_bc(records: list[Record]) -> str | None:
    """Per dataset with both an ``omiga`` and a ``bc`` column (no overrides): whether OMIGA's final return is
    above its data's mean episode return (one-sample t-test over seeds) and above BC's (Welch's t-test), each
    side marked :data:`STALE_MARK` where stale and :data:`DIVERGED_MARK` where a seed diverged; None when no
    dataset has both."""
    cells = group(records, "dataset", "column")
    rows = []
    for dataset in dataset_order(records):
        if (dataset, "omiga") not in cells or (dataset, "bc") not in cells:
            continue
        omiga, bc = finals(cells[dataset, "omiga"]), finals(cells[dataset, "bc"])
        data = float(cells[dataset, "omiga"][0]["behaviour_return"]["mean"])
        p_data = float(scipy.stats.ttest_1samp(omiga, data).pvalue) if len(omiga) > 1 else float("nan")
        _, p_bc, _ = welch(omiga, bc)
        steps = cells[dataset, "omiga"][0]["final"]["step"]
        marked = {c: _pm(values) + (f" {STALE_MARK}" if is_stale(cells[dataset, c]) else "")
                  + (f" {DIVERGED_MARK}" if any(diverged(r) for r in cells[dataset, c]) else "")
                  for c, values in (("omiga", omiga), ("bc", bc))}
        rows.append(_row([dataset, f"{steps:,}", f"{data:.1f}", marked["omiga"], marked["bc"],
                          against(omiga.mean() - data, p_data, "above its data", "below its data", "level with its data"),
                          against(omiga.mean() - bc.mean(), p_bc, "above BC", "below BC", "level with BC")]))
    if not rows:
        return None
    return ("Final return per seed. Against the data: a one-sample t-test of OMIGA's seeds against the data's mean "
            "episode return; against BC: Welch's t-test. Two-sided, at p < "
            f"{SIGNIFICANCE}; with 2 or 3 seeds only large differences show."
            + (f" {STALE_MARK}: a stale cell, as in the table above; its comparison is with a config the suite no "
               "longer trains." if any(STALE_MARK in row for row in rows) else "")
            + (f" {DIVERGED_MARK}: a seed's critic diverged, as listed under the table above; its final return is "
               "in the mean." if any(DIVERGED_MARK in row for row in rows) else "") + "\n\n"
            + "\n".join([_row(["dataset", "steps", "data", "OMIGA", "BC", "OMIGA vs data", "OMIGA vs BC"]),
                          "|---|---:|---:|---:|---:|---|---|", *rows]))


# ------------------------------------------------------------------------------------- mixed precision
def precision_comparisons(records: list[Record]) -> list[dict[str, Any]]:
    """float32 against bfloat16 per dataset (and algorithm with its other overrides): the final returns of both
    sides and Welch's t-test (unequal variances, Welch–Satterthwaite df, two-sided) of bfloat16 - float32.

    The test needs both sides trained with the same config apart from the dtype. Both cells train the same config
    now, so they did then exactly when their stale differences (:func:`stale_differences`) agree; where they
    do not (one side retrained after a default changed), ``config_apart`` lists each side's and no test is made."""
    sides: dict[tuple[str, str], dict[str, list[Record]]] = defaultdict(dict)
    for (dataset, column), runs in group(records, "dataset", "column").items():
        dtype = runs[0]["overrides"].get("compute_dtype")
        if dtype in DTYPES and all(trained_dtypes(r) in (None, dtype) for r in runs):  # one dtype throughout
            others = {k: v for k, v in runs[0]["overrides"].items() if k != "compute_dtype"}
            name = " ".join([runs[0]["algo"], *(f"{k}={v}" for k, v in others.items())])
            sides[dataset, name][dtype] = runs
    comparisons = []
    order = dataset_order(records)
    for (dataset, name), by_dtype in sorted(sides.items(), key=lambda kv: order.index(kv[0][0])):
        if len(by_dtype) < 2:
            continue
        fp32, bf16 = finals(by_dtype["float32"]), finals(by_dtype["bfloat16"])
        apart = {dtype: sorted({d for r in by_dtype[dtype] for d in stale_differences(r)}) for dtype in DTYPES}
        config_apart = apart if apart["float32"] != apart["bfloat16"] else None
        t, p, df = welch(bf16, fp32) if config_apart is None else (float("nan"),) * 3
        speed = {dtype: _median_speed(runs) for dtype, runs in by_dtype.items()}
        devices = {dtype: {str(r.get("device")) for r in runs} for dtype, runs in by_dtype.items()}
        comparisons.append({"dataset": dataset, "name": name, "float32": fp32, "bfloat16": bf16,
                            "difference": float(bf16.mean() - fp32.mean()), "t": t, "p": p, "df": df,
                            "config_apart": config_apart,
                            "iterations_per_s": speed, "same_device": len(set().union(*devices.values())) == 1,
                            "drift": {d: late_drift(runs) for d, runs in by_dtype.items()}})
    return comparisons


def late_drift(runs: list[Record], window: int = SETTLE_WINDOW) -> tuple[float, float, int] | None:
    """Whether a cell's returns have levelled off: (drift, p, window). Per seed, the mean return over its last
    ``window`` evaluations minus that over the ``window`` before; drift is their mean over seeds and p that of a
    two-sided one-sample t-test of them against 0 (the evaluations' own ups and downs are the noise, not the
    seeds' spread of final returns). None with fewer than ``2 * window`` evaluations or one seed."""
    returns = np.array([[e["return_mean"] for e in r["evaluations"]] for r in runs], dtype=float)
    if returns.shape[1] < 2 * window or len(runs) < 2:
        return None
    changes = returns[:, -window:].mean(axis=1) - returns[:, -2 * window:-window].mean(axis=1)
    if np.ptp(changes) == 0:   # no spread: the t statistic is 0 or infinite
        return float(changes[0]), 1.0 if changes[0] == 0 else 0.0, window
    return float(changes.mean()), float(scipy.stats.ttest_1samp(changes, 0.0).pvalue), window


def settled_text(comparison: dict[str, Any]) -> str:
    """Per side, whether its late drift is significant, in words."""
    parts = []
    for dtype in DTYPES:
        found = comparison["drift"].get(dtype)
        if found is None:
            parts.append(f"{dtype}: too few evaluations to tell")
            continue
        drift, p, window = found
        state = "levelled off" if p >= SIGNIFICANCE else "still moving"
        parts.append(f"{dtype} {state} (last {window} evaluations {drift:+.1f} on the {window} before, p = {p:.3g})")
    return "; ".join(parts)


def _median_speed(runs: list[Record]) -> float | None:
    """The median training it/s of a cell's records (one value per run folder; None when unrecorded)."""
    rates = [r["iterations_per_s"] for r in runs if r.get("iterations_per_s")]
    return float(np.median(rates)) if rates else None


def _speed_cell(comparison: dict[str, Any]) -> str:
    """fp32 / bf16 it/s, with the speed-up only where both sides trained on the same device (a ratio across
    machines would mostly measure the machines)."""
    speed = comparison["iterations_per_s"]
    fp32, bf16 = speed.get("float32"), speed.get("bfloat16")
    if not fp32 or not bf16:
        return "-"
    if not comparison["same_device"]:
        return f"{fp32:.0f} / {bf16:.0f} (different devices)"
    return f"{fp32:.0f} / {bf16:.0f} ({bf16 / fp32:.2f}x)"


def verdict(comparison: dict[str, Any]) -> str:
    """Whether bfloat16 and float32 agree within seed noise (p >= :data:`SIGNIFICANCE`) or differ, in words."""
    if comparison.get("config_apart"):
        sides = "; ".join(f"{dtype}: {', '.join(found) or 'the config the cell trains now'}"
                          for dtype, found in comparison["config_apart"].items())
        return (f"not compared: the sides trained with different configs besides the dtype ({sides}); the next "
                "`omiga bench` of the suite trains the stale side again")
    if not np.isfinite(comparison["p"]):
        return "no test possible (needs 2 seeds per side and some seed variance)"
    by = f"by {abs(comparison['difference']):.1f}"
    return against(comparison["difference"], comparison["p"], f"differ beyond seed noise: bfloat16 higher {by}",
                   f"differ beyond seed noise: bfloat16 lower {by}", "agree within seed noise")


def precision_section(records: list[Record]) -> str | None:
    """The mixed-precision table and a verdict per dataset (None when no cell compares compute dtypes)."""
    comparisons = precision_comparisons(records)
    if not comparisons:
        return None
    rows = [_row(["dataset", "algorithm", "seeds (fp32 / bf16)", "float32 final return", "bfloat16 final return",
                  "difference (bf16 - fp32)", "Welch t", "df", "p (two-sided)", "it/s fp32 / bf16 (speed-up)"]),
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for c in comparisons:
        rows.append(_row([c["dataset"], c["name"], f"{len(c['float32'])} / {len(c['bfloat16'])}", _pm(c["float32"]),
                          _pm(c["bfloat16"]), f"{c['difference']:+.1f}",
                          *(f"{c[key]:{spec}}" if np.isfinite(c[key]) else "-" for key, spec in (("t", "+.2f"), ("df", ".1f"), ("p", ".3f"))),
                          _speed_cell(c)]))
    verdicts = "\n".join(f"- {c['dataset']} ({c['name']}): {verdict(c)}; {settled_text(c)}" for c in comparisons)
    return ("Test: Welch's t-test on the final return per seed, bfloat16 against float32 (unequal variances, "
            "Welch–Satterthwaite degrees of freedom, two-sided; `scipy.stats.ttest_ind(equal_var=False)`). "
            f"The sides *agree within seed noise* when p ≥ {SIGNIFICANCE}; with few seeds only a large difference "
            "can reach significance, so agreement is the absence of evidence of a difference, not proof of equality. "
            f"A side has *levelled off* when its seeds' change of mean return from the {SETTLE_WINDOW} evaluations "
            f"before the last {SETTLE_WINDOW} to those last ones is not significant (one-sample t-test over seeds, "
            f"two-sided, p ≥ {SIGNIFICANCE})."
            "\n\n" + "\n".join(rows) + "\n\n" + verdicts)


# ---------------------------------------------------------------------------------- interval estimates
def score_matrices(records: list[Record]) -> tuple[dict[str, np.ndarray], list[str], int, list[str]] | None:
    """Per column a [runs, datasets] matrix of final normalised scores over the datasets where every column kept
    has scores, each cell cut to its ``n`` lowest seeds (``n`` the smallest seed count among them); returns
    (matrices, datasets, n, left-out columns), or None when fewer than 2 datasets qualify.

    A column is left out when it has scores on fewer than half as many datasets as the best-covered column (a
    sweep under way), and, while fewer than 2 datasets qualify, the kept column with the fewest: one such column
    would otherwise shrink every column's estimate to its few datasets."""
    columns, cells = column_order(records), group(records, "dataset", "column")
    covered = {c: [d for d in dataset_order(records) if (d, c) in cells and has_final(cells[d, c], "normalised_score")]
               for c in columns}
    most = max(len(v) for v in covered.values())
    kept = [c for c in columns if 2 * len(covered[c]) >= most]

    def common(chosen: list[str]) -> list[str]:
        return [d for d in dataset_order(records) if all(d in covered[c] for c in chosen)]

    while len(kept) > 1 and len(common(kept)) < 2:
        kept.remove(min(kept, key=lambda c: len(covered[c])))
    datasets = common(kept)
    if not kept or len(datasets) < 2:
        return None
    n = min(len(cells[d, c]) for d in datasets for c in kept)
    return ({c: np.stack([finals(cells[d, c][:n], "normalised_score") for d in datasets], axis=1) for c in kept},
            datasets, n, [f"{c} ({len(covered[c])} of {most})" for c in columns if c not in kept])


def stratified_bootstrap(scores: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """``reps`` resamples of a [runs, datasets] matrix, each dataset's runs drawn with replacement independently
    of the other datasets' (rliable's ``StratifiedBootstrap`` without task resampling): [reps, runs, datasets]."""
    runs, tasks = scores.shape
    return scores[rng.integers(0, runs, size=(reps, runs, tasks)), np.arange(tasks)]


def interval_estimates(matrices: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> dict[str, dict[str, figures.Estimate]]:
    """Per column and aggregate of :data:`AGGREGATES`: point estimate and 95% percentile bootstrap CI from
    :func:`stratified_bootstrap` (each column's resamples from its own generator seeded ``seed``: reproducible)."""
    estimates = {}
    for column, scores in matrices.items():
        samples = stratified_bootstrap(scores, reps, np.random.default_rng(seed))
        boot = np.array([[fn(sample) for fn in AGGREGATES.values()] for sample in samples])
        low, high = np.percentile(boot, [2.5, 97.5], axis=0)
        estimates[column] = {name: (float(fn(scores)), float(lo), float(hi))
                             for (name, fn), lo, hi in zip(AGGREGATES.items(), low, high)}
    return estimates


def intervals_table(estimates: dict[str, dict[str, figures.Estimate]]) -> str:
    """The interval estimates as markdown: ``point [low, high]`` per column and aggregate."""
    names = list(AGGREGATES)
    rows = [_row(["column", *names]), "|---|" + "---:|" * len(names)]
    rows += [_row([column, *(f"{p:.1f} [{lo:.1f}, {hi:.1f}]" for p, lo, hi in (values[n] for n in names))])
             for column, values in estimates.items()]
    return "\n".join(rows)


# ------------------------------------------------------------------------------------------ marl-eval
def marl_eval(records: list[Record]) -> dict[str, Any]:
    """Every evaluation in marl-eval's raw-data layout (instadeepai/marl-eval, README "Data Structure for Raw
    Experiment data", and its ``data_processing_utils``):
    ``{env: {task: {algorithm: {"seed_<k>": {"step_<i>": {"step_count", "return", ["win_rate"]}, ...,
    "absolute_metrics": {...}}}}}}``, the ``absolute_metrics`` entry last (marl-eval reads a run's last key).

    env is the record's ``env``, task its dataset, algorithm its column label (``[suite/protocol]`` appended
    where the same label comes from several tables of one env; commas, which marl-eval refuses in algorithm
    names, become ';'). The records hold each seed's mean return over its evaluation episodes, not the
    episodes, so every metric list has one element (marl-eval's form for metrics computed over episodes);
    ``absolute_metrics`` is the final evaluation (no separate 10x-episode evaluation of a best policy exists).
    ``step_<i>`` counts evaluations from 0; ``step_count`` is the gradient step.
    """
    tables_of: dict[tuple[str, str], set[tuple[str, str]]] = defaultdict(set)
    for r in records:
        tables_of[r["env"], r["column"]].add((r["suite"], r["protocol"]))
    out: dict[str, Any] = {}
    for (env, dataset, suite, protocol, column), runs in group(records, "env", "dataset", "suite", "protocol", "column").items():
        name = column if len(tables_of[env, column]) == 1 else f"{column} [{suite}/{protocol}]"
        out.setdefault(env, {}).setdefault(dataset, {})[name.replace(",", ";")] = {
            f"seed_{r['seed']}": _marl_eval_run(r) for r in runs}
    return out


def _marl_eval_run(record: Record) -> dict[str, Any]:
    def metrics_of(evaluation: dict[str, Any]) -> dict[str, list[float]]:
        values = {"return": [evaluation["return_mean"]]}
        if evaluation.get("win_rate") is not None:
            values["win_rate"] = [evaluation["win_rate"]]
        return values

    run: dict[str, Any] = {f"step_{i}": {"step_count": e["step"], **metrics_of(e)} for i, e in enumerate(record["evaluations"])}
    run["absolute_metrics"] = metrics_of(record["final"])
    return run


# ---------------------------------------------------------------------------------------------- speed
def speed_section(speed: dict[str, dict[str, Any]]) -> str:
    """The speed benchmarks' tables, per given JSON record (name: record), from its own numbers."""
    parts = ["## Speed"]
    for source, record in speed.items():
        if record.get("benchmark") == "eval_speed":
            parts += [f"### {source}",
                      (f"Evaluation throughput measured {record['date']} at commit {str(record['commit'])[:12]} on "
                       f"{record['cpu_count']} CPUs ({record['device']}), load average "
                       f"{', '.join(f'{x:.1f}' for x in record['load_average'])}; best of {record['rounds']} rounds. "
                       "Untrained policies end some episodes early: env-steps/s is the figure that carries over."),
                      eval_speed_table(record)]
            continue
        machine = record.get("machine", {})
        commit = str(record.get("git", {}).get("commit", "unrecorded"))[:12]
        devices = ", ".join(machine.get("jax_devices", [])) or "unrecorded"
        # one CPU model name covers machines with and without bf16 matrix units (this project's two AMD EPYC
        # kinds); files measured before train_speed.py recorded them say neither
        units = {True: ", bf16 matrix units", False: ", no bf16 matrix units"}.get(machine.get("bf16_matrix_units"), "")
        parts += [f"### {source}",
                  (f"Measured {record.get('date_utc', 'at an unrecorded time')} at commit {commit} on "
                   f"{machine.get('cpu', 'an unrecorded CPU')} ({machine.get('cpus', '?')} CPUs{units}, JAX devices {devices}); "
                   "best of the measured rounds.")]
        shapes = record["shapes"].values()
        if all("torch_reference" in s and set(DTYPES) <= s["omiga"].keys() for s in shapes):
            parts += ["OMIGA's update against the PyTorch reference (it/s per seed):", speed_table(record)]
        # the benchmark always times omiga's own row; a table of that row alone (--algos '') says nothing new
        if any(len(s.get("algorithms", {})) > 1 for s in shapes):
            parts += ["Every algorithm's update (float32, one seed):", algorithm_speed_table(record)]
        parts += ["Seeds trained together (vmapped):", seeds_batch_table(record)]
    return "\n\n".join(parts)


# ---------------------------------------------------------------------------------------------- writing
def table_order(keys: Iterable[tuple[str, str]]) -> list[tuple[str, str]]:
    """(suite, protocol) pairs in the order of the named suites (the paper's Table 1 first), other suites after
    by name; within a suite the full protocol first."""
    from omiga.bench.suites import PROTOCOLS, named_suites

    names = list(named_suites())
    return sorted(keys, key=lambda k: (names.index(k[0]) if k[0] in names else len(names), k[0],
                                       PROTOCOLS.index(k[1]) if k[1] in PROTOCOLS else len(PROTOCOLS), k[1]))


CELLS_TEXT = ("Cells: return of the final evaluation, mean ± std over seeds (sample std), the normalised score "
              "(and the win rate, on SMAX) in parentheses; best mean return of a row in **bold**; `-`: no record; "
              f"{STALE_MARK}: trained with an earlier config than the cell trains with now (listed under its table).")
"""How to read a :func:`results_table` cell (every generated table says it)."""


def header(records: list[Record]) -> str:
    """The report's title and provenance: how many records, from which commits and devices, when."""
    commits = sorted({str(r["commit"])[:12] for r in records})
    # a cell resumed on another machine names each of its devices
    devices = sorted({d for r in records for d in str(r.get("device", "unrecorded")).split(DEVICES_SEPARATOR)})
    finished = sorted(str(r["finished"]) for r in records if r.get("finished"))
    when = "" if not finished else f", finished {finished[0]}" + (f" to {finished[-1]}" if finished[-1] != finished[0] else "")
    return (f"# Benchmark report\n\nGenerated by `omiga report` from {len(records)} run records (commit "
            f"{', '.join(commits)}; device {'; '.join(devices)}{when}). Every number is computed from the records, "
            f"except the published table: {load_published()['source']}.\n\n"
            f"{CELLS_TEXT} Figures and `marl_eval.json` (every evaluation, marl-eval's layout) lie beside this file.")


def table_section(suite: str, protocol: str, records: list[Record], out_dir: Path, reps: int) -> str:
    """One table's section of the README; writes its figures under ``out_dir/<suite>-<protocol>/``."""
    folder = f"{suite}-{protocol}".replace("/", "_")
    parts = [f"## {suite} ({protocol} protocol)", protocol_text(records), results_table(records)]
    parts += [t for t in (stale_text(records), divergence_text(records), settings_text(records),
                          paper_settings_text(records), published_table(records)) if t]
    lines, metric = alpha_lines(records)
    if lines:
        figures.save_figure(figures.alpha_figure(f"{folder}: final {metric} against alpha", lines, metric),
                            out_dir / folder / "alpha.png")
        parts += ["### Alpha", f"![alpha]({folder}/alpha.png)"]
    if suite == ABLATION_SUITE:
        datasets, bars, stale = ablation_bars(records)
        figure = figures.ablation_figure(f"{folder}: ablation of w", datasets, bars, score_metric(records)[1], stale)
        figures.save_figure(figure, out_dir / folder / "ablation.png")
        parts += ["### Ablation of w", f"![ablation]({folder}/ablation.png)"]
    versus = omiga_against_data_and_bc(records)
    if versus:
        parts += ["### OMIGA against its data and BC", versus]
    precision = precision_section(records)
    if precision:
        parts += ["### Mixed precision", precision]
    parts += ["### Interval estimates across datasets", aggregates_text(records, out_dir, folder, reps)]
    parts += ["### Learning curves", curves_text(records, out_dir, folder)]
    return "\n\n".join(parts)


def aggregates_text(records: list[Record], out_dir: Path, folder: str, reps: int) -> str:
    """The interval estimates, one set per training length of the table (pooling 5k-step cells with 1M-step
    ones would aggregate two protocols), or one sentence why there are none."""
    by_length: dict[int, list[Record]] = defaultdict(list)
    for record in records:
        by_length[record["final"]["step"]].append(record)
    if len(by_length) == 1:
        return _aggregates_of(records, out_dir, f"{folder}/aggregates.png", folder, reps)
    lengths = sorted(by_length)
    return f"One set per training length ({', '.join(f'{steps:,}' for steps in lengths)} gradient steps): " \
           "pooled, they would aggregate different protocols.\n\n" + "\n\n".join(
               f"#### {steps:,} gradient steps\n\n" + _aggregates_of(
                   by_length[steps], out_dir, f"{folder}/aggregates-{steps}-steps.png", f"{folder}, {steps:,} steps", reps)
               for steps in lengths)


def _aggregates_of(records: list[Record], out_dir: Path, figure: str, title: str, reps: int) -> str:
    """The interval estimates of ``records``: explanation, table and figure (written to ``out_dir/figure``)."""
    found = score_matrices(records)
    if found is None:
        return "None: they need normalised scores of every column on at least 2 datasets."
    matrices, datasets, n, left_out = found
    estimates = interval_estimates(matrices, reps)
    figures.save_figure(figures.intervals_figure(f"{title}: {len(datasets)} datasets, {n} seeds each", estimates),
                        out_dir / figure)
    skipped = (f"Left out, with scores on too few of the datasets (its count against the best-covered column's): "
               f"{', '.join(left_out)}. " if left_out else "")
    cells = group(records, "dataset", "column")
    stale, total = sum(is_stale(cells[d, c]) for d in datasets for c in matrices), len(datasets) * len(matrices)
    pooled = ("" if not stale else f" All {total} of these cells are stale ({STALE_MARK} in the table)." if stale == total
              else f" {stale} of these {total} cells are stale ({STALE_MARK} in the table) and are pooled with the "
              "current ones.")
    return (skipped + f"Final normalised scores of the {len(datasets)} datasets where every column has them "
            f"({', '.join(datasets)}), each cell cut to its {n} lowest seeds ({n}: the fewest seeds of any of these "
            f"cells), as a [seeds x datasets] matrix per column. Aggregates from `rliable.metrics` (optimality gap "
            f"below 100); 95% CIs by stratified bootstrap (seeds resampled with replacement within each dataset, "
            f"as rliable's `StratifiedBootstrap`; percentile intervals; {reps} replications, numpy seed 0).{pooled}\n\n"
            + intervals_table(estimates) + f"\n\n![aggregates]({figure})")


def curves_text(records: list[Record], out_dir: Path, folder: str) -> str:
    """Writes a learning-curve figure per dataset of the table; returns the markdown embedding them."""
    cells = group(records, "dataset", "column")
    embeds = []
    for dataset in dataset_order(records):
        curves = {c + (f" {STALE_MARK} stale" if is_stale(cells[dataset, c]) else ""):
                  curve(cells[dataset, c]) for c in column_order(records) if (dataset, c) in cells}
        behaviour = next(r for r in records if r["dataset"] == dataset)["behaviour_return"]["mean"]
        path = f"{folder}/curves/{dataset.replace('/', '_')}.png"
        figures.save_figure(figures.curves_figure(f"{dataset} ({folder})", curves, behaviour), out_dir / path)
        embeds.append(f"![{dataset}]({path})")
    return "\n".join(embeds)


def render(records: list[Record], out_dir: Path, speed: dict[str, dict[str, Any]] | None = None, reps: int = 2000) -> str:
    """The README's markdown for :func:`prepare`'d records; writes the figures it embeds into ``out_dir``."""
    sections = [header(records)]
    by_table = group(records, "suite", "protocol")
    sections += [table_section(suite, protocol, by_table[suite, protocol], out_dir, reps)
                 for suite, protocol in table_order(by_table)]
    if speed:
        sections.append(speed_section(speed))
    return "\n\n".join(sections) + "\n"


def write_report(records: Iterable[Record], out_dir: Path, speed: dict[str, dict[str, Any]] | None = None,
                 bootstrap_reps: int = 2000) -> Path:
    """Write the report into ``out_dir`` (README.md, marl_eval.json, figures; text atomically) and return the
    README's path. ``speed`` maps a name (e.g. the file's) to a speed benchmark record (its JSON)."""
    out_dir = Path(out_dir)
    records = prepare(records)
    readme = out_dir / "README.md"
    write_atomic(readme, render(records, out_dir, speed, bootstrap_reps).encode())
    write_atomic(out_dir / "marl_eval.json", (json.dumps(marl_eval(records), indent=1) + "\n").encode())
    return readme

"""The report's markdown tables and the notes under them: results laid out like the paper's Table 1, the
published table, stale and diverged cells, protocols and settings, OMIGA against its data, its behaviour policy and
BC, and the mixed-precision comparison; and the points of the alpha and ablation figures."""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from omiga.bench.cells import (DIVERGED_MARK, STALE_MARK, Record, column_order, dataset_order, diverged, group,
                               is_lite, is_stale, load_published, stale_differences, trained_dtypes)
from omiga.bench.records import trained_algo_config
from omiga.bench.statistics import (SETTLE_WINDOW, SIGNIFICANCE, against, drift_text, finals, has_final, mean_std,
                                    one_sample, precision_comparisons, score_metric, verdict, welch)


def pm(values: np.ndarray, digits: int = 1) -> str:
    """``mean ± std`` of seed values (the mean alone for one value)."""
    mean, std = mean_std(values)
    return f"{mean:.{digits}f}" if len(values) == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def row(cells: Iterable[str]) -> str:
    """A markdown table row."""
    return "| " + " | ".join(cells) + " |"


CELLS_TEXT = ("Cells: return of the final evaluation, mean ± std over seeds (sample std), the normalised score "
              "(and the win rate, on SMAX) in parentheses; best mean return of a row in **bold**; `-`: no record; "
              f"{STALE_MARK}: trained with an earlier config than the cell trains with now (listed under its table).")
"""How to read a :func:`results_table` cell (every generated table says it)."""


def cell_text(runs: list[Record], expected: int) -> str:
    """A table cell: final return mean ± std over seeds, then (normalised score, win rate) where the records
    have them, then the seed count where it is below ``expected``."""
    text = pm(finals(runs))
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
    rows = [row(["dataset", "behaviour return", *columns]), "|---|---:|" + "---:|" * len(columns)]
    for dataset in dataset_order(records):
        present = {c: cells[dataset, c] for c in columns if (dataset, c) in cells}
        expected = max(max(len(runs), len(runs[0].get("seeds_in_batch") or ())) for runs in present.values())
        best = max(finals(runs).mean() for runs in present.values())
        first = next(iter(present.values()))[0]
        behaviour = f"{first['behaviour_return']['mean']:.1f}"
        if first.get("behaviour_win_rate") is not None:
            behaviour += f" ({100 * first['behaviour_win_rate']:.0f}% won)"
        line = [dataset, behaviour]
        for column in columns:
            runs = present.get(column)
            text = "-" if runs is None else cell_text(runs, expected)
            line.append(f"**{text}**" if runs is not None and finals(runs).mean() == best else text)
        rows.append(row(line))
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
    return (f"{STALE_MARK} Stale: trained with another config or dataset than the cell trains with now (a default or a "
            "paper setting changed, or the dataset was rebuilt, since), so the next `omiga bench` of the suite trains it "
            "again:\n\n" + "\n".join(lines))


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
    rows = [row(["paper's dataset", "ours", *names.values()]), "|---|---|" + "---:|" * len(names)]
    for dataset in matched:
        task, quality = first[dataset]["task"], first[dataset]["quality"]
        values = published["tasks"][task][quality]
        best = max(values[a]["mean"] for a in names)
        cells = [f"{values[a]['mean']:.2f} ± {values[a]['std']:.2f}" for a in names]
        cells = [f"**{c}**" if values[a]["mean"] == best else c for a, c in zip(names, cells)]
        rows.append(row([f"{task} {quality}", dataset + (" (lite: a subset of the data)" if is_lite(dataset) else ""), *cells]))
    source, statistic = (text[0].upper() + text[1:] for text in (published["source"], published["statistic"]))
    return f"### Published (different simulator and data)\n\n{source}. {statistic}.\n\n" + "\n".join(rows)


def alpha_lines(records: list[Record]) -> tuple[dict[str, list[tuple[float, float, float]]], str]:
    """A line per dataset and configuration (algorithm and overrides other than alpha) whose cells vary ``alpha``:
    the points (alpha, mean, std over seeds) of the final :func:`score_metric`; and the metric's name. A line is
    named by its dataset, plus its configuration where several configurations vary alpha."""
    varied: dict[tuple[str, str], dict[float, list[Record]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if isinstance(r["overrides"].get("alpha"), (int, float)):   # 'auto' has no place on the alpha axis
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


def behaviour_policy_of(record: Record, registry: dict[str, Any]) -> tuple[dict[str, Any], int] | None:
    """The best of the noise-free behaviour policy returns (``behaviour_policies``) of the registry dataset a record
    trained on, and how many policies it is the best of; None where the record's dataset is not the registry's
    (another name, or its checksum: the dataset was rebuilt since) or its policies are not measured."""
    from omiga.datasets.registry import BEHAVIOUR_POLICIES, best_behaviour_policy

    entry = registry["datasets"].get(record["dataset"])
    if entry is None or entry.get("checksum") != record["dataset_checksum"] or not entry.get(BEHAVIOUR_POLICIES):
        return None
    return best_behaviour_policy(entry), len(entry[BEHAVIOUR_POLICIES])


def omiga_against_data_and_bc(records: list[Record], registry: dict[str, Any] | None = None) -> str | None:
    """Per dataset with both an ``omiga`` and a ``bc`` column (no overrides): whether OMIGA's final return is
    above its data's mean episode return and above its behaviour policy's noise-free return (the best policy's,
    from ``registry``, default the committed one: :func:`behaviour_policy_of`; one-sample t-tests over seeds), and
    above BC's (Welch's t-test), and whether BC's is above the policy's; each side marked :data:`STALE_MARK` where
    stale and :data:`DIVERGED_MARK` where a seed diverged; None when no dataset has both."""
    if registry is None:
        from omiga.datasets.registry import load_registry

        registry = load_registry()
    cells = group(records, "dataset", "column")
    rows = []
    for dataset in dataset_order(records):
        if (dataset, "omiga") not in cells or (dataset, "bc") not in cells:
            continue
        omiga, bc = finals(cells[dataset, "omiga"]), finals(cells[dataset, "bc"])
        first = cells[dataset, "omiga"][0]
        data = float(first["behaviour_return"]["mean"])
        _, p_bc, _ = welch(omiga, bc)
        steps = first["final"]["step"]
        marked = {c: pm(values) + (f" {STALE_MARK}" if is_stale(cells[dataset, c]) else "")
                  + (f" {DIVERGED_MARK}" if any(diverged(r) for r in cells[dataset, c]) else "")
                  for c, values in (("omiga", omiga), ("bc", bc))}
        found = behaviour_policy_of(first, registry)
        if found is None:
            policy_cells = ["-", "-", "-"]
        else:
            best, count = found
            policy = float(best["mean"])
            policy_cells = [f"{policy:.1f}" + (f" (best of {count})" if count > 1 else ""),
                            against(omiga.mean() - policy, one_sample(omiga, policy), "above its policy",
                                    "below its policy", "level with its policy"),
                            against(bc.mean() - policy, one_sample(bc, policy), "above its policy", "below its policy",
                                    "level with its policy")]
        rows.append(row([dataset, f"{steps:,}", f"{data:.1f}", policy_cells[0], marked["omiga"], marked["bc"],
                         against(omiga.mean() - data, one_sample(omiga, data), "above its data", "below its data",
                                 "level with its data"),
                         policy_cells[1],
                         against(omiga.mean() - bc.mean(), p_bc, "above BC", "below BC", "level with BC"),
                         policy_cells[2]]))
    if not rows:
        return None
    return ("Final return per seed. Against the data: a one-sample t-test of the seeds against the data's mean "
            "episode return. Against the policy: the same test against the noise-free return of the data's behaviour "
            "policy (each agent's mean action, or on SMAX its most probable available action; the best policy's where "
            "the data hold several; `behaviour_policies` in the registry, 32 episodes or more), so a method that only "
            "takes the noise out of the data is level with it; `-` where the record's dataset is not the registry's "
            "(rebuilt since) or its policies are not measured. Both references are taken as exact. Against BC: Welch's "
            f"t-test. Two-sided, at p < {SIGNIFICANCE}; with 2 or 3 seeds only large differences show."
            + (f" {STALE_MARK}: a stale cell, as in the table above; its comparison is with a config the suite no "
               "longer trains." if any(STALE_MARK in line for line in rows) else "")
            + (f" {DIVERGED_MARK}: a seed's critic diverged, as listed under the table above; its final return is "
               "in the mean." if any(DIVERGED_MARK in line for line in rows) else "") + "\n\n"
            + "\n".join([row(["dataset", "steps", "data", "policy", "OMIGA", "BC", "OMIGA vs data", "OMIGA vs policy",
                              "OMIGA vs BC", "BC vs policy"]),
                         "|---|---:|---:|---:|---:|---:|---|---|---|---|", *rows]))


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


def precision_section(records: list[Record]) -> str | None:
    """The mixed-precision table and a verdict per dataset (None when no cell compares compute dtypes)."""
    comparisons = precision_comparisons(records)
    if not comparisons:
        return None
    rows = [row(["dataset", "algorithm", "seeds (fp32 / bf16)", "float32 final return", "bfloat16 final return",
                 "difference (bf16 - fp32)", "Welch t", "df", "p (two-sided)", "it/s fp32 / bf16 (speed-up)"]),
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for c in comparisons:
        rows.append(row([c["dataset"], c["name"], f"{len(c['float32'])} / {len(c['bfloat16'])}", pm(c["float32"]),
                         pm(c["bfloat16"]), f"{c['difference']:+.1f}",
                         *(f"{c[key]:{spec}}" if np.isfinite(c[key]) else "-" for key, spec in (("t", "+.2f"), ("df", ".1f"), ("p", ".3f"))),
                         _speed_cell(c)]))
    verdicts = "\n".join(f"- {c['dataset']} ({c['name']}): {verdict(c)}; {drift_text(c)}" for c in comparisons)
    return ("Test: Welch's t-test on the final return per seed, bfloat16 against float32 (unequal variances, "
            "Welch–Satterthwaite degrees of freedom, two-sided; `scipy.stats.ttest_ind(equal_var=False)`). "
            f"The sides *agree within seed noise* when p ≥ {SIGNIFICANCE}; with few seeds only a large difference "
            "can reach significance, so agreement is the absence of evidence of a difference, not proof of equality. "
            f"Late drift: each seed's change of mean return from the {SETTLE_WINDOW} evaluations before the last "
            f"{SETTLE_WINDOW} to those last ones, tested against 0 (one-sample t-test over seeds, two-sided); *no drift "
            f"detected* when p ≥ {SIGNIFICANCE}. With 3 seeds that is not evidence that the returns have settled: two "
            "seeds may still rise while the third falls, so each seed's change is given."
            "\n\n" + "\n".join(rows) + "\n\n" + verdicts)

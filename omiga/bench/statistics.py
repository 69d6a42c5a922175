"""The report's statistics, from a cell's runs: seed means and spreads, learning curves, Welch's t-test, the
one-sample t-test against a fixed return (the data's, its behaviour policy's) and the tests of the mixed-precision
comparison (bfloat16 against float32, and late drift of each side's returns).

Seed statistics are over a cell's seeds: mean and sample standard deviation (ddof 1).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np
import scipy.stats

from omiga.bench import figures
from omiga.bench.cells import DTYPES, Record, dataset_order, group, stale_differences, trained_dtypes

SIGNIFICANCE = 0.05
SETTLE_WINDOW = 3   # evaluations compared with the ones before them in the test for late drift (:func:`late_drift`)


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


def welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """Welch's t-test of mean(a) - mean(b) (unequal variances, Welch–Satterthwaite df, two-sided): (t, p, df),
    NaN where a side has one value or neither varies."""
    if len(a) < 2 or len(b) < 2:
        return float("nan"), float("nan"), float("nan")
    test = scipy.stats.ttest_ind(a, b, equal_var=False)
    return float(test.statistic), float(test.pvalue), float(test.df)


def one_sample(values: np.ndarray, reference: float) -> float:
    """Two-sided one-sample t-test of ``values`` (seed returns) against ``reference``, taken as exact: p, NaN for
    one value."""
    return float(scipy.stats.ttest_1samp(values, reference).pvalue) if len(values) > 1 else float("nan")


def against(mean_difference: float, p: float, above: str, below: str, level: str) -> str:
    """A two-sided test's outcome in words: ``above``/``below`` when p < :data:`SIGNIFICANCE`, ``level`` otherwise."""
    if not np.isfinite(p):
        return "no test possible"
    if p >= SIGNIFICANCE:
        return f"{level} (p = {p:.3f})"
    return f"{above if mean_difference > 0 else below} (p = {p:.3g})"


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


class Drift(NamedTuple):
    """The test for late drift of a cell's returns (:func:`late_drift`)."""

    mean: float   # mean over seeds of each seed's change
    p: float   # two-sided one-sample t-test of the changes against 0
    window: int
    changes: tuple[float, ...]   # per seed: mean return of its last ``window`` evaluations minus the ``window`` before


def late_drift(runs: list[Record], window: int = SETTLE_WINDOW) -> Drift | None:
    """Whether a cell's returns still drift at the end of training. Per seed, the mean return over its last
    ``window`` evaluations minus that over the ``window`` before; the test is a two-sided one-sample t-test of
    these changes against 0 (the evaluations' own ups and downs are the noise, not the seeds' spread of final
    returns). With 3 seeds it detects only a drift that is large against the changes' spread, so p >= 0.05 says
    no drift was detected, not that the returns have settled. None with fewer than ``2 * window``
    evaluations or one seed."""
    returns = np.array([[e["return_mean"] for e in r["evaluations"]] for r in runs], dtype=float)
    if returns.shape[1] < 2 * window or len(runs) < 2:
        return None
    changes = returns[:, -window:].mean(axis=1) - returns[:, -2 * window:-window].mean(axis=1)
    per_seed = tuple(float(c) for c in changes)
    if np.ptp(changes) == 0:   # no spread: the t statistic is 0 or infinite
        return Drift(per_seed[0], 1.0 if changes[0] == 0 else 0.0, window, per_seed)
    return Drift(float(changes.mean()), float(scipy.stats.ttest_1samp(changes, 0.0).pvalue), window, per_seed)


def drift_text(comparison: dict[str, Any]) -> str:
    """Per side, what the test for late drift found, with each seed's change, in words."""
    parts = []
    for dtype in DTYPES:
        found = comparison["drift"].get(dtype)
        if found is None:
            parts.append(f"{dtype}: too few evaluations to tell")
            continue
        state = "no drift detected" if found.p >= SIGNIFICANCE else "still moving"
        seeds = ", ".join(f"{c:+.1f}" for c in found.changes)
        parts.append(f"{dtype}: {state} (last {found.window} evaluations {found.mean:+.1f} on the {found.window} "
                     f"before; per seed {seeds}; p = {found.p:.3g})")
    return "; ".join(parts)


def _median_speed(runs: list[Record]) -> float | None:
    """The median training it/s of a cell's records (one value per run folder; None when unrecorded)."""
    rates = [r["iterations_per_s"] for r in runs if r.get("iterations_per_s")]
    return float(np.median(rates)) if rates else None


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

"""Whether a critic diverged: a run's logged return estimates checked against the bounds its rewards allow.

With every per-step team reward in [r_min, r_max] and discount gamma < 1, every discounted sum of rewards from
any step, ended by a terminal at any later step or never, lies in

    [min(0, r_min) / (1 - gamma), max(0, r_max) / (1 - gamma)]

(0 is included because an episode may end at once). So does the value of any policy, the data's included. A
learner's logged estimate of the team's discounted return of the data's actions (the metrics it names in
``return_estimates``, e.g. OMIGA's mean Q_tot over the batch) outside these bounds cannot be such a value: the
critic is wrong there for certain. A seed is flagged where an estimate leaves the bounds by more than
:data:`MARGIN` of their width (or is not finite): an untrained critic's small errors around 0 are not a
divergence, a runaway one passes any margin within a few thousand steps. The check is one-sided: an estimate
inside the limits may still be wrong, but a flagged one cannot be a value.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

MARGIN = 0.1
"""How far, as a fraction of the bounds' width, a return estimate must leave the bounds to count as diverged."""


def value_bounds(reward_range: Sequence[float], gamma: float) -> tuple[float, float]:
    """[min(0, r_min), max(0, r_max)] / (1 - gamma): where every discounted return of rewards in ``reward_range``
    lies."""
    low, high = float(reward_range[0]), float(reward_range[1])
    return min(0.0, low) / (1.0 - gamma), max(0.0, high) / (1.0 - gamma)


def divergence_limits(bounds: tuple[float, float], margin: float = MARGIN) -> tuple[float, float]:
    """``bounds`` widened on each side by ``margin`` of their width."""
    slack = margin * (bounds[1] - bounds[0])
    return bounds[0] - slack, bounds[1] + slack


def checked_bounds(metrics: Sequence[str], gamma: float | None,
                   reward_range: Sequence[float] | None) -> tuple[float, float] | None:
    """The :func:`value_bounds` that ``metrics`` are checked against; None where there is nothing to check: no
    return estimate (BC), no discount, or no ``reward_range`` (a run described before it was stored)."""
    if not metrics or gamma is None or reward_range is None:
        return None
    return value_bounds(reward_range, gamma)


def return_limits(learner: Any, reward_range: Sequence[float]) -> dict[str, tuple[float, float]]:
    """The :func:`divergence_limits` of each of ``learner``'s ``return_estimates`` for rewards in ``reward_range``
    (none where :func:`checked_bounds` finds nothing to check)."""
    bounds = checked_bounds(learner.return_estimates, getattr(learner.config, "gamma", None), reward_range)
    return {} if bounds is None else {metric: divergence_limits(bounds) for metric in learner.return_estimates}


def outside(values: Any, limits: tuple[float, float]) -> Any:
    """Which of ``values`` (an array) are not finite or lie outside ``limits``."""
    values = np.asarray(values, dtype=np.float64)
    return ~((values >= limits[0]) & (values <= limits[1]))


def first_out_of_limits(points: Iterable[tuple[int, float]], limits: tuple[float, float]) -> tuple[int, float] | None:
    """The first (step, value) of ``points`` (in step order) that is not finite or lies outside ``limits``."""
    for step, value in sorted(points):
        if outside(value, limits):
            return step, value
    return None


def value_checks(metrics_csv: str | Path, seeds: Sequence[int], metrics: Sequence[str],
                 bounds: tuple[float, float]) -> dict[int, dict[str, Any]]:
    """Per seed, the check of ``metrics_csv``'s return-estimate columns ``metrics`` against ``bounds``
    (:func:`value_bounds`): ``{"metrics", "bounds", "limits", "diverged_at", "metric", "value"}``, the last three
    naming the first logged step where an estimate left the :func:`divergence_limits` (all three null where none
    did); a value that is not finite is written as its name ("nan", "inf", "-inf"), which strict JSON has no
    number for."""
    points: dict[tuple[int, str], list[tuple[int, float]]] = {(s, m): [] for s in seeds for m in metrics}
    with Path(metrics_csv).open(newline="") as f:
        for row in csv.DictReader(f):
            seed = int(row["seed"])
            for metric in metrics:
                if (seed, metric) in points and row.get(metric) not in (None, ""):
                    points[seed, metric].append((int(row["step"]), float(row[metric])))
    limits, checks = divergence_limits(bounds), {}
    for seed in seeds:
        found = [(hit, metric) for metric in metrics
                 if (hit := first_out_of_limits(points[seed, metric], limits)) is not None]
        (step, value), metric = min(found) if found else ((None, None), None)
        checks[seed] = {"metrics": list(metrics), "bounds": list(bounds), "limits": list(limits), "diverged_at": step,
                        "metric": metric, "value": value if value is None or math.isfinite(value) else str(value)}
    return checks

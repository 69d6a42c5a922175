"""Benchmark suites: algorithms x datasets x overrides, each with the paper's full protocol and a reduced one.

A suite is a list of *groups*; a group is the product ``algos x datasets x overrides`` trained under one
:class:`Protocol`. Every (algorithm, dataset, overrides) triple is a *cell*; its seeds train together as a
batch dimension. Named suites (:data:`SUITES`) reproduce the paper's experiments; a YAML file describes
one of your own::

    name: my-sweep
    reduced:                       # or `full:`, or `groups:` (protocol "custom")
      - algos: [omiga, bc]
        datasets: [hopper-3x1-medium-lite]
        overrides: [{alpha: 1.0}, {alpha: 10.0}]       # optional: one cell per entry (default [{}])
        dataset_overrides: {hopper-3x1-medium-lite: {alpha: 5.0}}  # optional, for algos with that field
        protocol: {steps: 10000, seeds: [0, 1, 2], eval_every: 5000, eval_episodes: 32}

Everything is checked when the suite is built: unknown algorithms, option names and out-of-range values, and
keys that a mapping of this layout does not have (a dataset_overrides entry for a dataset the group lacks, or with
an option none of its algorithms has, included) fail with one line naming the file (or suite) and the group.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omiga.algos import ALGORITHMS, ALIASES, algorithm_entry, make_config, requested_compute_dtype
from omiga.config import NonNegativeInt, PositiveInt, Seeds, config_class
from omiga.errors import OmigaInputError

PROTOCOLS = ("full", "reduced", "custom")


@config_class
class Protocol:
    """How long and how often every cell of a group trains and is evaluated."""

    steps: PositiveInt = 1_000_000
    """Gradient steps per seed (paper: 1e6)."""
    seeds: Seeds = (0, 1, 2, 3, 4)
    """Seeds of every cell, trained together (paper: 5)."""
    eval_every: NonNegativeInt = 50_000
    """Steps between evaluations (0: only the final one)."""
    eval_episodes: PositiveInt = 32
    """Episodes per seed and evaluation (paper: 32)."""
    checkpoint_every: PositiveInt = 10_000
    """Steps between checkpoints: a killed sweep loses at most this much training per running cell."""


FULL = Protocol()
"""The paper's protocol: 1e6 steps, 5 seeds, 32 evaluation episodes (evaluated every 50k steps here)."""


def algo_slug(algo: str) -> str:
    """An algorithm's name as a folder name (``omiga-w/o-w`` -> ``omiga-wo-w``)."""
    return algo.replace("/", "")


def dataset_slug(dataset: str) -> str:
    """A registry name as it is; a dataset file by its name without folders and suffix."""
    return Path(dataset).stem if dataset.endswith((".h5", ".hdf5")) or "/" in dataset else dataset


def trained_config(algo: str, dataset: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The config ``algo`` trains with on ``dataset`` given ``overrides``, as a dict: the algorithm's registered
    defaults, the paper's settings for the dataset (as train() applies them) and the overrides, validated; its
    compute_dtype as asked ('auto' stays 'auto', the same on every machine)."""
    from omiga.train.run import dataset_defaults   # the paper's per-dataset settings, as train() applies them

    used = {**dataclasses.asdict(make_config(algo, **overrides)), **dataset_defaults(dataset, algo, overrides)}
    if "compute_dtype" in used:
        used["compute_dtype"] = requested_compute_dtype(algo, overrides)
    return used


def config_differences(algo: str, dataset: str, overrides: dict[str, Any], recorded: dict[str, Any],
                       discrete: bool = False) -> list[str]:
    """Where a run's recorded ``algo_config`` is not what ``algo`` with ``overrides`` trains on ``dataset`` now,
    e.g. ``alpha 10.0 (now 1.0)`` for a paper setting that came later. A field the record lacks was added since:
    it counts only where its config declares (``BEHAVIOUR_BEFORE``) that the record trained otherwise than the
    field's value now. An 'auto' compute dtype (either dtype is one) does not count, nor, for a record on
    ``discrete`` actions, a field that only continuous policies use (``CONTINUOUS_ONLY``)."""
    from omiga.algos.base import recorded_config   # the learners' base imports JAX; building a suite does not

    now = json.loads(json.dumps(trained_config(algo, dataset, overrides)))
    recorded = recorded_config(algorithm_entry(algo).config, recorded, discrete)
    return [f"{k} {recorded[k]} (now {now[k]})" for k in now
            if k in recorded and recorded[k] != now[k] and not (k == "compute_dtype" and now[k] == "auto")]


@dataclass(frozen=True)
class Cell:
    """One algorithm on one dataset with one set of overrides, under one protocol."""

    algo: str
    dataset: str
    overrides: tuple[tuple[str, Any], ...]
    protocol: Protocol

    @property
    def label(self) -> str:
        """The cell's column in a table: the algorithm plus its suite overrides, e.g. ``omiga alpha=2``."""
        return " ".join([self.algo, *(f"{k}={v}" for k, v in self.overrides)])

    @property
    def slug(self) -> str:
        """The cell's folder, ``<dataset>/<algo>[+key=value...]`` (no spaces): unique within a suite and protocol."""
        name = algo_slug(self.algo) + "".join(f"+{k}={v}" for k, v in self.overrides)
        return f"{dataset_slug(self.dataset)}/{name}".replace(" ", "")

    def trained_config(self) -> dict[str, Any]:
        """The config the cell trains with (:func:`trained_config`)."""
        return trained_config(self.algo, self.dataset, dict(self.overrides))

    def config_differences(self, recorded: dict[str, Any], discrete: bool = False) -> list[str]:
        """Where a run's recorded ``algo_config`` is not what the cell trains now (:func:`config_differences`)."""
        return config_differences(self.algo, self.dataset, dict(self.overrides), recorded, discrete)

    @property
    def run_key(self) -> str:
        """The cell's run folder below ``--runs``, ``<dataset>/<algo>[+key=value...]/<steps>x<seeds>-<digest>``,
        shared by every suite that trains the same thing. The name lists the overrides that change what the
        algorithm would use on this dataset anyway (its default, or the paper's setting for the dataset); the
        digest covers the whole config it trains with (its compute_dtype as asked: an 'auto' cell keeps one folder
        on every kind of machine and resumes in that machine's dtype), the dataset as given and the protocol's
        seeds, steps and evaluations (not ``checkpoint_every``: a resume is bit-exact). So a cell that two suites train alike
        trains once, while a changed default makes new folders rather than resuming runs of the old one (and
        renames the folders of cells that override it: change a default only between sweeps)."""
        overrides = dict(self.overrides)
        used, usual = self.trained_config(), dataclasses.replace(self, overrides=()).trained_config()
        name = algo_slug(self.algo) + "".join(f"+{k}={list(used[k]) if isinstance(used[k], tuple) else used[k]}"
                                              for k in overrides if used[k] != usual[k])
        p = self.protocol
        identity = json.dumps({"dataset": self.dataset, "algo": self.algo, "config": used, "steps": p.steps,
                               "seeds": list(p.seeds), "eval_every": p.eval_every, "eval_episodes": p.eval_episodes},
                              sort_keys=True)
        digest = hashlib.sha256(identity.encode()).hexdigest()[:8]
        return f"{dataset_slug(self.dataset)}/{name}/{p.steps}x{len(p.seeds)}-{digest}".replace(" ", "")


@dataclass(frozen=True)
class Group:
    """``algos x datasets x overrides`` under one protocol; ``dataset_overrides`` adds per-dataset settings
    (e.g. the paper's alpha 2 on 6h_vs_8z-poor) to the algorithms whose config has those fields."""

    algos: tuple[str, ...]
    datasets: tuple[str, ...]
    protocol: Protocol
    overrides: tuple[dict[str, Any], ...] = ({},)
    dataset_overrides: dict[str, dict[str, Any]] = field(default_factory=dict)

    def cells(self) -> list[Cell]:
        cells = []
        for dataset in self.datasets:
            for algo in self.algos:
                fields = {f.name for f in dataclasses.fields(algorithm_entry(algo).config)}
                per_dataset = {k: v for k, v in self.dataset_overrides.get(dataset, {}).items() if k in fields}
                for overrides in self.overrides:
                    merged = {**per_dataset, **overrides}
                    cells.append(Cell(algo, dataset, tuple(sorted(merged.items())), self.protocol))
        return cells


@dataclass(frozen=True)
class Suite:
    """A named experiment: its groups under the paper's full protocol and under the reduced one."""

    name: str
    description: str
    groups: dict[str, tuple[Group, ...]]
    reduced_note: str = ""
    """What the reduced protocol cuts, in words (the report and ``omiga bench --list`` show it)."""

    def cells(self, protocol: str) -> list[Cell]:
        """Every cell of ``protocol``, checked: known algorithms, valid overrides, no duplicates."""
        if protocol not in self.groups:
            raise OmigaInputError("--protocol", f"suite '{self.name}' has no '{protocol}' protocol "
                                                f"(it has: {', '.join(self.groups)})")
        from omiga.datasets.registry import dataset_names

        cells = [cell for group in self.groups[protocol] for cell in group.cells()]
        known = set(dataset_names())
        seen: set[str] = set()
        for cell in cells:
            if cell.dataset not in known and not Path(cell.dataset).is_file():
                raise OmigaInputError(self.name, f"cell {cell.slug}: '{cell.dataset}' is neither a registry dataset "
                                                 "nor a dataset file (omiga datasets list)")
            if cell.slug in seen:
                raise OmigaInputError(self.name, f"cell {cell.slug} appears twice in the '{protocol}' protocol")
            seen.add(cell.slug)
            try:
                make_config(cell.algo, **dict(cell.overrides))
            except OmigaInputError as error:
                raise OmigaInputError(self.name, f"cell {cell.slug}: {error}") from None
        return cells


# ----------------------------------------------------------------------------------- named suites
MUJOCO_TASKS = ("ant-2x4", "hopper-3x1", "halfcheetah-6x1")
MUJOCO_QUALITIES = ("expert", "medium", "medium-replay", "medium-expert")
PAPER_ORDER = ("bc", "bcq-ma", "cql-ma", "icq", "omar", "omiga")
FILTERED_BC = ("bc-top10", "bc-top25", "bc-top50")
"""%BC, the baseline column that tells whether value learning adds more than choosing good episodes (docs/algorithms/bc.md)."""
BASELINE_ORDER = PAPER_ORDER[:1] + FILTERED_BC + PAPER_ORDER[1:]
"""The Table 1 and ``baselines`` suites' algorithms: the paper's, with filtered BC beside BC (a cell's folder names only
its own algorithm, so adding one leaves every other cell's records where they are)."""
SMAX_QUALITIES = ("good", "medium", "poor")
SMAX_MIXES = ("good-poor", "good-medium", "medium-poor")


def _registered(names: Iterable[str]) -> tuple[str, ...]:
    """The algorithms of ``names`` that are registered (a suite uses whatever exists)."""
    return tuple(n for n in names if ALIASES.get(n, n) in ALGORITHMS)


def _datasets(tasks: Iterable[str], qualities: Iterable[str], lite: bool) -> tuple[str, ...]:
    return tuple(f"{t}-{q}{'-lite' if lite else ''}" for t in tasks for q in qualities)


def _registry_datasets(prefix: str, quality: Callable[[str], bool], lite: bool) -> tuple[str, ...]:
    """The registry's datasets of tasks starting with ``prefix`` whose quality ``quality`` accepts (full or lite)."""
    from omiga.datasets.registry import load_registry

    entries = load_registry()["datasets"]
    return tuple(name for name, e in entries.items() if e["task"].startswith(prefix) and quality(e["quality"])
                 and (e["size"] == "lite") == lite)


def _smax_suite(name: str, description: str, qualities: tuple[str, ...], algos: tuple[str, ...]) -> Suite:
    """A SMAX suite on the registry's full datasets (1000 episodes, the paper's size) in both protocols: a
    training step costs the same on a lite dataset, and the full one is the data the paper's numbers are of."""
    full_sets = _registry_datasets("smax-", lambda quality: quality in qualities, False)
    algos = _registered(algos)
    return Suite(name, description, {
        "full": (Group(algos, full_sets, FULL),),
        "reduced": (Group(algos, full_sets, Protocol(steps=10_000, seeds=(0, 1, 2), eval_every=5000, checkpoint_every=5000)),)},
        "10k steps instead of 1e6, 3 seeds instead of 5")


BASELINE_DATASETS = {
    "reduced": ("hopper-3x1-medium-lite", "halfcheetah-6x1-medium-replay-lite",
                "smax-6h_vs_8z-good", "smax-6h_vs_8z-medium", "smax-6h_vs_8z-poor"),
    "full": ("hopper-3x1-medium", "halfcheetah-6x1-medium-replay",
             "smax-6h_vs_8z-good", "smax-6h_vs_8z-medium", "smax-6h_vs_8z-poor")}
"""The ``baselines`` suite's datasets: a MuJoCo task each where OMIGA is above and below its data at short
budgets, and the SMAX map with every quality."""
ABLATION_ALGOS = ("omiga", "omiga-w/o-w", "omiga-local-w")
DTYPE_OVERRIDES = ({"compute_dtype": "float32"}, {"compute_dtype": "bfloat16"})
PRECISION_REDUCED = Protocol(steps=200_000, seeds=(0, 1, 2), eval_every=20_000, checkpoint_every=10_000)
"""``precision``'s reduced protocol: long enough for OMIGA's returns on the Hopper and Ant medium and
medium-replay datasets to level off (hopper-3x1-medium reaches its data's return by 50k steps), short enough
that the comparison decides the default compute dtype before the 1e6-step depth cells of ``table1-mujoco``
train. On halfcheetah-6x1-medium OMIGA still rises after 200k steps (its 1e6-step depth cells end near the
data's return), so there the report's test for late drift, not this length, says which side still moves."""
PRECISION_DEPTH = Protocol(steps=600_000, seeds=(0, 1, 2), eval_every=50_000, checkpoint_every=10_000)
"""``precision-depth``'s reduced protocol: by 600k steps the three evaluations before the last three (350k-450k)
already sit on the plateau of the 1e6-step ``table1-mujoco`` OMIGA curve on halfcheetah-6x1-medium, so the
report's test for late drift can find none where ``precision``'s 200k steps cannot."""
POLICY_OVERRIDES = ({"policy_distribution": "tanh-gaussian"}, {"policy_distribution": "gaussian"},
                    {"policy_distribution": "laplace"})
MIXER_INPUT_DATASETS = ("hopper-3x1-medium-replay", "halfcheetah-6x1-medium-replay")
MIXER_INPUT_OVERRIDES = ({"mixer_input": "state"}, {"mixer_input": "zscored-state"}, {"mixer_input": "views"})
"""OMIGA's mixer input (issues 57 item 2 and 60): the raw global state (the default), the z-scored global state, or
the agents' views concatenated, as the authors' code fed its mixer."""
ALPHAS = (0.5, 1.0, 2.0, 10.0, 50.0)
"""The alpha suite's grid: around the paper's two settings, 10 (its default) and 1 (on HalfCheetah-medium)."""
ALPHA_AUTO_DATASETS = (*_datasets(MUJOCO_TASKS, ("medium", "medium-replay"), lite=False),
                       "hopper-3x1-expert-eps70-lite", "halfcheetah-6x1-expert-eps70-lite",
                       "smax-6h_vs_8z-medium", "smax-6h_vs_8z-poor")
"""The ``alpha-auto`` suite's datasets: the six full medium and medium-replay MaMuJoCo datasets, the two headroom
datasets (an expert's actions, each replaced by a uniform one with probability 0.7, where BC stays far below the
expert: far more room above the data than the medium ones) and two SMAX datasets."""
ALPHA_AUTO_OVERRIDES = ({"alpha": "auto"}, {"alpha": 1.0}, {"alpha": 3.0}, {"alpha": 10.0})
"""alpha 'auto' against fixed alphas. The paper's settings are among them (10; 1 on HalfCheetah-medium) except on
smax-6h_vs_8z-poor, whose paper alpha 2 is a cell of its own (:data:`ALPHA_AUTO_PAPER_ONLY`)."""
ALPHA_AUTO_PAPER_ONLY = {"smax-6h_vs_8z-poor": ({"alpha": 2.0},)}
ALPHA_AUTO_REDUCED = Protocol(steps=200_000, seeds=(0, 1, 2), eval_every=20_000, checkpoint_every=10_000)
"""``alpha-auto``'s reduced protocol (issue 59): 200k steps x 3 seeds, long enough for OMIGA on the Hopper and Ant
datasets to level off (``precision``'s protocol, whose report tests for late drift where HalfCheetah still rises)."""


def _alpha_auto_groups(protocol: Protocol) -> tuple[Group, ...]:
    return (Group(("omiga",), ALPHA_AUTO_DATASETS, protocol, overrides=ALPHA_AUTO_OVERRIDES),
            *(Group(("omiga",), (dataset,), protocol, overrides=overrides)
              for dataset, overrides in ALPHA_AUTO_PAPER_ONLY.items()))


DIAGNOSTIC_DATASETS = ("polygame-twopeaks-mixed", "polygame-twopeaks-h10-mixed")
"""The ``diagnostic`` suite's datasets: the diagnostic game (docs/datasets/diagnostic-game.md) in one round and in ten,
where filtering whole episodes by return no longer isolates the good rounds."""
DIAGNOSTIC_OMIGA_OVERRIDES = ({}, {"alpha": "auto"}, {"alpha": 0.1})
"""OMIGA at its default alpha (10), at 'auto' and at 0.1: the two modes' rewards differ by 0.5, and the policy weights
exp(w (Q_i - V_i) / alpha) pick one mode, rather than average both, only at a temperature well below that."""
DIAGNOSTIC_REDUCED = Protocol(steps=5000, seeds=(0, 1, 2), eval_every=1000, checkpoint_every=5000)


HEADROOM_QUALITIES = ("expert-eps", "expert-ou")
"""The datasets with headroom (issue 55 item 3; scripts/behaviour/make_headroom.py), by the start of their quality:
each task's expert played without its own noise, each agent's action replaced with probability P% by a uniform random
one (expert-eps<P>), or with Ornstein-Uhlenbeck noise added (expert-ou)."""
HEADROOM_ALGOS = ("bc", "bc-top10", "omiga")
HEADROOM_REDUCED = Protocol(steps=50_000, seeds=(0, 1, 2), eval_every=10_000, checkpoint_every=10_000)
"""``headroom``'s reduced protocol, on the lite datasets: its BC cells are each dataset's acceptance (BC at least 20%
below the best behaviour policy's noise-free return; the cards show it)."""


def _headroom_datasets(lite: bool) -> tuple[str, ...]:
    """The registry's datasets with headroom (:data:`HEADROOM_QUALITIES`, MaMuJoCo's only), full or lite."""
    return _registry_datasets("", lambda quality: quality.startswith(HEADROOM_QUALITIES), lite)


def named_suites() -> dict[str, Suite]:
    """The paper's experiments (SMAX suites list the SMAX datasets the registry holds)."""
    mujoco_algos = _registered(BASELINE_ORDER)
    halfcheetah = _datasets(("halfcheetah-6x1",), MUJOCO_QUALITIES, lite=False)
    halfcheetah_lite = _datasets(("halfcheetah-6x1",), MUJOCO_QUALITIES, lite=True)
    short = Protocol(steps=5000, seeds=(0, 1), eval_every=2500, checkpoint_every=2500)
    long = Protocol(steps=1_000_000, seeds=(0, 1, 2), eval_every=50_000, checkpoint_every=10_000)
    medium_50k = Protocol(steps=50_000, seeds=(0, 1, 2), eval_every=10_000, checkpoint_every=10_000)
    suites = [
        Suite("table1-mujoco", "Table 1, multi-agent MuJoCo: 3 tasks x 4 qualities x every registered baseline and OMIGA", {
            "full": (Group(mujoco_algos, _datasets(MUJOCO_TASKS, MUJOCO_QUALITIES, lite=False), FULL),),
            "reduced": (Group(mujoco_algos, _datasets(MUJOCO_TASKS, MUJOCO_QUALITIES, lite=True), short),
                        Group(_registered(("bc", "omiga")),
                              _datasets(MUJOCO_TASKS, ("medium", "medium-replay"), lite=False), long))},
            "breadth: every algorithm on the 12 lite datasets (100k transitions instead of 1M and more), 5k steps, "
            "2 seeds, evaluations at 2.5k and 5k; depth: OMIGA and BC on the 6 full medium and medium-replay "
            "datasets for the paper's 1e6 steps, 3 seeds instead of 5, evaluated every 50k steps"),
        _smax_suite("table1-smac", "Table 1, SMAC through SMAX: good / medium / poor of every SMAX map in the registry",
                    SMAX_QUALITIES, BASELINE_ORDER),
        _smax_suite("mixed-smac", "Mixed SMAC datasets (good-poor, good-medium, medium-poor) of the SMAX maps that have them",
                    SMAX_MIXES, PAPER_ORDER),
        Suite("ablation-w", "Ablation of w: OMIGA, OMIGA without w, OMIGA with local w, on the HalfCheetah datasets", {
            "full": (Group(ABLATION_ALGOS, halfcheetah, FULL),),
            "reduced": (Group(ABLATION_ALGOS, halfcheetah_lite, medium_50k),)},
            "the 4 lite HalfCheetah datasets, 50k steps instead of 1e6, 3 seeds instead of 5, evaluated every 10k"),
        Suite("alpha", f"OMIGA's alpha on the HalfCheetah datasets (alpha in {list(ALPHAS)})", {
            "full": (Group(("omiga",), halfcheetah, FULL, overrides=tuple({"alpha": a} for a in ALPHAS)),),
            "reduced": (Group(("omiga",), _datasets(("halfcheetah-6x1",), ("medium", "medium-replay"), lite=True),
                              medium_50k, overrides=tuple({"alpha": a} for a in ALPHAS)),)},
            "medium and medium-replay lite datasets only, 50k steps instead of 1e6, 3 seeds instead of 5"),
        Suite("alpha-auto", "OMIGA's alpha 'auto' (from the data's reward scale) against fixed alphas 1, 3 and 10 and "
                            "the paper's settings, on the medium and medium-replay MaMuJoCo datasets, the headroom "
                            "datasets and two SMAX datasets", {
            "full": _alpha_auto_groups(FULL),
            "reduced": _alpha_auto_groups(ALPHA_AUTO_REDUCED)},
            "200k steps instead of 1e6, 3 seeds instead of 5, evaluated every 20k: 41 cells, about 40 core-hours at "
            "the bfloat16 rate precision measured on an AMX core, so the fixed alphas train on the full datasets too"),
        Suite("mixer-input", "OMIGA's mixer input (mixer_input: state, zscored-state, views) on the full Hopper and "
                             "HalfCheetah medium-replay datasets", {
            "full": (Group(("omiga",), MIXER_INPUT_DATASETS, FULL, overrides=MIXER_INPUT_OVERRIDES),),
            "reduced": (Group(("omiga",), MIXER_INPUT_DATASETS, PRECISION_REDUCED, overrides=MIXER_INPUT_OVERRIDES),)},
            "200k steps instead of 1e6, 3 seeds instead of 5, evaluated every 20k"),
        Suite("precision", "float32 vs bfloat16 matmuls (float32 accumulation): OMIGA on 3 tasks x 2 qualities", {
            "full": (Group(("omiga",), _datasets(MUJOCO_TASKS, ("medium", "medium-replay"), lite=False), FULL,
                           overrides=DTYPE_OVERRIDES),),
            "reduced": (Group(("omiga",), _datasets(MUJOCO_TASKS, ("medium", "medium-replay"), lite=False),
                              PRECISION_REDUCED, overrides=DTYPE_OVERRIDES),)},
            "200k steps instead of 1e6, 3 seeds instead of 5, evaluated every 20k (one core trains the 6 float32 "
            "cells in about 9 hours, the bfloat16 ones in about 4; at 1e6 steps the float32 half alone would take "
            "about 45)"),
        Suite("precision-depth", "float32 vs bfloat16 matmuls, OMIGA on halfcheetah-6x1-medium until its returns "
                                 "level off", {
            "full": (Group(("omiga",), ("halfcheetah-6x1-medium",), FULL, overrides=DTYPE_OVERRIDES),),
            "reduced": (Group(("omiga",), ("halfcheetah-6x1-medium",), PRECISION_DEPTH, overrides=DTYPE_OVERRIDES),)},
            "the one dataset where precision's 200k steps do not settle OMIGA; 600k steps instead of 1e6, 3 seeds "
            "instead of 5, evaluated every 50k (about 6 core-hours for float32 and 4 for bfloat16 on an "
            "AVX512-BF16 EPYC core, 27-33 and 40-57 it/s with the other core training the other cell)"),
        Suite("policy", "Laplace vs Gaussian vs tanh-Gaussian policies (policy_distribution): BC and OMIGA on the medium "
                        "datasets", {
            "full": (Group(("bc", "omiga"), _datasets(MUJOCO_TASKS, ("medium",), lite=False), FULL,
                           overrides=POLICY_OVERRIDES),),
            "reduced": (Group(("bc", "omiga"), _datasets(MUJOCO_TASKS, ("medium",), lite=True),
                              Protocol(steps=10_000, seeds=(0, 1, 2), eval_every=5000, checkpoint_every=5000),
                              overrides=POLICY_OVERRIDES),)},
            "the 3 lite medium datasets, 10k steps instead of 1e6, 3 seeds instead of 5, evaluated every 5k"),
        Suite("baselines", "Every algorithm on one dataset of each kind the baselines were first compared on "
                           "(docs/algorithms/README.md; docs/smax.md for the SMAX rows)", {
            "full": (Group(mujoco_algos, BASELINE_DATASETS["full"], FULL),),
            "reduced": (Group(mujoco_algos, BASELINE_DATASETS["reduced"],
                              Protocol(steps=10_000, seeds=(0, 1, 2), eval_every=5000, checkpoint_every=1000)),)},
            "10k steps instead of 1e6, 3 seeds instead of 5, the two MuJoCo datasets in their lite size; "
            "the SMAX datasets (6h_vs_8z, 1000 episodes) at full size"),
        Suite("diagnostic", "The diagnostic cooperative game (known optimum, a data mean that scores 0): BC, filtered BC "
                            "(top 10%) and OMIGA at alpha 10, 'auto' and 0.1", {
            "full": (Group(("bc", "bc-top10"), DIAGNOSTIC_DATASETS, FULL),
                     Group(("omiga",), DIAGNOSTIC_DATASETS, FULL, overrides=DIAGNOSTIC_OMIGA_OVERRIDES)),
            "reduced": (Group(("bc", "bc-top10"), DIAGNOSTIC_DATASETS, DIAGNOSTIC_REDUCED),
                        Group(("omiga",), DIAGNOSTIC_DATASETS, DIAGNOSTIC_REDUCED, overrides=DIAGNOSTIC_OMIGA_OVERRIDES))},
            "5k steps instead of 1e6 (the game's datasets hold 10k and 100k transitions), 3 seeds instead of 5, "
            "evaluated every 1k"),
        Suite("headroom", "Datasets with headroom: the 3 MaMuJoCo tasks' experts without their noise, actions replaced "
                          "at random (eps) or with Ornstein-Uhlenbeck noise (ou): BC, filtered BC (top 10%) and OMIGA", {
            "full": (Group(HEADROOM_ALGOS, _headroom_datasets(lite=False), FULL),),
            "reduced": (Group(HEADROOM_ALGOS, _headroom_datasets(lite=True), HEADROOM_REDUCED),)},
            "the 6 lite datasets (100k transitions instead of 1M), 50k steps instead of 1e6, 3 seeds instead of 5, "
            "evaluated every 10k"),
        Suite("smoke", "Two algorithms x two seeds on hopper-3x1-medium-lite for a few hundred steps (checks a setup)", {
            "reduced": (Group(("bc", "omiga"), ("hopper-3x1-medium-lite",),
                              Protocol(steps=400, seeds=(0, 1), eval_every=200, eval_episodes=2, checkpoint_every=200)),)},
            "400 steps, 2 seeds, 2 evaluation episodes: a setup check, not a result"),
    ]
    return {s.name: s for s in suites}


# ---------------------------------------------------------------------------------------- YAML
SUITE_KEYS = ("name", "description", "reduced_note", "full", "reduced", "groups")
GROUP_KEYS = ("algos", "datasets", "overrides", "dataset_overrides", "protocol")


def _refuse_unknown(raw: dict[Any, Any], known: Iterable[str], where: str, what: str = "key",
                    known_as: str = "known") -> None:
    """One line naming the keys of a suite's mapping that are not ``known``, and what is: a typo never drops a
    setting silently."""
    known = list(known)
    unknown = sorted({str(k) for k in raw} - set(known))
    if unknown:
        raise OmigaInputError(where, f"unknown {what}(s) {', '.join(unknown)} ({known_as}: {', '.join(known)})")


def _group_from_yaml(raw: Any, where: str) -> Group:
    if not isinstance(raw, dict):
        raise OmigaInputError(where, "must be a mapping with algos, datasets and protocol")
    _refuse_unknown(raw, GROUP_KEYS, where)
    for key in ("algos", "datasets"):
        if not isinstance(raw.get(key), list) or not raw[key] or not all(isinstance(x, str) for x in raw[key]):
            raise OmigaInputError(where, f"'{key}' must be a non-empty list of names")
    configs = []
    for algo in raw["algos"]:
        try:
            configs.append(algorithm_entry(algo).config)
        except OmigaInputError as error:
            raise OmigaInputError(where, error.problem) from None
    overrides = raw.get("overrides", [{}])
    if not isinstance(overrides, list) or not all(isinstance(o, dict) for o in overrides) or not overrides:
        raise OmigaInputError(where, "'overrides' must be a non-empty list of mappings")
    per_dataset = raw.get("dataset_overrides", {})
    if not isinstance(per_dataset, dict) or not all(isinstance(v, dict) for v in per_dataset.values()):
        raise OmigaInputError(where, "'dataset_overrides' must map dataset names to mappings")
    # each setting applies to the group's algorithms that have it, so a name none of them has is a typo
    options = list(dict.fromkeys(f.name for config in configs for f in dataclasses.fields(config)))
    _refuse_unknown(per_dataset, raw["datasets"], f"{where} dataset_overrides", "dataset", "the group's datasets")
    for dataset, settings in per_dataset.items():
        _refuse_unknown(settings, options, f"{where} dataset_overrides.{dataset}", "option",
                        f"options of {', '.join(raw['algos'])}")
    protocol_fields = raw.get("protocol", {})
    if not isinstance(protocol_fields, dict):
        raise OmigaInputError(where, "'protocol' must be a mapping")
    if isinstance(protocol_fields.get("seeds"), list):
        protocol_fields = {**protocol_fields, "seeds": tuple(protocol_fields["seeds"])}
    try:
        protocol = Protocol(**protocol_fields)
    except OmigaInputError as error:   # named by its YAML key, not by the CLI flag the config error names
        key = f".{error.where.removeprefix('--').replace('-', '_')}" if error.where.startswith("--") else ""
        raise OmigaInputError(where, f"protocol{key}: {error.problem}") from None
    return Group(tuple(raw["algos"]), tuple(raw["datasets"]), protocol, tuple(overrides), per_dataset)


def load_suite_file(path: str | Path) -> Suite:
    """A suite from a YAML file (layout in the module docstring); one-line errors name the file."""
    import yaml

    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as error:
        raise OmigaInputError(path, f"cannot read ({error.strerror})") from None
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        at_line = f" at line {mark.line + 1}" if mark else ""
        raise OmigaInputError(path, f"not valid YAML{at_line}") from None
    if not isinstance(raw, dict):
        raise OmigaInputError(path, "must be a mapping with a name and full / reduced / groups lists")
    _refuse_unknown(raw, SUITE_KEYS, str(path))
    name = raw.get("name", path.stem)
    if not isinstance(name, str) or not name or "/" in name:
        raise OmigaInputError(path, "'name' must be a non-empty string without '/'")
    groups: dict[str, tuple[Group, ...]] = {}
    for key in ("full", "reduced", "groups"):
        if key in raw:
            entries = raw[key]
            if not isinstance(entries, list) or not entries:
                raise OmigaInputError(path, f"'{key}' must be a non-empty list of groups")
            protocol = "custom" if key == "groups" else key
            groups[protocol] = tuple(_group_from_yaml(g, f"{path} {key}[{i}]") for i, g in enumerate(entries))
    if not groups:
        raise OmigaInputError(path, "has no groups (give 'full', 'reduced' or 'groups')")
    suite = Suite(name, str(raw.get("description", "")), groups, str(raw.get("reduced_note", "")))
    for protocol in groups:
        try:
            suite.cells(protocol)
        except OmigaInputError as error:
            raise OmigaInputError(path, error.problem) from None
    return suite


def get_suite(name_or_path: str) -> Suite:
    """A named suite, or a suite read from a ``.yaml`` / ``.yml`` file."""
    if name_or_path.endswith((".yaml", ".yml")) or Path(name_or_path).is_file():
        return load_suite_file(name_or_path)
    suites = named_suites()
    if name_or_path not in suites:
        raise OmigaInputError("SUITE", f"unknown suite '{name_or_path}' (named: {', '.join(suites)}; or a .yaml file)")
    return suites[name_or_path]

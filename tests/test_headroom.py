"""The datasets with headroom (issue 55 item 3 b, c; scripts/behaviour/make_headroom.py): every task has both kinds in
both sizes, as the script's recipes say; the BC numbers their cards show are the committed run records'; each one
passes its acceptance; the ``headroom`` suite trains on them."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
from helpers import load_script

from omiga.bench.suites import HEADROOM_ALGOS, HEADROOM_QUALITIES, HEADROOM_REDUCED, named_suites
from omiga.datasets import cards
from omiga.datasets import registry as reg

REPO = Path(__file__).resolve().parents[1]
SCRIPT = load_script(REPO / "scripts" / "behaviour" / "make_headroom.py", "make_headroom")
REGISTRY = reg.load_registry()
TASKS = sorted(SCRIPT.OU_NOISE)
NAMES = [SCRIPT.dataset_name(t, q, s) for t in TASKS for q in SCRIPT.qualities(t) for s in ("lite", "full")]


def test_every_task_has_both_kinds_in_both_sizes_from_the_scripts_recipe() -> None:
    for task in TASKS:
        expert = json.loads((reg.CHECKPOINT_ROOT / task / "selection.json").read_text())["expert"]["policy"]
        assert {q.split("-")[1].rstrip("0123456789") for q in SCRIPT.qualities(task)} == set(SCRIPT.KINDS)
        for quality in SCRIPT.qualities(task):
            for size in ("lite", "full"):
                entry = REGISTRY["datasets"][SCRIPT.dataset_name(task, quality, size)]
                assert (entry["task"], entry["quality"], entry["size"]) == (task, quality, size)
                assert entry["recipe"] == SCRIPT.recipe_of(task, quality, size, expert)
                assert entry["transitions"] >= SCRIPT.SIZES[size] and entry["fingerprint"]
    headroom = {n for n, e in REGISTRY["datasets"].items() if e["quality"].startswith(HEADROOM_QUALITIES)}
    assert headroom == set(NAMES)
    assert "ant-2x4-expert-eps70" in headroom and "hopper-3x1-expert-eps50-lite" in headroom


def bc_cell(entry: dict) -> dict:
    (bc,) = [c for c in entry["benchmark"]["cells"] if c["algo"] == "bc"]
    return bc


@pytest.mark.parametrize("name", NAMES)
def test_the_benchmark_is_the_records_and_the_card_states_whether_bc_is_20_percent_below_the_best_policy(name: str) -> None:
    entry = REGISTRY["datasets"][name]
    lite = name if name.endswith("-lite") else f"{name}-lite"
    assert entry["benchmark"] == SCRIPT.benchmark(lite, REGISTRY["datasets"][lite]["checksum"], REPO / "results" / "records")
    bc = bc_cell(entry)
    assert bc["seeds"] == list(HEADROOM_REDUCED.seeds) and bc["steps"] == HEADROOM_REDUCED.steps
    best = reg.best_behaviour_policy(entry)["mean"]
    assert entry["returns"]["mean"] < cards.HEADROOM_BC_SHARE * best   # the data hold the headroom
    card = (REPO / entry["card"]).read_text()
    assert f"| {bc['label']} | {bc['steps']:,} | 3 | {bc['mean']:.1f} ± {bc['std']:.1f} |" in card
    met = bc["mean"] <= cards.HEADROOM_BC_SHARE * best
    assert f"**{'met' if met else 'not met'}**, BC returns {100 * bc['mean'] / best:.0f}% of it" in card


@pytest.mark.parametrize("task", TASKS)
def test_every_task_has_a_dataset_of_each_kind_where_bc_stays_20_percent_below_the_best_policy(task: str) -> None:
    """Issue 55's acceptance, measured: BC (the default policy class, 3 seeds) at most 80% of the best behaviour
    policy's noise-free return, on at least one dataset of each kind per task."""
    for kind in SCRIPT.KINDS:
        shares = {q: bc_cell(REGISTRY["datasets"][f"{task}-{q}-lite"])["mean"]
                  / reg.best_behaviour_policy(REGISTRY["datasets"][f"{task}-{q}-lite"])["mean"]
                  for q in SCRIPT.qualities(task, (kind,))}
        assert min(shares.values()) <= cards.HEADROOM_BC_SHARE, f"{task} {kind}: BC's shares of the expert {shares}"


def test_the_card_says_whether_bc_meets_the_acceptance_and_when_nothing_is_measured() -> None:
    entry = copy.deepcopy(REGISTRY["datasets"]["hopper-3x1-expert-ou"])
    refs = REGISTRY["tasks"]["hopper-3x1"]
    best = reg.best_behaviour_policy(entry)["mean"]
    (bc,) = [c for c in entry["benchmark"]["cells"] if c["algo"] == "bc"]
    text = cards.card_text("hopper-3x1-expert-ou", entry, refs)
    assert "on `hopper-3x1-expert-ou-lite` (this dataset's lite size)" in text
    assert f"**met**, BC returns {100 * bc['mean'] / best:.0f}% of it" in text
    assert "Ornstein-Uhlenbeck noise on every action entry (theta 0.05, sigma 0.15: stationary std 0.48" in text
    bc["mean"] = 0.81 * best
    assert "**not met**, BC returns 81% of it" in cards.card_text("hopper-3x1-expert-ou", entry, refs)
    del entry["benchmark"]
    assert "Not measured yet: `scripts/behaviour/policy_returns.py`, `omiga bench headroom --algos bc`" in \
        cards.card_text("hopper-3x1-expert-ou", entry, refs)
    plain = REGISTRY["datasets"]["hopper-3x1-expert-lite"]   # not a headroom dataset: no such section
    assert "Measured: BC" not in cards.card_text("hopper-3x1-expert-lite", plain, refs)


def test_the_headroom_suite_trains_bc_filtered_bc_and_omiga_on_every_headroom_dataset() -> None:
    suite = named_suites()["headroom"]
    lite = {n for n in NAMES if n.endswith("-lite")}
    for protocol, datasets in (("reduced", lite), ("full", set(NAMES) - lite)):
        cells = suite.cells(protocol)
        assert {c.dataset for c in cells} == datasets
        assert {(c.dataset, c.algo) for c in cells} == {(d, a) for d in datasets for a in HEADROOM_ALGOS}
    assert all(c.protocol == HEADROOM_REDUCED for c in suite.cells("reduced"))

"""benchmarks/authors_comparison.py: the exporter to the paper's HDF5 layout and the record table (the authors'
code itself is the user's and is not run here)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from helpers import load_script

from omiga.data.importers import import_mamujoco_hdf5
from omiga.data.views import global_view
from omiga.datasets.recipes import rollout

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "authors_comparison.py"


def _script():
    return load_script(SCRIPT, "authors_comparison")


def test_export_is_the_paper_layout_and_imports_back(tmp_path):
    """One d = 1 row per episode holding the final state's view; s = o = zscore(state, id) per agent; omiga's own
    importer of the paper's files reads back the same transitions, ends and raw states."""
    dataset = rollout("hopper-3x1", None, 200, seed=3, num_envs=2)
    rows = _script().paper_rows(dataset)
    T, E = dataset.num_transitions, dataset.num_episodes
    assert rows["s"].shape == (T + E, 3, 14) and rows["a"].shape == (T + E, 3, 1) and rows["d"].shape == (T + E, 1)
    ends = np.cumsum(dataset.episode_lengths + 1) - 1
    assert np.flatnonzero(rows["d"][:, 0]).tolist() == ends.tolist()
    np.testing.assert_allclose(rows["o"][ends], np.asarray(global_view(dataset.final_state, 3)), atol=1e-6)
    np.testing.assert_array_equal(rows["s"], rows["o"])
    path = tmp_path / "Hopper-v2-3x1-test.hdf5"
    _script().export_paper_hdf5(dataset, path)
    back = import_mamujoco_hdf5(path)
    assert back.num_transitions == T and back.episode_lengths.tolist() == dataset.episode_lengths.tolist()
    np.testing.assert_array_equal(back.actions, dataset.actions)
    np.testing.assert_array_equal(back.reward, dataset.reward)
    np.testing.assert_allclose(back.state, dataset.state, rtol=1e-4, atol=1e-4)
    assert back.terminal.sum() + back.truncated.sum() == E


def test_table_tests_each_variant_against_the_authors(tmp_path):
    def record(variant, implementation, values):
        return {"dataset": "d", "variant": variant, "implementation": implementation, "seeds": [0, 1, 2],
                "evaluations": [{"step": 10_000, "return_mean": values}]}

    (tmp_path / "a.json").write_text(json.dumps(record("authors", "authors", [1000.0, 1100.0, 1200.0])))
    (tmp_path / "b.json").write_text(json.dumps(record("default", "omiga", [400.0, 500.0, 450.0])))
    (tmp_path / "c.json").write_text(json.dumps(record("same", "omiga", [1000.0, 1100.0, 1200.0])))
    text = _script().table(tmp_path)
    lines = {line.split(" | ")[0].strip("| "): line for line in text.splitlines() if line.startswith("| ")}
    assert "1100 ± 100" in lines["authors"] and "p =" not in lines["authors"]
    assert "450 ± 50 (p = 0.00)" in lines["default"]
    assert "(p = 1.00)" in lines["same"]


def test_curves_draw_one_panel_per_dataset_with_the_authors_and_each_policy_class(tmp_path):
    def record(dataset, variant, implementation):
        return {"dataset": dataset, "variant": variant, "implementation": implementation, "seeds": [0, 1],
                "evaluations": [{"step": 5000, "return_mean": [1.0, 2.0]}, {"step": 10_000, "return_mean": [3.0, 5.0]}]}

    for i, (dataset, variant, implementation) in enumerate([("d1", "authors", "authors"), ("d1", "laplace", "omiga"),
                                                            ("d2", "gaussian", "omiga"), ("d2", "other", "omiga")]):
        (tmp_path / f"{i}.json").write_text(json.dumps(record(dataset, variant, implementation)))
    import matplotlib.pyplot as plt

    drawn = []
    original = plt.Axes.plot
    plt.Axes.plot = lambda self, *a, **k: drawn.append((self, k["label"])) or original(self, *a, **k)
    try:
        out = _script().curves(tmp_path, tmp_path / "out" / "curves.png")
    finally:
        plt.Axes.plot = original
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [(ax.get_title(), label) for ax, label in drawn] == [("d1", "authors (2)"), ("d1", "laplace (2)"),
                                                                 ("d2", "gaussian (2)")]

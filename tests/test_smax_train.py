"""SMAX datasets end to end: recipe determinism, then discrete OMIGA trained and evaluated through the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from omiga.cli.main import main
from omiga.data.format import load_dataset, save_dataset
from omiga.datasets.recipes import leading_fraction, smax_rollout


@pytest.fixture(scope="module")
def smax_data(small_smax_chunks):
    return smax_rollout("5m_vs_6m", None, 24, seed=5)


def test_smax_recipe_is_deterministic_and_valid(smax_data):
    data = smax_data
    data.validate("smax dataset")
    assert data.num_episodes == 24 and data.discrete and data.avail is not None
    assert data.metadata.env == "smax" and data.metadata.episode_limit == 70
    assert (data.episode_lengths <= 70).all()
    assert len(data.metadata.extra["episode_won"]) == 24
    again = smax_rollout("5m_vs_6m", None, 24, seed=5)
    assert again.checksum() == data.checksum()
    assert smax_rollout("5m_vs_6m", None, 24, seed=6).checksum() != data.checksum()
    # the episodes do not depend on how many are asked for: the first 10 of 24 (3 chunks) are the 10 of a
    # 10-episode rollout (a whole chunk and part of the next)
    first = smax_rollout("5m_vs_6m", None, 10, seed=5)
    np.testing.assert_array_equal(first.reward, data.reward[: first.num_transitions])
    half = leading_fraction(data, 0.5)
    assert half.num_episodes < data.num_episodes
    assert half.metadata.extra["episode_won"] == data.metadata.extra["episode_won"][: half.num_episodes]


def test_cli_trains_and_evaluates_on_smax_with_win_rate(smax_data, tmp_path, capsys):
    """Discrete OMIGA through the CLI on a SMAX dataset (every other algorithm acts through the same learner
    interface, which tests/test_algorithms.py checks on masked discrete data)."""
    path = tmp_path / "smax.h5"
    save_dataset(smax_data, path)
    out = tmp_path / "run"
    code = main(["train", "--dataset", str(path), "--algo", "omiga", "--steps", "60", "--eval-every", "0",
                 "--eval-episodes", "3", "--out", str(out), "--no-progress", "--no-tensorboard", "--log-every", "30"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "win rate" in printed
    results = json.loads((out / "results.json").read_text())
    assert results["run"]["train"]["obs_mode"] == "local"   # 'auto' reads SMAX data in its agents' own views
    final = results["final"]
    assert len(final["win_rate"]) == 1 and 0.0 <= final["win_rate"][0] <= 1.0
    assert "normalised_score" not in final
    header = (out / "evaluations.csv").read_text().splitlines()[0]
    assert header.endswith("win_rate")
    assert main(["eval", str(out), "--episodes", "2"]) == 0
    assert "win rate" in capsys.readouterr().out
    loaded = load_dataset(path)
    assert loaded.checksum() == smax_data.checksum()

"""The diagnostic cooperative game (issue 55 item 3): its reward at known points, the VecEnv contract, the dataset
recipe's determinism and what its data's mean action scores, the registry entries, the suite, and a real
`omiga train` / `omiga eval` round trip with evaluation in the game."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import load_script, train_and_evaluate

from omiga.datasets import registry as reg
from omiga.datasets.recipes import polygame_rollout, run_recipe
from omiga.envs import make_vec_env
from omiga.envs.polygame import SCENARIOS, STRATEGIES, PolygameVecEnv, game_of, scenario_of, strategy_actions
from omiga.errors import OmigaInputError

REPO = Path(__file__).resolve().parents[1]
REGISTRY = reg.load_registry()
GAME_NAMES = sorted(n for n, e in REGISTRY["datasets"].items() if e["task"].startswith("polygame-"))
MIXTURE = [("coordinated-a", 0.3), ("coordinated-b", 0.3), ("miscoordinated-ab", 0.1), ("miscoordinated-ba", 0.1),
           (None, 0.2)]


def joint(*entries: float) -> np.ndarray:
    """A two-agent joint action [N=2, A=1]."""
    return np.asarray(entries, np.float64)[:, None]


# ------------------------------------------------------------------------------------------------ the reward
@pytest.mark.parametrize("action, reward", [
    ((0.5, 0.5), 1.0),          # the optimum: both agents at peak A
    ((-0.5, -0.5), 0.5),        # peak B, the worse mode
    ((0.0, 0.0), 0.0),          # the per-agent average of the two modes: what BC converges to
    ((0.5, -0.5), 0.0),         # miscoordination: each agent at a peak, not the same one
    ((-0.5, 0.5), 0.0),
    ((0.7, 0.5), 1.0 - 0.02 / 0.16),   # on peak A's slope: mean squared distance 0.02, rho^2 0.16
    ((0.1, 0.1), 0.0),          # peak A's rim: mean squared distance rho^2 exactly
    ((0.5, 5.0), 1.0 - 0.125 / 0.16),   # played clipped to (0.5, 1): mean squared distance 0.125 from A
])
def test_the_reward_at_known_points(action: tuple[float, float], reward: float) -> None:
    game = SCENARIOS["twopeaks"]
    assert game.reward(joint(*action)) == pytest.approx(reward, abs=1e-12)
    env = PolygameVecEnv("twopeaks", num_envs=1)
    env.reset(0)
    assert env.step(joint(*action)[None]).reward[0] == pytest.approx(reward, abs=1e-6)


def test_the_optimum_is_the_best_of_a_dense_grid_and_the_strategies_score_their_peaks() -> None:
    game = SCENARIOS["twopeaks"]
    grid = np.linspace(-1, 1, 201)
    rewards = game.reward(np.stack(np.meshgrid(grid, grid, indexing="ij"), axis=-1)[..., None])
    best = np.unravel_index(np.argmax(rewards), rewards.shape)
    assert rewards.max() == pytest.approx(1.0) and (grid[best[0]], grid[best[1]]) == pytest.approx((0.5, 0.5))
    assert game.optimum_return == 1.0 and SCENARIOS["twopeaks-h10"].optimum_return == 10.0
    scores = {name: float(game.reward(strategy_actions(game, name))) for name in STRATEGIES}
    assert scores == {"coordinated-a": 1.0, "coordinated-b": 0.5, "miscoordinated-ab": 0.0, "miscoordinated-ba": 0.0}


# ------------------------------------------------------------------------------------------ the VecEnv contract
def test_reset_and_step_shapes_and_the_end_of_an_episode() -> None:
    env = make_vec_env("polygame", "twopeaks-h10", "", 3, None, None)
    assert isinstance(env, PolygameVecEnv) and env.spec.episode_limit == 10 and not env.spec.discrete
    assert (env.spec.num_agents, env.spec.obs_sizes, env.spec.state_dim, env.spec.action_sizes) == (2, (1, 1), 1, (1, 1))
    obs, state, avail = env.reset(0)
    assert obs.shape == (3, 2, 1) and state.shape == (3, 1) and avail is None and not obs.any()
    actions = np.broadcast_to(joint(0.5, 0.5), (3, 2, 1))
    for t in range(1, 11):
        res = env.step(actions)
        assert res.obs.shape == (3, 2, 1) and res.state.shape == (3, 1) and res.reward.shape == (3,)
        np.testing.assert_allclose(res.reward, 1.0)
        assert not res.truncated.any() and res.terminal.all() == (t == 10) and res.avail is None
        np.testing.assert_allclose(res.final_state[:, 0], t / 10)   # the state after the step: t rounds done
        np.testing.assert_allclose(res.state[:, 0], 0.0 if t == 10 else t / 10)   # auto-reset after the last
        np.testing.assert_array_equal(res.final_obs[:, :, 0], np.broadcast_to(res.final_state, (3, 2)))


def test_inactive_copies_stay_and_a_shorter_limit_truncates() -> None:
    env = PolygameVecEnv("twopeaks-h10", num_envs=2, episode_limit=3)
    env.reset([5, 9])
    for _ in range(2):
        res = env.step(np.zeros((2, 2, 1)) + 0.5, active=np.array([True, False]))
    assert res.reward.tolist() == [1.0, 0.0] and res.state[:, 0].tolist() == pytest.approx([0.2, 0.0])
    res = env.step(np.zeros((2, 2, 1)) + 0.5)
    assert res.truncated.tolist() == [True, False] and not res.terminal.any()
    assert make_vec_env("polygame", "twopeaks", "", 1).spec.episode_limit == 1   # a larger limit keeps the rounds


def test_bad_names_and_misuse_fail_clearly() -> None:
    with pytest.raises(OmigaInputError, match="^scenario: unknown polygame scenario 'threepeaks' .*twopeaks"):
        make_vec_env("polygame", "threepeaks", "", 1)
    with pytest.raises(OmigaInputError, match="^agent_conf: polygame scenarios have no agent layout"):
        make_vec_env("polygame", "twopeaks", "2x1", 1)
    with pytest.raises(OmigaInputError, match="^policy: unknown polygame strategy 'nope'"):
        strategy_actions(game_of("twopeaks"), "nope")
    with pytest.raises(RuntimeError, match="before reset"):
        PolygameVecEnv("twopeaks").step(np.zeros((1, 2, 1)))
    assert scenario_of("polygame-twopeaks") == scenario_of("twopeaks") == "twopeaks" and scenario_of("Hopper-3x1") is None


# ------------------------------------------------------------------------------------------------ the recipe
def test_the_recipe_is_deterministic_and_its_mean_action_scores_nothing() -> None:
    one, two = (polygame_rollout("twopeaks-h10", MIXTURE, 300, seed=4, noise=0.1) for _ in range(2))
    assert one.checksum() == two.checksum()
    assert polygame_rollout("twopeaks-h10", MIXTURE, 300, seed=5, noise=0.1).checksum() != one.checksum()
    one.validate()
    assert one.num_transitions == 3000 and one.terminal.sum() == 300 and not one.truncated.any()
    np.testing.assert_array_equal(one.state.reshape(300, 10)[0], (np.arange(10) / 10).astype(np.float32))
    counts = one.metadata.extra["strategy_steps"]
    assert sum(counts.values()) == 3000 and abs(counts["coordinated-a"] / 3000 - 0.3) < 0.05 and "uniform" in counts
    mean = one.actions.mean(axis=0)   # [N, A]: both modes equally often, so every agent's mean is near 0 ...
    assert np.abs(mean).max() < 0.05 and SCENARIOS["twopeaks-h10"].reward(mean) == 0.0   # ... which scores 0


def test_the_recipe_refuses_bad_fractions_and_noise() -> None:
    with pytest.raises(OmigaInputError, match="^policies: need fractions > 0 that sum to 1"):
        polygame_rollout("twopeaks", [("coordinated-a", 0.5)], 10, 0, 0.1)
    with pytest.raises(OmigaInputError, match="^noise: must be >= 0"):
        polygame_rollout("twopeaks", [("coordinated-a", 1.0)], 10, 0, -1.0)
    with pytest.raises(OmigaInputError, match="^episodes: must be > 0"):
        polygame_rollout("twopeaks", [("coordinated-a", 1.0)], 0, 0, 0.1)


@pytest.mark.parametrize("name", GAME_NAMES)
def test_each_registry_entry_rebuilds_to_its_checksum(name: str) -> None:
    """The game's builds take a second (the full ones too): each is rebuilt from its recipe and must be the registry's."""
    entry = REGISTRY["datasets"][name]
    data = run_recipe(entry["task"], entry["recipe"], reg.CHECKPOINT_ROOT, entry["quality"], entry["source"],
                      load_part=lambda part: pytest.fail(f"no parts expected, got {part}"))
    assert data.checksum() == entry["checksum"] and data.num_episodes == entry["episodes"]
    H = int(data.episode_lengths[0])
    rounds = data.actions.astype(np.float64).reshape(-1, H, 2, 1).mean(axis=0)
    np.testing.assert_allclose(rounds, entry["mean_actions"]["bc"], rtol=1e-12)
    assert SCENARIOS[scenario_of(entry["task"])].reward(rounds).sum() == 0.0   # what BC converges to scores nothing


# -------------------------------------------------------------------------------- registry, card and the suite
def test_the_registry_knows_the_optimum_and_the_strategies_noise_free_returns() -> None:
    script = load_script(REPO / "scripts" / "behaviour" / "policy_returns.py", "policy_returns")
    for name in GAME_NAMES:
        entry, task = REGISTRY["datasets"][name], REGISTRY["datasets"][name]["task"]
        game = game_of(scenario_of(task))
        assert reg.normalised_score(task, game.optimum_return) == pytest.approx(100.0)
        assert reg.normalised_score(scenario_of(task), game.optimum_return) == pytest.approx(100.0)   # as a run names it
        assert reg.best_behaviour_policy(entry)["mean"] == pytest.approx(game.optimum_return)
        for item in entry[reg.BEHAVIOUR_POLICIES]:
            assert item["mean"] == pytest.approx(game.horizon * float(game.reward(strategy_actions(game, item["policy"]))))
    measured = script.policy_return("polygame-twopeaks-h10", "coordinated-b", 32, 0)
    assert (measured["mean"], measured["std"], measured["episodes"]) == (pytest.approx(5.0), pytest.approx(0.0), 32)


def test_bc_scores_at_least_a_fifth_below_the_best_behaviour_policy_and_the_card_shows_it() -> None:
    """Issue 55 item 3's acceptance, on the committed measurement: every game dataset in the diagnostic suite has
    BC's 3 seeds at most 80% of the best behaviour strategy's noise-free return, and its card shows BC's and OMIGA's
    numbers next to the optimum (the card is generated from the entry: test_registry_consistency)."""
    measured = [n for n in GAME_NAMES if "benchmark" in REGISTRY["datasets"][n]]
    assert {"polygame-twopeaks-mixed", "polygame-twopeaks-h10-mixed"} <= set(measured)
    for name in measured:
        entry = REGISTRY["datasets"][name]
        cells = {cell["label"]: cell for cell in entry["benchmark"]["cells"]}
        assert len(cells["bc"]["returns"]) == 3 and "omiga" in cells
        assert cells["bc"]["mean"] <= 0.8 * reg.best_behaviour_policy(entry)["mean"]
        card = (REPO / entry["card"]).read_text()
        for label in ("known optimum", "bc", "omiga"):
            assert f"| {label} |" in card


def test_the_diagnostic_suite_trains_bc_filtered_bc_and_omiga_for_seconds() -> None:
    from omiga.bench.suites import named_suites

    cells = named_suites()["diagnostic"].cells("reduced")
    assert {c.dataset for c in cells} == {"polygame-twopeaks-mixed", "polygame-twopeaks-h10-mixed"}
    assert {c.label for c in cells} == {"bc", "bc-top10", "omiga", "omiga alpha=auto", "omiga alpha=0.1"}
    assert all(c.protocol.seeds == (0, 1, 2) and c.protocol.steps <= 10_000 for c in cells)


def test_the_dataset_trains_with_evaluation_in_the_game_and_evaluates_again(run_cli, tmp_path: Path,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMIGA_DATA_DIR", str(tmp_path / "data"))
    results, evaluated = train_and_evaluate(run_cli, "polygame-twopeaks-h10-mixed-lite", tmp_path / "run")
    assert results["run"]["dataset_metadata"]["env"] == "polygame"
    final = results["final"]
    assert 0.0 <= final["return_mean"][0] <= 10.0 and "normalised_score" in final
    assert json.loads((tmp_path / "run" / "results.json").read_text())["final"] == final
    assert 0.0 <= evaluated["return_mean"][0] <= 10.0


def test_datasets_list_shows_the_games_returns_to_three_decimals(run_cli) -> None:
    """The game's returns lie between 0 and 10: shown as MaMuJoCo's (no decimals) they would all read 0 or 1."""
    code, out, _ = run_cli("datasets", "list", "--task", "polygame-twopeaks")
    entry = REGISTRY["datasets"]["polygame-twopeaks-mixed"]
    assert code == 0 and f"{entry['returns']['mean']:.3f} ± {entry['returns']['std']:.3f}" in out
    assert "1.000 ± 0.000 (best of 4)" in out

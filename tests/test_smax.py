"""The SMAX adapter against JaxMARL's own environment, the stand-in maps, the real-SMAC adapter, win rates."""

from __future__ import annotations

import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from omiga.algos import LearnerSpec, make_learner
from omiga.envs import make_vec_env
from omiga.envs.smax import MAPS, SmaxVecEnv, make_smax, smac_reward, smax_spec
from omiga.errors import OmigaInputError
from omiga.train.evaluate import Evaluator
from omiga.train.loop import init_states, seed_keys


def random_available(rng: np.random.Generator, avail: np.ndarray) -> np.ndarray:
    """One uniformly random available action per copy and agent: avail [E, N, K] -> [E, N]."""
    scores = rng.random(avail.shape) * avail
    return scores.argmax(axis=-1)


def test_adapter_reproduces_jaxmarl_step_by_step():
    """Same seeds and actions -> JaxMARL's observations, world state, masks and episode ends, and SMAC's reward
    computed from JaxMARL's unit health, through several auto-resets (a short episode limit forces truncations;
    battles end by wipe-outs too)."""
    limit, seeds = 12, [3, 4]
    ours = SmaxVecEnv("5m_vs_6m", num_envs=2, episode_limit=limit)
    ref = make_smax("5m_vs_6m", episode_limit=limit)
    agents = ref.agents
    step_fn, reset_fn, avail_fn = jax.jit(ref.step), jax.jit(ref.reset), jax.jit(ref.get_avail_actions)
    step_env_fn = jax.jit(ref.step_env)   # JaxMARL's step before its auto-reset: the health after the step
    keys, ref_states = [], []
    for seed in seeds:  # the key flow SmaxVecEnv documents: PRNGKey(seed) -> (key, reset key) -> (key, step key) ...
        key, reset_key = jax.random.split(jax.random.PRNGKey(seed))
        ref_obs, state = reset_fn(reset_key)
        keys.append(key)
        ref_states.append((ref_obs, state))
    obs, state, avail = ours.reset(seeds)
    rng = np.random.default_rng(0)
    ends = {"terminal": 0, "truncated": 0}
    allies = ref.num_allies
    enemy_full = np.asarray(ref.unit_type_health)[np.asarray(ref_states[0][1].state.unit_types)][allies:]
    max_reward = 10 * len(enemy_full) + 200 + enemy_full.sum()   # SMAC's max_reward (SMAX has no shields)
    paid = 0.0
    for t in range(40):
        for e in range(2):
            ref_obs, ref_state = ref_states[e]
            np.testing.assert_allclose(obs[e], np.stack([np.asarray(ref_obs[a]) for a in agents]), atol=1e-6)
            np.testing.assert_allclose(state[e], np.asarray(ref_obs["world_state"]), atol=1e-6)
            ref_avail = avail_fn(ref_state)
            np.testing.assert_array_equal(avail[e], np.stack([np.asarray(ref_avail[a]) for a in agents]).astype(bool))
        actions = random_available(rng, avail)
        result = ours.step(actions)
        for e in range(2):
            keys[e], step_key = jax.random.split(keys[e])
            action_dict = {a: actions[e, i] for i, a in enumerate(agents)}
            health = np.asarray(step_env_fn(jax.random.split(step_key)[0], ref_states[e][1], action_dict)[1].state.unit_health)
            before = np.asarray(ref_states[e][1].state.unit_health)[allies:]
            after = health[allies:]
            ref_obs, ref_state, _, dones, _ = step_fn(step_key, ref_states[e][1], action_dict)
            ref_states[e] = (ref_obs, ref_state)
            assert bool(result.terminal[e] | result.truncated[e]) == bool(dones["__all__"])
            assert not (result.terminal[e] and result.truncated[e])
            won = bool((health[:allies] > 0).any() and not (after > 0).any())
            assert bool(result.info["won"][e]) == won
            kills = np.sum((before > 0) & (after <= 0))
            smac = (np.sum(before - after) + 10 * kills + 200 * won) * 20 / max_reward
            assert result.reward[e] == pytest.approx(smac, abs=1e-4)
            paid += smac
            ends["terminal"] += int(result.terminal[e])
            ends["truncated"] += int(result.truncated[e])
        obs, state, avail = result.obs, result.state, result.avail
    assert ends["truncated"] > 0, "the short limit must have truncated some episodes"
    assert paid > 0, "some damage must have been dealt"


@pytest.mark.parametrize("name, max_reward", [("6h_vs_8z", 10 * 8 + 200 + 8 * 150.0), ("5m_vs_6m", 10 * 6 + 200 + 6 * 45.0)])
def test_smac_reward_of_a_won_battle_is_20_with_smacs_win_share(name, max_reward):
    """Killing every enemy over several steps, then winning, pays 20 in all; the win's own share is SMAC's
    200 x 20 / max_reward (2.7 on 6h_vs_8z: SMAX's own reward would give it 10 of 20)."""
    task = SmaxVecEnv(name).task
    assert task.max_reward == pytest.approx(max_reward)
    full = np.asarray(task.map.enemy_max_health, np.float32)
    health = [full, full * 0.5, full * 0.2, np.zeros_like(full)]
    steps = [float(smac_reward(jnp.asarray(a), jnp.asarray(b), jnp.asarray(i == 2), task.max_reward))
             for i, (a, b) in enumerate(zip(health, health[1:]))]
    assert sum(steps) == pytest.approx(20.0, abs=1e-4)
    no_win = float(smac_reward(jnp.asarray(health[2]), jnp.asarray(health[3]), jnp.asarray(False), task.max_reward))
    assert steps[-1] - no_win == pytest.approx(200 * 20 / max_reward, abs=1e-5)


def test_final_rows_inactive_copies_and_limits():
    env = SmaxVecEnv("6h_vs_8z", num_envs=3, episode_limit=5)
    assert env.spec.episode_limit == 5 and env.spec.discrete and env.spec.num_agents == 6
    obs, state, avail = env.reset(0)
    types = lambda tree: jax.tree.map(lambda x: (x.shape, x.dtype, x.weak_type), tree)
    fresh = types(env._env_state)
    rng = np.random.default_rng(1)
    active = np.array([True, False, True])
    age = np.zeros(3, int)   # steps since each copy's episode began
    truncations = 0
    for t in range(12):
        before = (obs.copy(), state.copy())
        result = env.step(random_available(rng, avail), active)
        np.testing.assert_array_equal(result.obs[1], before[0][1])   # the inactive copy does not move
        np.testing.assert_array_equal(result.state[1], before[1][1])
        assert result.reward[1] == 0 and not result.terminal[1] and not result.truncated[1]
        age += active
        ended = result.terminal | result.truncated
        np.testing.assert_array_equal(result.truncated, active & (age == 5) & ~result.terminal)
        np.testing.assert_array_equal(result.final_obs[~ended], result.obs[~ended])
        for e in np.flatnonzero(ended):   # the final row is the old episode's, the current one the new episode's
            assert not np.array_equal(result.final_state[e], result.state[e])
        truncations += int(result.truncated.sum())
        age[ended] = 0
        obs, state, avail = result.obs, result.state, result.avail
    assert truncations >= 2
    # a fresh state is typed as every later one (JaxMARL's initial state is not), so the jitted step traces once
    assert types(env._env_state) == fresh
    assert make_vec_env("smax", "6h_vs_8z", "", 1, None, None).spec.episode_limit == MAPS["6h_vs_8z"].episode_limit


@pytest.mark.parametrize("name", sorted(MAPS))
def test_every_map_builds_with_smac_limits(name):
    spec = smax_spec(name)
    smax_map = MAPS[name]
    assert spec.env == "smax" and spec.scenario == name and spec.discrete
    assert spec.num_agents == sum(count for _, count in smax_map.allies)
    enemies = sum(count for _, count in smax_map.enemies)
    assert spec.action_sizes == (5 + enemies,) * spec.num_agents   # 4 moves + stop + one attack per enemy
    assert spec.episode_limit == smax_map.episode_limit
    assert smax_map.standin == (smax_map.smac_map != name)


def test_bad_map_and_limit_are_one_line_errors():
    with pytest.raises(OmigaInputError, match="unknown SMAX map 'corridor'.*corridor-standin"):
        smax_spec("corridor")
    with pytest.raises(OmigaInputError, match="episode_limit.*>= 1"):
        smax_spec("5m_vs_6m", episode_limit=0)


def test_real_smac_missing_is_one_clear_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "smac", None)  # as on a machine without the original smac package
    with pytest.raises(OmigaInputError) as error:
        make_vec_env("smac", "5m_vs_6m", "", 1, None, None)
    message = str(error.value)
    assert "StarCraft II" in message and "oxwhirl/smac" in message and "\n" not in message


class _FakeStarCraft2Env:
    """The subset of smac.env.StarCraft2Env the adapter calls: 2 agents, 3 actions, wins at step 3 of seed 1.
    At its limit (step 4) it ends the episode as SMAC does: ``terminated`` either way, ``info["episode_limit"]``
    only when launched with ``continuing_episode=True``."""

    launched: list[int] = []

    def __init__(self, map_name: str, seed: int, continuing_episode: bool = False):
        self.map_name, self.seed, self.t, self.continuing_episode = map_name, seed, 0, continuing_episode
        _FakeStarCraft2Env.launched.append(seed)

    def get_env_info(self):
        return {"n_agents": 2, "n_actions": 3, "obs_shape": 4, "state_shape": 5, "episode_limit": 4}

    def reset(self):
        self.t = 0

    def get_obs(self):
        return [np.full(4, 10 * self.seed + self.t + i, np.float32) for i in range(2)]

    def get_state(self):
        return np.full(5, 10 * self.seed + self.t, np.float32)

    def get_avail_actions(self):
        return [[1, 1, int(self.t % 2 == 0)] for _ in range(2)]

    def step(self, actions):
        assert len(actions) == 2 and all(isinstance(a, int) for a in actions)
        self.t += 1
        if self.seed == 1 and self.t == 3:
            return 20.0, True, {"battle_won": True}
        if self.t == 4:
            return 1.0, True, {"battle_won": False, **({"episode_limit": True} if self.continuing_episode else {})}
        return 1.0, False, {}

    def close(self):
        pass


def test_real_smac_adapter_on_a_stand_in_game(monkeypatch):
    smac = types.ModuleType("smac")
    smac_env = types.ModuleType("smac.env")
    smac_env.StarCraft2Env = _FakeStarCraft2Env
    monkeypatch.setitem(sys.modules, "smac", smac)
    monkeypatch.setitem(sys.modules, "smac.env", smac_env)
    env = make_vec_env("smac", "5m_vs_6m", "", 2, None, None)
    assert env.spec.num_agents == 2 and env.spec.action_sizes == (3, 3) and env.spec.state_dim == 5
    obs, state, avail = env.reset([0, 1])
    assert state[:, 0].tolist() == [0, 10] and avail.dtype == bool
    launched = len(_FakeStarCraft2Env.launched)
    env.reset([0, 1])
    assert len(_FakeStarCraft2Env.launched) == launched  # same seeds: the games are reused
    for t in range(1, 5):
        result = env.step(np.zeros((2, 2), np.int64))
        if t == 3:  # copy 1 wins: terminal, won, final row of the old episode, then a reset
            assert result.terminal.tolist() == [False, True] and result.info["won"].tolist() == [False, True]
            assert result.final_state[1, 0] == 13 and result.state[1, 0] == 10
        if t == 4:  # copy 0 reaches SMAC's episode limit: truncated, not terminal
            assert result.truncated.tolist() == [True, False] and result.terminal.tolist() == [False, False]
            assert result.final_state[0, 0] == 4 and result.state[0, 0] == 0
    env.close()
    # what the adapter relies on: SMAC launched without continuing_episode ends at its limit with no flag
    plain = _FakeStarCraft2Env("5m_vs_6m", 0)
    assert [plain.step([0, 0])[1:] for _ in range(4)][-1] == (True, {"battle_won": False})


def test_evaluator_reports_win_rate_and_masked_greedy_actions():
    spec = smax_spec("5m_vs_6m")
    learner = make_learner("omiga", LearnerSpec(spec.num_agents, spec.obs_dim, spec.state_dim, spec.action_sizes, True))
    states = init_states(learner, seed_keys((0, 1))[0])
    chosen_unavailable = []

    class Checked(SmaxVecEnv):
        def step(self, actions, active=None):
            picked = np.take_along_axis(self._last_avail, np.asarray(actions)[..., None], axis=-1)[..., 0]
            chosen_unavailable.append(int((~picked[active]).sum()))
            result = super().step(actions, active)
            self._last_avail = result.avail
            return result

        def reset(self, seed):
            out = super().reset(seed)
            self._last_avail = out[2]
            return out

    evaluator = Evaluator(lambda n: Checked("5m_vs_6m", n), "local", num_episodes=3)
    result = evaluator.evaluate(learner, jax.vmap(learner.policy_params)(states))
    assert result.returns.shape == (2, 3) and result.wins.shape == (2, 3)
    summary = result.summary()
    assert len(summary["win_rate"]) == 2 and all(0.0 <= w <= 1.0 for w in summary["win_rate"])
    assert sum(chosen_unavailable) == 0 and len(chosen_unavailable) > 0
    assert (result.lengths <= MAPS["5m_vs_6m"].episode_limit).all()

"""Every registered algorithm learns within a CI-sized budget, against a bar stated here.

Two one-step cooperative tasks (each transition is a whole episode, gamma = 0, so a method's greedy joint
action can be scored exactly), and one two-step task where only the bootstrap can tell the right first action:

* a **discrete matrix game** with a poor behaviour mixture (:data:`helpers.GAME_BEHAVIOUR` mostly plays
  (0, 0), payoff 3; the best available joint action (2, 3) pays 10);
* a **continuous game**, r = 10 (-(a1 + a2 - 0.8)^2 - (a1 - a2)^2), optimum (0.4, 0.4), with behaviour
  actions N(-0.3, 0.35) per agent, whose mean action earns -19.6;
* a **two-step game** (:func:`two_step_game_dataset`, gamma = 0.9): at the first step each agent either takes 1
  now (action 0) or invests (action 1, reward 0); at the second step every agent that invested adds 5, whatever
  is played. Investing is worth 0.9 x 5 = 4.5 against taking's 1, but only through the discounted second step:
  by the first step's reward alone (gamma = 0) taking is optimal. The behaviour invests 40% of the time.

Bars, and why:

* ``bc`` imitates: on the game its greedy joint action is the behaviour's most frequent one, (0, 0); on
  the continuous game its deterministic action is within 0.1 of the behaviour's mean action. That is what
  cloning a unimodal behaviour must give; nothing more can be asked of it.
* filtered BC (``bc-top10`` ...) imitates the episodes it keeps, the top fraction by return: their most
  frequent action per agent, or their mean action.
* every other (value-based) method must beat BC: on the game its greedy joint action pays more than
  (0, 0)'s 3; on the continuous game its action earns at least a quarter of the way from the behaviour
  mean's -19.6 to the optimum's 0 (>= -14.7). The data cover the better actions (the behaviour plays
  (2, 3) 2% of the time; actions up to 0.4 lie within two behaviour standard deviations), so an offline
  method that uses rewards at all must move towards them, while conservatism may keep it short of the
  optimum: a quarter of the gap separates "learned from the rewards" from "imitated" with a wide margin
  over seed noise, without asking conservative methods for the unconstrained optimum. On the two-step game
  every value-based method must invest with both agents, which needs the bootstrap (every one of them takes
  instead when trained with gamma = 0 on the same data); BC takes, the behaviour's more frequent first action.
* ``omiga``, the library's method, must recover the optimum from the poor data with each of 2 seeds: (2, 3)
  on the game (each agent's optimal action is also its best on average under the behaviour, so a monotone
  value decomposition can represent it; the behaviour never plays agent 0's unavailable action 1, which
  would pay more), and an action within 0.12 of (0.4, 0.4) on the continuous game.

Sizes: hidden (32, 32), mixer 16 (BCQ-MA's VAE 32 x 2; OMAR's samples in ``SETTINGS``), 3000 updates of 128
on the game, 4000 of 128 on the continuous game, 800 of 128 on the two-step game, one seed (OMIGA two). A method may
need a temperature or trade-off scaled to these rewards (listed in ``SETTINGS`` with the reason).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (CONTINUOUS_BEHAVIOUR_MEAN, GAME_BEHAVIOUR, GAME_PAYOFF, continuous_game_dataset,
                     continuous_game_reward, matrix_game_dataset)

from omiga.algos import ALGORITHMS, algorithm_entry, make_learner
from omiga.data.format import DatasetMetadata, MultiAgentDataset
from omiga.train.fit import TrainConfig, fit
from omiga.train.sampler import learner_spec, training_episodes

BASE = {"hidden": (32, 32), "mixer_hidden": 16, "vae_hidden": (32, 32)}
IMITATION = {"bc"}
FILTERED = {name for name in ALGORITHMS if name.startswith("bc-top")}
"""Filtered BC imitates the episodes it keeps (:func:`training_episodes`): each agent's most frequent action there
(discrete), or their mean action (continuous)."""
OPTIMAL = {"omiga"}
# Per-algorithm settings for these small-reward one-step tasks (the algorithms' defaults otherwise):
SETTINGS: dict[str, dict] = {
    # OMIGA's alpha divides advantages of a few reward units: the paper's 10 makes every weight ~1 (imitation).
    "omiga": {"alpha": 0.25}, "omiga-w/o-w": {"alpha": 0.25}, "omiga-local-w": {"alpha": 0.25},
    # At CQL's fixed point Q(a) = r(a) + alpha/2 (1 - pi(a)/mu(a)): with alpha = 1 the penalty outweighs the rare
    # optimum's margin at these reward scales (agent 0's best action is 10% of the data); 0.5 keeps it conservative.
    # OMAR's Monte-Carlo sample counts cut like the networks (its defaults 10 CQL samples, a search of 20 with 5
    # elites): its update evaluates Q on every sample, so these sizes halve its cost here; it ended at the same
    # action with either (reward -3.2 at 4000 updates).
    "omar": {"cql_alpha": 0.5, "cql_samples": 5, "search_samples": 10, "search_elites": 3},
    # BCQ's candidate threshold 0.3 keeps only actions played at least 30% as often as the behaviour's mode: on
    # this game that is (0, 0) alone (agent 0's best action is at 0.2 / 0.7), so BCQ would be BC by
    # construction; 0.1 admits the rare optimum. Continuous: the VAE fits this narrow 1-D behaviour almost
    # exactly, so candidates sit at its mean and BCQ moves at most phi; 0.25 lets it move a quarter of the range.
    "bcq-ma": {"threshold": 0.1, "phi": 0.25},
    # As OMIGA's alpha: the paper's temperature 10 makes the advantage weights ~uniform at these reward scales.
    "icq": {"beta_actor": 0.25},
    # CQL's 40k steps of BC warm start would cover the whole budget here (an imitating actor); a quarter of it.
    "cql-ma": {"bc_warm_start_steps": 1000},
}
# OMIGA again with alpha 'auto' (the same bars): alpha_0 is in units of the data's reward std, which on these one-step
# games is the spread of the rewards between actions itself, so the optimum asks for a small one (0.02: the
# continuous game's fixed 0.25 in those units; on the other two games a sharper temperature than their fixed 0.25).
AUTO = {"alpha": "auto", "alpha_auto_base": 0.02}
VARIANTS = [(name, {}) for name in ALGORITHMS] + [("omiga", AUTO)]
VARIANT_IDS = list(ALGORITHMS) + ["omiga-alpha=auto"]
CONTINUOUS_BAR = 0.75 * continuous_game_reward(np.float64(CONTINUOUS_BEHAVIOUR_MEAN), np.float64(CONTINUOUS_BEHAVIOUR_MEAN))


def _overrides(name: str, gamma: float, options: dict) -> dict:
    fields = {f.name for f in dataclasses.fields(algorithm_entry(name).config)}
    return {k: v for k, v in {**BASE, **SETTINGS.get(name, {}), **options, "gamma": gamma}.items() if k in fields}


def _train(name: str, dataset, steps: int, batch_size: int, tmp_path, gamma: float = 0.0, options: dict | None = None):
    """The learner and each seed's policy params: seeds 0 and 1 for an ``OPTIMAL`` method (both must reach the
    optimum), seed 0 otherwise."""
    seeds = (0, 1) if name in OPTIMAL else (0,)
    learner = make_learner(name, learner_spec(dataset, "local"), **_overrides(name, gamma, options or {}))
    config = TrainConfig(steps=steps, batch_size=batch_size, seeds=seeds, obs_mode="local", eval_every=0,
                         log_every=steps // 4, checkpoint_every=steps, out_dir=str(tmp_path / "run"),
                         tensorboard=False, progress=False)
    params = jax.vmap(learner.policy_params)(fit(learner, dataset, config).state)
    return learner, [jax.tree_util.tree_map(lambda x: x[i], params) for i in range(len(seeds))]


@pytest.mark.parametrize("name, options", VARIANTS, ids=VARIANT_IDS)
def test_discrete_game(name: str, options: dict, tmp_path):
    dataset = matrix_game_dataset()
    learner, per_seed = _train(name, dataset, 3000, 128, tmp_path, options=options)
    imitation = [int(np.argmax(p)) for p in GAME_BEHAVIOUR]
    for params in per_seed:
        greedy = np.asarray(learner.act(params, jnp.ones((1, 2, 2)), jnp.asarray(dataset.avail[:1]),
                                        jax.random.PRNGKey(0), True))[0]
        payoff = GAME_PAYOFF[greedy[0], greedy[1]]
        if name in IMITATION:
            assert greedy.tolist() == imitation, f"{name} should imitate the behaviour's {imitation}, played {greedy}"
        elif name in FILTERED:
            kept = training_episodes(dataset, learner.config).actions
            modes = [int(np.bincount(kept[:, i]).argmax()) for i in range(kept.shape[1])]
            assert greedy.tolist() == modes, f"{name} should imitate its kept episodes' {modes}, played {greedy}"
        elif name in OPTIMAL:
            assert greedy.tolist() == [2, 3], f"{name} played {greedy.tolist()}, not the optimum (2, 3)"
        else:
            assert payoff > GAME_PAYOFF[imitation[0], imitation[1]], f"{name} played {greedy.tolist()} (payoff {payoff})"


@pytest.mark.parametrize("name, options", VARIANTS, ids=VARIANT_IDS)
def test_continuous_game(name: str, options: dict, tmp_path):
    dataset = continuous_game_dataset()
    learner, per_seed = _train(name, dataset, 4000, 128, tmp_path, options=options)
    for params in per_seed:
        joint = np.asarray(learner.act(params, jnp.ones((1, 2, 2)), None, jax.random.PRNGKey(0), True))[0, :, 0]
        reward = float(continuous_game_reward(joint[0], joint[1]))
        if name in IMITATION:
            np.testing.assert_allclose(joint, CONTINUOUS_BEHAVIOUR_MEAN, atol=0.1)
        elif name in FILTERED:
            np.testing.assert_allclose(joint, training_episodes(dataset, learner.config).actions[:, :, 0].mean(0),
                                       atol=0.1)
        elif name in OPTIMAL:
            np.testing.assert_allclose(joint, [0.4, 0.4], atol=0.12)
        else:
            assert reward >= CONTINUOUS_BAR, f"{name} acted {joint.tolist()} (reward {reward:.1f}, bar {CONTINUOUS_BAR:.1f})"


TAKE, INVEST = 0, 1
TWO_STEP_BONUS, TWO_STEP_INVEST, TWO_STEP_GAMMA = 5.0, 0.4, 0.9


def two_step_game_dataset(episodes: int = 2000, seed: int = 0) -> MultiAgentDataset:
    """The two-step game, 2 agents with 2 actions each. Step 1: each agent takes (reward 1 each) or invests (0),
    investing with probability ``TWO_STEP_INVEST``. Step 2 (terminal): ``TWO_STEP_BONUS`` per agent that invested,
    whatever is played (uniform actions). Observations [first step, second step, this agent invested]; the state
    [first step, second step, agent 0 invested, agent 1 invested]."""
    rng = np.random.default_rng(seed)
    n = 2
    first = (rng.random((episodes, n)) < TWO_STEP_INVEST).astype(np.int32)   # 1: invested
    obs, state = np.zeros((episodes, 2, n, 3), np.float32), np.zeros((episodes, 2, 4), np.float32)
    obs[:, 0, :, 0] = state[:, 0, 0] = 1
    obs[:, 1, :, 1] = state[:, 1, 1] = 1
    obs[:, 1, :, 2], state[:, 1, 2:] = first, first
    actions = np.stack([first, rng.integers(0, 2, size=(episodes, n))], axis=1).astype(np.int32)
    reward = np.stack([(first == TAKE).sum(-1), TWO_STEP_BONUS * first.sum(-1)], axis=1).astype(np.float32)
    rows = 2 * episodes
    return MultiAgentDataset(
        state=state.reshape(rows, 4), obs=obs.reshape(rows, n, 3), actions=actions.reshape(rows, n),
        reward=reward.reshape(rows), terminal=np.tile([False, True], episodes), truncated=np.zeros(rows, bool),
        episode_lengths=np.full(episodes, 2, np.int64), final_state=np.zeros((episodes, 4), np.float32),
        final_obs=np.zeros((episodes, n, 3), np.float32), obs_sizes=np.full(n, 3), action_sizes=np.full(n, 2),
        metadata=DatasetMetadata(env="game", scenario="two-step", obs_mode="local", episode_limit=2),
        avail=np.ones((rows, n, 2), bool), final_avail=np.ones((episodes, n, 2), bool))


@pytest.mark.parametrize("name, options", VARIANTS, ids=VARIANT_IDS)
def test_two_step_game_needs_the_bootstrap(name: str, options: dict, tmp_path):
    dataset = two_step_game_dataset()
    learner, per_seed = _train(name, dataset, 800, 128, tmp_path, gamma=TWO_STEP_GAMMA, options=options)
    first_step = jnp.asarray(dataset.obs[:1])
    for params in per_seed:
        joint = np.asarray(learner.act(params, first_step, jnp.asarray(dataset.avail[:1]), jax.random.PRNGKey(0),
                                       True))[0].tolist()
        if name in IMITATION:
            assert joint == [TAKE, TAKE], f"{name} should imitate the behaviour's more frequent first action, played {joint}"
        elif name in FILTERED:   # its kept episodes are those where the agents invested most
            kept = training_episodes(dataset, learner.config)
            first = kept.actions[kept.episode_starts]
            assert joint == [int(np.bincount(first[:, i]).argmax()) for i in range(2)], f"{name} played {joint}"
        else:
            assert joint == [INVEST, INVEST], f"{name} played {joint} at the first step: the bootstrap should make investing best"

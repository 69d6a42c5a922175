"""One test every registered algorithm passes (like d3rlpy's shared algorithm tester).

For every name in :data:`omiga.algos.ALGORITHMS`, continuous and discrete, on synthetic data of 1, 3 and
6 agents (agents with different observation and action sizes; discrete data with masks that forbid some
actions; each kind on 3 agents and on one of 1 or 6, so that both sizes are covered): finite metrics after a
few hundred updates, the logged return estimates inside the bounds the rewards allow, actions inside [-1, 1]
(padded dimensions zero) or among the available ones, checkpoint save / load giving identical actions, the
same seed giving identical numbers, a seed's numbers independent of the seeds vmapped beside it, and a
bit-exact resume. A new algorithm is covered by registering it; nothing here names one, except the options run
through the contract once more (``VARIANTS``) because they change a learner's state.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import make_synthetic_dataset

from omiga.algos import ALGORITHMS, algorithm_entry, make_learner
from omiga.train.fit import TrainConfig, fit
from omiga.train.health import value_bounds, value_checks
from omiga.train.loop import init_states, seed_keys
from omiga.train.run import load_policy
from omiga.train.sampler import learner_spec, sample_batch, to_device

# Small networks keep the suite fast; each algorithm keeps every other setting at its default.
SMALL = {"hidden": (16, 16), "mixer_hidden": 8, "vae_hidden": (16, 16)}
# Beside the 3-agent contract: 6 continuous agents (HalfCheetah 6x1's shape) and 1 discrete agent. Every
# distinct shape is one more XLA compile per algorithm, the suite's main cost.
SHAPES = [(6, False), (1, True)]
STEPS, CHUNK = 200, 50
# Options whose learner state or update differ from the registered default's, run through the contract once more:
# OMIGA's alpha 'auto' keeps its running reward variance in the state (resume, seeds vmapped beside each other).
VARIANTS = [(name, {}) for name in ALGORITHMS] + [("omiga", {"alpha": "auto"})]
VARIANT_IDS = [name + "".join(f"-{k}={v}" for k, v in options.items()) for name, options in VARIANTS]


def _small(name: str) -> dict:
    fields = {f.name for f in dataclasses.fields(algorithm_entry(name).config)}
    return {k: v for k, v in SMALL.items() if k in fields}


def _config(tmp_path, run: str, steps: int, seeds: tuple[int, ...] = (0, 3)) -> TrainConfig:
    return TrainConfig(steps=steps, batch_size=32, seeds=seeds, obs_mode="global", eval_every=0, log_every=CHUNK,
                       checkpoint_every=CHUNK * 2, out_dir=str(tmp_path / run), tensorboard=False, progress=False)


def _leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _seed_slice(tree, index: int):
    return jax.tree_util.tree_map(lambda x: x[index], tree)


def _check_metrics_finite(name: str, out_dir) -> None:
    rows = list(csv.DictReader((out_dir / "metrics.csv").open()))
    assert rows, "no metrics logged"
    for row in rows:
        for key, value in row.items():
            assert math.isfinite(float(value)), f"{name}: metric {key} = {value} at step {row['step']}"


def _check_return_estimates(name: str, learner, dataset, out_dir, seeds: list[int]) -> None:
    """Every learner with a discount (a TD critic) names the metrics that estimate the team's return, it logs
    them, and a short run on the synthetic data stays inside the bounds its rewards allow."""
    assert bool(learner.return_estimates) == hasattr(learner.config, "gamma"), name
    header = next(csv.reader((out_dir / "metrics.csv").open()))
    assert set(learner.return_estimates) <= set(header), f"{name} does not log {learner.return_estimates}"
    reward_range = json.loads((out_dir / "results.json").read_text())["run"]["reward_range"]
    assert reward_range == [float(dataset.reward.min()), float(dataset.reward.max())]
    if learner.return_estimates:
        bounds = value_bounds(reward_range, learner.config.gamma)
        checks = value_checks(out_dir / "metrics.csv", seeds, learner.return_estimates, bounds)
        assert [c["diverged_at"] for c in checks.values()] == [None] * len(seeds), f"{name}: {checks}"


@functools.partial(jax.jit, static_argnums=(0, 5))
def _act_all_seeds(learner, params, obs, avail, keys, deterministic: bool):
    """``learner.act`` for every seed's policy ([S, ...] params and keys), compiled once: eager, it costs the
    suite more than the training it checks."""
    return jax.vmap(lambda p, k: learner.act(p, obs, avail, k, deterministic))(params, keys)


def _check_actions(name: str, learner, params, dataset, seeds: int) -> None:
    """Deterministic and sampled actions are inside [-1, 1] with padded dims zero, or available."""
    batch = sample_batch(to_device(dataset, "global"), jax.random.PRNGKey(7), 64)
    spec = learner.spec
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(seeds))
    for deterministic in (True, False):
        for actions in np.asarray(_act_all_seeds(learner, params, batch.obs, batch.avail, keys, deterministic)):
            if spec.discrete:
                assert actions.shape == (64, spec.num_agents)
                chosen = np.take_along_axis(np.asarray(batch.avail), actions[..., None], axis=-1)[..., 0]
                assert chosen.all(), f"{name} chose an unavailable action"
            else:
                assert actions.shape == (64, spec.num_agents, spec.action_dim)
                assert np.all(np.abs(actions) <= 1.0)
                assert np.all(actions[:, spec.action_mask() == 0] == 0.0), "padded action dims must be zero"


def _dataset(num_agents: int, discrete: bool):
    return make_synthetic_dataset(num_agents=num_agents, discrete=discrete, episodes=8, seed=num_agents)


@pytest.mark.parametrize("discrete", [False, True], ids=["continuous", "discrete"])
@pytest.mark.parametrize("name, options", VARIANTS, ids=VARIANT_IDS)
def test_algorithm_contract(name: str, options: dict, discrete: bool, tmp_path):
    """3 agents of different observation and action sizes: the whole contract."""
    dataset = _dataset(3, discrete)
    learner = make_learner(name, learner_spec(dataset, "global"), **_small(name), **options)

    straight = fit(learner, dataset, _config(tmp_path, "straight", STEPS))
    _check_metrics_finite(name, straight.out_dir)
    _check_return_estimates(name, learner, dataset, straight.out_dir, [0, 3])

    # Same seed, same numbers: an interrupted run resumed from its checkpoint ends bit-identical.
    half = fit(learner, dataset, _config(tmp_path, "split", CHUNK))
    resumed = fit(learner, dataset, _config(tmp_path, "split", STEPS), resume=True)
    assert resumed.step == STEPS
    for a, b in zip(_leaves(straight.state), _leaves(resumed.state), strict=True):
        np.testing.assert_array_equal(a, b)

    # A seed's numbers do not depend on the seeds trained beside it: seed 3 next to seed 0 (second in the
    # batch) equals seed 3 next to seed 5 (first), as it would alone. A seed that got another seed's data,
    # keys or gradients would differ by about as much as training moved it; the tolerance, 1% of that per
    # leaf, allows for kernels whose order of summation depends on the position in the batch. Compared
    # early, before chaotic training amplifies rounding. Two seeds each: the training step compiled for
    # the runs above serves.
    partnered = fit(learner, dataset, _config(tmp_path, "partnered", CHUNK, seeds=(3, 5)))
    start = init_states(learner, seed_keys((3, 5))[0])
    for a, b, initial in zip(_leaves(_seed_slice(half.state, 1)), _leaves(_seed_slice(partnered.state, 0)),
                             _leaves(_seed_slice(start, 0)), strict=True):
        moved = float(np.max(np.abs(b.astype(np.float64) - initial), initial=0.0))
        assert float(np.max(np.abs(a.astype(np.float64) - b), initial=0.0)) <= 1e-2 * moved + 1e-7

    params = jax.vmap(learner.policy_params)(straight.state)
    _check_actions(name, learner, params, dataset, seeds=2)

    # The checkpoint alone rebuilds the learner and its policies: identical deterministic actions.
    loaded, loaded_params, run = load_policy(straight.out_dir)
    assert run["algo"] == name and run["step"] == STEPS
    batch = sample_batch(to_device(dataset, "global"), jax.random.PRNGKey(8), 64)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.zeros(2, jnp.int32))
    want = _act_all_seeds(learner, params, batch.obs, batch.avail, keys, True)
    got = _act_all_seeds(loaded, loaded_params, batch.obs, batch.avail, keys, True)
    np.testing.assert_array_equal(np.asarray(want), np.asarray(got))


@pytest.mark.parametrize("num_agents, discrete", SHAPES, ids=[f"{n}{'d' if d else 'c'}" for n, d in SHAPES])
@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_algorithm_on_six_and_one_agents(name: str, num_agents: int, discrete: bool, tmp_path):
    """6 continuous and 1 discrete agent: finite metrics and valid actions."""
    dataset = _dataset(num_agents, discrete)
    learner = make_learner(name, learner_spec(dataset, "global"), **_small(name))
    result = fit(learner, dataset, _config(tmp_path, "run", STEPS, seeds=(1,)))
    _check_metrics_finite(name, result.out_dir)
    _check_actions(name, learner, jax.vmap(learner.policy_params)(result.state), dataset, seeds=1)


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_config_defaults_are_the_papers_shared_settings(name: str):
    """Adam 5e-4, gamma 0.99, tau 0.005, hidden 256x2, mixer 64, gradient clip 1 (the paper's appendix),
    wherever an algorithm has such a field."""
    config = algorithm_entry(name).config(**dict(algorithm_entry(name).defaults))
    shared = {"gamma": 0.99, "tau": 0.005, "hidden": (256, 256), "mixer_hidden": 64, "grad_clip": 1.0}
    for field, value in shared.items():
        if hasattr(config, field):
            assert getattr(config, field) == value, f"{name}.{field}"
    for field in dataclasses.fields(config):
        if field.name.endswith("_lr"):
            assert getattr(config, field.name) == 5e-4, f"{name}.{field.name}"
    assert jnp.zeros(()).dtype == jnp.float32

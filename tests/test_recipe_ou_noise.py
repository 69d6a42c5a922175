"""The rollout recipes' Ornstein-Uhlenbeck noise option (issue 55 item 3c): the recursion, seeded and restarted with
every episode, exactly as the data holds it; its autocorrelation; its declared ranges, checked when a recipe is read."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from omiga.behaviour.common import load_policy
from omiga.datasets import registry as reg
from omiga.datasets.recipes import OUNoise, action_noise, rollout, run_recipe
from omiga.errors import OmigaInputError

from helpers import registry_load_error

POLICY = "hopper-3x1/expert.policy.msgpack"
OU = {"kind": "ou", "theta": 0.15, "sigma": 0.8}


@pytest.fixture(scope="module")
def policy():
    return load_policy(reg.CHECKPOINT_ROOT / POLICY)


def replayed_actions(data, policy, noise: OUNoise, seed: int, restart: bool = True) -> np.ndarray:
    """The actions a one-copy rollout in finish order must hold, row t being step t: the policy's mean action plus
    the OU recursion drawn from ``default_rng(seed)``, clipped; the noise back at 0 after every episode's last row
    (``restart``) or carried on into the next episode."""
    rng = np.random.default_rng(seed)
    mean = policy.mean_and_std(data.obs)[0]
    ends = data.terminal | data.truncated
    x = np.zeros((1, *mean.shape[1:]))
    out = np.empty_like(mean)
    for t in range(data.num_transitions):
        x = noise.advance(x, rng)
        out[t] = np.clip(mean[t] + x[0], -1.0, 1.0)
        if restart and ends[t]:
            x = np.zeros_like(x)
    return out


def test_the_data_hold_the_mean_action_plus_the_seeded_recursion_restarted_every_episode(policy) -> None:
    noise = action_noise(OU)
    data = rollout("hopper-3x1", policy, 200, seed=9, num_envs=1, noise=noise)
    assert data.num_episodes >= 3   # strong noise: Hopper falls within about a hundred steps
    np.testing.assert_allclose(data.actions, replayed_actions(data, policy, noise, seed=9), atol=1e-5)
    # carried over into the next episode, the noise would give other actions from the second episode on
    carried = replayed_actions(data, policy, noise, seed=9, restart=False)
    second = int(data.episode_lengths[0])
    np.testing.assert_allclose(data.actions[:second], carried[:second], atol=1e-5)
    assert not np.allclose(data.actions[second:], carried[second:], atol=1e-3)


def test_a_recipe_builds_the_same_data_from_the_same_seed_and_other_data_from_another(policy) -> None:
    recipe = {"kind": "rollout", "policy": POLICY, "transitions": 400, "seed": 4, "episode_order": "round-robin",
              "noise": OU}
    build = lambda r: run_recipe("hopper-3x1", r, reg.CHECKPOINT_ROOT, "expert-ou", "test", load_part=lambda n: None)
    first, again = build(recipe), build(copy.deepcopy(recipe))
    assert first.checksum() == again.checksum()
    assert first.metadata.extra["recipe"]["noise"] == OU
    assert build({**recipe, "seed": 5}).checksum() != first.checksum()
    assert build({**recipe, "noise": {**OU, "theta": 0.3}}).checksum() != first.checksum()
    assert np.abs(first.actions).max() <= 1.0


def autocorrelations(data, policy, lags: tuple[int, ...]) -> list[float]:
    """The added noise's correlation with itself ``lag`` rows later (pairs in one episode, both unclipped), pooled over
    Hopper's thigh and leg agents; the foot's mean action lies outside the action box nearly always, clipped."""
    added = data.actions[:, :2, 0] - policy.mean_and_std(data.obs)[0][:, :2, 0]
    valid = np.abs(data.actions[:, :2, 0]) < 1.0
    episode = np.repeat(np.arange(data.num_episodes), data.episode_lengths)
    out = []
    for lag in lags:
        pair = (episode[lag:] == episode[:-lag])[:, None] & valid[lag:] & valid[:-lag]
        out.append(float(np.corrcoef(added[:-lag][pair], added[lag:][pair])[0, 1]))
    return out


def test_the_noise_is_correlated_in_time_and_the_correlation_decays_as_one_minus_theta_to_the_lag(policy) -> None:
    noise = OUNoise(theta=0.15, sigma=0.1)
    data = rollout("hopper-3x1", policy, 4000, seed=3, num_envs=4, episode_order="round-robin", noise=noise)
    lags = (1, 2, 5, 10, 20)
    acf = autocorrelations(data, policy, lags)
    assert acf[0] > 0.7 and all(a > b for a, b in zip(acf, acf[1:])), acf
    for lag, value in zip(lags, acf):
        assert value == pytest.approx((1 - noise.theta) ** lag, abs=0.1), (lag, acf)
    # theta 1 draws fresh noise every step: no correlation from one step to the next
    white = rollout("hopper-3x1", policy, 4000, seed=3, num_envs=4, episode_order="round-robin",
                    noise=OUNoise(theta=1.0, sigma=0.1))
    assert abs(autocorrelations(white, policy, (1,))[0]) < 0.1


def test_stationary_std_and_the_range_are_the_documented_ones() -> None:
    assert OUNoise(theta=0.15, sigma=0.3).stationary_std == pytest.approx(0.3 / np.sqrt(0.15 * 1.85))
    assert OUNoise(theta=1.0, sigma=0.3).stationary_std == pytest.approx(0.3)
    assert action_noise(None) is None
    assert action_noise({"kind": "ou", "theta": 1, "sigma": 2}) == OUNoise(theta=1.0, sigma=2.0)


@pytest.mark.parametrize("spec, message", [
    ({**OU, "theta": 0.0}, "recipe noise.theta: must be in (0, 1], got 0.0"),
    ({**OU, "theta": 1.5}, "recipe noise.theta: must be in (0, 1], got 1.5"),
    ({**OU, "sigma": 0.0}, "recipe noise.sigma: must be in (0, 2], got 0.0"),
    ({**OU, "sigma": 2.5}, "recipe noise.sigma: must be in (0, 2], got 2.5"),
    ({**OU, "sigma": float("nan")}, "recipe noise.sigma: must be in (0, 2], got nan"),
    ({"kind": "ou", "theta": 0.15}, "recipe noise: kind 'ou' takes exactly theta and sigma, got theta"),
    ({**OU, "mu": 0.0}, "recipe noise: kind 'ou' takes exactly theta and sigma, got mu, sigma, theta"),
    ({**OU, "kind": "gaussian"}, "recipe noise: must be a mapping with kind one of ou, got"),
    (0.3, "recipe noise: must be a mapping with kind one of ou, got 0.3"),
    ({**OU, "sigma": "0.3"}, "recipe noise: theta and sigma must be numbers"),
    ({**OU, "theta": True}, "recipe noise: theta and sigma must be numbers"),
])
def test_a_bad_noise_option_is_one_line_naming_the_field(spec: Any, message: str) -> None:
    with pytest.raises(OmigaInputError) as error:
        action_noise(spec)
    assert str(error.value).startswith(message) and "\n" not in str(error.value)
    recipe = {"kind": "rollout", "policy": POLICY, "transitions": 100, "seed": 0, "noise": spec}
    with pytest.raises(OmigaInputError, match="^recipe noise"):
        run_recipe("hopper-3x1", recipe, reg.CHECKPOINT_ROOT, "q", "s", load_part=lambda n: None)


def test_noise_needs_a_policy_and_excludes_random_replacement(policy) -> None:
    with pytest.raises(OmigaInputError, match="^noise: needs a policy"):
        rollout("hopper-3x1", None, 100, seed=0, noise=OUNoise())
    with pytest.raises(OmigaInputError, match="^noise: needs a policy, and no random_action_prob"):
        rollout("hopper-3x1", policy, 100, seed=0, noise=OUNoise(), random_action_prob=0.5)


def test_a_registry_with_a_bad_noise_option_stops_loading_with_one_line(tmp_path: Path, run_cli) -> None:
    registry = copy.deepcopy(reg.load_registry())
    entry = registry["datasets"]["hopper-3x1-medium-lite"]
    entry["recipe"] = {**entry["recipe"], "noise": {**OU, "sigma": 3.0}}
    path, error = registry_load_error(tmp_path, registry)
    assert error == (f"{path}: dataset 'hopper-3x1-medium-lite': recipe noise.sigma: must be in (0, 2], "
                     "got 3.0")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(reg, "REGISTRY_FILE", path)
        code, out, err = run_cli("datasets", "build", "hopper-3x1-medium-lite", "--out-dir", tmp_path / "built")
    assert code == 2 and err == f"omiga: error: {error}\n"
    assert not (tmp_path / "built").exists()

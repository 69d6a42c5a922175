"""Pieces every behaviour trainer shares: task names, running normalisers, the per-agent Gaussian actor,
checkpoints (msgpack, atomic writes, no pickle), policy files, and the CSV / TensorBoard / progress logger.

A *policy file* (``*.policy.msgpack``) is what the dataset recipes need: the per-agent actor parameters
(stacked on a leading agent axis), the observation normaliser and a small JSON header (task, trainer,
env steps, architecture). It is evaluated in numpy (float64) by :func:`numpy_policy`, so building a dataset
needs no JAX and gives the same numbers for the same file and seed.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from omiga.config import Discount, PositiveFloat, PositiveInt, Probability, Seed, config_class
from omiga.errors import OmigaInputError
from omiga.fileio import append, write_atomic

# ------------------------------------------------------------------------------------------ tasks
TASKS = {"ant-2x4": ("Ant", "2x4"), "hopper-3x1": ("Hopper", "3x1"), "halfcheetah-6x1": ("HalfCheetah", "6x1")}


def parse_task(task: str) -> tuple[str, str]:
    """``"Hopper-3x1"`` / ``"hopper-3x1"`` -> ``("Hopper", "3x1")``."""
    key = task.strip().lower()
    if key in TASKS:
        return TASKS[key]
    if "-" in task:
        scenario, conf = task.rsplit("-", 1)
        from omiga.envs.mamujoco import SCENARIOS

        for known in SCENARIOS:
            if known.lower() == scenario.lower():
                return known, conf
    raise OmigaInputError("--task", f"unknown task '{task}' (known: Ant-2x4, Hopper-3x1, HalfCheetah-6x1, or <Scenario>-<conf>)")


def task_key(scenario: str, agent_conf: str) -> str:
    return f"{scenario.lower()}-{agent_conf}"


# ------------------------------------------------------------------------------ running statistics
class RunningMeanStd:
    """Running mean / variance over the leading axis (Chan et al. parallel update), float64."""

    def __init__(self, shape: tuple[int, ...], epsilon: float = 1e-4):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = float(epsilon)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, *self.mean.shape)
        batch_mean, batch_var, n = x.mean(0), x.var(0), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + delta ** 2 * self.count * n / total
        self.var = m2 / total
        self.count = total

    def normalise(self, x: np.ndarray, clip: float = 10.0) -> np.ndarray:
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -clip, clip)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean, "var": self.var, "count": np.asarray(self.count)}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.mean, self.var, self.count = np.asarray(d["mean"], np.float64), np.asarray(d["var"], np.float64), float(d["count"])


# ---------------------------------------------------------------------------------- actor network
def _orthogonal(rng: np.random.Generator, shape: tuple[int, int], gain: float) -> np.ndarray:
    rows, cols = shape
    a = rng.standard_normal((max(rows, cols), min(rows, cols)))
    q, r = np.linalg.qr(a)
    q = q * np.sign(np.diag(r))
    q = q if rows >= cols else q.T
    return (gain * q[:rows, :cols]).astype(np.float32)


def actor_init(seed: int, num_agents: int, obs_dim: int, act_dim: int, hidden: tuple[int, ...], log_std_init: float):
    """Per-agent MLP actor parameters stacked on a leading agent axis: {layers: [{w, b}], log_std [N, A]}.
    Orthogonal init (gain sqrt 2, output layer 0.01), made in numpy from ``seed``."""
    rng = np.random.default_rng(seed)
    sizes = (obs_dim, *hidden, act_dim)
    layers = []
    for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        gain = 0.01 if i == len(sizes) - 2 else np.sqrt(2.0)
        w = np.stack([_orthogonal(rng, (fan_in, fan_out), gain) for _ in range(num_agents)])
        layers.append({"w": w, "b": np.zeros((num_agents, fan_out), np.float32)})
    return {"layers": layers, "log_std": np.full((num_agents, act_dim), log_std_init, np.float32)}


def actor_mean(params, obs, activation: str = "tanh"):
    """Mean action of one agent (``params`` unstacked) or of all agents (stacked params, obs [..., N, O]).

    Works for jax and numpy arrays alike: ``obs @ w`` broadcasts over the leading axes.
    """
    xp = np if isinstance(obs, np.ndarray) else __import__("jax.numpy", fromlist=["tanh"])
    act = {"tanh": xp.tanh, "relu": lambda v: xp.maximum(v, 0)}[activation]
    x = obs
    n = len(params["layers"])
    for i, layer in enumerate(params["layers"]):
        w, b = layer["w"], layer["b"]
        if w.ndim == 3:  # stacked over agents: x [..., N, I], w [N, I, O]
            x = xp.einsum("...ni,nio->...no", x, w) + b
        else:
            x = x @ w + b
        if i < n - 1:
            x = act(x)
    return x


def obs_pad_mask(obs_sizes, obs_dim: int) -> np.ndarray:
    """[N, O] bool, True on each agent's real observation entries."""
    return np.arange(obs_dim)[None, :] < np.asarray(obs_sizes)[:, None]


def clean_obs(obs: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Zero the padding of zero-padded local observations (the env adapter may leave it uninitialised)."""
    return np.where(mask, obs, np.float32(0)).astype(np.float32)


# ------------------------------------------------------------------------------ PPO config and equations
@config_class
class PPOSchedule:
    """The fields HAPPO / MAPPO on MaMuJoCo (:class:`omiga.behaviour.ppo.PPOConfig`) and MAPPO on SMAX
    (:class:`omiga.behaviour.smax_mappo.SmaxPPOConfig`) share, with their common defaults."""

    num_envs: PositiveInt = 16
    """Environments stepped together."""
    rollout_len: PositiveInt = 128
    """Steps per environment per update (batch = num_envs x rollout_len)."""
    epochs: PositiveInt = 5
    """Passes over the batch per update."""
    minibatches: PositiveInt = 4
    """Minibatches per pass."""
    lr_final_frac: Probability = 0.1
    """Fraction of each learning rate reached at the end of training (annealed linearly)."""
    gamma: Discount = 0.99
    """Discount factor."""
    gae_lambda: Probability = 0.95
    """GAE lambda."""
    clip: PositiveFloat = 0.2
    """PPO clip range of the probability ratio."""
    seed: Seed = 0
    """Run seed."""


def gae_advantages(reward, value, done, last_value, gamma: float, lam: float):
    """Generalised advantage estimation over the leading time axis (JAX), for any trailing shape:
    delta_t = r_t + gamma (1 - d_t) V_{t+1} - V_t,  A_t = delta_t + gamma lambda (1 - d_t) A_{t+1},
    with ``done`` d_t = 1 where the episode ended after step t (``last_value`` is V after the last step)."""
    import jax
    import jax.numpy as jnp

    def backward(carry, xs):
        next_adv, next_value = carry
        r, v, d = xs
        nonterminal = 1.0 - d
        adv = r + gamma * next_value * nonterminal - v + gamma * lam * nonterminal * next_adv
        return (adv, v), adv

    shape = jnp.broadcast_shapes(reward.shape[1:], value.shape[1:], done.shape[1:])
    reward, value, done = (jnp.broadcast_to(x, (x.shape[0], *shape)) for x in (reward, value, done))
    _, adv = jax.lax.scan(backward, (jnp.zeros(shape), jnp.broadcast_to(last_value, shape)), (reward, value, done),
                          reverse=True)
    return adv


def clipped_surrogate(ratio, advantage, clip: float):
    """PPO's clipped surrogate min(r A, clip(r, 1 - eps, 1 + eps) A) (to be maximised)."""
    import jax.numpy as jnp

    return jnp.minimum(ratio * advantage, jnp.clip(ratio, 1 - clip, 1 + clip) * advantage)


def clipped_value_error(prediction, old_prediction, target, clip: float):
    """PPO's clipped value loss (per element, to be minimised): the larger of (V - R)^2 and
    (V_old + clip(V - V_old, -eps, eps) - R)^2, so one update cannot move the value far from the rollout's."""
    import jax.numpy as jnp

    clipped = old_prediction + jnp.clip(prediction - old_prediction, -clip, clip)
    return jnp.maximum((prediction - target) ** 2, (clipped - target) ** 2)


# ----------------------------------------------------------------------------- serialisation
def to_numpy_tree(tree):
    import jax

    return jax.tree_util.tree_map(lambda x: x if isinstance(x, str) else np.asarray(x), tree)


def save_msgpack(path: str | os.PathLike, tree: dict[str, Any]) -> None:
    """Write a pytree of arrays / scalars / strings with flax's msgpack (no pickle), atomically."""
    from flax import serialization

    write_atomic(path, serialization.msgpack_serialize(to_numpy_tree(tree)))


def load_msgpack(path: str | os.PathLike) -> dict[str, Any]:
    from flax import serialization

    path = Path(path)
    if not path.exists():
        raise OmigaInputError(path, "no such checkpoint file")
    try:
        return serialization.msgpack_restore(path.read_bytes())
    except Exception as error:  # msgpack raises several unrelated types on damaged input
        raise OmigaInputError(path, f"unreadable checkpoint ({type(error).__name__}: corrupt or truncated)") from None


# ------------------------------------------------------------------------------------ run configs
#: Config fields a resumed run cannot change: they fix the shapes of the saved networks and buffers (and, for
#: SMAX MAPPO's ``actor`` / ``gru_hidden`` / ``value_norm``, what the saved training state holds).
FIXED_ON_RESUME = ("seed", "sequential", "num_envs", "buffer_size", "actor_hidden", "critic_hidden", "activation",
                   "actor", "gru_hidden", "value_norm", "critic_input", "orthogonal_init")


def config_from_json(cls, text: str):
    """A trainer config dataclass ``cls`` from its JSON form in a checkpoint (lists back to tuples)."""
    fields = json.loads(text)
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


def resumed_config(stored, overrides: dict[str, Any], run: Path, step: int):
    """The stored config of a run with ``overrides`` applied for the rest of it (e.g. a lower learning rate
    once training nears a target level). Each change is appended to ``run/resumes.jsonl`` with the step it
    took effect at, so a run's history stays readable."""
    changed = {k: v for k, v in overrides.items() if getattr(stored, k) != v}
    fixed = sorted(set(changed) & set(FIXED_ON_RESUME))
    if fixed:
        raise OmigaInputError("--set", f"cannot change {', '.join(fixed)} when resuming (they fix the saved shapes)")
    if not changed:
        return stored
    config = replace(stored, **changed)  # validated before anything is written
    entry = {"step": step, "changed": {k: [getattr(stored, k), v] for k, v in changed.items()}}
    append(run / "resumes.jsonl", (json.dumps(entry) + "\n").encode())
    return config



def open_run(out: str | os.PathLike, task: str, config_class: type, config, resume: bool,
             resume_overrides: dict[str, Any] | None) -> tuple[Path, Path, dict[str, Any] | None, Any]:
    """A behaviour trainer's run folder, before anything is written to it: ``(out, checkpoint path, stored
    checkpoint or None, config)``. With ``resume`` the checkpoint must exist and be of ``task``, and its stored
    config wins (``resume_overrides`` aside); without it, a folder that already holds a run is refused, so
    that nothing trained is overwritten. ``config`` None means ``config_class()``."""
    out = Path(out)
    ckpt_path = out / "checkpoint.msgpack"
    raw = None
    if resume:
        if not ckpt_path.exists():
            raise OmigaInputError("--resume", f"no checkpoint at {ckpt_path}")
        raw = load_msgpack(ckpt_path)
        if raw.get("task") != task:
            raise OmigaInputError("--resume", f"checkpoint is for task {raw.get('task')}, not {task}")
        config = resumed_config(config_from_json(config_class, raw["config"]), resume_overrides or {}, out, int(raw["step"]))
    elif ckpt_path.exists():
        raise OmigaInputError("--out", f"{out} already holds a run; pass --resume to continue it or choose another folder")
    return out, ckpt_path, raw, config or config_class()

# ----------------------------------------------------------------------------------- policy files
@dataclass
class Policy:
    """A decentralised Gaussian policy in numpy: stacked per-agent actor parameters + obs normaliser."""

    params: dict[str, Any]
    obs_mean: np.ndarray   # [N, O]
    obs_var: np.ndarray    # [N, O]
    header: dict[str, Any]

    @property
    def activation(self) -> str:
        return self.header.get("activation", "tanh")

    def mean_and_std(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """obs [E, N, O] raw local observations -> (mean [E, N, A], std [N, A]), float64."""
        x = (obs.astype(np.float64) - self.obs_mean) / np.sqrt(self.obs_var + 1e-8)
        clip = self.header.get("obs_clip", 10.0)
        if clip is not None:
            x = np.clip(x, -clip, clip)
        mean = actor_mean(self.params, x, self.activation)
        if self.header.get("squash") == "tanh":
            mean = np.tanh(mean)
        return mean, np.exp(self.params["log_std"])

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        mean, std = self.mean_and_std(obs)
        return mean + std * rng.standard_normal(mean.shape)


def policy_path(run: Path, env_steps: int) -> Path:
    """Where a trainer saves its policy after ``env_steps`` steps (the name the selection scripts read)."""
    return Path(run) / "policies" / f"step_{env_steps:09d}.policy.msgpack"


def save_policy(path: str | os.PathLike, params, obs_rms: RunningMeanStd, header: dict[str, Any]) -> None:
    save_msgpack(path, {"params": params, "obs_mean": obs_rms.mean, "obs_var": obs_rms.var,
                        "header": json.dumps(header, sort_keys=True)})


def load_policy(path: str | os.PathLike) -> Policy:
    raw = load_msgpack(path)
    try:
        params = raw["params"]
        raw_layers = params["layers"]
        if isinstance(raw_layers, dict):
            raw_layers = [layer for _, layer in sorted(raw_layers.items(), key=lambda kv: int(kv[0]))]
        layers = [{"w": np.asarray(layer["w"], np.float64), "b": np.asarray(layer["b"], np.float64)} for layer in raw_layers]
        params64 = {"layers": layers, "log_std": np.asarray(params["log_std"], np.float64)}
        return Policy(params64, np.asarray(raw["obs_mean"], np.float64), np.asarray(raw["obs_var"], np.float64),
                      json.loads(raw["header"]))
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise OmigaInputError(path, f"not an omiga policy file ({type(error).__name__}: {error})") from None


class SaveSchedule:
    """When a behaviour trainer writes its policy files (what the dataset recipes collect from, every
    ``policy_every`` env steps from step 0) and its resume checkpoint (every ``checkpoint_every`` steps).

    The two counters are part of the checkpoint (:meth:`state`, read back by ``resumed``), so a resumed run
    keeps the schedule of an uninterrupted one. ``save_policy_file(step)`` and ``save_checkpoint()`` are the
    trainer's own writers; ``save_checkpoint`` may call :meth:`state`.
    """

    def __init__(self, run: Path, policy_every: int, checkpoint_every: int, save_policy_file: Callable[[int], None],
                 save_checkpoint: Callable[[], None], resumed: dict[str, Any] | None = None):
        self.run, self.policy_every, self.checkpoint_every = Path(run), policy_every, checkpoint_every
        self.save_policy_file, self.save_checkpoint = save_policy_file, save_checkpoint
        self.next_policy, self.next_ckpt = 0, checkpoint_every
        if resumed is not None:
            self.next_policy, self.next_ckpt = int(resumed["next_policy"]), int(resumed["next_ckpt"])

    def state(self) -> dict[str, int]:
        return {"next_policy": self.next_policy, "next_ckpt": self.next_ckpt}

    def before_update(self, step: int) -> None:
        """A policy file of the policy that is about to collect data, when one is due."""
        if step >= self.next_policy:
            self.save_policy_file(step)
            self.next_policy += self.policy_every

    def after_update(self, step: int) -> None:
        """A checkpoint, when one is due."""
        if step >= self.next_ckpt:
            self.save_checkpoint()
            self.next_ckpt += self.checkpoint_every

    def finish(self, step: int) -> None:
        """The final policy file (unless one was written at this very step) and the final checkpoint."""
        if not policy_path(self.run, step).exists():
            self.save_policy_file(step)
        self.save_checkpoint()


def recent_mean(values: list[float], last: int = 20) -> float:
    """Mean of the last ``last`` values (NaN before the first one), the trainers' smoothed training return."""
    return float(np.mean(values[-last:])) if values else float("nan")


# ---------------------------------------------------------------------------------------- logging
def _csv_bytes(rows) -> bytes:
    """``rows`` as CSV text, for one atomic write or append (:mod:`omiga.fileio`)."""
    buffer = io.StringIO()
    csv.writer(buffer).writerows(rows)
    return buffer.getvalue().encode()


class RunLogger:
    """Writes metrics to ``progress.csv`` and TensorBoard, and shows a progress bar with env-steps/s and returns."""

    def __init__(self, out: Path, total_steps: int, start_step: int = 0, quiet: bool = False):
        from omiga.events import EventFile
        from omiga.progress import progress_bar

        self.out = Path(out)
        self.csv_path = self.out / "progress.csv"
        self._fields: list[str] | None = None
        if self.csv_path.exists():
            with open(self.csv_path) as f:
                header = f.readline().strip()
            self._fields = header.split(",") if header else None
        self.events = EventFile(self.out / "tb")
        self.bar = progress_bar(total_steps, unit="step", initial=start_step, disable=quiet, unit_scale=True,
                                dynamic_ncols=True, mininterval=2.0)
        self._last_step, self._last_time = start_step, time.time()

    def log(self, step: int, metrics: dict[str, float]) -> None:
        now = time.time()
        sps = (step - self._last_step) / max(now - self._last_time, 1e-9)
        self._last_step, self._last_time = step, now
        row = {"env_steps": step, "env_steps_per_s": round(sps, 1), "time": round(now, 1), **metrics}
        self.events.add_scalars(step, {k: float(v) for k, v in row.items()
                                       if k not in ("env_steps", "time") and np.isfinite(v)})
        if self._fields is None or any(k not in self._fields for k in row):
            old_rows = []
            if self._fields is not None and self.csv_path.exists():
                with open(self.csv_path, newline="") as f:
                    old_rows = list(csv.DictReader(f))
            self._fields = (self._fields or []) + [k for k in row if k not in (self._fields or [])]
            write_atomic(self.csv_path, _csv_bytes([self._fields, *([r.get(k, "") for k in self._fields] for r in old_rows)]))
        append(self.csv_path, _csv_bytes([[row.get(k, "") for k in self._fields]]))
        self.bar.n = step
        ret = metrics.get("return_mean")
        self.bar.set_postfix({"sps": f"{sps:.0f}", "ret": "-" if ret is None or np.isnan(ret) else f"{ret:.0f}"}, refresh=True)

    def close(self) -> None:
        self.bar.close()

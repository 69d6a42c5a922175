"""Dataset recipes: deterministic rollouts of committed behaviour policies into omiga datasets.

A recipe is a small JSON object (stored in ``omiga/registry/datasets.json``):

``{"kind": "rollout", "policy": P, "transitions": T, "seed": s[, "episode_order": o]}``
    T transitions (whole episodes; the episode that crosses T is kept) of policy file P, actions sampled
    from its stochastic policy. ``"policy": null`` = uniform random actions.
    With ``"random_action_prob": p`` (D4RL's noisy style: a per-step mixture of a good policy and uniform random
    actions), each agent at each step takes P's noise-free mean action, replaced with probability p by a uniform
    random action in [-1, 1].
    With ``"noise": {"kind": "ou", "theta": th, "sigma": sg}`` (noise correlated in time), each agent plays P's
    noise-free mean action plus Ornstein-Uhlenbeck noise (:class:`OUNoise`: th in (0, 1], sg in (0, 2], both
    required, checked when the recipe is read), clipped to [-1, 1]; the noise restarts at 0 with every episode.
``{"kind": "replay", "policies": [{"policy": P_j, "fraction": f_j}, ...], "transitions": T, "seed": s[, "episode_order": o]}``
    medium-replay: policy j contributes ``round(f_j * T)`` transitions (rollout seed ``s + 1000 j``), in
    training order; ``f_j`` is the share of the training steps that policy j's stretch of training collected.

``episode_order`` says which finished episodes of the parallel environment copies are kept:
``"round-robin"`` (every copy's first episode, then every copy's second, ...) keeps episode lengths unbiased
even for a few episodes; ``"finish"`` (the default, the order episodes finished in) favours short episodes
when a rollout holds only a few per copy, and stays for the recipes recorded with it.
``{"kind": "smax-rollout", "policy": P | null, "episodes": K, "seed": s}``
    K whole episodes of a SMAX map (the entry's task, ``smax-<map>``), one per environment copy: copy j
    starts from ``fold_in(PRNGKey(s), j)``; actions are sampled from SMAX policy file P's masked
    categorical (null: uniformly among the available actions); a recurrent (GRU) actor's hidden state starts
    at zeros in every copy and is carried through the episode. The rollout is one jitted ``lax.scan``
    per chunk of copies, so it is deterministic on a platform and takes seconds.
``{"kind": "polygame-rollout", "policies": [{"policy": S_j | null, "fraction": f_j}, ...], "episodes": K, "noise_std": sigma, "seed": s}``
    K whole episodes of the diagnostic game (the entry's task, ``polygame-<scenario>``, :mod:`omiga.envs.polygame`),
    one per environment copy; at every step each copy plays scripted joint strategy S_j with probability f_j, its
    noise-free action plus Gaussian noise of std sigma, clipped (null: uniform random actions), all drawn from
    ``numpy.random.default_rng(s)``.
``{"kind": "concat", "parts": [name, ...]}``
    the named registry datasets joined episode-wise (medium-expert = medium + expert).
``{"kind": "mix", "parts": [a, b], "fraction": 0.5}``
    the leading episodes covering ``fraction`` of each part's transitions, joined.

Determinism: environment copy e is reset with ``seed + e`` (later resets continue the copy's own RNG),
action noise comes from ``numpy.random.default_rng(seed)``, policies are evaluated in float64 numpy, and
finished episodes are kept in a fixed order (see ``episode_order``). The same policy file and seed therefore
give the same dataset and checksum on the same platform.
"""

from __future__ import annotations

import time
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Any, Callable

import annotated_types as at
import numpy as np

from omiga.config import UnitInterval, config_class
from omiga.data.format import DatasetMetadata, MultiAgentDataset, concatenate
from omiga.errors import OmigaInputError

DEFAULT_ROLLOUT_ENVS = 16
SMAX_CHUNK_BYTES = 256 * 2**20


@config_class
class OUNoise:
    """Ornstein-Uhlenbeck action noise (a recipe's ``"noise": {"kind": "ou", "theta": ..., "sigma": ...}``): one
    process per environment copy, agent and action entry, at 0 when the copy's episode starts and advanced before
    every step, ``x <- (1 - theta) x + sigma eps`` with ``eps ~ N(0, 1)`` (DDPG's exploration noise, dt = 1). Its
    autocorrelation at lag k is ``(1 - theta) ** k`` and its stationary std ``sigma / sqrt(theta (2 - theta))``."""

    theta: UnitInterval = 0.15
    """Pull towards 0 per step: 1 draws fresh noise every step; a small theta lets the noise drift for about
    1 / theta steps."""
    sigma: Annotated[float, at.Interval(gt=0, le=2)] = 0.2
    """Std of each step's innovation, in action units; above 2, the width of the action box, one step alone
    saturates the clip."""

    @property
    def stationary_std(self) -> float:
        return self.sigma / float(np.sqrt(self.theta * (2.0 - self.theta)))

    def advance(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The noise one step on from ``x``."""
        return (1.0 - self.theta) * x + self.sigma * rng.standard_normal(x.shape)


NOISE_KINDS = ("ou",)


def action_noise(spec: Any) -> OUNoise | None:
    """A recipe's ``noise`` value as the noise it describes (None: no noise option), checked: a known kind and
    exactly its parameters, each in its range (one line naming the recipe field otherwise)."""
    if spec is None:
        return None
    if not isinstance(spec, dict) or spec.get("kind") not in NOISE_KINDS:
        raise OmigaInputError("recipe noise", f"must be a mapping with kind one of {', '.join(NOISE_KINDS)}, got {spec!r}")
    params = {k: v for k, v in spec.items() if k != "kind"}
    if set(params) != {"theta", "sigma"}:
        raise OmigaInputError("recipe noise", f"kind 'ou' takes exactly theta and sigma, got {', '.join(sorted(params)) or 'none'}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in params.values()):
        raise OmigaInputError("recipe noise", f"theta and sigma must be numbers, got {params}")
    try:
        return OUNoise(**params)
    except OmigaInputError as error:   # named by its recipe field, not by the CLI flag config errors name
        raise OmigaInputError(f"recipe noise.{error.where.removeprefix('--')}", error.problem) from None


def rollout(task: str, policy, transitions: int, seed: int, num_envs: int = DEFAULT_ROLLOUT_ENVS,
            quality: str = "", source: str = "", extra: dict[str, Any] | None = None,
            progress: Callable[[int], None] | None = None, episodes: int | None = None,
            episode_order: str = "finish", random_action_prob: float | None = None,
            noise: OUNoise | None = None) -> MultiAgentDataset:
    """Roll ``policy`` (a :class:`omiga.behaviour.common.Policy`, or None for uniform random actions) out
    on ``task`` until at least ``transitions`` transitions of finished episodes are collected (or, with
    ``episodes``, until that many episodes are finished, whichever comes first), in ``episode_order``.
    ``random_action_prob`` p: the policy's mean action, each agent's replaced with probability p by a uniform
    random one (None: sampled from the stochastic policy). ``noise``: the policy's mean action plus that noise,
    restarted with every episode of a copy."""
    from omiga.behaviour.common import clean_obs, obs_pad_mask, parse_task
    from omiga.envs.mamujoco import MaMuJoCoVecEnv

    if transitions <= 0:
        raise OmigaInputError("transitions", f"must be > 0, got {transitions}")
    if random_action_prob is not None and (policy is None or not 0.0 <= random_action_prob <= 1.0):
        raise OmigaInputError("random_action_prob", f"needs a policy and a probability in [0, 1], got {random_action_prob}")
    if noise is not None and (policy is None or random_action_prob is not None):
        raise OmigaInputError("noise", "needs a policy, and no random_action_prob (each replaces the sampled action)")
    if episode_order not in ("finish", "round-robin"):
        raise OmigaInputError("episode_order", f"must be 'finish' or 'round-robin', got '{episode_order}'")
    scenario, conf = parse_task(task)
    env = MaMuJoCoVecEnv(scenario, conf, num_envs)
    spec = env.spec
    N, O, A, E = spec.num_agents, spec.obs_dim, spec.action_dim, num_envs
    if policy is not None and (list(policy.header["obs_sizes"]) != list(spec.obs_sizes)
                               or list(policy.header["action_sizes"]) != list(spec.action_sizes)):
        raise OmigaInputError("policy", f"policy was trained on {policy.header.get('task')}, not {task}")
    pad = obs_pad_mask(spec.obs_sizes, O)
    act_mask = np.arange(A)[None, :] < np.asarray(spec.action_sizes)[:, None]
    rng = np.random.default_rng(seed)
    obs, state, _ = env.reset(seed=seed)
    obs = clean_obs(obs, pad)
    drift = np.zeros((E, N, A))   # the noise option's state, per copy, agent and action entry
    cur: list[dict[str, list]] = [{k: [] for k in ("state", "obs", "actions", "reward")} for _ in range(E)]
    done_eps: list[dict[str, Any]] = []
    per_copy: list[list[dict[str, Any]]] = [[] for _ in range(E)]  # round-robin: each copy's episodes in order
    collected = finished = reported = 0

    def round_robin_prefix() -> list[dict[str, Any]] | None:
        """The round-robin episodes reaching the budget, or None while one of them is still running."""
        kept, total = [], 0
        for k in range(max(len(eps) for eps in per_copy) + 1):
            for eps in per_copy:
                if k >= len(eps):
                    return None
                kept.append(eps[k])
                total += len(eps[k]["reward"])
                if total >= transitions or (episodes is not None and len(kept) >= episodes):
                    return kept
        return None

    try:
        while collected < transitions and (episodes is None or len(done_eps) < episodes):
            if policy is None:
                a = rng.uniform(-1.0, 1.0, (E, N, A))
            elif random_action_prob is not None:
                replace = rng.random((E, N, 1)) < random_action_prob
                a = np.where(replace, rng.uniform(-1.0, 1.0, (E, N, A)), policy.mean_and_std(obs)[0])
            elif noise is not None:
                drift = noise.advance(drift, rng)
                a = policy.mean_and_std(obs)[0] + drift
            else:
                a = policy.sample(obs, rng)
            a = np.where(act_mask, np.clip(a, -1.0, 1.0), 0.0).astype(np.float32)
            res = env.step(a)
            for e in range(E):
                c = cur[e]
                c["state"].append(state[e]); c["obs"].append(obs[e]); c["actions"].append(a[e]); c["reward"].append(res.reward[e])
                if res.terminal[e] or res.truncated[e]:
                    drift[e] = 0.0   # the copy's next episode starts with fresh noise
                    episode = {"state": np.stack(c["state"]), "obs": np.stack(c["obs"]), "actions": np.stack(c["actions"]),
                               "reward": np.asarray(c["reward"], np.float32), "terminal": bool(res.terminal[e]),
                               "final_state": res.final_state[e].copy(), "final_obs": clean_obs(res.final_obs[e], pad)}
                    cur[e] = {k: [] for k in cur[e]}
                    # the progress display counts up to the budget: the last episode and, in round-robin
                    # order, the episodes beyond the kept prefix run past it
                    if progress is not None and (counted := min(len(episode["reward"]), transitions - reported)) > 0:
                        progress(counted)
                        reported += counted
                    if episode_order == "round-robin":
                        per_copy[e].append(episode)
                        finished += len(episode["reward"])
                        continue
                    done_eps.append(episode)
                    collected += len(episode["reward"])
                    if collected >= transitions or (episodes is not None and len(done_eps) >= episodes):
                        break
            obs, state = clean_obs(res.obs, pad), res.state
            enough = finished >= transitions or (episodes is not None and sum(map(len, per_copy)) >= episodes)
            if episode_order == "round-robin" and enough and (kept := round_robin_prefix()) is not None:
                done_eps = kept
                break
    finally:
        env.close()
    lengths = np.array([len(ep["reward"]) for ep in done_eps], np.int64)
    T = int(lengths.sum())
    ends = np.cumsum(lengths) - 1
    terminal = np.zeros(T, bool)
    truncated = np.zeros(T, bool)
    for i, ep in enumerate(done_eps):
        (terminal if ep["terminal"] else truncated)[ends[i]] = True
    meta = DatasetMetadata(env="mamujoco", scenario=scenario, agent_conf=conf, obs_mode="local", agent_obsk=spec.agent_obsk,
                           quality=quality, episode_limit=spec.episode_limit, source=source, extra=dict(extra or {}))
    return MultiAgentDataset(
        state=np.concatenate([ep["state"] for ep in done_eps]).astype(np.float32),
        obs=np.concatenate([ep["obs"] for ep in done_eps]).astype(np.float32),
        actions=np.concatenate([ep["actions"] for ep in done_eps]).astype(np.float32),
        reward=np.concatenate([ep["reward"] for ep in done_eps]).astype(np.float32),
        terminal=terminal, truncated=truncated, episode_lengths=lengths,
        final_state=np.stack([ep["final_state"] for ep in done_eps]).astype(np.float32),
        final_obs=np.stack([ep["final_obs"] for ep in done_eps]).astype(np.float32),
        obs_sizes=np.asarray(spec.obs_sizes, np.int64), action_sizes=np.asarray(spec.action_sizes, np.int64),
        metadata=meta)


@lru_cache(maxsize=8)
def _smax_episodes(map_name: str, actor_hidden: tuple[int, ...] | None, gru_hidden: int | None = None,
                   greedy: bool = False):
    """(task, jitted ``episodes(actor_params, keys [C]) -> rows [C, L, ...]``) of a map and actor architecture
    (None: uniform random available actions; ``gru_hidden``: a recurrent actor of that hidden size; ``greedy``: each
    agent's most probable available action instead of a sample). The actor's
    parameters are an argument, not constants, and the function is built once per map and architecture: one
    compilation serves every policy of a training run."""
    import jax
    import jax.numpy as jnp

    from omiga.behaviour.smax_mappo import SmaxActorCritic
    from omiga.envs.smax import SmaxTask
    from omiga.nets.policies import categorical_mode, categorical_sample

    task = SmaxTask(map_name)
    spec = task.spec
    N, K, L = spec.num_agents, spec.action_dim, spec.episode_limit
    net = None if actor_hidden is None else SmaxActorCritic(N, K, actor_hidden, (1,), gru_hidden=gru_hidden)
    recurrent = net is not None and net.recurrent

    def one_episode(params, key):
        """Step one copy L times from a fresh episode: every episode ends within L steps; rows after
        its end (the next episode, already begun by the auto-reset) are cut off afterwards. A recurrent
        actor's hidden state starts at zeros, is carried from step to step, and is zeroed again after a
        step that ends an episode (the next one starts afresh)."""
        key, reset_key = jax.random.split(key)
        env_state, view = task.reset(reset_key)
        hidden = net.initial_hidden() if recurrent else None   # [N, H] per copy (None: no state)

        def step(carry, _):
            env_state, view, hidden, key = carry
            key, k_act, k_env = jax.random.split(key, 3)
            if recurrent:
                hidden, logits = net.actor_step(params, hidden, view.obs)
            else:
                logits = jnp.zeros((N, K)) if net is None else net.logits(params, view.obs)
            actions = categorical_mode(logits, view.avail) if greedy else categorical_sample(k_act, logits, view.avail)
            out = task.step(k_env, env_state, actions)
            if recurrent:
                hidden = jnp.where(out.terminal | out.truncated, 0.0, hidden)
            row = {"obs": view.obs, "state": view.state, "avail": view.avail, "actions": actions, "reward": out.reward,
                   "terminal": out.terminal, "truncated": out.truncated, "won": out.won, "final_obs": out.final_view.obs,
                   "final_state": out.final_view.state, "final_avail": out.final_view.avail}
            return (out.env_state, out.view, hidden, key), row

        return jax.lax.scan(step, (env_state, view, hidden, key), None, length=L)[1]

    return task, jax.jit(jax.vmap(one_episode, in_axes=(None, 0)))


def smax_rollout(map_name: str, policy, episodes: int, seed: int, quality: str = "", source: str = "",
                 extra: dict[str, Any] | None = None, progress: Callable[[int], None] | None = None,
                 greedy: bool = False) -> MultiAgentDataset:
    """``episodes`` whole episodes of SMAX ``map_name`` under ``policy`` (a
    :class:`omiga.behaviour.smax_mappo.SmaxPolicy`, feed-forward or recurrent, or None for uniform random
    available actions); ``greedy``: the policy without its sampling noise, each agent taking its most probable
    available action."""
    import jax
    import jax.numpy as jnp

    if episodes <= 0:
        raise OmigaInputError("episodes", f"must be > 0, got {episodes}")
    if policy is not None and policy.header.get("scenario") != map_name:
        raise OmigaInputError("policy", f"policy was trained on {policy.header.get('task')}, not smax-{map_name}")
    if greedy and policy is None:
        raise OmigaInputError("greedy", "needs a policy: uniform random actions have no most probable one")
    if policy is None:
        task, run_chunk = _smax_episodes(map_name, None)
    elif policy.recurrent:
        task, run_chunk = _smax_episodes(map_name, tuple(policy.header["hidden"]), policy.gru_hidden, greedy)
    else:
        task, run_chunk = _smax_episodes(map_name, tuple(policy.header["hidden"]), None, greedy)
    spec = task.spec
    N, O, K, S, L = spec.num_agents, spec.obs_dim, spec.action_dim, spec.state_dim, spec.episode_limit
    params = None if policy is None else policy.params

    # Copies run in chunks of a size fixed by the map alone (about SMAX_CHUNK_BYTES of rows): XLA's
    # vectorised arithmetic can differ in the last bit between batch sizes, and a flipped bit can change
    # which actions are available, so the chunk size must not depend on the number of episodes.
    per_copy = L * (4 * (2 * N * O + 2 * S + N) + 2 * N * K + 16)
    chunk = max(1, SMAX_CHUNK_BYTES // per_copy)
    base = jax.random.PRNGKey(seed)
    parts: list[dict[str, np.ndarray]] = []
    lengths, wins = [], []
    for start in range(0, episodes, chunk):
        count = min(chunk, episodes - start)
        keys = jax.vmap(lambda j: jax.random.fold_in(base, j))(jnp.arange(start, start + chunk))
        rows = jax.device_get(run_chunk(params, keys))
        for j in range(count):
            ended = rows["terminal"][j] | rows["truncated"][j]
            length = int(np.argmax(ended)) + 1
            last = length - 1
            parts.append({"obs": rows["obs"][j, :length], "state": rows["state"][j, :length],
                          "avail": rows["avail"][j, :length], "actions": rows["actions"][j, :length],
                          "reward": rows["reward"][j, :length], "terminal": bool(rows["terminal"][j, last]),
                          "final_obs": rows["final_obs"][j, last], "final_state": rows["final_state"][j, last],
                          "final_avail": rows["final_avail"][j, last]})
            lengths.append(length)
            wins.append(bool(rows["won"][j, last]))
            if progress is not None:
                progress(1)
    lengths_arr = np.asarray(lengths, np.int64)
    T = int(lengths_arr.sum())
    ends = np.cumsum(lengths_arr) - 1
    terminal, truncated = np.zeros(T, bool), np.zeros(T, bool)
    for i, part in enumerate(parts):
        (terminal if part["terminal"] else truncated)[ends[i]] = True
    stack = lambda name, dtype: np.concatenate([p[name] for p in parts]).astype(dtype)
    final = lambda name, dtype: np.stack([p[name] for p in parts]).astype(dtype)
    meta = DatasetMetadata(env="smax", scenario=map_name, agent_conf="", obs_mode="local", agent_obsk=None,
                           quality=quality, episode_limit=L, source=source,
                           extra={**(extra or {}), "episode_won": [int(w) for w in wins]})
    return MultiAgentDataset(
        state=stack("state", np.float32), obs=stack("obs", np.float32), actions=stack("actions", np.int32),
        reward=stack("reward", np.float32), terminal=terminal, truncated=truncated, episode_lengths=lengths_arr,
        final_state=final("final_state", np.float32), final_obs=final("final_obs", np.float32),
        obs_sizes=np.asarray(spec.obs_sizes, np.int64), action_sizes=np.asarray(spec.action_sizes, np.int64),
        metadata=meta, avail=stack("avail", bool), final_avail=final("final_avail", bool))


def polygame_rollout(scenario: str, policies: list[tuple[str | None, float]], episodes: int, seed: int,
                     noise: float, quality: str = "", source: str = "", extra: dict[str, Any] | None = None,
                     progress: Callable[[int], None] | None = None) -> MultiAgentDataset:
    """``episodes`` whole episodes of the diagnostic game's ``scenario`` (:mod:`omiga.envs.polygame`), one per
    environment copy. At every step each copy draws one of ``policies`` ((strategy or None, fraction) pairs) with
    the given probabilities: a scripted joint strategy's noise-free action plus Gaussian noise of std ``noise`` on
    every entry, clipped to [-1, 1], or (None) every agent's action uniform in [-1, 1]. How often each was drawn is
    kept in ``metadata.extra["strategy_steps"]``."""
    from omiga.envs.polygame import ENV, PolygameVecEnv, strategy_actions

    if episodes <= 0:
        raise OmigaInputError("episodes", f"must be > 0, got {episodes}")
    fractions = np.asarray([f for _, f in policies], np.float64)
    if not policies or (fractions <= 0).any() or abs(fractions.sum() - 1.0) > 1e-9:
        raise OmigaInputError("policies", f"need fractions > 0 that sum to 1, got {fractions.tolist()}")
    if not noise >= 0:
        raise OmigaInputError("noise", f"must be >= 0, got {noise}")
    env = PolygameVecEnv(scenario, num_envs=episodes)
    game, spec, E = env.game, env.spec, episodes
    planned = np.stack([np.zeros((game.num_agents, game.action_dim)) if name is None else strategy_actions(game, name)
                        for name, _ in policies])   # [K, N, A]; a uniform policy's row is unused
    uniform = np.asarray([name is None for name, _ in policies])
    rng = np.random.default_rng(seed)
    obs, state, _ = env.reset(seed)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("state", "obs", "actions", "reward")}
    drawn = np.zeros(len(policies), np.int64)
    for _ in range(spec.episode_limit):
        k = rng.choice(len(policies), size=E, p=fractions)
        gaussian = planned[k] + noise * rng.standard_normal((E, game.num_agents, game.action_dim))
        random = rng.uniform(-1.0, 1.0, (E, game.num_agents, game.action_dim))
        actions = np.clip(np.where(uniform[k][:, None, None], random, gaussian), -1.0, 1.0).astype(np.float32)
        res = env.step(actions)
        for name, value in (("state", state), ("obs", obs), ("actions", actions), ("reward", res.reward)):
            rows[name].append(value)
        drawn += np.bincount(k, minlength=len(policies))
        obs, state = res.obs, res.state
    H = spec.episode_limit   # the game's rounds: every copy's episode ended at the last step, as terminal
    episode_major = {name: np.swapaxes(np.stack(values), 0, 1).reshape(E * H, *values[0].shape[1:])
                     for name, values in rows.items()}   # [H, E, ...] -> episode after episode
    terminal = np.zeros(E * H, bool)
    terminal[H - 1::H] = True
    counts = {name or "uniform": int(n) for (name, _), n in zip(policies, drawn)}
    meta = DatasetMetadata(env=ENV, scenario=scenario, agent_conf="", obs_mode="local", agent_obsk=None,
                           quality=quality, episode_limit=H, source=source,
                           extra={**(extra or {}), "strategy_steps": counts})
    if progress is not None:
        progress(E)
    return MultiAgentDataset(
        state=episode_major["state"].astype(np.float32), obs=episode_major["obs"].astype(np.float32),
        actions=episode_major["actions"], reward=episode_major["reward"].astype(np.float32), terminal=terminal,
        truncated=np.zeros(E * H, bool), episode_lengths=np.full(E, H, np.int64),
        final_state=res.final_state.astype(np.float32), final_obs=res.final_obs.astype(np.float32),
        obs_sizes=np.asarray(spec.obs_sizes, np.int64), action_sizes=np.asarray(spec.action_sizes, np.int64),
        metadata=meta)


def leading_fraction(dataset: MultiAgentDataset, fraction: float) -> MultiAgentDataset:
    """The leading whole episodes of ``dataset`` that first reach ``fraction`` of its transitions."""
    if not 0 < fraction <= 1:
        raise OmigaInputError("fraction", f"must be in (0, 1], got {fraction}")
    target = fraction * dataset.num_transitions
    k = int(np.searchsorted(np.cumsum(dataset.episode_lengths), target) + 1)
    k = min(max(k, 1), dataset.num_episodes)
    T = int(dataset.episode_lengths[:k].sum())
    arrays = {}
    for name, array in dataset.arrays().items():
        if name in ("obs_sizes", "action_sizes"):
            arrays[name] = array
        elif name in ("episode_lengths", "final_state", "final_obs", "final_avail"):
            arrays[name] = array[:k]
        else:
            arrays[name] = array[:T]
    metadata = dataset.metadata
    if "episode_won" in metadata.extra:
        metadata = DatasetMetadata(**{**metadata.__dict__, "extra": {**metadata.extra, "episode_won": metadata.extra["episode_won"][:k]}})
    return MultiAgentDataset(metadata=metadata, **arrays)


def replay_part_sizes(recipe: dict[str, Any]) -> list[int]:
    """A replay recipe's transitions per policy: its fractions of the budget, rounded (their sum may miss the
    budget by a transition or two)."""
    total = int(recipe["transitions"])
    return [int(round(float(item["fraction"]) * total)) for item in recipe["policies"]]


def run_recipe(task: str, recipe: dict[str, Any], policy_root: Path, quality: str, source: str,
               load_part: Callable[[str], MultiAgentDataset], progress: Callable[[int], None] | None = None
               ) -> MultiAgentDataset:
    """Execute one recipe (see the module docstring); ``load_part`` gives registry datasets by name."""
    from omiga.behaviour.common import load_policy

    kind = recipe.get("kind")
    extra = {"recipe": recipe}
    order = recipe.get("episode_order", "finish")
    if kind == "smax-rollout":
        from omiga.behaviour.smax_mappo import load_smax_policy, smax_map_of

        policy = None if recipe["policy"] is None else load_smax_policy(policy_root / recipe["policy"])
        return smax_rollout(smax_map_of(task), policy, int(recipe["episodes"]), int(recipe["seed"]), quality=quality,
                            source=source, extra=extra, progress=progress)
    if kind == "polygame-rollout":
        from omiga.envs.polygame import scenario_of

        policies = [(item["policy"], float(item["fraction"])) for item in recipe["policies"]]
        return polygame_rollout(scenario_of(task) or task, policies, int(recipe["episodes"]), int(recipe["seed"]),
                                float(recipe["noise_std"]), quality=quality, source=source, extra=extra, progress=progress)
    if kind == "rollout":
        policy = None if recipe["policy"] is None else load_policy(policy_root / recipe["policy"])
        prob = recipe.get("random_action_prob")
        noise = action_noise(recipe.get("noise"))
        return rollout(task, policy, int(recipe["transitions"]), int(recipe["seed"]), quality=quality, source=source,
                       extra=extra, progress=progress, episode_order=order,
                       random_action_prob=None if prob is None else float(prob), noise=noise)
    if kind == "replay":
        seed = int(recipe["seed"])
        parts = [rollout(task, load_policy(policy_root / item["policy"]), n, seed + 1000 * j, quality=quality,
                         source=source, progress=progress, episode_order=order)
                 for j, (item, n) in enumerate(zip(recipe["policies"], replay_part_sizes(recipe))) if n > 0]
        meta = parts[0].metadata
        meta.extra = extra
        return concatenate(parts, meta)
    if kind in ("concat", "mix"):
        frac = float(recipe.get("fraction", 1.0))
        parts = [load_part(name) for name in recipe["parts"]]
        if kind == "mix":
            parts = [leading_fraction(p, frac) for p in parts]
        if all("episode_won" in p.metadata.extra for p in parts):  # SMAX: which episodes were won, kept episode-wise
            extra = {**extra, "episode_won": [w for p in parts for w in p.metadata.extra["episode_won"]]}
        meta = DatasetMetadata(**{**parts[0].metadata.__dict__, "quality": quality, "source": source, "extra": extra})
        return concatenate(parts, meta)
    raise OmigaInputError("recipe", f"unknown recipe kind '{kind}'")


def timed(fn, *args, **kwargs):
    start = time.time()
    out = fn(*args, **kwargs)
    return out, time.time() - start

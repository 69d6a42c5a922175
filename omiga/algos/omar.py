"""OMAR: Offline Multi-Agent RL with Actor Rectification (Pan et al., ICML 2022, "Plan Better Amid
Conservatism"), a baseline of the OMIGA paper's Table 1.

Independent learners (OMAR's setting): every agent i has a twin local critic Q_i^1, Q_i^2 (o_i, a_i)
(:class:`omiga.nets.critics.TwinLocalQ`) trained on the team reward with a CQL penalty, and a policy pi_i
whose policy-gradient step is rectified towards the best action a zeroth-order search finds in Q_i^1.
There is no mixer. Continuous actions (TD3-style, as OMAR's code: deterministic tanh actors, target
actors, no target-policy smoothing and no delayed actor updates):

Critic, per agent (:func:`twin_td_target`, :func:`twin_critic_loss`):

    y_i  = r + gamma (1 - terminal) min_k Q_i^k'(o'_i, pi_i'(o'_i))            (target critics and actor)
    L_Q  = sum_k E_D[ (y_i - Q_i^k(o_i, a_i))^2 ] + alpha * sum_k P_i^k

with P_i^k the CQL(H) penalty on head k (:mod:`omiga.algos.conservative`): logsumexp over 3M proposals
(M uniform, M around pi_i(o_i), M around pi_i(o'_i), all evaluated at o_i) of Q - log p, minus Q at the
data. OMAR's policy proposals are its deterministic action plus N(0, 0.2^2) noise, clipped to [-1, 1]
(:func:`noisy_policy_samples`); log p is that Gaussian's log-density (OMAR's code subtracts the density
itself, not its log: not reproduced). Each agent's penalty is averaged over agents, as its TD loss is, so
every critic head carries alpha against its own TD loss, as in OMAR's code. alpha = 1 (OMAR's code for
HalfCheetah-medium; its 5 for medium-replay and expert applies there as a per-dataset setting,
``PAPER_SETTINGS``).

Actor rectification (:func:`action_search`, :func:`rectified_action`, :func:`policy_objective`): a
cross-entropy search over actions in Q_i^1 (MaMuJoCo settings of OMAR's code: 2 iterations, 20 samples,
5 elites, start N(0, 2^2), samples clipped to [-1, 1], mu and sigma refitted to the elites after each
iteration, the previous iteration's elites kept as candidates) gives a_search; a_hat is the better, by
Q_i^1, of pi_i(o_i) and a_search; then

    L_pi = mean_{i, D}[ tau ||pi_i(o_i) - a_hat||^2 - (1 - tau) Q_i^1(o_i, pi_i(o_i)) + 1e-3 ||pi_i(o_i)||^2 ]

with a_hat fixed and ||.||^2 the mean over the agent's real action dimensions (OMAR's ``F.mse_loss``).
tau = 0.7 (``omar_coe``: OMAR's code for HalfCheetah-medium; 0.9 medium-replay, 0.5 expert, 1.0 random).
As in OMAR's code, the actor step reads the critics after this step's critic update.

Discrete actions (OMAR defines none; the analogue chosen here keeps OMAR's structure): twin Q_i over
actions, the exact CQL penalty over available actions, and a categorical actor. The search is exhaustive:
a_hat = argmax over available actions of Q_i^1(o_i, .). The actor minimises
tau * CE(pi_i, a_hat) - (1 - tau) sum_a pi_i(a | o_i) Q_i^1(o_i, a) (:func:`discrete_policy_objective`:
imitation of the rectified action mixed with maximising the expected Q^1, the two terms of the
continuous loss; there is no action-magnitude term), and the target takes the expectation under the
target actor, y_i = r + gamma (1 - terminal) min_k sum_a pi_i'(a | o'_i) Q_i^k'(o'_i, a), over the
available actions. Acting: the actor's most likely available action (or a sample).

``compat='lineage'`` is not the method: the public OMAR code behind the paper's numbers (the OMIGA authors'
port, published with vietbt/ComaDICE) never used the refitted search distribution: every iteration draws
fresh N(0, 2^2) samples clipped to +-1, which are mostly saturated (|a| = 1), so a_hat is usually a corner
of the action box. 'lineage' reproduces exactly that (elites are still carried over); it changes nothing
for discrete actions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from flax import struct

from omiga.algos.base import Batch, LearnerSpec, Metrics, Params, adam, apply_gradients, soft_update
from omiga.algos.conservative import cql_penalty, cql_proposals, discrete_cql_penalty
from omiga.algos.config import OmarConfig
from omiga.nets.critics import Actor, DeterministicActor, LocalQ, TwinLocalQ, actor_action, twin_head_params
from omiga.nets.policies import categorical_mode, masked_logits

_LOG_2PI = math.log(2.0 * math.pi)  # a Python float: jnp here would start JAX's backend at import


class OmarState(struct.PyTreeNode):
    params: dict[str, Params]   # q (twin), policy
    target: dict[str, Params]   # q, policy
    opt: dict[str, Any]         # critic, policy
    step: jnp.ndarray


# ----------------------------------------------------------------------------------------- equations
def twin_td_target(reward: jnp.ndarray, terminal: jnp.ndarray, gamma: float, next_q: jnp.ndarray) -> jnp.ndarray:
    """y_i = r + gamma (1 - terminal) min_k Q_i^k'(o'_i, a'_i): next_q [2, B, N] -> [B, N]."""
    return reward[:, None] + gamma * (1.0 - terminal[:, None]) * jnp.min(next_q, axis=0)


def twin_critic_loss(y: jnp.ndarray, q_data: jnp.ndarray, penalties: jnp.ndarray,
                     alpha: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(L_Q, TD part): sum_k mean[(y - Q^k)^2] + alpha sum_k P^k, with q_data [2, B, N], penalties [2]."""
    td = jnp.sum(jnp.mean((y[None] - q_data) ** 2, axis=(1, 2)))
    return td + alpha * jnp.sum(penalties), td


def noisy_policy_samples(key: jax.Array, action: jnp.ndarray, num: int, noise: float,
                         action_mask: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """OMAR's CQL policy proposals: clip(pi(o) + eps, -1, 1), eps ~ N(0, noise^2), with log N(eps; 0, noise^2)
    over the real action dimensions -> ([num, B, N, A], [num, B, N])."""
    eps = noise * jax.random.normal(key, (num, *action.shape))
    log_density = jnp.sum((-0.5 * (eps / noise) ** 2 - jnp.log(noise) - 0.5 * _LOG_2PI) * action_mask, axis=-1)
    return jnp.clip(action + eps, -1.0, 1.0) * action_mask, log_density


def action_search(key: jax.Array, q1: Callable[[jnp.ndarray], jnp.ndarray], shape: tuple[int, ...],
                  action_mask: jnp.ndarray, iters: int, samples: int, elites: int, sigma: float,
                  refit: bool) -> tuple[jnp.ndarray, jnp.ndarray]:
    """OMAR's cross-entropy search for argmax_a Q^1(o, a), per agent and row -> (a_search [B, N, A], Q^1 [B, N]).

    ``q1`` maps actions [S, B, N, A] to values [S, B, N]. Each iteration samples ``samples`` actions from
    N(mu, sigma^2) clipped to [-1, 1], adds the previous elites, keeps the ``elites`` best and (``refit``)
    sets mu, sigma to their mean and (unbiased) std. Without ``refit`` (the lineage) every iteration samples
    N(0, sigma0^2). The result is the best candidate of the last iteration.
    """
    mu, std = jnp.zeros(shape), jnp.full(shape, sigma)
    elite_actions = elite_values = None
    for iteration in range(iters):  # a few (2) iterations of whole-batch work, unrolled
        key, sub = jax.random.split(key)
        actions = jnp.clip(mu + std * jax.random.normal(sub, (samples, *shape)), -1.0, 1.0) * action_mask
        values = q1(actions)
        if iteration:
            actions = jnp.concatenate([actions, elite_actions])
            values = jnp.concatenate([values, elite_values])
        top, index = jax.lax.top_k(jnp.moveaxis(values, 0, -1), elites)     # [B, N, E], best first
        elite_values = jnp.moveaxis(top, -1, 0)
        elite_actions = jnp.take_along_axis(actions, jnp.moveaxis(index, -1, 0)[..., None], axis=0)
        if refit:
            mu, std = jnp.mean(elite_actions, axis=0), jnp.std(elite_actions, axis=0, ddof=1)
    return elite_actions[0], elite_values[0]


def rectified_action(policy_action: jnp.ndarray, policy_value: jnp.ndarray, search_action: jnp.ndarray,
                     search_value: jnp.ndarray) -> jnp.ndarray:
    """a_hat: the search's action where its Q^1 beats the policy's, else the policy's (ties: the policy)."""
    return jax.lax.stop_gradient(jnp.where((search_value > policy_value)[..., None], search_action, policy_action))


def policy_objective(policy_action: jnp.ndarray, a_hat: jnp.ndarray, q_policy: jnp.ndarray,
                     action_mask: jnp.ndarray, coe: float, l2: float) -> jnp.ndarray:
    """L_pi = mean[ tau ||pi(o) - a_hat||^2 - (1 - tau) Q^1(o, pi(o)) + l2 ||pi(o)||^2 ], ||.||^2 per agent the
    mean over its real action dimensions."""
    dims = jnp.sum(action_mask, axis=-1)
    mimic = jnp.sum(((policy_action - a_hat) * action_mask) ** 2, axis=-1) / dims
    magnitude = jnp.sum((policy_action * action_mask) ** 2, axis=-1) / dims
    return jnp.mean(coe * mimic - (1.0 - coe) * q_policy + l2 * magnitude)


def discrete_policy_objective(logits: jnp.ndarray, avail: jnp.ndarray | None, a_hat: jnp.ndarray,
                              q1_all: jnp.ndarray, coe: float) -> jnp.ndarray:
    """L_pi = mean[ -tau log pi(a_hat | o) - (1 - tau) sum_{a available} pi(a | o) Q^1(o, a) ], Q^1 fixed."""
    log_probs = jax.nn.log_softmax(masked_logits(logits, avail), axis=-1)
    imitation = -jnp.take_along_axis(log_probs, a_hat[..., None], axis=-1)[..., 0]
    q1 = jax.lax.stop_gradient(q1_all if avail is None else jnp.where(avail, q1_all, 0.0))
    expected_q = jnp.sum(jnp.exp(log_probs) * q1, axis=-1)
    return jnp.mean(coe * imitation - (1.0 - coe) * expected_q)


# ------------------------------------------------------------------------------------------ learner
class Omar:
    """OMAR on the :class:`omiga.algos.base.Learner` interface."""

    name: ClassVar[str] = "omar"
    return_estimates: ClassVar[tuple[str, ...]] = ("q_mean",)  # each independent Q_i is trained on the team reward

    def __init__(self, spec: LearnerSpec, config: OmarConfig = OmarConfig()):
        self.spec, self.config = spec, config
        c, n = config, spec.num_agents
        self.q_net = TwinLocalQ(c.hidden, n, spec.action_dim, spec.discrete, c.shared_params, c.compute_dtype)
        self.q1_net = LocalQ(c.hidden, n, spec.action_dim, spec.discrete, c.shared_params, c.compute_dtype)
        if spec.discrete:
            self.actor: Any = Actor(c.hidden, n, spec.action_dim, True, c.shared_params, c.compute_dtype)
        else:
            self.actor = DeterministicActor(c.hidden, n, spec.action_dim, c.shared_params, c.compute_dtype)
        self.critic_opt = adam(c.q_lr, c.grad_clip)
        self.policy_opt = adam(c.policy_lr, c.grad_clip)
        self.action_mask = jnp.asarray(spec.action_mask())

    def init(self, key: jax.Array) -> OmarState:
        s = self.spec
        obs = jnp.zeros((1, s.num_agents, s.obs_dim))
        actions = jnp.zeros((1, s.num_agents), jnp.int32) if s.discrete else jnp.zeros((1, s.num_agents, s.action_dim))
        kq, kp = jax.random.split(key)
        params = {"q": self.q_net.init(kq, obs, actions), "policy": self.actor.init(kp, obs)}
        opt = {"critic": self.critic_opt.init(params["q"]), "policy": self.policy_opt.init(params["policy"])}
        return OmarState(params=params, target=dict(params), opt=opt, step=jnp.zeros((), jnp.int32))

    def _mu(self, policy: Params, obs: jnp.ndarray) -> jnp.ndarray:
        """The deterministic action pi_i(o_i), padded dimensions zero."""
        return self.actor.apply(policy, obs) * self.action_mask

    def _q1_at(self, q_params: Params, obs: jnp.ndarray) -> Callable[[jnp.ndarray], jnp.ndarray]:
        """actions [S, B, N, A] -> Q_i^1(o_i, a) [S, B, N] at the batch's observations (head 1 alone; the
        observations' part of its first layer computed once for all S actions)."""
        q1 = twin_head_params(q_params, 0)
        return lambda actions: self.q1_net.apply(q1, obs, actions)

    def _next_q(self, target: dict[str, Params], batch: Batch) -> jnp.ndarray:
        """Both target heads at the target actor's next action [2, B, N]; discrete: its expectation under pi'."""
        if not self.spec.discrete:
            return self.q_net.apply(target["q"], batch.next_obs, self._mu(target["policy"], batch.next_obs))
        next_pi = jax.nn.softmax(masked_logits(self.actor.apply(target["policy"], batch.next_obs), batch.next_avail))
        next_q_all = self.q_net.apply(target["q"], batch.next_obs, None)            # [2, B, N, K]
        if batch.next_avail is not None:  # unavailable actions: no probability, and no value read
            next_q_all = jnp.where(batch.next_avail, next_q_all, 0.0)
        return jnp.sum(next_pi * next_q_all, axis=-1)

    def _critic_loss(self, policy: Params, batch: Batch, y: jnp.ndarray,
                     key: jax.Array) -> Callable[[Params], tuple[jnp.ndarray, tuple]]:
        """L_Q as a function of the twin critic's parameters (CQL proposals drawn once, from ``key``)."""
        c = self.config
        if self.spec.discrete:
            def discrete_loss(q_params: Params):
                q_all = self.q_net.apply(q_params, batch.obs, None)                  # [2, B, N, K]
                index = jnp.broadcast_to(batch.actions[None, ..., None].astype(jnp.int32), (*q_all.shape[:-1], 1))
                q_data = jnp.take_along_axis(q_all, index, axis=-1)[..., 0]
                penalties = jnp.mean(jax.vmap(discrete_cql_penalty, in_axes=(0, None, 0))(q_all, batch.avail, q_data),
                                     axis=-1)   # averaged over the agents, as their TD losses are
                loss, td = twin_critic_loss(y, q_data, penalties, c.cql_alpha)
                return loss, (td, jnp.mean(penalties), q_data)
            return discrete_loss

        proposals, log_density = cql_proposals(
            key, batch.obs, batch.next_obs, c.cql_samples, self.action_mask,
            lambda k, obs: noisy_policy_samples(k, self._mu(policy, obs), c.cql_samples, c.cql_noise, self.action_mask))
        actions = jnp.concatenate([batch.actions[None], proposals])   # the data's and the 3M proposals: one call

        def continuous_loss(q_params: Params):
            q = self.q_net.apply(q_params, batch.obs, actions)                       # [2, 1 + 3M, B, N]
            q_data = q[:, 0]
            penalties = jnp.mean(jax.vmap(cql_penalty, in_axes=(0, None, 0))(q[:, 1:], log_density, q_data),
                                 axis=-1)   # averaged over the agents, as their TD losses are
            loss, td = twin_critic_loss(y, q_data, penalties, c.cql_alpha)
            return loss, (td, jnp.mean(penalties), q_data)
        return continuous_loss

    def _policy_loss(self, policy: Params, q_params: Params, batch: Batch,
                     key: jax.Array) -> tuple[Callable[[Params], jnp.ndarray], jnp.ndarray]:
        """L_pi as a function of the actor's parameters, with a_hat found in ``q_params``' Q^1; also the
        fraction of (row, agent) pairs where a_hat is not the policy's own action."""
        c = self.config
        if self.spec.discrete:
            q1_all = self.q1_net.apply(twin_head_params(q_params, 0), batch.obs, None)
            a_hat = categorical_mode(q1_all, batch.avail)   # exhaustive search over the available actions
            greedy = categorical_mode(self.actor.apply(policy, batch.obs), batch.avail)
            return (lambda p: discrete_policy_objective(self.actor.apply(p, batch.obs), batch.avail, a_hat, q1_all,
                                                        c.omar_coe)), jnp.mean((a_hat != greedy).astype(jnp.float32))

        q1 = self._q1_at(q_params, batch.obs)
        policy_action = self._mu(policy, batch.obs)
        search_action, search_value = action_search(key, q1, policy_action.shape, self.action_mask, c.search_iters,
                                                    c.search_samples, c.search_elites, c.search_sigma,
                                                    refit=c.compat != "lineage")
        a_hat = rectified_action(policy_action, q1(policy_action[None])[0], search_action, search_value)

        def continuous_loss(p: Params) -> jnp.ndarray:
            action = self._mu(p, batch.obs)
            return policy_objective(action, a_hat, q1(action[None])[0], self.action_mask, c.omar_coe, c.action_l2)
        return continuous_loss, jnp.mean(jnp.any(a_hat != policy_action, axis=-1).astype(jnp.float32))

    def update(self, state: OmarState, batch: Batch, key: jax.Array) -> tuple[OmarState, Metrics]:
        c = self.config
        params, target = state.params, state.target
        k_cql, k_search = jax.random.split(key)

        y = twin_td_target(batch.reward, batch.terminal, c.gamma, self._next_q(target, batch))
        critic_loss = self._critic_loss(params["policy"], batch, y, k_cql)
        (q_loss, (td, penalty, q_data)), q_grads = jax.value_and_grad(critic_loss, has_aux=True)(params["q"])
        q_params, critic_opt, critic_norm = apply_gradients(self.critic_opt, params["q"], state.opt["critic"], q_grads)

        # The actor step reads the critics just updated (OMAR's order).
        policy_loss, rectified = self._policy_loss(params["policy"], q_params, batch, k_search)
        pi_loss, policy_grads = jax.value_and_grad(policy_loss)(params["policy"])
        policy, policy_opt, policy_norm = apply_gradients(self.policy_opt, params["policy"], state.opt["policy"],
                                                          policy_grads)
        new_params = {"q": q_params, "policy": policy}
        metrics = {"q_loss": q_loss, "td_loss": td, "cql_penalty": penalty, "policy_loss": pi_loss,
                   "q_mean": jnp.mean(q_data), "target_mean": jnp.mean(y), "rectified_fraction": rectified,
                   "critic_grad_norm": critic_norm, "policy_grad_norm": policy_norm}
        new_state = OmarState(params=new_params, target=soft_update(target, new_params, c.tau),
                              opt={"critic": critic_opt, "policy": policy_opt}, step=state.step + 1)
        return new_state, metrics

    def policy_params(self, state: OmarState) -> Params:
        return state.params["policy"]

    def act(self, policy_params: Params, obs: jnp.ndarray, avail: jnp.ndarray | None, key: jax.Array,
            deterministic: bool) -> jnp.ndarray:
        if self.spec.discrete:
            return actor_action(True, self.actor.apply(policy_params, obs), avail, self.action_mask, key, deterministic)
        return self._mu(policy_params, obs)  # a deterministic policy: evaluation and sampling alike

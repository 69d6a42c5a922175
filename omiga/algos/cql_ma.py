"""CQL-MA: conservative Q-learning on a value-decomposed global Q (the OMAR / OMIGA papers' baseline).

Method: CQL (Kumar et al., NeurIPS 2020) applied to local critics Q_i(o_i, a_i) that are mixed by the
same non-negative mixer as OMIGA (:class:`omiga.nets.mixer.StateMixer`):

    Q_tot(o, a) = sum_i w_i(s) Q_i(o_i, a_i) + b(s),   w_i >= 0.

Continuous actions have twin critics, as CQL: two local heads Q_i^1, Q_i^2 (:class:`omiga.nets.critics.TwinLocalQ`)
mixed by one mixer, Q_tot^k = sum_i w_i Q_i^k + b (the mixer reads the state only, so it is no action-value
estimate that the minimum could correct; BCQ-MA and ICQ share theirs likewise). Critic (both heads and the
mixer), one loss (:func:`critic_loss_terms`):

    L_Q = sum_k E_D[ (y - Q_tot^k(o, a))^2 ] + alpha * sum_k P^k,
    y   = r + gamma (1 - terminal) [ sum_i w'_i min_k Q_i^k'(o'_i, a'_i) + b' ]   (:func:`td_target`, target Q and mixer)

with P^k the CQL(H) penalty of head k, summed over agents, so that every local critic Q_i^k carries alpha, as
CQL's critic does (:mod:`omiga.algos.conservative`):

    P^k = sum_i mean_D[ logsumexp_j (Q_i^k(o_i, a_j) - log p(a_j)) - Q_i^k(o_i, a_i) ]

over 3M proposals a_j: M uniform on [-1, 1]^A_i, M from pi_i(.|o_i) and M from pi_i(.|o'_i) (evaluated at
o_i; the importance-sampled form of the CQL paper's appendix and reference code). alpha = 1 (the OMAR and
OMIGA papers' CQL-MA; OMAR's code's 5 on HalfCheetah medium-replay and expert is a per-dataset setting,
``PAPER_SETTINGS``). The mixer's b is not inside any logsumexp: the penalty regularises Q_i only.

Continuous actions: a tanh-Gaussian actor per agent improves on the mixed critic, SAC-style as in CQL
(:func:`policy_objective`), with a' ~ pi(.|o') in the target and no entropy term in the target
(``deterministic_backup=True``, the CQL reference code's default, its eq. 3):

    L_pi  = E_D[ sum_i beta_i log pi_i(a~_i | o_i) - [ sum_i w_i min_k Q_i^k(o_i, a~_i) + b ] ],
                a~ ~ pi(.|o) reparameterised, w and b fixed
    L_beta = -E_D[ log beta_i (log pi_i(a~_i | o_i) + Hbar_i) ]          (:func:`temperature_objective`)

For its first ``bc_warm_start_steps`` (40k, CQL's MuJoCo ``policy_eval_start``) the actor is trained by
behaviour cloning instead, with the same entropy term (:func:`bc_warm_start_objective`):

    L_pi^BC = E_D[ sum_i beta_i log pi_i(a~_i | o_i) - sum_i log pi_i(a_i | o_i) ]

chosen inside the jitted update by the state's step. The entropy temperatures beta_i are learned per agent by
automatic entropy tuning as in the CQL paper (SAC's rule, target entropy Hbar_i = -A_i, log beta_i initialised
at 0 as in CQL's code). The actor's loss and the critic's loss both read the networks as they are before this
step's updates (the CQL code's order).

Discrete actions: one critic Q_i(o_i, .) over actions (as CQL's discrete DQN variant), no actor: the policy is
greedy, argmax over the available actions of Q_i (sampled acting is greedy too). The penalty's logsumexp runs
exactly over the available actions, summed over agents as on continuous actions. The target is double-Q style: a'_i = argmax over available actions of the online Q_i(o'_i, .),
evaluated by the target Q_i and mixed by the target mixer (as pymarl's QMIX with ``double_q``; the OMIGA
paper is silent on discrete CQL-MA).

``compat='lineage'`` is not the method: it reproduces the public code behind the paper's CQL-MA numbers (the
OMIGA authors' CQL-MA, published with vietbt/ComaDICE): one critic, no BC warm start (its ``_bc_iteration`` is
-1), and a penalty that puts the mixer inside, b included once per agent, and subtracts no proposal densities
(:func:`lineage_penalty`):

    P_lineage = mean_D[ sum_i logsumexp_j (w_i Q_i(o_i, a_j) + b) ] - mean_D[ Q_tot(o, a) ]

Its gradient in b is N - 1 for N agents, so b drifts down without bound for N >= 2.
"""

from __future__ import annotations

from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from flax import struct

from omiga.algos.base import Batch, LearnerSpec, Metrics, Params, adam, apply_gradients, soft_update
from omiga.algos.conservative import cql_penalty, cql_proposals, discrete_cql_penalty, masked_logsumexp
from omiga.algos.omiga import td_target
from omiga.algos.config import CQLMAConfig
from omiga.nets.critics import Actor, LocalQ, TwinLocalQ, actor_action, actor_log_prob
from omiga.nets.mixer import StateMixer, mix
from omiga.nets.policies import categorical_mode, split_gaussian_head, tanh_gaussian_sample_with_log_prob


class CQLMAState(struct.PyTreeNode):
    params: dict[str, Params]   # q (twin on continuous actions), mixer (+ policy, log_temperature [N] if continuous)
    target: dict[str, Params]   # q, mixer
    opt: dict[str, Any]         # critic (q + mixer) (+ policy, temperature)
    step: jnp.ndarray


# ----------------------------------------------------------------------------------------- equations
def critic_loss_terms(y: jnp.ndarray, q_tot: jnp.ndarray, penalty: jnp.ndarray,
                      alpha: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(L_Q, TD part) with L_Q = sum_k mean[(y - Q_tot^k)^2] + alpha * P: ``q_tot`` [K, B] (K critics) or [B]
    (one), ``y`` [B], ``penalty`` the heads' penalties summed."""
    td = jnp.sum(jnp.mean((y - q_tot) ** 2, axis=-1))
    return td + alpha * penalty, td


def lineage_penalty(mixed_logsumexp: jnp.ndarray, q_tot: jnp.ndarray) -> jnp.ndarray:
    """The lineage's penalty mean_D[ sum_i logsumexp_j (w_i Q_i(a_j) + b) ] - mean_D[ Q_tot(a_data) ].

    ``mixed_logsumexp`` [B, N] is each agent's logsumexp of its mixed values, b included; not CQL.
    """
    return jnp.mean(jnp.sum(mixed_logsumexp, axis=-1)) - jnp.mean(q_tot)


def policy_objective(temperature: jnp.ndarray, log_prob: jnp.ndarray, q_tot: jnp.ndarray) -> jnp.ndarray:
    """L_pi = mean_D[ sum_i beta_i log pi_i(a~_i | o_i) - Q_tot(o, a~) ]."""
    return jnp.mean(jnp.sum(temperature * log_prob, axis=-1) - q_tot)


def bc_warm_start_objective(temperature: jnp.ndarray, log_prob: jnp.ndarray,
                            data_log_prob: jnp.ndarray) -> jnp.ndarray:
    """L_pi^BC = mean_D[ sum_i beta_i log pi_i(a~_i | o_i) - sum_i log pi_i(a_i | o_i) ] (CQL's warm start)."""
    return jnp.mean(jnp.sum(temperature * log_prob - data_log_prob, axis=-1))


def temperature_objective(log_temperature: jnp.ndarray, log_prob: jnp.ndarray,
                          target_entropy: jnp.ndarray) -> jnp.ndarray:
    """L_beta = -mean_D[ sum_i log beta_i (log pi_i + Hbar_i) ] with log pi held fixed (SAC's rule)."""
    return -jnp.mean(jnp.sum(log_temperature * jax.lax.stop_gradient(log_prob + target_entropy), axis=-1))


# ------------------------------------------------------------------------------------------ learner
class CQLMA:
    """CQL-MA on the :class:`omiga.algos.base.Learner` interface."""

    name: ClassVar[str] = "cql-ma"
    return_estimates: ClassVar[tuple[str, ...]] = ("q_tot",)

    def __init__(self, spec: LearnerSpec, config: CQLMAConfig = CQLMAConfig()):
        self.spec, self.config = spec, config
        c, n = config, spec.num_agents
        # twin critics on continuous actions (CQL's); one where CQL has one (discrete) or the lineage had one
        self.twin = not spec.discrete and c.compat != "lineage"
        critic = TwinLocalQ if self.twin else LocalQ
        self.q_net = critic(c.hidden, n, spec.action_dim, spec.discrete, c.shared_params, c.compute_dtype)
        self.warm_start_steps = 0 if c.compat == "lineage" else c.bc_warm_start_steps
        self.mixer = StateMixer(n, c.mixer_hidden, c.compute_dtype)
        self.critic_opt = adam(c.q_lr, c.grad_clip)
        self.action_mask = jnp.asarray(spec.action_mask())
        if not spec.discrete:  # discrete CQL-MA is greedy in Q: no actor
            self.actor = Actor(c.hidden, n, spec.action_dim, False, c.shared_params, c.compute_dtype)
            self.policy_opt = adam(c.policy_lr, c.grad_clip)
            self.temperature_opt = adam(c.temperature_lr, c.grad_clip)
            self.target_entropy = -jnp.sum(self.action_mask, axis=-1)  # [N]: -A_i, SAC's default

    def init(self, key: jax.Array) -> CQLMAState:
        s = self.spec
        obs = jnp.zeros((1, s.num_agents, s.obs_dim))
        actions = jnp.zeros((1, s.num_agents), jnp.int32) if s.discrete else jnp.zeros((1, s.num_agents, s.action_dim))
        kq, km, kp = jax.random.split(key, 3)
        params = {"q": self.q_net.init(kq, obs, actions), "mixer": self.mixer.init(km, jnp.zeros((1, s.state_dim)), obs)}
        opt = {"critic": self.critic_opt.init({"q": params["q"], "mixer": params["mixer"]})}
        if not s.discrete:
            params["policy"] = self.actor.init(kp, obs)
            params["log_temperature"] = jnp.zeros((s.num_agents,))
            opt["policy"] = self.policy_opt.init(params["policy"])
            opt["temperature"] = self.temperature_opt.init(params["log_temperature"])
        target = {"q": params["q"], "mixer": params["mixer"]}
        return CQLMAState(params=params, target=target, opt=opt, step=jnp.zeros((), jnp.int32))

    def _policy_samples(self, policy: Params, key: jax.Array, obs: jnp.ndarray,
                        num: int) -> tuple[jnp.ndarray, jnp.ndarray]:
        """``num`` reparameterised samples of pi(.|o) and their log-densities: [num, B, N, A], [num, B, N]."""
        return self._samples_of(self.actor.apply(policy, obs), key, num)

    def _samples_of(self, out: jnp.ndarray, key: jax.Array, num: int) -> tuple[jnp.ndarray, jnp.ndarray]:
        """``num`` samples and log-densities of the tanh-Gaussian with the actor's output ``out``."""
        mean, log_std = split_gaussian_head(out)
        shape = (num, *mean.shape)
        return tanh_gaussian_sample_with_log_prob(key, jnp.broadcast_to(mean, shape), jnp.broadcast_to(log_std, shape),
                                                  self.action_mask)

    def _heads(self, q_params: Params, obs: jnp.ndarray, actions: jnp.ndarray) -> jnp.ndarray:
        """Every continuous critic head's Q_i^k(o_i, a_i) -> [K, ..., N] (K = 2 twins, or the lineage's 1)."""
        q = self.q_net.apply(q_params, obs, actions)
        return q if self.twin else q[None]

    def _q_at(self, q_params: Params, obs: jnp.ndarray, actions: jnp.ndarray) -> jnp.ndarray:
        """Q_i^k(o_i, a_j) for sampled actions [M, B, N, A] at the batch's observations -> [K, M, B, N] (the
        observations' part of the first layer computed once for all M actions)."""
        return self._heads(q_params, obs, actions)

    def update(self, state: CQLMAState, batch: Batch, key: jax.Array) -> tuple[CQLMAState, Metrics]:
        if self.spec.discrete:
            return self._update_discrete(state, batch)
        return self._update_continuous(state, batch, key)

    def _critic_step(self, state: CQLMAState, critic_loss) -> tuple[dict[str, Params], Any, Metrics]:
        critic = {"q": state.params["q"], "mixer": state.params["mixer"]}
        (loss, (td, penalty, q_tot, q_data, b)), grads = jax.value_and_grad(critic_loss, has_aux=True)(critic)
        critic, critic_opt, norm = apply_gradients(self.critic_opt, critic, state.opt["critic"], grads)
        metrics = {"q_loss": loss, "td_loss": td, "cql_penalty": penalty, "q_tot": jnp.mean(q_tot),
                   "q_mean": jnp.mean(q_data), "b_mean": jnp.mean(b), "critic_grad_norm": norm}
        return critic, critic_opt, metrics

    def _update_continuous(self, state: CQLMAState, batch: Batch, key: jax.Array) -> tuple[CQLMAState, Metrics]:
        c = self.config
        params, target = state.params, state.target
        k_next, k_cql, k_pi = jax.random.split(key, 3)

        next_actions, _ = self._policy_samples(params["policy"], k_next, batch.next_obs, 1)
        next_w, next_b = self.mixer.apply(target["mixer"], batch.next_state, batch.next_obs)
        next_q = jnp.min(self._heads(target["q"], batch.next_obs, next_actions[0]), axis=0)   # per agent, over heads
        y = td_target(batch.reward, batch.terminal, c.gamma, mix(next_w, next_q, next_b))
        proposals, log_density = cql_proposals(
            k_cql, batch.obs, batch.next_obs, c.cql_samples, self.action_mask,
            lambda k, obs: self._policy_samples(params["policy"], k, obs, c.cql_samples))
        actions = jnp.concatenate([batch.actions[None], proposals])   # the data's and the 3M proposals: one call

        def critic_loss(critic: dict[str, Params]):
            w, b = self.mixer.apply(critic["mixer"], batch.state, batch.obs)
            q = self._q_at(critic["q"], batch.obs, actions)                         # [K, 1 + 3M, B, N]
            q_data, q_proposals = q[:, 0], q[:, 1:]                                 # [K, B, N], [K, 3M, B, N]
            q_tot = mix(w, q_data, b)                                               # [K, B]
            if c.compat == "lineage":  # one head
                penalty = lineage_penalty(jax.nn.logsumexp(w * q_proposals[0] + b[:, None], axis=0), q_tot[0])
            else:  # every head's every local critic carries alpha
                penalty = jnp.sum(jax.vmap(cql_penalty, in_axes=(0, None, 0))(q_proposals, log_density, q_data))
            loss, td = critic_loss_terms(y, q_tot, penalty, c.cql_alpha)
            return loss, (td, penalty, q_tot, q_data, b)

        w, b = self.mixer.apply(params["mixer"], batch.state, batch.obs)
        temperature = jnp.exp(params["log_temperature"])
        warm_start = state.step < self.warm_start_steps   # a traced flag: one program for the whole scan

        def policy_loss(policy: Params) -> tuple[jnp.ndarray, jnp.ndarray]:
            out = self.actor.apply(policy, batch.obs)
            actions, log_prob = self._samples_of(out, k_pi, 1)
            q_tot = mix(w, jnp.min(self._heads(params["q"], batch.obs, actions[0]), axis=0), b)
            data_log_prob = actor_log_prob(False, out, batch.actions, None, self.action_mask)
            loss = jnp.where(warm_start, bc_warm_start_objective(temperature, log_prob[0], data_log_prob),
                             policy_objective(temperature, log_prob[0], q_tot))
            return loss, log_prob[0]

        (pi_loss, log_prob), policy_grads = jax.value_and_grad(policy_loss, has_aux=True)(params["policy"])
        temp_loss, temp_grads = jax.value_and_grad(temperature_objective)(params["log_temperature"], log_prob,
                                                                          self.target_entropy)
        critic, critic_opt, metrics = self._critic_step(state, critic_loss)
        policy, policy_opt, policy_norm = apply_gradients(self.policy_opt, params["policy"], state.opt["policy"],
                                                          policy_grads)
        log_temperature, temperature_opt, _ = apply_gradients(self.temperature_opt, params["log_temperature"],
                                                              state.opt["temperature"], temp_grads)
        new_params = {"q": critic["q"], "mixer": critic["mixer"], "policy": policy, "log_temperature": log_temperature}
        metrics.update({"policy_loss": pi_loss, "temperature_loss": temp_loss, "temperature": jnp.mean(temperature),
                        "entropy": -jnp.mean(log_prob), "policy_grad_norm": policy_norm,
                        "bc_warm_start": warm_start.astype(jnp.float32)})
        new_state = CQLMAState(params=new_params, target=soft_update(target, critic, c.tau),
                               opt={"critic": critic_opt, "policy": policy_opt, "temperature": temperature_opt},
                               step=state.step + 1)
        return new_state, metrics

    def _update_discrete(self, state: CQLMAState, batch: Batch) -> tuple[CQLMAState, Metrics]:
        c = self.config
        params, target = state.params, state.target

        # Double-Q target: the online Q_i picks a'_i among the available actions, the target Q_i rates it.
        next_actions = categorical_mode(self.q_net.apply(params["q"], batch.next_obs, None), batch.next_avail)
        next_w, next_b = self.mixer.apply(target["mixer"], batch.next_state, batch.next_obs)
        next_q = self.q_net.apply(target["q"], batch.next_obs, next_actions)
        y = td_target(batch.reward, batch.terminal, c.gamma, mix(next_w, next_q, next_b))

        def critic_loss(critic: dict[str, Params]):
            w, b = self.mixer.apply(critic["mixer"], batch.state, batch.obs)
            q_all = self.q_net.apply(critic["q"], batch.obs, None)
            q_data = jnp.take_along_axis(q_all, batch.actions[..., None].astype(jnp.int32), axis=-1)[..., 0]
            q_tot = mix(w, q_data, b)
            if c.compat == "lineage":
                penalty = lineage_penalty(masked_logsumexp(w[..., None] * q_all + b[:, None, None], batch.avail), q_tot)
            else:  # summed over agents: every local critic carries alpha
                penalty = jnp.sum(discrete_cql_penalty(q_all, batch.avail, q_data))
            loss, td = critic_loss_terms(y, q_tot, penalty, c.cql_alpha)
            return loss, (td, penalty, q_tot, q_data, b)

        critic, critic_opt, metrics = self._critic_step(state, critic_loss)
        new_state = CQLMAState(params=critic, target=soft_update(target, critic, c.tau), opt={"critic": critic_opt},
                               step=state.step + 1)
        return new_state, metrics

    def policy_params(self, state: CQLMAState) -> Params:
        return state.params["q"] if self.spec.discrete else state.params["policy"]

    def act(self, policy_params: Params, obs: jnp.ndarray, avail: jnp.ndarray | None, key: jax.Array,
            deterministic: bool) -> jnp.ndarray:
        if self.spec.discrete:  # greedy over the available actions, sampled or not
            return categorical_mode(self.q_net.apply(policy_params, obs, None), avail)
        out = self.actor.apply(policy_params, obs)
        return actor_action(False, out, None, self.action_mask, key, deterministic)

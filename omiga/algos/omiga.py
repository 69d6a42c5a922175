"""OMIGA: Offline Multi-agent RL with Implicit Global-to-local value regularisation (Wang et al., NeurIPS 2023).

Per agent i: local Q_i(o_i, a_i), local V_i(o_i), policy pi_i(a_i | o_i). A mixer gives w_i(o) >= 0
and b(o), and decomposes both global values with the same weights:

    Q_tot(o, a) = sum_i w_i(o) Q_i(o_i, a_i) + b(o)        V_tot(o) = sum_i w_i(o) V_i(o_i) + b(o)

Each gradient step minimises three in-sample losses (the paper's Algorithm 1):

1. local values (implicit V objective, eq. :func:`v_objective`)
       L_V = E_D[ exp(w_i (Q_i - V_i) / alpha) + w_i V_i / alpha ]
   whose minimiser satisfies E_mu[ exp(w_i (Q_i - V_i) / alpha) ] = 1; Q_i and w come from the targets.
2. local Q, w and b (TD on the decomposed global Q, eq. :func:`td_target`)
       L_Q = E_D[ (r + gamma (1 - terminal) V_tot'(o') - Q_tot(o, a))^2 ]   with target V and mixer.
3. policies (advantage-weighted regression, eq. :func:`policy_weights`, :func:`weighted_log_likelihood`)
       L_pi = -E_D[ exp(w_i (Q_i - V_i) / alpha) log pi_i(a_i | o_i) ]   with the weights held fixed.

Continuous pi_i is by default a Laplace, a ~ Laplace(tanh(mean), b), whose weighted fit puts tanh(mean) at the
data's weighted median action (``policy_distribution``; the authors' code fitted a tanh-Gaussian, which fails on data
with many actions at exactly +-1, and IQL's Gaussian fits the weighted mean, which a share of random actions pulls
away: docs/algorithms/policy.md).
The mixer reads the raw global state (``mixer_input``; the authors' code fed it the agents' views concatenated,
through one hidden layer shared by w and b: ``mixer_input="views"``, ``mixer_shared_hidden``). What each of the
authors' choices changes on data with headroom: docs/algorithms/omiga.md.
With ``alpha="auto"`` the temperature is set in the rewards' own unit (eq. :func:`auto_temperature`):
       alpha = alpha_0 sigma_r,   sigma_r^2 = the mean over the updates so far of each batch's reward variance
   (an estimate of the data's per-step reward variance, kept in :class:`OmigaAutoState`): alpha weighs a per-step
   penalty against per-step rewards, so rewards x c give alpha x c, and Q_i - V_i x c the same weights
   (docs/algorithms/omiga.md, "Choosing alpha from the data").
Targets for Q, V and the mixer follow by Polyak averaging (tau). Ablations (``weighting``):
``"global"`` (OMIGA), ``"none"`` (``omiga-w/o-w``: w = 1 in the V objective and the policy weight; the
mixer still decomposes Q_tot for the TD loss) and ``"local"`` (``omiga-local-w``: w_i from o_i only).
"""

from __future__ import annotations

from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from omiga.algos.base import Batch, LearnerSpec, LikelihoodPolicyLearner, Metrics, Params, adam, apply_gradients, soft_update
from omiga.algos.config import OmigaConfig
from omiga.nets.critics import Actor, LocalQ, LocalV, actor_log_prob
from omiga.nets.mixer import LocalWeightMixer, StateMixer, mix

EXPONENT_CLIP = 10.0


class OmigaState(struct.PyTreeNode):
    params: dict[str, Params]   # q, mixer, v, policy
    target: dict[str, Params]   # q, mixer, v
    opt: dict[str, Any]         # critic (q + mixer), v, policy
    step: jnp.ndarray


class OmigaAutoState(OmigaState):
    """The state of ``alpha="auto"``: :class:`OmigaState` plus the running reward variance that sets alpha (a
    fixed-alpha state keeps its old layout, so its checkpoints load as before)."""

    reward_var: jnp.ndarray  # mean of the batches' reward variances over the updates so far


# ----------------------------------------------------------------------------------------- equations
def v_objective(w: jnp.ndarray, q: jnp.ndarray, v: jnp.ndarray, alpha: float | jnp.ndarray) -> jnp.ndarray:
    """L_V = mean[ exp(w (Q - V) / alpha) + w V / alpha ] in a numerically stable form.

    z = clip(w (Q - V) / alpha, -10, 10) and m = max(max z, -1) (held fixed); the loss is scaled by
    exp(-m), which keeps exp() bounded without moving the minimiser:
        mean[ exp(z - m) + exp(-m) w V / alpha ].
    """
    z = jnp.clip(w * (q - v) / alpha, -EXPONENT_CLIP, EXPONENT_CLIP)
    m = jax.lax.stop_gradient(jnp.maximum(jnp.max(z), -1.0))
    return jnp.mean(jnp.exp(z - m) + jnp.exp(-m) * w * v / alpha)


def auto_temperature(reward: jnp.ndarray, reward_var: jnp.ndarray, step: jnp.ndarray,
                     base: float) -> tuple[jnp.ndarray, jnp.ndarray]:
    """alpha 'auto': (alpha, new running variance) from this batch's team rewards [B].

        s_t = s_{t-1} + (var(r_batch) - s_{t-1}) / t,   alpha = base sqrt(s_t)

    t = step + 1 is the update's number, so s_t is the mean of the t batches' variances: it converges to the data's
    per-step reward variance (x (B - 1) / B), which does not change while an offline run trains, so nothing is
    forgotten. Rewards x c give alpha x c exactly. Rewards that never vary give the float32 floor, the sharpest alpha.
    """
    reward_var = reward_var + (jnp.var(reward) - reward_var) / (step + 1).astype(jnp.float32)
    return base * jnp.sqrt(jnp.maximum(reward_var, jnp.finfo(jnp.float32).tiny)), reward_var


def td_target(reward: jnp.ndarray, terminal: jnp.ndarray, gamma: float, next_v_tot: jnp.ndarray) -> jnp.ndarray:
    """y = r + gamma (1 - terminal) V_tot'(o')."""
    return reward + gamma * (1.0 - terminal) * next_v_tot


def policy_weights(w: jnp.ndarray, q: jnp.ndarray, v: jnp.ndarray, alpha: float | jnp.ndarray) -> jnp.ndarray:
    """exp(clip(w_i (Q_i - V_i) / alpha, -10, 10)), held fixed in the policy loss -> [B, N]."""
    return jax.lax.stop_gradient(jnp.exp(jnp.clip(w * (q - v) / alpha, -EXPONENT_CLIP, EXPONENT_CLIP)))


def weighted_log_likelihood(weights: jnp.ndarray, log_prob: jnp.ndarray) -> jnp.ndarray:
    """L_pi = -mean[ weight * log pi_i(a_i | o_i) ] (advantage-weighted regression)."""
    return -jnp.mean(weights * log_prob)


# ------------------------------------------------------------------------------------------ learner
class Omiga(LikelihoodPolicyLearner):
    """OMIGA on the :class:`omiga.algos.base.Learner` interface."""

    name: ClassVar[str] = "omiga"
    return_estimates: ClassVar[tuple[str, ...]] = ("q_tot",)

    def __init__(self, spec: LearnerSpec, config: OmigaConfig = OmigaConfig()):
        self.spec, self.config = spec, config
        c, n = config, spec.num_agents
        self.q_net = LocalQ(c.hidden, n, spec.action_dim, spec.discrete, c.shared_params, c.compute_dtype)
        self.v_net = LocalV(c.hidden, n, c.shared_params, c.compute_dtype)
        self.actor = Actor(c.hidden, n, spec.action_dim, spec.discrete, c.shared_params, c.compute_dtype)
        self.mixer: nn.Module = (LocalWeightMixer(n, c.mixer_hidden, c.compute_dtype, c.mixer_input) if c.weighting == "local"
                                 else StateMixer(n, c.mixer_hidden, c.compute_dtype, c.mixer_input, c.mixer_shared_hidden))
        self.critic_opt = adam(c.q_lr, c.grad_clip)
        self.v_opt = adam(c.v_lr, c.grad_clip)
        self.policy_opt = adam(c.policy_lr, c.grad_clip)
        self.action_mask = jnp.asarray(spec.action_mask())

    def _dummy_inputs(self) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
        s = self.spec
        obs = jnp.zeros((1, s.num_agents, s.obs_dim))
        actions = jnp.zeros((1, s.num_agents), jnp.int32) if s.discrete else jnp.zeros((1, s.num_agents, s.action_dim))
        return obs, jnp.zeros((1, s.state_dim)), actions

    def init(self, key: jax.Array) -> OmigaState:
        obs, state, actions = self._dummy_inputs()
        kq, km, kv, kp = jax.random.split(key, 4)
        params = {"q": self.q_net.init(kq, obs, actions), "mixer": self.mixer.init(km, state, obs),
                  "v": self.v_net.init(kv, obs), "policy": self.actor.init(kp, obs)}
        opt = {"critic": self.critic_opt.init({"q": params["q"], "mixer": params["mixer"]}),
               "v": self.v_opt.init(params["v"]), "policy": self.policy_opt.init(params["policy"])}
        target = {name: params[name] for name in ("q", "mixer", "v")}
        fields = {"params": params, "target": target, "opt": opt, "step": jnp.zeros((), jnp.int32)}
        if self.config.alpha == "auto":
            return OmigaAutoState(**fields, reward_var=jnp.zeros((), jnp.float32))
        return OmigaState(**fields)

    def _regularisation_weight(self, w: jnp.ndarray) -> jnp.ndarray:
        return jnp.ones_like(w) if self.config.weighting == "none" else w

    def update(self, state: OmigaState, batch: Batch, key: jax.Array) -> tuple[OmigaState, Metrics]:
        del key  # every OMIGA loss is in-sample: no sampling inside the update
        c = self.config
        params, target = state.params, state.target

        # Fixed quantities from the target networks.
        q_target = self.q_net.apply(target["q"], batch.obs, batch.actions)
        w_target, _ = self.mixer.apply(target["mixer"], batch.state, batch.obs)
        w_reg = self._regularisation_weight(w_target)
        next_w, next_b = self.mixer.apply(target["mixer"], batch.next_state, batch.next_obs)
        next_v_tot = mix(next_w, self.v_net.apply(target["v"], batch.next_obs), next_b)
        y = td_target(batch.reward, batch.terminal, c.gamma, next_v_tot)
        alpha, auto = c.alpha, {}
        if c.alpha == "auto":
            alpha, reward_var = auto_temperature(batch.reward, state.reward_var, state.step, c.alpha_auto_base)
            auto = {"reward_var": reward_var}

        def critic_loss(critic: dict[str, Params]) -> tuple[jnp.ndarray, jnp.ndarray]:
            w, b = self.mixer.apply(critic["mixer"], batch.state, batch.obs)
            q_tot = mix(w, self.q_net.apply(critic["q"], batch.obs, batch.actions), b)
            return jnp.mean((y - q_tot) ** 2), q_tot

        def value_loss(v_params: Params) -> tuple[jnp.ndarray, jnp.ndarray]:
            v = self.v_net.apply(v_params, batch.obs)
            return v_objective(w_reg, q_target, v, alpha), v

        critic = {"q": params["q"], "mixer": params["mixer"]}
        (q_loss, q_tot), critic_grads = jax.value_and_grad(critic_loss, has_aux=True)(critic)
        (v_loss, v), v_grads = jax.value_and_grad(value_loss, has_aux=True)(params["v"])
        weights = policy_weights(w_reg, q_target, v, alpha)

        def policy_loss(policy: Params) -> jnp.ndarray:
            out = self.actor.apply(policy, batch.obs)
            log_prob = actor_log_prob(self.spec.discrete, out, batch.actions, batch.avail, self.action_mask,
                                      self.config.policy_distribution)
            return weighted_log_likelihood(weights, log_prob)

        pi_loss, policy_grads = jax.value_and_grad(policy_loss)(params["policy"])

        critic, critic_opt, critic_norm = apply_gradients(self.critic_opt, critic, state.opt["critic"], critic_grads)
        v_params, v_opt, v_norm = apply_gradients(self.v_opt, params["v"], state.opt["v"], v_grads)
        policy, policy_opt, policy_norm = apply_gradients(self.policy_opt, params["policy"], state.opt["policy"], policy_grads)
        new_params = {"q": critic["q"], "mixer": critic["mixer"], "v": v_params, "policy": policy}
        new_target = soft_update(target, {name: new_params[name] for name in target}, c.tau)
        metrics = {"q_loss": q_loss, "v_loss": v_loss, "policy_loss": pi_loss, "q_tot": jnp.mean(q_tot),
                   "v_mean": jnp.mean(v), "w_mean": jnp.mean(w_target), "weight_mean": jnp.mean(weights),
                   "weight_max": jnp.max(weights), "critic_grad_norm": critic_norm, "v_grad_norm": v_norm,
                   "policy_grad_norm": policy_norm}
        if auto:   # only 'auto' logs alpha: a fixed-alpha run's metrics keep their columns
            metrics["alpha"] = alpha
        new_state = state.replace(params=new_params, target=new_target,
                                  opt={"critic": critic_opt, "v": v_opt, "policy": policy_opt}, step=state.step + 1,
                                  **auto)
        return new_state, metrics

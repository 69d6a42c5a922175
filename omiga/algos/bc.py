"""BC: behaviour cloning of each agent's local policy.

The OMIGA paper's Table 1 has no BC column; BC is the baseline every offline comparison needs, and the paper's
code lineage has one (the OMIGA authors' BC, published with vietbt/ComaDICE, whose paper reports BC on OMIGA's
datasets).

Each agent's policy pi_i(a_i | o_i) maximises the likelihood of the data's actions (:func:`bc_loss`):

    L_pi = -E_D[ mean_i log pi_i(a_i | o_i) ]

Continuous: pi_i is by default a Laplace around a squashed mean, log pi(a) = sum_d [-|a_d - tanh(mu_d)| / b_d - log(2 b_d)]
over the agent's real action dimensions, so tanh(mu) fits the data's median action; ``policy_distribution='gaussian'``
fits log N(a_d; tanh(mu_d), sigma_d) (IQL's policy class, the mean) and ``'tanh-gaussian'`` a = tanh(u),
log pi(a) = log N(atanh(a); mu, sigma) - sum_d log(1 - a_d^2), instead (docs/algorithms/policy.md). Discrete: a categorical over
the available actions (masked cross-entropy). Evaluation acts with tanh(mean) / the most likely available
action. No value functions, no targets.

``compat='lineage'`` reproduces the defect of that public continuous BC: its training step computed and logged the
loss but never called the optimiser, so the policy kept its initial, random parameters. Here the loss and its
gradient are computed and logged, and the parameters and optimiser state are left unchanged. The public discrete
BC does step its optimiser, so on discrete actions 'lineage' is BC itself (as BCQ-MA's and OMAR's lineage change
nothing where the public code has no defect).
"""

from __future__ import annotations

from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import optax
from flax import struct

from omiga.algos.base import Batch, LearnerSpec, LikelihoodPolicyLearner, Metrics, Params, adam, apply_gradients
from omiga.algos.config import BCConfig
from omiga.nets.critics import Actor, actor_action, actor_log_prob


class BCState(struct.PyTreeNode):
    params: dict[str, Params]   # policy
    opt: dict[str, Any]         # policy
    step: jnp.ndarray


def bc_loss(log_prob: jnp.ndarray) -> jnp.ndarray:
    """L_pi = -mean[ log pi_i(a_i | o_i) ] over batch and agents."""
    return -jnp.mean(log_prob)


class BC(LikelihoodPolicyLearner):
    """Behaviour cloning on the :class:`omiga.algos.base.Learner` interface."""

    name: ClassVar[str] = "bc"
    return_estimates: ClassVar[tuple[str, ...]] = ()  # no critic

    def __init__(self, spec: LearnerSpec, config: BCConfig = BCConfig()):
        self.spec, self.config = spec, config
        c = config
        self.actor = Actor(c.hidden, spec.num_agents, spec.action_dim, spec.discrete, c.shared_params, c.compute_dtype)
        self.policy_opt = adam(c.policy_lr, c.grad_clip)
        self.action_mask = jnp.asarray(spec.action_mask())

    def init(self, key: jax.Array) -> BCState:
        policy = self.actor.init(key, jnp.zeros((1, self.spec.num_agents, self.spec.obs_dim)))
        return BCState(params={"policy": policy}, opt={"policy": self.policy_opt.init(policy)},
                       step=jnp.zeros((), jnp.int32))

    def update(self, state: BCState, batch: Batch, key: jax.Array) -> tuple[BCState, Metrics]:
        del key  # maximum likelihood on the data: nothing is sampled

        def policy_loss(policy: Params) -> tuple[jnp.ndarray, jnp.ndarray]:
            out = self.actor.apply(policy, batch.obs)
            log_prob = actor_log_prob(self.spec.discrete, out, batch.actions, batch.avail, self.action_mask,
                                      self.config.policy_distribution)
            return bc_loss(log_prob), out

        (loss, out), grads = jax.value_and_grad(policy_loss, has_aux=True)(state.params["policy"])
        if self.config.compat == "lineage" and not self.spec.discrete:  # the public continuous BC never stepped
            policy, opt, grad_norm = state.params["policy"], state.opt["policy"], optax.tree.norm(grads)
        else:
            policy, opt, grad_norm = apply_gradients(self.policy_opt, state.params["policy"], state.opt["policy"], grads)
        metrics = {"policy_loss": loss, "policy_grad_norm": grad_norm, **self._fit_metrics(out, batch)}
        return BCState(params={"policy": policy}, opt={"policy": opt}, step=state.step + 1), metrics

    def _fit_metrics(self, out: jnp.ndarray, batch: Batch) -> Metrics:
        """How close the evaluation policy is to the data: action MSE (continuous) or accuracy (discrete)."""
        greedy = actor_action(self.spec.discrete, out, batch.avail, self.action_mask, jax.random.PRNGKey(0), True)
        if self.spec.discrete:
            return {"accuracy": jnp.mean((greedy == batch.actions).astype(jnp.float32))}
        error = jnp.sum((greedy - batch.actions * self.action_mask) ** 2, axis=-1) / jnp.sum(self.action_mask, axis=-1)
        return {"action_mse": jnp.mean(error)}

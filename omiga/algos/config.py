"""Every algorithm's config: a frozen dataclass of hyperparameters, each field documented with its valid range.

The configs live apart from the learners (:mod:`omiga.algos.omiga`, :mod:`omiga.algos.bc`, ...) so that reading
them needs no JAX: the CLI builds its flags and help from these classes (``omiga train --help`` answers at once),
and the bench layer checks records against them. Defaults are the papers' settings, as each docstring says.
Shared fields come first (:class:`NetworkConfig`, :class:`LikelihoodPolicyConfig`, :class:`TDConfig`,
:class:`MixedTDConfig`), then one config per algorithm.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

import annotated_types as at

from omiga.config import (Compat, ComputeDtype, Discount, NonNegativeFloat, NonNegativeInt, PolicyDistribution,
                          PositiveFloat, PositiveInt, Probability, UnitInterval, Widths, config_class)
from omiga.errors import OmigaInputError


# ------------------------------------------------------------------------------- shared config fields
@config_class
class NetworkConfig:
    """The fields every learner's config starts with (the OMIGA paper's shared settings as defaults)."""

    hidden: Widths = (256, 256)
    """Hidden layer widths of every per-agent network: Q, V and policy (ReLU)."""
    grad_clip: PositiveFloat | None = 1.0
    """Global gradient-norm clip of every optimiser (none: no clip)."""
    shared_params: bool = True
    """One network for all agents with a one-hot id appended (paper), or separate per-agent parameters
    evaluated as a batched matmul."""
    compute_dtype: ComputeDtype = "float32"
    """'float32'; 'bfloat16' for bf16 matmul inputs with float32 accumulation (float32 weights, optimiser
    and losses); or 'auto': bfloat16 where the device has bf16 matrix units (AMX / AVX512-BF16 CPUs, NVIDIA
    compute capability 8.0+, TPUs), float32 elsewhere, resolved when the config is built."""


@config_class
class LikelihoodPolicyConfig(NetworkConfig):
    """:class:`NetworkConfig` plus the policy of every learner that fits pi_i to the data's actions by (weighted)
    likelihood: BC, ICQ and OMIGA."""

    BEHAVIOUR_BEFORE: ClassVar[dict[str, Any]] = {"policy_distribution": "tanh-gaussian"}
    """Fields added after records were made, each with the value that trains as before it existed: a record
    without ``policy_distribution`` fitted a tanh-Gaussian, so it is stale (omiga.bench.suites.Cell)."""
    CONTINUOUS_ONLY: ClassVar[frozenset[str]] = frozenset({"policy_distribution"})
    """Fields that do not change training on discrete actions: a record on SMAX made before them is not stale."""

    policy_lr: UnitInterval = 5e-4
    """Adam learning rate of pi_i."""
    policy_distribution: PolicyDistribution = "laplace"
    """Continuous pi_i: 'laplace' (a ~ Laplace(tanh(mean), b): its fit puts tanh(mean) at the data's weighted median
    action), 'gaussian' (a ~ N(tanh(mean), std), IQL's policy class: the weighted mean) or 'tanh-gaussian' (a = tanh(u),
    u ~ N(mean, std), the OMIGA authors' code). All act with tanh(mean). A mean is pulled towards 0 by a share of
    uniform random actions, and the tanh-Gaussian's by data actions at exactly +-1 (about half of HalfCheetah's), scored
    at atanh(+-(1 - 1e-7)); a median by neither (docs/algorithms/policy.md)."""


@config_class
class TDConfig(NetworkConfig):
    """:class:`NetworkConfig` plus what every learner with a TD-trained critic shares."""

    gamma: Discount = 0.99
    """Discount factor."""
    tau: UnitInterval = 0.005
    """Polyak rate of the target networks."""
    q_lr: UnitInterval = 5e-4
    """Adam learning rate of the local Q_i (and the mixer, where there is one)."""


@config_class
class MixedTDConfig(TDConfig):
    """:class:`TDConfig` plus the size of the value-decomposition mixer (w_i >= 0, b)."""

    mixer_hidden: PositiveInt = 64
    """Hidden width of the mixer's w and b heads."""


# ------------------------------------------------------------------------------- one config per algorithm
@config_class
class OmigaConfig(MixedTDConfig, LikelihoodPolicyConfig):
    """OMIGA hyperparameters (defaults: the paper's multi-agent MuJoCo settings)."""

    BEHAVIOUR_BEFORE: ClassVar[dict[str, Any]] = {**LikelihoodPolicyConfig.BEHAVIOUR_BEFORE, "mixer_input": "state",
                                                  "mixer_shared_hidden": False}

    alpha: PositiveFloat | Literal["auto"] = 10.0
    """Regularisation temperature, > 0: the paper uses 10, and 1 on HalfCheetah-medium (which applies by itself there:
    ``PAPER_SETTINGS`` in :mod:`omiga.datasets.registry`). Or 'auto': chosen from the data, never from returns, as
    alpha = alpha_auto_base x sigma_r, sigma_r the std of the data's per-step team reward (estimated from the
    minibatches, kept in the learner state, logged as the metric ``alpha``). alpha weighs a penalty paid per step
    against the rewards paid per step, so this is alpha in the rewards' own unit: rewards x c give alpha x c and the
    same policy weights (docs/algorithms/omiga.md, "Choosing alpha from the data")."""
    alpha_auto_base: PositiveFloat = 3.0
    """alpha_0 of alpha 'auto' (unused otherwise), > 0: the temperature in units of the data's reward std. 3 because
    the registered MaMuJoCo and SMAX datasets have reward stds between about 0.6 and 1.4, where fixed alphas of 2 to
    3 did best on the datasets with room above their data (halfcheetah-6x1-medium-replay-lite, hopper with half its
    actions random), 1 and below fell behind or diverged, and halfcheetah-6x1-medium-lite was level from 2 to 50."""
    v_lr: UnitInterval = 5e-4
    """Adam learning rate of V_i."""
    weighting: Literal["global", "none", "local"] = "global"
    """'global' (OMIGA), 'none' (omiga-w/o-w: w = 1 in the regulariser) or 'local' (omiga-local-w)."""
    mixer_input: Literal["state", "zscored-state", "views"] = "state"
    """What the mixer's w and b read: 'state' (the environment's raw global state), 'zscored-state' (that state
    z-scored within the vector) or 'views' (the agents' learner inputs concatenated, N x D: what the authors'
    code fed its mixer; on MaMuJoCo N copies of zscore(state, one-hot id)). With weighting 'local', b's input."""
    mixer_shared_hidden: bool = False
    """w and b read one shared hidden layer (the authors' code) instead of one hidden layer each."""
    compute_dtype: ComputeDtype = "auto"
    """As :class:`NetworkConfig`'s, but 'auto' by default: bfloat16 matmuls where the device has bf16 matrix
    units, float32 elsewhere. The ``precision`` suite found bfloat16 OMIGA's final returns within seed noise of
    float32's (Welch p >= 0.39, 200k steps x 3 seeds) on all six of its datasets, at 1.7-2.8x
    float32's it/s on an AMX CPU (results/report/README.md; trained with tanh-Gaussian policies, before the
    Gaussian became the default)."""


@config_class
class BCConfig(LikelihoodPolicyConfig):
    """BC hyperparameters (the OMIGA paper's shared settings)."""

    top_fraction: Annotated[float, at.Interval(gt=0, le=1)] = 1.0
    """Filtered BC (%BC): train on the top fraction of the dataset's episodes by return only, ceil(fraction x
    episodes) of them and at least one, ties to the earlier episode (``bc-top10``, ``bc-top25`` and ``bc-top50`` are
    0.1, 0.25 and 0.5). 1: every episode, plain BC."""
    compat: Compat = "none"
    """'none': behaviour cloning. 'lineage' is NOT the method: on continuous actions it reproduces the public
    continuous BC of the paper's code lineage, which never took an optimiser step (the policy stays at its
    initialisation while the loss is still computed and logged). The public discrete BC does step, so on
    discrete actions 'lineage' trains as 'none'."""


Threshold = Annotated[float, at.Interval(ge=0, lt=1)]
"""[0, 1): below 1 the most likely action is always a candidate."""


@config_class
class BcqMaConfig(MixedTDConfig):
    """BCQ-MA hyperparameters (shared settings: the OMIGA paper's; BCQ-specific ones: the BCQ papers')."""

    generative_lr: UnitInterval = 5e-4
    """Adam learning rate of the VAE (continuous) or the imitation head G (discrete)."""
    perturbation_lr: UnitInterval = 5e-4
    """Adam learning rate of the perturbation network (continuous)."""
    vae_hidden: Widths = (256, 256)
    """Hidden layer widths of the VAE's encoder and decoder: the OMIGA paper's 256 x 2 for every network
    (BCQ's own paper used 750 x 2, about 3x the cost per update here)."""
    phi: UnitInterval = 0.05
    """Perturbation range Phi: xi(o, a) moves each action dimension by at most Phi (BCQ: 0.05)."""
    clip_lambda: Probability = 0.75
    """Soft clipped double Q: lambda min(Q1', Q2') + (1 - lambda) max(Q1', Q2') (BCQ: 0.75)."""
    kl_weight: NonNegativeFloat = 0.5
    """Weight of the VAE's KL term (BCQ: 0.5)."""
    latent_clip: PositiveFloat = 0.5
    """Sampled latents z ~ N(0, 1) are clipped to [-latent_clip, latent_clip] (BCQ: 0.5)."""
    target_candidates: PositiveInt = 10
    """Candidate actions per next observation in the target (BCQ: 10)."""
    act_candidates: PositiveInt = 100
    """Candidate actions per observation when acting (BCQ: 100)."""
    threshold: Threshold = 0.3
    """Discrete: candidates are available actions with G(a|o) / max G(.|o) > threshold (discrete BCQ: 0.3)."""
    logit_reg: NonNegativeFloat = 0.01
    """Discrete: weight of the mean squared logits of G in its loss (discrete BCQ's code: 0.01)."""
    compat: Compat = "none"
    """'none': BCQ-MA as defined. 'lineage' is NOT the method: it reproduces the public code's defects
    (continuous: VAE latent sized 2 x agent count, z and agent id swapped in the decoder's training call)."""


@config_class
class CQLMAConfig(MixedTDConfig):
    """CQL-MA hyperparameters (the OMIGA paper's shared settings; CQL's alpha 1 per critic, 10 samples per
    proposal, twin critics and 40k steps of BC warm start)."""

    BEHAVIOUR_BEFORE: ClassVar[dict[str, Any]] = {"bc_warm_start_steps": 0}
    """A record without ``bc_warm_start_steps`` trained without the warm start, with one critic and the penalty
    averaged over agents (on discrete actions too, so the field is not continuous-only here): it is stale."""

    cql_alpha: NonNegativeFloat = 1.0
    """Trade-off alpha of the CQL penalty carried by each local critic Q_i (each twin head's Q_i too): the
    penalties are summed over agents, as CQL gives its critic alpha (1 in the OMAR and OMIGA papers' CQL-MA;
    OMAR's code 5 on HalfCheetah medium-replay and expert, applied there as a per-dataset setting)."""
    cql_samples: PositiveInt = 10
    """Actions per proposal (uniform, pi(o), pi(o')) in the penalty's importance-sampled logsumexp
    (continuous actions; CQL uses 10)."""
    bc_warm_start_steps: NonNegativeInt = 40_000
    """Continuous actions: the first steps train the actor by behaviour cloning, beta log pi(a~) - log pi(a_data),
    instead of the CQL actor loss (critic and temperature train throughout); CQL's MuJoCo script:
    ``policy_eval_start`` 40k. 0: none. Not used by 'lineage' (its public code had none)."""
    policy_lr: UnitInterval = 5e-4
    """Adam learning rate of pi_i (continuous actions)."""
    temperature_lr: UnitInterval = 5e-4
    """Adam learning rate of the per-agent entropy temperatures (continuous actions)."""
    compat: Compat = "none"
    """'none': CQL's penalty on every local Q_i, twin critics on continuous actions. 'lineage' is NOT the method:
    it reproduces the public code (one critic, no warm start) and its penalty, logsumexp of w_i Q_i + b per agent
    summed over agents (b inside every agent's logsumexp, so b drifts), without the proposal densities. The public
    code has no discrete CQL-MA: on discrete actions 'lineage' is an extrapolation (the same form over the
    available actions), not a reproduction."""


@config_class
class IcqConfig(MixedTDConfig, LikelihoodPolicyConfig):
    """ICQ hyperparameters (shared settings: the OMIGA paper's)."""

    BEHAVIOUR_BEFORE: ClassVar[dict[str, Any]] = {**LikelihoodPolicyConfig.BEHAVIOUR_BEFORE,
                                                  "critic_weight_clip": float("inf")}
    """As :class:`LikelihoodPolicyConfig`'s, and a record without ``critic_weight_clip`` was trained unclipped."""

    beta_critic: PositiveFloat = 10.0
    """Temperature of the critic's softmax weights over the batch (the OMIGA paper's 'Lagrangian coefficient' 10)."""
    critic_weight_clip: PositiveFloat = 1.0
    """Upper bound of the critic's weights omega (ICQ's continuous-control code: 1, which keeps the backup a
    gamma-contraction; the batch size or more switches the clip off)."""
    beta_actor: PositiveFloat = 10.0
    """Temperature of the actor's softmax weights over the batch (10, as the critic's)."""
    policy_samples: PositiveInt = 10
    """Continuous: actions sampled from pi_i to estimate the baseline E_pi Q_i of the advantage."""
    td_lambda: Probability = 0.8
    """lambda of the lineage's (lambda gamma)^k position weights (used only by compat='lineage'; its code: 0.8)."""
    compat: Compat = "none"
    """'none': ICQ as defined. 'lineage' is NOT the method: it reproduces the public code's defects (no B
    factor on the softmax weights, which then need no clip; TD errors weighted by (lambda gamma)^k, k the
    position in the minibatch). The public code has no discrete ICQ: on discrete actions 'lineage' is an
    extrapolation (the same two defects), not a reproduction."""


@config_class
class OmarConfig(TDConfig):
    """OMAR hyperparameters (the OMIGA paper's shared settings; OMAR's MaMuJoCo search and penalty)."""

    omar_coe: Probability = 0.7
    """tau of the actor loss: weight of the rectification term against the Q term (OMAR's code: 0.7 on
    HalfCheetah-medium, 0.9 medium-replay, 0.5 expert, 1.0 random)."""
    cql_alpha: NonNegativeFloat = 1.0
    """Trade-off alpha of the CQL penalty of each critic head (OMAR's code: 1 on HalfCheetah-medium and
    random, 5 on medium-replay and expert)."""
    cql_samples: PositiveInt = 10
    """Actions per proposal (uniform, around pi(o), around pi(o')) in the CQL logsumexp (OMAR: 10)."""
    cql_noise: PositiveFloat = 0.2
    """Std of the Gaussian noise around the policy's action in the CQL policy proposals (OMAR: 0.2)."""
    search_iters: PositiveInt = 2
    """Iterations of the cross-entropy action search (OMAR's MaMuJoCo setting: 2)."""
    search_samples: PositiveInt = 20
    """Actions sampled per search iteration (OMAR's MaMuJoCo setting: 20)."""
    search_elites: Annotated[int, at.Ge(2)] = 5
    """Elites the search refits its mean and std to (OMAR's MaMuJoCo setting: 5); at most search_samples."""
    search_sigma: PositiveFloat = 2.0
    """Initial std of the search distribution, whose initial mean is 0 (OMAR: 2)."""
    action_l2: NonNegativeFloat = 1e-3
    """Weight of the actor's ||pi(o)||^2 term (OMAR: 1e-3)."""
    policy_lr: UnitInterval = 5e-4
    """Adam learning rate of pi_i."""
    compat: Compat = "none"
    """'none': OMAR's cross-entropy search, refitted to its elites. 'lineage' is NOT the method: it
    reproduces the public code behind the paper's OMAR numbers, whose search never used the refitted
    distribution (every iteration draws N(0, sigma^2) clipped to +-1, saturating the actions)."""

    def __post_init__(self) -> None:
        if self.search_elites > self.search_samples:
            raise OmigaInputError("--search-elites", f"must be at most --search-samples ({self.search_samples}), "
                                  f"got {self.search_elites}")

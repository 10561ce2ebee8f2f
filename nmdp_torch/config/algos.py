"""Schemas for ``conf/algo``: the training algorithm and its loop."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import List, Optional


class Estimator(StrEnum):
    theorem8 = "theorem8"          # covariance form for tilted policies (MATH.md §5)
    state_value = "state_value"    # Theorems 5–7, any parameterisation (MATH.md §4)


class Optimizer(StrEnum):
    natural = "natural"  # natural gradient F⁻¹g (closed form on tables), line search with critic=exact
    adam = "adam"
    sgd = "sgd"
    lbfgs = "lbfgs"      # strong-Wolfe L-BFGS on the exact J (critic=exact only)


@dataclass
class ActorCriticConfig:
    """Infinite-horizon actor-critic: rollouts -> critic -> Theorem 5–8 gradient -> step."""
    name: str = "actor_critic"
    estimator: Estimator = Estimator.theorem8
    optimizer: Optimizer = Optimizer.natural
    lr: float = 0.5                # step size (natural: fraction of the natural step; ignored
                                   # with critic=exact, which line-searches the exact J)
    iterations: int = 150
    num_trajectories: int = 64     # rollouts per iteration (per worker under torchrun)
    horizon: int = 200             # max steps per rollout (FE truncates, IHD: γ^horizon is the bias)
    burn_in: int = 50              # IH: steps discarded before visits count as stationary
    max_kl: Optional[float] = 0.1   # trust region for sampled steps: mean KL(Π_old‖Π_new) per visited state
    min_escape: Optional[float] = 1e-6        # FE: refuse steps that leave a state escape prob. 1 − Π(x|x) below this
    max_objective_ratio: Optional[float] = 10.0  # refuse sampled steps that multiply the exact J by more than this
    weight_decay: float = 0.0      # L2 penalty on θ; needed for NMDP costs (see README)
    grad_clip: Optional[float] = None
    eval_every: int = 1            # iterations between exact evaluations (tabular)
    target_gap: Optional[float] = None  # stop early once the exact relative gap is below this
    certificate_rollouts: int = 10000   # FE LMDP: rollouts of the final policy estimating J* (0: off)


class LDSBackend(StrEnum):
    auto = "auto"       # sparse for large systems with a sparse closed loop A + BK, else dense
    dense = "dense"
    sparse = "sparse"


class Baseline(StrEnum):
    loo = "loo"      # leave-one-out mean of the other rollouts (unbiased)
    mean = "mean"    # batch mean (bias O(1/k))
    none = "none"


class LDSSampledOptimizer(StrEnum):
    adam = "adam"
    sgd = "sgd"


@dataclass
class AnalyticConfig:
    """L-BFGS (strong-Wolfe line search) on the exact expected cost of an LDS; one
    iteration per train step (paper §5.2: the analytic NMDP-REINFORCE gradient)."""
    name: str = "analytic"
    iterations: int = 500          # the most L-BFGS iterations
    history_size: int = 50
    max_eval: int = 25             # cost evaluations allowed per iteration (line search)
    lr: float = 1.0                # initial step of each line search
    tolerance_grad: float = 1e-9   # stop when max |∂J/∂K| falls below this
    tolerance_change: float = 1e-13  # ... or when an iteration lowers J by less than this × max(1, |J|)
    backend: LDSBackend = LDSBackend.auto


@dataclass
class NMDPReinforceLDSConfig:
    """Sampled NMDP-REINFORCE (Theorem 1) on an LDS, to compare with algo=analytic."""
    name: str = "nmdp_reinforce_lds"
    iterations: int = 300
    num_rollouts: int = 256        # trajectories per iteration (per worker under torchrun)
    optimizer: LDSSampledOptimizer = LDSSampledOptimizer.adam
    lr: float = 0.02
    baseline: Baseline = Baseline.loo
    causal: bool = True
    eval_every: int = 1            # iterations between exact evaluations of the current gains
    backend: LDSBackend = LDSBackend.auto


class LineSearch(StrEnum):
    noiseless = "noiseless"  # the cost of one noiseless rollout (the paper's protocol, §5.1)
    crn = "crn"              # mean noisy cost over a few rollouts, common random numbers
    none = "none"            # fixed step θ ← θ + lr · direction


class PI2Form(StrEnum):
    paper = "paper"          # Theorem 3: θ += Σ_k w_k ε_k, w = softmax(−S/λ)
    reference = "reference"  # Theodorou/Schaal: per-step cost-to-go, h-normalised, projected noise


@dataclass
class FiniteHorizonAlgoConfig:
    """Algorithm 1's loop (pendulum): k noisy rollouts -> direction -> line search on the
    noiseless cost (or a fixed step) -> θ update."""
    name: str = "nmdp_reinforce"
    iterations: int = 200
    num_rollouts: int = 100        # k noisy rollouts per iteration (per worker under torchrun)
    linesearch: LineSearch = LineSearch.crn      # the paper used noiseless (see docs/pendulum.md)
    ls_rollouts: int = 10          # linesearch=crn: noisy rollouts per candidate (common random numbers)
    ls_candidates: int = 8         # step lengths tried per iteration, in one batched noiseless rollout
    ls_grow: int = 3               # of them, how many are longer than the last accepted step
    ls_factor: float = 2.0         # ratio between consecutive step lengths
    initial_step: float = 1.0      # first line-search step length ‖Δθ‖
    max_kl: Optional[float] = 2.0  # trust region: steps (line search or fixed) keep the mean
                                   # KL(Π_old‖Π_new) per visited state at most this (2: the
                                   # commands move by two noise s.d. rms); null: no bound
    min_slope: Optional[float] = 1e-6  # ... and push no visited command deeper into the squash's
                                   # saturation than this slope ∂u_c/∂raw (unless already there;
                                   # 1e-6: within 5e-7 of the bound, float64 underflows at ~1e-16)
    lr: float = 0.01               # linesearch=false: θ ← θ + lr · direction
    baseline: Baseline = Baseline.loo
    causal: bool = True            # score at t times the cost from t on


@dataclass
class NMDPReinforceConfig(FiniteHorizonAlgoConfig):
    """Theorem 1's estimator (MATH.md §3)."""
    name: str = "nmdp_reinforce"


@dataclass
class GaussNewtonConfig(FiniteHorizonAlgoConfig):
    """Theorem 2: direction −(H + λI)⁻¹ g, λ = damping · tr(H)/P."""
    name: str = "gauss_newton"
    damping: float = 0.1


@dataclass
class PI2Config(FiniteHorizonAlgoConfig):
    """PI² in the paper form or the reference form (MATH.md §3)."""
    name: str = "pi2"
    form: PI2Form = PI2Form.paper
    lam: Optional[float] = None    # paper form temperature λ; None: λ = (max S − min S)/h per batch
    h: float = 10.0                # min–max sharpness (reference form; paper form when lam is None)
    lr: float = 1.0                # PI² itself has no learning rate: θ += δθ


@dataclass
class ReinforceConfig(FiniteHorizonAlgoConfig):
    """Classical state–action REINFORCE with a Gaussian policy N(f_θ(x), σ_π²) (Remark 1)."""
    name: str = "reinforce"
    policy_noise: Optional[float] = None  # σ_π in torque units; None: the system's σ/√dt


@dataclass
class PPOConfig:
    """torchrl's ClipPPOLoss with a Collector over the pendulum EnvBase (reward = −cost per step)."""
    name: str = "ppo"
    env_steps: int = 3800000       # total environment steps (default: nmdp_reinforce's default run)
    num_envs: int = 100            # environments stepped together (one batched EnvBase)
    frames_per_batch: Optional[int] = None  # env steps per PPO iteration (whole episodes; None:
                                   # num_envs × problem.horizon, one episode per environment)
    epochs: int = 10
    minibatch: Optional[int] = None  # samples per PPO minibatch (None: the largest divisor of
                                   # frames_per_batch up to 1000, so any horizon works)
    lr: float = 1e-2                # Adam, actor (RBF weights) and critic; 3e-4 barely moves the RBF
    clip: float = 0.2
    gamma: float = 1.0             # finite horizon: the undiscounted sum is the objective
    gae_lambda: float = 0.95
    entropy_coef: float = 0.0
    init_log_std: float = 0.0      # log σ of the Gaussian (pre-tanh, in units of u_max)
    critic_hidden: List[int] = field(default_factory=lambda: [64, 64])
    max_grad_norm: float = 1.0


class CandidateScheme(StrEnum):
    random = "random"                 # M draws from P0 (self-normalised estimates)
    gauss_hermite = "gauss_hermite"   # M Gauss–Hermite nodes over the 1-D noise (deterministic)
    cells = "cells"                   # M equal noise cells, the noise redrawn inside the chosen one


class NetworkDtype(StrEnum):
    float64 = "float64"               # the reference precision (every estimator test)
    float32 = "float32"               # f_θ and the critic's network (~2× faster on a CPU); softmax,
                                      # weights, KL, returns and the covariance stay float64


class EvalScheme(StrEnum):
    cells = "cells"                   # exact cell-wise tilt, its exact KL (unbiased for that policy)
    random = "random"                 # SIR on M P0 draws (biased high, O(1/M)), KL by Gauss–Hermite


@dataclass
class CandidateActorCriticConfig:
    """Theorem 8 actor-critic on a continuous LMDP (pendulum_lmdp): the tilt realised by M
    candidate successors per state (MATH.md §7)."""
    name: str = "candidate_actor_critic"
    candidate_scheme: CandidateScheme = CandidateScheme.gauss_hermite
    candidates: Optional[int] = None  # M candidate successors per visited state; null: by the number
                                   # of actuators m (gauss_hermite k^m, k = 16, 4, 3, 2, ...; random 64)
    optimizer: Optimizer = Optimizer.natural   # natural (CG + KL trust region) or adam
    lr: float = 1.0                # natural: first trial step (fraction of F⁻¹g); adam: learning rate
    max_kl: Optional[float] = 0.02  # trust region: mean KL(Π_old‖Π_new) per visited state ...
    max_kl_final: Optional[float] = 0.002  # ... shrinking to this by the last iteration (cosine);
                                   # null: constant. Late noisy steps then cannot undo the progress
    cg_iterations: int = 10
    cg_damping: float = 1e-3       # F + damping·I, relative to Σμ
    fisher_sources: int = 512      # visited states subsampled for Fisher products and the trust region
    iterations: int = 150
    num_trajectories: Optional[int] = None  # rollouts per iteration (per worker under torchrun);
                                   # null: 256 for FE (a run exits after ~26 steps: 64 gave too few
                                   # visited states, FE missed 5 % on 1 of 3 seeds), 64 for IHD/IH
    horizon: int = 300             # steps per rollout (FE stops at exit)
    burn_in: int = 100             # IH: steps before visits count as stationary
    eval_rollouts: int = 512       # final Monte Carlo evaluation of J (metrics.json)
    eval_scheme: Optional[EvalScheme] = None  # ... how next states are drawn from Π_θ; null: cells
                                   # for m ≤ 2 actuators, random beyond (where cells are refused)
    eval_candidates: Optional[int] = None  # ... noise cells (cells) or P0 draws (random) per step;
                                   # null: cells 128 (m = 1) or 256 = 16² (m = 2), random 128
    eval_kl_nodes: Optional[int] = None  # ... random only: KL(Π‖P0) per step by this many (k^m)
                                   # Gauss–Hermite nodes; null: 32 (m = 1), 36, 27, then 2^m
    eval_burn_in: int = 200        # ... IH: steps discarded before averaging
    network_dtype: NetworkDtype = NetworkDtype.float64  # f_θ's and the TD critic's networks
    critic_warm_epochs: Optional[int] = None  # critic=td: passes on every fit after the first (a warm
                                   # start: its network holds the last policy's value); null: critic.epochs
    critic_warm_formulations: List[str] = field(default_factory=lambda: ["ihd", "fe", "ih"])  # ... for these only
    chunk: int = 4096              # candidates per network pass in the gradient and critic values
                                   # (bounded activations: cache-friendly, less memory; same result)
    init_policy: Optional[str] = None  # a checkpoint (or run folder) whose f_θ starts this run, e.g. an
                                   # IHD run's for first exit; same policy config; null: a fresh network


SCHEMAS = {
    "actor_critic": ActorCriticConfig,
    "candidate_actor_critic": CandidateActorCriticConfig,
    "analytic": AnalyticConfig,
    "nmdp_reinforce_lds": NMDPReinforceLDSConfig,
    "nmdp_reinforce": NMDPReinforceConfig,
    "gauss_newton": GaussNewtonConfig,
    "pi2": PI2Config,
    "reinforce": ReinforceConfig,
    "ppo": PPOConfig,
}

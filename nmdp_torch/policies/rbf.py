"""Deterministic pendulum controllers u_c = f_θ(α, ω, t), bounded |u_c| ≤ u_max (MATH.md §3).

Both policies keep all their parameters in one flat vector ``theta`` (P,), so that every
finite-horizon algorithm is written on vectors (Gauss–Newton solves, PI² averages, line
searches over θ + η d), and both can evaluate *many parameter vectors at once*:
``command(α, ω, t, theta=Θ)`` with Θ (M, P) runs M policies on M batches of states. The
trainers use that twice: to score the k rollouts with one backward pass (per-rollout
gradients = gradients w.r.t. k copies of θ), and to line-search several step sizes in one
batched noiseless rollout.

* :class:`RBFPolicy` — the paper's normalised RBF mixture: Gaussians centred on a 10×10 grid
  over (α wrapped to [−π, π), ω ∈ [−8, 8]), normalised to sum to one, weights θ; time-invariant
  by default, or one weight vector per time step (``time_varying``).
* :class:`PendulumMLP` — an MLP on (cos α, sin α, ω/8).

Both squash through u_max tanh(raw / u_max): linear for small commands, bounded for large.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..errors import ConfigError
from ..problems.pendulum import features, wrap_angle


class PendulumPolicy(nn.Module):
    """Base: a flat ``theta`` and ``raw(theta (M, P), α (M, N), ω (M, N), t (M, N)) -> (M, N)``."""

    time_varying = False

    def __init__(self, num_params: int, u_max: float, horizon: int):
        super().__init__()
        self.theta = nn.Parameter(torch.zeros(num_params, dtype=torch.float64, device="cpu"))   # placed by .to()
        self.u_max = float(u_max)
        self.horizon = int(horizon)

    @property
    def num_params(self) -> int:
        return self.theta.numel()

    def raw(self, theta, alpha, omega, t):
        raise NotImplementedError

    def squash(self, raw: torch.Tensor) -> torch.Tensor:
        return self.u_max * torch.tanh(raw / self.u_max)

    def command(self, alpha: torch.Tensor, omega: torch.Tensor, t=0,
                theta: torch.Tensor | None = None) -> torch.Tensor:
        """u_c for states of any shape; ``t`` an int or a tensor broadcastable to α.

        ``theta`` None: this policy's own θ. ``theta`` (M, P): M policies, α of shape (M, ...)
        (row m of the states is evaluated with θ_m).
        """
        if self.time_varying:
            t = torch.as_tensor(t, dtype=torch.long, device=alpha.device).expand(alpha.shape)
        if theta is None:
            shape = alpha.shape
            out = self.raw(self.theta.unsqueeze(0), alpha.reshape(1, -1), omega.reshape(1, -1),
                           t.reshape(1, -1) if self.time_varying else None)
            return self.squash(out).reshape(shape)
        M = theta.shape[0]
        shape = alpha.shape
        out = self.raw(theta, alpha.reshape(M, -1), omega.reshape(M, -1),
                       t.reshape(M, -1) if self.time_varying else None)
        return self.squash(out).reshape(shape)

    def command_fn(self, theta: torch.Tensor | None = None):
        """The (α, ω, t) -> u_c callable the rollout engine calls (θ fixed, no autograd)."""
        if theta is None:
            theta = self.theta.detach().unsqueeze(0)
            return lambda a, w, t: self.command(a.unsqueeze(0), w.unsqueeze(0), t, theta=theta)[0]
        theta = theta.detach()
        return lambda a, w, t: self.command(a, w, t, theta=theta)

    def describe(self) -> str:
        return type(self).__name__


class RBFBasis(nn.Module):
    """Normalised Gaussian RBFs on an (α, ω) grid: φ_j = exp(−d_j²/2) / Σ_i exp(−d_i²/2),
    d_j² = (wrap(α − a_j)/s_α)² + ((ω − b_j)/s_ω)².

    Centres: ``n_alpha`` angles spaced 2π/n_alpha over [−π, π) (periodic) × ``n_omega``
    velocities evenly over [−omega_max, omega_max]; widths = ``width`` × grid spacing.
    The features of the RBF policy and of the pendulum LMDP's LSTD critic.
    """

    def __init__(self, n_alpha: int = 10, n_omega: int = 10, omega_max: float = 8.0, width: float = 1.0):
        if n_alpha < 1 or n_omega < 2 or not omega_max > 0 or not width > 0:
            raise ConfigError("an RBF grid (policy=rbf, critic.features=rbf) needs n_alpha >= 1, n_omega >= 2, "
                              "omega_max > 0, width > 0")
        super().__init__()
        self.n_alpha, self.n_omega = int(n_alpha), int(n_omega)
        a = -math.pi + 2 * math.pi * torch.arange(n_alpha, dtype=torch.float64, device="cpu") / n_alpha
        b = torch.linspace(-omega_max, omega_max, n_omega, dtype=torch.float64, device="cpu")
        self.register_buffer("grid_alpha", a)
        self.register_buffer("grid_omega", b)
        ca, cb = torch.meshgrid(a, b, indexing="ij")
        self.register_buffer("centre_alpha", ca.reshape(-1))     # centre j = (i_α, i_ω) row-major
        self.register_buffer("centre_omega", cb.reshape(-1))
        self.scale_alpha = width * 2 * math.pi / n_alpha
        self.scale_omega = width * 2 * omega_max / (n_omega - 1)
        self.omega_max = float(omega_max)

    @property
    def size(self) -> int:
        return self.n_alpha * self.n_omega

    def _factors(self, alpha: torch.Tensor, omega: torch.Tensor):
        """The Gaussian is separable on the grid, exp(−(d_α² + d_ω²)/2) = e_α · e_ω: the two
        factors (..., n_alpha), (..., n_omega); e_ω scaled by its row maximum (cancelled by the
        normalisation) so that it cannot underflow far off the grid."""
        da = wrap_angle(alpha.unsqueeze(-1) - self.grid_alpha) / self.scale_alpha
        dw = (omega.unsqueeze(-1) - self.grid_omega) / self.scale_omega
        ea = torch.exp(-0.5 * da * da)          # |d_α| <= π/s_α: no underflow
        lw = -0.5 * dw * dw
        ew = torch.exp(lw - lw.max(-1, keepdim=True).values)
        return ea, ew

    def forward(self, alpha: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """Normalised activations φ(x), shape (..., n_alpha·n_omega), summing to 1."""
        ea, ew = self._factors(alpha, omega)
        phi = ea.unsqueeze(-1) * ew.unsqueeze(-2)
        return (phi / (ea.sum(-1) * ew.sum(-1))[..., None, None]).flatten(-2)


class RBFPolicy(PendulumPolicy):
    """Normalised Gaussian RBF mixture (:class:`RBFBasis`): u_c = u_max tanh(Σ_j φ_j(x) θ_j / u_max).
    With ``time_varying`` θ has one block of n_alpha·n_omega weights per time step.
    """

    def __init__(self, u_max: float, horizon: int, n_alpha: int = 10, n_omega: int = 10,
                 omega_max: float = 8.0, width: float = 1.0, time_varying: bool = False):
        rbf = RBFBasis(n_alpha, n_omega, omega_max, width)      # validates the grid
        blocks = horizon if time_varying else 1
        super().__init__(blocks * n_alpha * n_omega, u_max, horizon)
        self.rbf = rbf
        self.num_centres = self.rbf.size
        self.time_varying = bool(time_varying)
        self.n_alpha, self.n_omega = int(n_alpha), int(n_omega)
        self.scale_alpha, self.scale_omega = self.rbf.scale_alpha, self.rbf.scale_omega
        self.omega_max = self.rbf.omega_max

    @property
    def centre_alpha(self) -> torch.Tensor:
        return self.rbf.centre_alpha

    @property
    def centre_omega(self) -> torch.Tensor:
        return self.rbf.centre_omega

    def _factors(self, alpha: torch.Tensor, omega: torch.Tensor):
        return self.rbf._factors(alpha, omega)

    def basis(self, alpha: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """Normalised activations φ(x), shape (..., n_alpha·n_omega), summing to 1."""
        return self.rbf(alpha, omega)

    def raw(self, theta, alpha, omega, t):
        """Σ_j φ_j θ_j = e_αᵀ Θ e_ω / (Σ e_α Σ e_ω) with Θ the weights as an n_alpha × n_omega grid."""
        M = theta.shape[0]
        ea, ew = self._factors(alpha, omega)                       # (M, N, nα), (M, N, nω)
        if self.time_varying:
            W = theta.view(M, self.horizon, self.n_alpha, self.n_omega)
            W = W[torch.arange(M, device=W.device).unsqueeze(1), t.clamp(0, self.horizon - 1)]   # (M, N, nα, nω)
            num = torch.einsum("mni,mnij,mnj->mn", ea, W, ew)
        else:
            W = theta.view(M, self.n_alpha, self.n_omega)
            num = (torch.matmul(ea, W) * ew).sum(-1)
        return num / (ea.sum(-1) * ew.sum(-1))

    def command_jacobian(self, alpha: torch.Tensor, omega: torch.Tensor, t=0) -> torch.Tensor:
        """∂u_c/∂θ restricted to the weight block in use at (x, t): (..., C) = tanh' · φ(x).

        The 'basis activations' g_t of PI²'s reference form (MATH.md §3).
        """
        u = self.command(alpha, omega, t)
        return (1 - (u / self.u_max) ** 2).unsqueeze(-1) * self.basis(alpha, omega)

    def describe(self) -> str:
        kind = "time-varying" if self.time_varying else "time-invariant"
        return f"RBF {self.num_centres} centres, {kind}, {self.num_params} parameters"


class PendulumMLP(PendulumPolicy):
    """u_c = u_max tanh(MLP(cos α, sin α, ω/8) / u_max), all layers in one flat θ."""

    _ACTIVATIONS = {"tanh": torch.tanh, "relu": torch.relu, "elu": nn.functional.elu,
                    "silu": nn.functional.silu}

    def __init__(self, u_max: float, horizon: int, hidden=(32, 32), activation: str = "tanh",
                 omega_scale: float = 8.0):
        sizes = [3, *[int(h) for h in hidden], 1]
        self.shapes = [(sizes[i + 1], sizes[i]) for i in range(len(sizes) - 1)]
        n = sum(o * i + o for o, i in self.shapes)
        super().__init__(n, u_max, horizon)
        if activation not in self._ACTIVATIONS:
            raise ConfigError(f"policy.activation={activation!r} (known: {', '.join(self._ACTIVATIONS)})")
        self.activation = self._ACTIVATIONS[activation]
        self.omega_scale = float(omega_scale)

    def init_(self, generator: torch.Generator) -> None:
        """PyTorch's default Linear init (uniform ±1/√fan_in), drawn from ``generator``."""
        parts = []
        for o, i in self.shapes:
            bound = 1 / math.sqrt(i)
            parts.append((torch.rand(o * i + o, generator=generator, dtype=torch.float64, device="cpu") * 2 - 1) * bound)
        with torch.no_grad():
            self.theta.copy_(torch.cat(parts))

    def raw(self, theta, alpha, omega, t):
        M = theta.shape[0]
        h = features(alpha, omega, self.omega_scale)          # (M, N, 3)
        offset = 0
        for layer, (o, i) in enumerate(self.shapes):
            W = theta[:, offset:offset + o * i].view(M, o, i)
            b = theta[:, offset + o * i:offset + o * i + o].view(M, 1, o)
            offset += o * i + o
            h = torch.matmul(h, W.transpose(1, 2)) + b
            if layer < len(self.shapes) - 1:
                h = self.activation(h)
        return h.squeeze(-1)

    def describe(self) -> str:
        return f"MLP {[o for o, _ in self.shapes[:-1]]}, {self.num_params} parameters"


def build_pendulum_policy(cfg, problem, generator: torch.Generator) -> PendulumPolicy:
    """The policy of ``conf/policy/{rbf,pendulum_mlp}.yaml``, randomly initialised from ``generator``."""
    name = cfg.name
    if name == "rbf":
        policy = RBFPolicy(problem.u_max, problem.horizon, n_alpha=cfg.n_alpha, n_omega=cfg.n_omega,
                           omega_max=cfg.omega_max, width=cfg.width, time_varying=cfg.time_varying)
        with torch.no_grad():
            policy.theta.copy_(torch.randn(policy.num_params, generator=generator,
                                           dtype=torch.float64, device="cpu") * cfg.init_std)
        return policy
    if name == "pendulum_mlp":
        act = getattr(cfg.activation, "value", cfg.activation)
        policy = PendulumMLP(problem.u_max, problem.horizon, hidden=list(cfg.hidden), activation=act)
        policy.init_(generator)
        return policy
    raise ConfigError(f"policy={name} is not a pendulum policy (rbf, pendulum_mlp)")


class EnvCommand(nn.Module):
    """A pendulum policy as a torchrl-style module: (state (..., 2), time t/T (..., 1)) -> action
    (..., 1), the deterministic command. Wrap in ``TensorDictModule(EnvCommand(p),
    in_keys=["state", "time"], out_keys=["action"])`` to drive :class:`PendulumEnv`."""

    def __init__(self, policy: PendulumPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, state: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        t = torch.round(time.squeeze(-1) * self.policy.horizon).long()
        return self.policy.command(state[..., 0], state[..., 1], t).unsqueeze(-1)

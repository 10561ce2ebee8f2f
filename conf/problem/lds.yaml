# @package _global_
# The paper's scalar example (§5.2): x_{t+1} = θ_t x_t + ε_t, ε ~ N(0, 1),
# cost 1 − exp(−x_T²/2) + λ Σ_t (θ_t − 1)². Exact gradients + L-BFGS by default.
defaults:
  - /schema/problem@problem: lds
  - override /formulation: fh
  - override /critic: none
  - override /algo: analytic
  - override /policy: gains
  - _self_

# @package _global_
# The MuJoCo pendulum as a continuous LMDP (docs/pendulum_lmdp.md): Theorem 8 with a neural
# tilt f_θ(cos α, sin α, ω) and a neural TD(λ) critic, the tilt realised by candidates.
# python train.py problem=pendulum_lmdp formulation=ihd|fe|ih
defaults:
  - /schema/problem@problem: pendulum_lmdp
  - override /formulation: ihd
  - override /policy: mlp
  - override /critic: td
  - override /algo: candidate_actor_critic
  - _self_

formulation:
  gamma: 0.99

# Speed (benchmarks/pendulum_lmdp_speed.py; docs/pendulum_lmdp.md#speed): float32 networks for
# f_θ and the critic (softmax, KL, returns and Theorem 8's coefficients stay float64), and for IHD
# a warm-started critic: 20 passes on the first fit, 5 on every later one (its network already
# holds the previous policy's value). FE keeps 20 passes per fit: its batches are ~26-step
# episodes, and the warm start cost its gap (seed 0: +1.1 % → +4.8 %) for no time saved. IH: not
# measured with a warm start, so not given one. algo.network_dtype=float64 algo.critic_warm_epochs=null:
# the reference.
algo:
  network_dtype: float32
  critic_warm_epochs: 5
  critic_warm_formulations: [ihd]

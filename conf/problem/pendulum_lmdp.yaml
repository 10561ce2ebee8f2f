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

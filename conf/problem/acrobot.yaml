# @package _global_
# Acrobot swing-up, torque at the elbow only (nmdp_torch/assets/mujoco/acrobot.xml): a config of problem=mujoco.
# Default algorithm Gauss–Newton (Theorem 2), as for the cart-pole. It ends in a local optimum
# (1.25–1.29 × the reference on seeds 0–2; 600 iterations, no trust region, a time input, more rollouts
# do not fix it on every seed: README "Why the acrobot misses").
defaults:
  - /schema/problem@problem: mujoco
  - override /formulation: fh
  - override /policy: mujoco_mlp
  - override /critic: none
  - override /algo: gauss_newton
  - _self_

problem:
  name: acrobot
  model: acrobot
  cost: nmdp_torch.problems.tasks:acrobot_swing_up
  horizon: 150

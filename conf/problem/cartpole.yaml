# @package _global_
# Cart-pole swing-up from hanging down (nmdp_torch/assets/mujoco/cartpole.xml): a config of problem=mujoco.
# Default algorithm Gauss–Newton (Theorem 2): NMDP-REINFORCE sat near 1.56 J* after 100 iterations here (README).
defaults:
  - /schema/problem@problem: mujoco
  - override /formulation: fh
  - override /policy: mujoco_mlp
  - override /critic: none
  - override /algo: gauss_newton
  - _self_

problem:
  name: cartpole
  model: cartpole
  cost: nmdp_torch.problems.tasks:cartpole_swing_up
  horizon: 150

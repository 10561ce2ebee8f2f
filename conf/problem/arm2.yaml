# @package _global_
# Two-joint planar arm reaching a target, m = 2 torque motors (nmdp_torch/assets/mujoco/arm2.xml):
# a config of problem=mujoco.
defaults:
  - /schema/problem@problem: mujoco
  - override /formulation: fh
  - override /policy: mujoco_mlp
  - override /critic: none
  - override /algo: nmdp_reinforce
  - _self_

problem:
  name: arm2
  model: arm2
  cost: nmdp_torch.problems.tasks:arm2_reach
  terminal_cost: nmdp_torch.problems.tasks:arm2_terminal
  horizon: 50

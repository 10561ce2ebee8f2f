# @package _global_
# Cart-pole swing-up from hanging down (nmdp_torch/assets/mujoco/cartpole.xml): a config of problem=mujoco.
defaults:
  - /schema/problem@problem: mujoco
  - override /formulation: fh
  - override /policy: mujoco_mlp
  - override /critic: none
  - override /algo: nmdp_reinforce
  - _self_

problem:
  name: cartpole
  model: cartpole
  cost: nmdp_torch.problems.tasks:cartpole_swing_up
  horizon: 150

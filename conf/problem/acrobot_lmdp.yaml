# @package _global_
# Acrobot as a continuous LMDP (docs/mujoco_lmdp.md): swing up from hanging down with the elbow
# torque only (IHD). A config of problem=mujoco_lmdp.
defaults:
  - /schema/problem@problem: mujoco_lmdp
  - override /formulation: ihd
  - override /policy: mlp
  - override /critic: td
  - override /algo: candidate_actor_critic
  - _self_

problem:
  name: acrobot_lmdp
  model: acrobot
  q: nmdp_torch.problems.lmdp_tasks:acrobot_q
  sigma0: 0.4
formulation:
  gamma: 0.995
algo:
  horizon: 500

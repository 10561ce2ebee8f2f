# @package _global_
# Cart-pole as a continuous LMDP (docs/mujoco_lmdp.md): swing up from hanging down and balance (IHD),
# or reach the upright target set (formulation=fe). A config of problem=mujoco_lmdp.
defaults:
  - /schema/problem@problem: mujoco_lmdp
  - override /formulation: ihd
  - override /policy: mlp
  - override /critic: td
  - override /algo: candidate_actor_critic
  - _self_

problem:
  name: cartpole_lmdp
  model: cartpole
  q: nmdp_torch.problems.lmdp_tasks:cartpole_q
  terminal: nmdp_torch.problems.lmdp_tasks:cartpole_upright
  sigma0: 1.5
formulation:
  gamma: 0.995
algo:
  horizon: 500

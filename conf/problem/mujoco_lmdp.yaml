# @package _global_
# Any MuJoCo model as a continuous LMDP, trained with Theorem 8 (docs/mujoco_lmdp.md):
#   python train.py problem=mujoco_lmdp problem.model=robot.xml problem.q=costs.py:q problem.sigma0=1.0 \
#       [formulation=fe problem.terminal=costs.py:done [problem.terminal_cost=costs.py:final]]
defaults:
  - /schema/problem@problem: mujoco_lmdp
  - override /formulation: ihd
  - override /policy: mlp
  - override /critic: td
  - override /algo: candidate_actor_critic
  - _self_

formulation:
  gamma: 0.99

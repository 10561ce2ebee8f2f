# @package _global_
# Any MuJoCo model as a finite-horizon NMDP (README "MuJoCo tasks"):
#   python train.py problem=mujoco problem.model=robot.xml problem.cost=costs.py:swing_up problem.horizon=150
defaults:
  - /schema/problem@problem: mujoco
  - override /formulation: fh
  - override /policy: mujoco_mlp
  - override /critic: none
  - override /algo: nmdp_reinforce
  - _self_

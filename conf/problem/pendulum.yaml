# @package _global_
# MuJoCo pendulum swing-up, finite horizon (docs/pendulum.md). Picks its natural defaults for
# the other groups; the command line still wins (python train.py problem=pendulum algo=pi2).
defaults:
  - /schema/problem@problem: pendulum
  - override /formulation: fh
  - override /policy: rbf
  - override /critic: none
  - override /algo: nmdp_reinforce
  - _self_

problem:
  dt: 0.05
  horizon: 100
  sigma: 0.5
  u_max: 5.0
  control_cost: 0.01

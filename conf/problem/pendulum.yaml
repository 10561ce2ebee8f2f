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

# @package _global_
# Your own LDS: python train.py problem=lds_file problem.path=FILE.npz (format: docs/lds.md).
defaults:
  - /schema/problem@problem: lds_file
  - override /formulation: fh
  - override /critic: none
  - override /algo: analytic
  - override /policy: gains
  - _self_

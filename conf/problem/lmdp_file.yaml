# Your own LMDP: python train.py problem=lmdp_file problem.path=FILE.npz (format: README.md).
defaults:
  - /schema/problem@_here_: lmdp_file
  - _self_

defaults:
  - /schema/problem@_here_: lmdp_file
  - _self_

path: ???  # python train.py problem=lmdp_file problem.path=FILE.npz

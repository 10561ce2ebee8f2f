defaults:
  - /schema/policy@_here_: mujoco_mlp
  - _self_

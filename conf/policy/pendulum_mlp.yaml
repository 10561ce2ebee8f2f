defaults:
  - /schema/policy@_here_: pendulum_mlp
  - _self_

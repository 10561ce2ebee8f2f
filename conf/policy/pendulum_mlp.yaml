defaults:
  - /schema/policy@_here_: pendulum_mlp
  - _self_

hidden: [32, 32]

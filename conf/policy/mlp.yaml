defaults:
  - /schema/policy@_here_: mlp
  - _self_

hidden: [64, 64]

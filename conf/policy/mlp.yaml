defaults:
  - /schema/policy@_here_: mlp
  - _self_

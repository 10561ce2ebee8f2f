defaults:
  - /schema/formulation@_here_: fe
  - _self_

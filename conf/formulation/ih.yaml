defaults:
  - /schema/formulation@_here_: ih
  - _self_

defaults:
  - /schema/formulation@_here_: ihd
  - _self_

defaults:
  - /schema/formulation@_here_: fh
  - _self_

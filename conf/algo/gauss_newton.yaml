defaults:
  - /schema/algo@_here_: gauss_newton
  - _self_

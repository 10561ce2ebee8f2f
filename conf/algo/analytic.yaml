defaults:
  - /schema/algo@_here_: analytic
  - _self_

defaults:
  - /schema/algo@_here_: pi2
  - _self_

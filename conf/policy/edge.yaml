defaults:
  - /schema/policy@_here_: edge
  - _self_

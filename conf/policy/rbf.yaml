defaults:
  - /schema/policy@_here_: rbf
  - _self_

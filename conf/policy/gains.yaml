defaults:
  - /schema/policy@_here_: gains
  - _self_

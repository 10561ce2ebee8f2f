defaults:
  - /schema/policy@_here_: table
  - _self_

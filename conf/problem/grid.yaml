defaults:
  - /schema/problem@_here_: grid
  - _self_

defaults:
  - /schema/problem@_here_: grid
  - _self_

height: 10
width: 10
layout: open
step_cost: 1.0

defaults:
  - /schema/problem@_here_: random_graph
  - _self_

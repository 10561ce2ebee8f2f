defaults:
  - /schema/problem@_here_: random_graph
  - _self_

n: 100
degree: 4

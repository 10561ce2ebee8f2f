defaults:
  - /schema/formulation@_here_: ihd
  - _self_

gamma: 0.95

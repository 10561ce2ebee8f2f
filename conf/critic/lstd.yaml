defaults:
  - /schema/critic@_here_: lstd
  - _self_

lam: 0.5
ridge: 1.0e-3

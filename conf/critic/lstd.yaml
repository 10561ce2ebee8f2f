defaults:
  - /schema/critic@_here_: lstd
  - _self_

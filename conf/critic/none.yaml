defaults:
  - /schema/critic@_here_: none
  - _self_

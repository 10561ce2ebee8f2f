defaults:
  - /schema/critic@_here_: exact
  - _self_

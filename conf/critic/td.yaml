defaults:
  - /schema/critic@_here_: td
  - _self_

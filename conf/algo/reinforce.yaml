defaults:
  - /schema/algo@_here_: reinforce
  - _self_

defaults:
  - /schema/algo@_here_: ppo
  - _self_

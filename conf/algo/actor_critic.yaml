defaults:
  - /schema/algo@_here_: actor_critic
  - _self_

defaults:
  - /schema/algo@_here_: candidate_actor_critic
  - _self_

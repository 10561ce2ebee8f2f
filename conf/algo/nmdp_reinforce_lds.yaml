defaults:
  - /schema/algo@_here_: nmdp_reinforce_lds
  - _self_

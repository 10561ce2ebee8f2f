defaults:
  - /schema/algo@_here_: nmdp_reinforce
  - _self_

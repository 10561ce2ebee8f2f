# @package _global_
# A ring of n agents with nearest-neighbour coupling and quadratic cost; each actuator sees
# the agents within problem.mask_radius (null: centralised). Riccati gives the optimum / bound.
defaults:
  - /schema/problem@problem: lds_ring
  - override /formulation: fh
  - override /critic: none
  - override /algo: analytic
  - override /policy: gains
  - _self_

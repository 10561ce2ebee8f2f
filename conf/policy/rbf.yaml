defaults:
  - /schema/policy@_here_: rbf
  - _self_

n_alpha: 10
n_omega: 10
omega_max: 8.0
time_varying: false

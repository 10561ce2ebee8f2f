# @package _global_
# Acrobot as a continuous LMDP (docs/mujoco_lmdp.md): swing up from hanging down with the elbow
# torque only (IHD). A config of problem=mujoco_lmdp.
# dt = 0.01 (the model's 0.02 is halved): at 0.02 MuJoCo's Euler step diverges from ~20 rad/s
# under this noise, speeds a swing-up reaches; q is per step of 0.01 and γ keeps a 4 s horizon.
# The critic predicts normalised values (its λ-returns are ~800) and its first fit regresses on
# Monte Carlo returns: without them it is still far below the values after 25 iterations and
# the policy does not move (docs/mujoco_lmdp.md, "Why the acrobot did not learn").
defaults:
  - /schema/problem@problem: mujoco_lmdp
  - override /formulation: ihd
  - override /policy: mlp
  - override /critic: td
  - override /algo: candidate_actor_critic
  - _self_

problem:
  name: acrobot_lmdp
  model: acrobot
  q: nmdp_torch.problems.lmdp_tasks:acrobot_q
  sigma0: 0.4
  dt: 0.01
formulation:
  gamma: 0.9975
critic:
  normalize: true
  first_lam: 1.0
algo:
  horizon: 500

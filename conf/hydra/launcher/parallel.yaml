# Local parallel sweep (joblib, one process per job): python train.py -m hydra/launcher=parallel seed=0,1,2,3
# Needs the [sweep] extra. Each job runs torch on num_threads (1) threads; n_jobs is how many run at once.
defaults:
  - joblib

n_jobs: 2

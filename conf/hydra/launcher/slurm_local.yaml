# The SLURM preset's launcher path without a cluster: submitit runs each job as a local process.
# python train.py -m hydra/launcher=slurm_local seed=0,1 (what the test suite checks).
defaults:
  - submitit_local

timeout_min: 30
cpus_per_task: 1

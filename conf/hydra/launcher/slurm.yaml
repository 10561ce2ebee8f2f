# SLURM sweep (submitit): python train.py -m hydra/launcher=slurm hydra.launcher.partition=NAME seed=0,1,2,3
# Needs the [sweep] extra and a file system shared with the nodes (the run folders are written there).
# One job per sweep point; every key here can be overridden on the command line (hydra.launcher.KEY=...).
defaults:
  - submitit_slurm

timeout_min: 120          # a pendulum_lmdp default run takes up to ~50 min on a shared CPU
cpus_per_task: 2
mem_gb: 8
tasks_per_node: 1         # data parallel inside a job: torchrun, see README "Multi-node"
nodes: 1
partition: null
array_parallelism: 64     # sweep jobs running at once

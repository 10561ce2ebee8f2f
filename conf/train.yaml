# Primary training config. Groups mirror the package's layers:
#   problem (what the world is) -> formulation -> policy -> critic -> algo
# A problem may switch the other groups' defaults (problem=pendulum picks algo=nmdp_reinforce),
# so it comes last; what you put on the command line still wins.
defaults:
  - train_schema
  - formulation: fe
  - policy: table
  - critic: lstd
  - algo: actor_critic
  - problem: grid
  - override hydra/help: train
  - _self_

seed: 0

hydra:
  run:
    dir: outputs/train/${problem.name}-${formulation.name}-${algo.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    # job folders named by what the job changed: 0_formulation=fe,seed=0
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  # Python logging (our progress lines, library warnings) goes to the run folder's train.log
  # only; the console gets the same lines from the program itself
  job_logging:
    root:
      handlers: [file]
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [resume, problem.path]   # paths would make nested folders

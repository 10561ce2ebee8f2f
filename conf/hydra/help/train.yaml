# python train.py --help (Hydra's own flags: --hydra-help)
app_name: train.py
header: |
  == ${hydra.help.app_name}: policy-gradient training for Noise-Action MDPs (Dvijotham & Todorov) ==

  python train.py [GROUP=OPTION ...] [KEY=VALUE ...]
  Every run writes its own folder (outputs/train/<problem>-<formulation>-<algo>/<time>/) with
  TensorBoard logs, checkpoint.pt, metrics.json, train.log and the composed config (.hydra/).
footer: |
  Docs: README.md (commands, sweeps, multi-node), docs/MATH.md (the corrected formulas),
  docs/pendulum.md, docs/pendulum_lmdp.md, docs/lds.md. Hydra's own flags: --hydra-help.
template: |
  ${hydra.help.header}
  == Config groups (pick one option each; a problem picks natural defaults for the others) ==

    problem       the world: ${options:problem}
    formulation   the objective: fe first exit, ihd discounted (formulation.gamma), ih average cost,
                  fh finite horizon (the problem's horizon)
    policy        how Π_θ is parameterised: ${options:policy}
    critic        how the value of Π_θ is estimated: ${options:critic}
    algo          the training algorithm: ${options:algo}

  == Main options (KEY=VALUE) ==

    seed=0                     every random stream is a function of it (runs are reproducible)
    algo.iterations=N          iterations to train (algo=ppo: algo.env_steps)
    resume=PATH/checkpoint.pt  continue that run; same groups, at least its iterations
    checkpoint_every=50        iterations between checkpoints (one is always written at the end)
    log_every=10               iterations between progress lines when not on a terminal
    progress=true              progress bar / lines, and long evaluations' progress
    num_threads=1              torch threads per process
    hydra.run.dir=DIR          put the run folder elsewhere

  See an option's keys and defaults: python train.py problem=grid --cfg job -p problem
  See the whole composed config:     python train.py [overrides] --cfg job

  == Examples ==

    python train.py formulation=ihd formulation.gamma=0.99
    python train.py problem=pendulum algo=gauss_newton
    python train.py problem=lmdp_file problem.path=my.npz formulation=ih
    python train.py -m seed=0,1,2 hydra/launcher=parallel        # sweep (pip install -e ".[sweep]")
    torchrun --nproc_per_node=4 train.py problem=pendulum        # data parallel

  ${hydra.help.footer}

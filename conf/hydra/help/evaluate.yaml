# python evaluate.py --help
app_name: evaluate.py
header: |
  == ${hydra.help.app_name}: evaluate a checkpoint written by train.py ==

  python evaluate.py checkpoint=PATH/checkpoint.pt [KEY=VALUE ...]
  Rebuilds the problem from the checkpoint's config, evaluates the policy exactly (where the
  problem allows) and by Monte Carlo, and writes metrics.json and pictures to
  outputs/evaluate/<time>/.
footer: |
  Docs: README.md ("Evaluate"). Hydra's own flags: --hydra-help.
template: |
  ${hydra.help.header}
  == Options (KEY=VALUE) ==

    checkpoint=PATH      the checkpoint.pt to evaluate (required)
    num_rollouts=1000    Monte Carlo rollouts (the estimate comes with its standard error)
    seed=0               seed of the evaluation's random streams
    animate=true         MuJoCo problems: render a GIF when OpenGL is available
    num_threads=1        torch threads
    hydra.run.dir=DIR    put the output folder elsewhere

  ${hydra.help.footer}

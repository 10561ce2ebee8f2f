defaults:
  - evaluate_schema
  - override hydra/help: evaluate
  - _self_

hydra:
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S}
  job_logging:
    root:
      handlers: [file]
  job:
    chdir: false

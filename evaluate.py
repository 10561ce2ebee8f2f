#!/usr/bin/env python
"""Evaluate a checkpoint: exact and Monte Carlo metrics, and pictures.

    python evaluate.py checkpoint=outputs/.../checkpoint.pt

The problem is rebuilt from the config saved in the checkpoint, which is loaded with
``torch.load(..., weights_only=True)``. Writes metrics.json and PNGs to its output dir.
"""

import hydra

from nmdp_torch import config

config.register()


@hydra.main(config_path="conf", config_name="evaluate", version_base=None)
def main(cfg):
    from nmdp_torch.cli import run_evaluate

    run_evaluate(cfg)


if __name__ == "__main__":
    import sys

    from nmdp_torch.cli import check_composes, check_writable

    check_composes(sys.argv, "evaluate")   # a config Hydra cannot compose: one line, exit status 2
    check_writable(sys.argv, "evaluate")   # a run folder that cannot be written: likewise
    main()

#!/usr/bin/env python
"""Train a policy.

    python train.py                                   # 10x10 grid world, first exit, LSTD critic
    python train.py problem=random_graph formulation=ihd critic=exact
    python train.py problem=lmdp_file problem.path=my.npz formulation=ih
    python train.py resume=outputs/.../checkpoint.pt algo.iterations=300

Config groups (conf/): problem, formulation, policy, critic, algo. ``--help`` lists them.
Each run writes TensorBoard logs, checkpoint.pt and metrics.json to its Hydra output dir.
"""

import hydra

from nmdp_torch import config

config.register()


@hydra.main(config_path="conf", config_name="train", version_base=None)
def main(cfg):
    from nmdp_torch.cli import run_train

    run_train(cfg)


if __name__ == "__main__":
    import sys

    from nmdp_torch.cli import check_composes, check_writable, resume_argv

    sys.argv = resume_argv(sys.argv)   # resume=CKPT: compose the checkpoint's run, not the default
    check_composes(sys.argv, "train")  # a config Hydra cannot compose: one line, exit status 2
    check_writable(sys.argv, "train")  # a run folder that cannot be written: likewise, before any work
    main()
    from nmdp_torch import distributed

    distributed.exit_worker()          # under torchrun: no interpreter teardown (see there)

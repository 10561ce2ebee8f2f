"""What ``train.py`` and ``evaluate.py`` do once Hydra has composed the config."""

from __future__ import annotations

import contextlib
import os
import sys

import torch
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from . import distributed
from .checkpoint import load_checkpoint, write_json
from .errors import NonFiniteError, UserError
from .seeding import seed_everything


@contextlib.contextmanager
def user_errors():
    """Bad input ends the program with one line on stderr and exit status 2 (1 for NaN)."""
    try:
        yield
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except (NonFiniteError, distributed.OutOfSyncError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)


def _run_dir() -> str:
    return HydraConfig.get().runtime.output_dir


def _setup(cfg: DictConfig) -> None:
    torch.set_num_threads(max(1, int(cfg.num_threads)))
    seed_everything(int(cfg.seed))


def resumed_config(cfg: DictConfig) -> tuple[DictConfig, dict, list[str]]:
    """The checkpoint's config with this command's overrides on top, composed (and so
    type-checked) by Hydra again."""
    ckpt = load_checkpoint(cfg.resume)
    saved = OmegaConf.create(ckpt["config"])
    new = [o for o in HydraConfig.get().overrides.task if not o.startswith("resume=")]
    groups = {"problem", "formulation", "policy", "critic", "algo"}
    changed = [o for o in new if o.split("=", 1)[0].lstrip("+~") in groups]
    if changed:
        raise UserError(f"resume keeps the checkpoint's config groups; cannot change {', '.join(changed)}")
    overrides = list(ckpt.get("overrides", [])) + new + [f"resume={cfg.resume}"]
    try:
        composed = compose(config_name="train", overrides=overrides)
    except Exception:  # config files moved since the checkpoint: fall back to the saved YAML
        composed = OmegaConf.merge(saved, OmegaConf.from_dotlist(new))
        composed.resume = cfg.resume
    return composed, ckpt, overrides


def run_train(cfg: DictConfig) -> dict:
    from .trainers import build_trainer
    from .trainers.base import report

    with user_errors():
        distributed.init()
        ckpt = None
        overrides = [o for o in HydraConfig.get().overrides.task]
        if cfg.resume:
            cfg, ckpt, overrides = resumed_config(cfg)
        _setup(cfg)
        run_dir = _run_dir()
        trainer = build_trainer(cfg, run_dir)      # builds and validates the problem
        if distributed.is_main():
            print(f"run dir: {run_dir}", file=sys.stderr)
        trainer.overrides = [o for o in overrides if not o.startswith("resume=")]
        if ckpt is not None:
            trainer.restore(ckpt)
            print(f"resumed from {cfg.resume} at iteration {trainer.iteration}", file=sys.stderr)
        metrics = trainer.fit()
        report(trainer, metrics)
        return metrics


def run_evaluate(cfg: DictConfig) -> dict:
    from .trainers import build_trainer

    with user_errors():
        ckpt = load_checkpoint(cfg.checkpoint)
        train_cfg = OmegaConf.create(ckpt["config"])
        torch.set_num_threads(max(1, int(cfg.num_threads)))
        seed_everything(int(cfg.seed))
        out_dir = _run_dir()
        trainer = build_trainer(train_cfg, out_dir)
        trainer.restore(ckpt)
        metrics = trainer.evaluate(cfg, out_dir)
        metrics = {"checkpoint": os.path.abspath(cfg.checkpoint), "iteration": trainer.iteration, **metrics}
        path = os.path.join(out_dir, "metrics.json")
        write_json(path, metrics)
        for k, v in metrics.items():
            if isinstance(v, (int, float)):
                print(f"{k}: {v:.6g}" if isinstance(v, float) else f"{k}: {v}", file=sys.stderr)
        print(f"metrics: {path}", file=sys.stderr)
        for f in sorted(os.listdir(out_dir)):
            if f.endswith((".png", ".gif", ".mp4")):
                print(f"figure:  {os.path.join(out_dir, f)}", file=sys.stderr)
        return metrics

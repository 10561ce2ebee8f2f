"""Shared fixtures: small problems of every kind, and a helper to run the CLI."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

torch.set_num_threads(1)


def run_cli(script: str, *overrides: str, cwd: str, timeout: float = 240) -> subprocess.CompletedProcess:
    """Run ``python <script> overrides...`` as a user would; returns the finished process."""
    env = {**os.environ, "PYTHONPATH": ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "HYDRA_FULL_ERROR": "0"}
    return subprocess.run([sys.executable, os.path.join(ROOT, script), *overrides], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def cli(tmp_path):
    def call(script: str, *overrides: str, **kw):
        return run_cli(script, *overrides, cwd=str(tmp_path), **kw)
    return call


def compose(*overrides: str):
    """The train config composed by Hydra, as train.py would see it."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from nmdp_torch import config
    config.register()
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base=None):
        return hydra_compose("train", overrides=list(overrides))

"""Defaults that work out of the box on a model with any number of actuators m: candidate
counts that are k^m, an evaluation scheme that exists for that m (cells only up to m = 2), and
for m = 1 exactly the numbers the pendulum results were measured with."""

from __future__ import annotations

import json

import pytest
from omegaconf import OmegaConf

from conftest import run_cli
from nmdp_torch.errors import ConfigError
from nmdp_torch.trainers.candidates import resolve_candidate_defaults


def _algo(**given):
    base = {"candidate_scheme": "gauss_hermite", "candidates": None, "eval_scheme": None,
            "eval_candidates": None, "eval_kl_nodes": None}
    return OmegaConf.create({**base, **given})


@pytest.mark.parametrize("m, expect", [
    (1, (16, "cells", 128, 32)),          # the measured pendulum defaults, unchanged
    (2, (16, "cells", 256, 36)),          # 4² nodes, 16² cells
    (3, (27, "random", 128, 27)),         # no cells beyond m = 2
    (6, (64, "random", 128, 64)),
])
def test_candidate_defaults_follow_the_number_of_actuators(m, expect):
    a = _algo()
    resolve_candidate_defaults(a, m)
    assert (a.candidates, a.eval_scheme, a.eval_candidates, a.eval_kl_nodes) == expect


def test_given_values_are_kept_and_hopeless_tensor_products_refused():
    a = _algo(candidates=25, eval_scheme="random", eval_candidates=64, eval_kl_nodes=9)
    resolve_candidate_defaults(a, 2)
    assert (a.candidates, a.eval_scheme, a.eval_candidates, a.eval_kl_nodes) == (25, "random", 64, 9)
    a = _algo(candidate_scheme="random")
    resolve_candidate_defaults(a, 13)
    assert a.candidates == 64
    with pytest.raises(ConfigError, match="candidate_scheme=random"):
        resolve_candidate_defaults(_algo(), 13)


def test_a_two_actuator_model_trains_and_evaluates_as_a_continuous_lmdp_at_the_defaults(tmp_path):
    """Before: the run trained, then its final evaluation refused 128 cells (not a square)."""
    (tmp_path / "q.py").write_text("def q(qpos, qvel):\n    return 0.01 * (qpos ** 2).sum(-1)\n")
    r = run_cli("train.py", "problem=mujoco_lmdp", "problem.model=arm2", "problem.q=q.py:q", "problem.sigma0=0.1",
                "algo.iterations=1", "algo.num_trajectories=4", "algo.horizon=10", "algo.eval_rollouts=4",
                "hydra.run.dir=run", cwd=str(tmp_path))
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["candidates"] == 16 and m["objective"] > 0
    # the checkpoint's config says what ran (resume and evaluate rebuild exactly this)
    from nmdp_torch.checkpoint import load_checkpoint
    algo = OmegaConf.create(load_checkpoint(str(tmp_path / "run" / "checkpoint.pt"))["config"]).algo
    assert (algo.candidates, algo.eval_scheme, algo.eval_candidates) == (16, "cells", 256)

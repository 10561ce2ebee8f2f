"""fit() callbacks: they see every step in order, can stop training, and leave the run's
checkpoint and metrics.json as a stopped run's."""

from __future__ import annotations

import json

import torch

from conftest import compose
from nmdp_torch.trainers import build_trainer
from nmdp_torch.trainers.base import Callback


class Recorder(Callback):
    def __init__(self, stop_at=None):
        self.events, self.stop_at = [], stop_at

    def on_train_start(self, trainer):
        self.events.append(("start", trainer.iteration))

    def on_step_end(self, trainer, iteration, metrics):
        assert trainer.iteration == iteration
        self.events.append(("step", iteration, metrics["objective"], metrics["samples"]))
        return iteration == self.stop_at

    def on_train_end(self, trainer, metrics):
        self.events.append(("end", metrics["iterations"]))


def _trainer(tmp_path, iterations=6):
    cfg = compose("problem.height=4", "problem.width=4", f"algo.iterations={iterations}", "progress=false",
                  "checkpoint_every=100000", "algo.eval_every=1")
    return build_trainer(cfg, str(tmp_path))


def test_callbacks_see_every_step_and_can_stop(tmp_path):
    rec, plain = Recorder(stop_at=3), []
    metrics = _trainer(tmp_path).fit(callbacks=[rec, lambda t, i, m: plain.append(i)])
    assert [e[0] for e in rec.events] == ["start", "step", "step", "step", "end"]
    assert [e[1] for e in rec.events[1:4]] == [1, 2, 3] and plain == [1, 2, 3]
    assert metrics["iterations"] == 3 and rec.events[-1] == ("end", 3)
    assert json.loads((tmp_path / "metrics.json").read_text())["iterations"] == 3
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["iteration"] == 3


def test_a_stopped_run_equals_a_shorter_run(tmp_path):
    """Stopping by callback at iteration 3 leaves the same policy as asking for 3 iterations."""
    stopped = _trainer(tmp_path / "a")
    stopped.fit(callbacks=lambda t, i, m: i == 3)
    short = _trainer(tmp_path / "b", iterations=3)
    short.fit()
    assert torch.equal(stopped.policy.tilt.f, short.policy.tilt.f)


def test_callbacks_get_the_logged_scalars_of_every_iteration(tmp_path):
    rec = Recorder()
    trainer = _trainer(tmp_path, iterations=4)
    trainer.fit(callbacks=[rec])
    steps = [e for e in rec.events if e[0] == "step"]
    assert [s[1] for s in steps] == [1, 2, 3, 4]
    # samples are cumulative: every iteration of LSTD actor-critic collects rollouts
    assert all(b[3] > a[3] for a, b in zip(steps, steps[1:]))


def test_relative_gap_is_zero_where_objective_and_optimum_agree_to_rounding():
    """q stored as integers truncated to 0: J = 0 against J* = 6e-17 read a gap of −1 (−100 %)."""
    import pytest

    from nmdp_torch.trainers.base import relative_gap
    assert relative_gap(0.0, 6e-17) == 0.0
    assert relative_gap(18.0009, 17.9849) == pytest.approx(0.016 / 17.9849)
    assert relative_gap(1e-3, 1e-6) == pytest.approx(999.0)       # a real gap above a tiny optimum stays relative
    assert relative_gap(17.9849 * (1 + 1e-14), 17.9849) == 0.0

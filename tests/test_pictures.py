"""Evaluation pictures explain themselves: every colour bar is labelled and every marked thing
(trajectories, goal, start, the ±π lines) is in a legend."""

from __future__ import annotations

import matplotlib
import pytest
from omegaconf import OmegaConf

from conftest import compose
from nmdp_torch.trainers import build_trainer

matplotlib.use("Agg")


def _figures(monkeypatch):
    from matplotlib.figure import Figure
    saved = []
    real = Figure.savefig

    def keep(fig, *a, **kw):
        saved.append(fig)
        return real(fig, *a, **kw)
    monkeypatch.setattr(Figure, "savefig", keep)
    return saved


def _labels(fig):
    legends, colorbars = [], []
    for ax in fig.axes:
        if ax.get_label() == "<colorbar>":
            colorbars.append(ax.get_ylabel())
        elif ax.get_legend() is not None:
            legends += [t.get_text() for t in ax.get_legend().get_texts()]
    return legends, colorbars


EVAL = OmegaConf.create({"num_rollouts": 8, "seed": 0, "animate": False, "num_threads": 1, "device": "cpu"})


@pytest.mark.parametrize("overrides,legend,colorbars", [
    (["problem.height=4", "problem.width=4", "algo.iterations=2"],
     {"sampled trajectories", "start", "goal (lowest state cost)"}, 2),
    (["problem=pendulum", "problem.horizon=20", "algo.iterations=1", "algo.num_rollouts=4"],
     {"α = ±π: upright", "±u_max: bound on the command", "noiseless rollout", "upright"}, 1),
    (["problem=pendulum_lmdp", "formulation=fe", "algo.iterations=1", "algo.num_trajectories=2",
      "algo.horizon=10", "algo.candidates=4", "algo.eval_candidates=4", "algo.eval_rollouts=2",
      "critic.epochs=1", "policy.hidden=[4]", "critic.hidden=[4]"],
     {"sampled trajectories", "start state"}, 3),
])
def test_evaluation_pictures_have_legends_and_labelled_colour_bars(overrides, legend, colorbars, tmp_path,
                                                                   monkeypatch):
    trainer = build_trainer(compose(*overrides, "progress=false"), str(tmp_path))
    trainer.fit()
    figures = _figures(monkeypatch)
    trainer.evaluate(EVAL, str(tmp_path))
    assert figures
    legends, bars = _labels(figures[0])
    assert legend <= set(legends), legends
    assert len(bars) >= colorbars and all(bars), bars

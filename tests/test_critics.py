"""Critics recover the exact value of a fixed policy as data grows."""

from __future__ import annotations

import pytest
import torch

from nmdp_torch.critics import LSTDCritic, TDCritic, linear_features
from nmdp_torch.exact import lmdp
from nmdp_torch.exact.evaluation import evaluate_policy
from nmdp_torch.formulation import Formulation
from nmdp_torch.policies.tilted import LookupFeatures, mlp
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.seeding import generator
from nmdp_torch.trainers.actor_critic import ActorCriticTrainer


class _Batches:
    """Rollouts of a fixed policy turned into critic batches (the trainer's own code path)."""

    def __init__(self, form):
        self.form = form
        self.gamma = 0.9 if form == "ihd" else None
        self.problem = p = grid_world(6, 6, layout="rooms", formulation=form).validate(form, 0.9)
        f = lmdp.solve(p, form, 0.9).tilt + 0.3 * torch.randn(p.n, generator=torch.Generator().manual_seed(0),
                                                               dtype=torch.float64)
        self.log_pi = lmdp.tilted_log_pi(p, f)
        self.exact = evaluate_policy(p, self.log_pi, form, 0.9)
        t = ActorCriticTrainer.__new__(ActorCriticTrainer)   # borrow critic_batch without a config
        t.problem, t.formulation = p, Formulation.of(form, 0.9)
        self.trainer = t

    def batch(self, k, num):
        from nmdp_torch.rollouts.tabular import sample_trajectories
        traj = sample_trajectories(self.problem, self.log_pi, num, 150, self.form, generator(0, "rollout", 0, k),
                                   burn_in=30 if self.form == "ih" else 0)
        return self.trainer.critic_batch(traj, self.log_pi)

    def error(self, critic):
        v = critic.values(torch.arange(self.problem.n))
        x = self.exact.v
        mu = self.exact.mu / self.exact.mu.sum()
        keep = ~self.problem.terminal
        if self.form == "ih":
            v = v - mu @ v
        return float(torch.sqrt((mu[keep] * (v - x)[keep] ** 2).sum()))


@pytest.mark.parametrize("form", ["fe", "ihd", "ih"])
@pytest.mark.parametrize("lam", [0.0, 0.7])
def test_lstd_error_falls_with_data(form, lam):
    data = _Batches(form)
    errors = []
    for num in (8, 128, 2048):
        critic = LSTDCritic(linear_features(data.problem, "one_hot"), form, data.gamma, lam=lam, ridge=1e-6)
        critic.fit(data.batch(num, num))
        errors.append(data.error(critic))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.01 * float(data.exact.v.abs().max())
    if form == "ih":
        assert critic.rho == pytest.approx(data.exact.rho, rel=0.02)


def test_lstd_memory_averages_batches():
    data = _Batches("ihd")
    one = LSTDCritic(linear_features(data.problem, "one_hot"), "ihd", 0.9, ridge=1e-6)
    many = LSTDCritic(linear_features(data.problem, "one_hot"), "ihd", 0.9, ridge=1e-6, memory=1.0)
    for k in range(8):
        b = data.batch(k, 32)
        one.fit(b)
        many.fit(b)
    assert data.error(many) < data.error(one)


@pytest.mark.parametrize("form", ["fe", "ihd", "ih"])
def test_td_critic_learns_the_value(form):
    data = _Batches(form)
    p = data.problem
    torch.manual_seed(0)
    critic = TDCritic(mlp(p.features.shape[1], [32, 32]), LookupFeatures(p.features), form, data.gamma,
                      lam=0.7, lr=1e-2, epochs=20, minibatch=8192, generator=generator(0, "critic"))
    before = data.error(critic)
    for k in range(5):
        critic.fit(data.batch(k, 96))
    after = data.error(critic)
    assert after < 0.25 * before

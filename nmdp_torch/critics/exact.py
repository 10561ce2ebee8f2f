"""The exact critic: v and μ of the current policy by sparse linear solves (tabular only)."""

from __future__ import annotations

import torch

from ..exact.evaluation import EvaluationCache, PolicyEvaluation
from ..problems.tabular import TabularProblem
from .base import Critic


class ExactCritic(Critic):
    exact = True

    def __init__(self, problem: TabularProblem, formulation, gamma: float | None = None):
        super().__init__(formulation, gamma)
        self.problem = problem
        self.evaluation: PolicyEvaluation | None = None
        # a trainer that evaluates the same policy for its own log shares this cache
        self.evaluations = EvaluationCache(problem, self.formulation)

    def evaluate(self, log_pi: torch.Tensor) -> PolicyEvaluation:
        self.evaluation = self.evaluations(log_pi)
        if self.evaluation.rho is not None:
            self.rho = self.evaluation.rho
        return self.evaluation

    def values(self, states: torch.Tensor) -> torch.Tensor:
        return self.evaluation.v[states]

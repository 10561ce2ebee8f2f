"""Each state's successors as a weighted set: the one shape every infinite-horizon estimator reads.

A tabular problem *enumerates* Next(x) with base weights P0(x'|x); a continuous problem
(the MuJoCo pendulum LMDP) *draws* M candidates from P0(·|x), with weights 1/M or
Gauss–Hermite weights. Either way the policy tilts the base weights by exp(−f(x')), and
Π[h](x), KL and the Theorem 8 covariance are segment reductions over the same flat arrays.

Layout (ragged, flat, segments contiguous and sorted): candidate ``i`` belongs to source
``seg[i]`` in ``0..num_sources-1``; ``log_base[i]`` is its log base weight (each segment's
base weights sum to 1); ``next`` holds the candidate states (long indices for tables, an
``(N, d)`` float tensor for continuous states); ``edge`` is the CSR edge id on tables.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def segment_sum(x: torch.Tensor, seg: torch.Tensor, num: int) -> torch.Tensor:
    """Sum of ``x`` (N, ...) over each segment -> (num, ...)."""
    out = x.new_zeros((num,) + x.shape[1:])
    return out.index_add(0, seg, x)


def segment_max(x: torch.Tensor, seg: torch.Tensor, num: int) -> torch.Tensor:
    out = x.new_full((num,), -torch.inf)
    return out.scatter_reduce(0, seg, x, reduce="amax", include_self=True)


def segment_logsumexp(x: torch.Tensor, seg: torch.Tensor, num: int) -> torch.Tensor:
    """log Σ_{i in segment} exp(x_i), stable (max-shifted). Differentiable in ``x``."""
    m = segment_max(x.detach(), seg, num)
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
    return m + torch.log(segment_sum(torch.exp(x - m[seg]), seg, num))


def segment_log_softmax(x: torch.Tensor, seg: torch.Tensor, num: int) -> torch.Tensor:
    return x - segment_logsumexp(x, seg, num)[seg]


def segment_sample(log_probs: torch.Tensor, seg: torch.Tensor, num: int,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """Draw one candidate per segment from normalised ``log_probs``; returns flat indices (num,).

    Inverse CDF on the global cumulative sum: segments are contiguous, so segment s owns the
    interval [C(start_s), C(end_s)) of the running total and one ``searchsorted`` serves all.
    """
    p = torch.exp(log_probs.detach())
    csum = torch.cumsum(p, 0)
    counts = torch.bincount(seg, minlength=num)
    ends = torch.cumsum(counts, 0)
    starts = ends - counts
    lo = torch.where(starts > 0, csum[(starts - 1).clamp(min=0)], torch.zeros_like(csum[:num]))
    hi = csum[ends - 1]
    u = torch.rand(num, generator=generator, dtype=p.dtype, device=p.device)
    idx = torch.searchsorted(csum, lo + u * (hi - lo), right=True)
    return torch.minimum(torch.maximum(idx, starts), ends - 1)


@dataclass
class Successors:
    """Candidate next states of ``num_sources`` source states (see module docstring)."""

    seg: torch.Tensor
    log_base: torch.Tensor
    next: torch.Tensor
    num_sources: int
    edge: torch.Tensor | None = None
    source: torch.Tensor | None = None  # the source states themselves (tables: indices)

    def __len__(self) -> int:
        return int(self.seg.shape[0])

    def expect(self, probs: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """Π[h](x) = Σ_{x'} Π(x'|x) h(x') for every source, given per-candidate probs."""
        if h.dim() > 1:
            return segment_sum(probs.unsqueeze(-1) * h, self.seg, self.num_sources)
        return segment_sum(probs * h, self.seg, self.num_sources)

    def log_softmax(self, logits: torch.Tensor) -> torch.Tensor:
        return segment_log_softmax(logits, self.seg, self.num_sources)

    def sample(self, log_probs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Index (into the flat candidate arrays) of one draw per source."""
        return segment_sample(log_probs, self.seg, self.num_sources, generator)

    def take(self, sources: torch.Tensor) -> "Successors":
        """The candidate sets of the given sources only (renumbered 0..k−1), for sets whose
        sources all own the same number of contiguous candidates (drawn candidates)."""
        M = len(self) // self.num_sources
        if M * self.num_sources != len(self):
            raise ValueError("take() needs the same number of candidates per source")
        k = sources.numel()
        idx = (sources[:, None] * M + torch.arange(M)).reshape(-1)
        return Successors(seg=torch.arange(k).repeat_interleave(M), log_base=self.log_base[idx],
                          next=self.next[idx], num_sources=k,
                          edge=None if self.edge is None else self.edge[idx],
                          source=None if self.source is None else self.source[sources])

"""Schemas for ``conf/formulation``: which objective (MATH.md §1)."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Formulation(StrEnum):
    fe = "fe"     # first exit
    ihd = "ihd"   # infinite horizon, discounted
    ih = "ih"     # infinite horizon, average cost
    fh = "fh"     # finite horizon (the horizon is the problem's)


@dataclass
class FormulationConfig:
    name: Formulation = Formulation.fe
    gamma: float = 0.95                   # used by ihd only


SCHEMAS = {
    "fe": FormulationConfig(name=Formulation.fe),
    "ihd": FormulationConfig(name=Formulation.ihd),
    "ih": FormulationConfig(name=Formulation.ih),
    "fh": FormulationConfig(name=Formulation.fh),
}

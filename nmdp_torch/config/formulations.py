"""Schemas for ``conf/formulation``: which objective (docs/MATH.md §1). What each one means
to the code is :class:`nmdp_torch.formulation.Formulation`, built from this group."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class FormulationName(StrEnum):
    fe = "fe"     # first exit
    ihd = "ihd"   # infinite horizon, discounted
    ih = "ih"     # infinite horizon, average cost
    fh = "fh"     # finite horizon (the horizon is the problem's)


@dataclass
class FormulationConfig:
    name: FormulationName = FormulationName.fe
    gamma: float = 0.95                   # used by ihd only


SCHEMAS = {
    "fe": FormulationConfig(name=FormulationName.fe),
    "ihd": FormulationConfig(name=FormulationName.ihd),
    "ih": FormulationConfig(name=FormulationName.ih),
    "fh": FormulationConfig(name=FormulationName.fh),
}

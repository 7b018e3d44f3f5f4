"""Engine-neutral physical parameters (and, later, DR distributions and reality profiles)."""

from randomization.distributions import PRESETS, DomainRandomization, Range, resolve
from randomization.params import PARAM_FIELDS, ParamBatch, ParamError, PhysicsParams

__all__ = [
    "PARAM_FIELDS",
    "PRESETS",
    "DomainRandomization",
    "ParamBatch",
    "ParamError",
    "PhysicsParams",
    "Range",
    "resolve",
]

"""Beliefs over sources: particle filters, NUTS, diagnostics (and, later, information)."""

from infomarl.inference import diagnostics, mcmc, particle_filter, resampling
from infomarl.inference.belief import MeasurementLog, ParticleBelief
from infomarl.inference.particle_filter import FilterState, UpdateInfo

__all__ = [
    "ParticleBelief",
    "MeasurementLog",
    "FilterState",
    "UpdateInfo",
    "particle_filter",
    "mcmc",
    "diagnostics",
    "resampling",
]

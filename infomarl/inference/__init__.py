"""Beliefs over sources: particle filters, NUTS, information utilities, diagnostics."""

from infomarl.inference import (
    decentralized,
    diagnostics,
    information,
    mcmc,
    particle_filter,
    resampling,
)
from infomarl.inference.belief import MeasurementLog, ParticleBelief
from infomarl.inference.grid import GridBelief, HitModel
from infomarl.inference.information import (
    EIGResult,
    action_mutual_information,
    entropy,
    expected_information_gain,
    gaussian_entropy,
    gaussian_kl,
    information_gain,
    kl_divergence,
    linear_gaussian_eig,
    nmc_eig,
)
from infomarl.inference.particle_filter import FilterState, UpdateInfo

__all__ = [
    "ParticleBelief",
    "GridBelief",
    "HitModel",
    "MeasurementLog",
    "FilterState",
    "UpdateInfo",
    "EIGResult",
    "entropy",
    "gaussian_entropy",
    "kl_divergence",
    "gaussian_kl",
    "information_gain",
    "expected_information_gain",
    "nmc_eig",
    "linear_gaussian_eig",
    "action_mutual_information",
    "particle_filter",
    "decentralized",
    "mcmc",
    "information",
    "diagnostics",
    "resampling",
]

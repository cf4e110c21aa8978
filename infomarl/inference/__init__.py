"""Beliefs over sources: particle filters, NUTS, information utilities, diagnostics."""

import warnings

from infomarl.inference import (
    decentralized,
    diagnostics,
    information,
    mcmc,
    particle_filter,
    resampling,
)
from infomarl.inference.belief import AbstractBelief, MeasurementLog, ParticleBelief
from infomarl.inference.grid import GridBelief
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
from infomarl.plumes import otto as _otto

__all__ = [
    "AbstractBelief",
    "ParticleBelief",
    "GridBelief",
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


def __getattr__(name: str):
    if name == "HitModel":  # a forward model: it lives in ``infomarl.plumes`` now
        warnings.warn("`infomarl.inference.HitModel` moved to `infomarl.plumes.HitModel`; import "
                      "it from there (the old path goes in the next release)",
                      DeprecationWarning, stacklevel=2)
        return _otto.HitModel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

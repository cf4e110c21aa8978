"""Forward models of a release (steady plumes, an intermittent puff world, OTTO's grid hit
model), sensors, priors and scenarios."""

from infomarl.plumes.base import AbstractPlume, AbstractSensor
from infomarl.plumes.gaussian import GaussianPlume
from infomarl.plumes.isotropic import IsotropicPlume
from infomarl.plumes.otto import HitModel, otto_mean_hits
from infomarl.plumes.puff import PuffPlume, PuffState
from infomarl.plumes.scenarios import NamedScenario, get_scenario
from infomarl.plumes.sensors import (
    CoarsenedSensor,
    GaussianSensor,
    IntermittentSensor,
    LogNormalSensor,
    PoissonSensor,
    ThresholdSensor,
)
from infomarl.plumes.source import PARAM_NAMES, Scenario, SourceParams, SourcePrior

__all__ = [
    "AbstractPlume",
    "AbstractSensor",
    "GaussianPlume",
    "IsotropicPlume",
    "HitModel",
    "otto_mean_hits",
    "PuffPlume",
    "PuffState",
    "CoarsenedSensor",
    "GaussianSensor",
    "IntermittentSensor",
    "LogNormalSensor",
    "PoissonSensor",
    "ThresholdSensor",
    "PARAM_NAMES",
    "Scenario",
    "SourceParams",
    "SourcePrior",
    "NamedScenario",
    "get_scenario",
]

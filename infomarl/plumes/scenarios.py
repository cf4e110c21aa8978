"""Named scenarios: a forward model, a sensor, a prior, and where a team starts.

``get_scenario(name)`` returns a :class:`NamedScenario`: the :class:`~infomarl.plumes.Scenario`
(plume, sensor, prior; the prior's box is the domain) plus the settings an experiment needs to
reproduce the task — where agents start, how fast they move, and the region releases are drawn
from so that the plume lies inside the domain. The scenario is what every agent *knows* (the
physics and the domain); the release itself is hidden and drawn per episode.

- ``"default"``: 100 m x 100 m, 3 m/s wind towards +x, class C (slightly unstable), a
  concentration sensor with a 1 mg/m^3 noise floor; agents start on the downwind edge, so the
  plume crosses them within a few steps.
- ``"sparse"``: the regime of the position paper's Figure 3 — a 500 m x 500 m domain, 2 m/s
  wind, class F (very stable: a narrow plume), a sensor whose noise floor (0.2 mg/m^3) hides
  everything but the plume's core, and agents that start on the upwind edge, so most
  readings are background noise around zero until the team finds the plume.
"""

from __future__ import annotations

from typing import NamedTuple

from infomarl.plumes.gaussian import GaussianPlume
from infomarl.plumes.sensors import GaussianSensor
from infomarl.plumes.source import Scenario, SourcePrior

__all__ = ["NamedScenario", "SCENARIOS", "START_MODES", "get_scenario", "default_scenario",
           "sparse_scenario"]

#: Start layouts a :class:`NamedScenario` may ask for (``PlumeSearch(start=...)``).
START_MODES = ("downwind", "upwind", "crosswind", "random")


class NamedScenario(NamedTuple):
    """A scenario with the settings of its task.

    Attributes:
        name: the registry name.
        scenario: the :class:`Scenario` (the prior's box is the domain, m).
        start: where agents start: one of :data:`START_MODES`.
        max_speed: distance an agent moves per step (m).
        release_box: ``((x_lo, x_hi), (y_lo, y_hi))`` (m) releases are drawn from uniformly,
            with ``log_rate`` within 0.5 of the prior mean: a box upwind enough that the
            plume stays inside the domain.
        comm_range: radius (m) of ``"range"`` communication.
        description: one line for humans.
    """

    name: str
    scenario: Scenario
    start: str
    max_speed: float
    release_box: tuple[tuple[float, float], tuple[float, float]]
    comm_range: float
    description: str


def default_scenario() -> Scenario:
    """A 100 m x 100 m domain, 3 m/s wind towards +x, class C (slightly unstable), rural.

    The sensor reads concentration (g/m^3) with a 1 mg/m^3 noise floor and 10 % relative
    noise; the prior is uniform over the domain with ``log_rate ~ N(0, 1)`` (log g/s).
    """
    return Scenario(
        GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="C", release_height=2.0,
                      sensor_height=1.5),
        GaussianSensor(sigma=1e-3, relative=0.1),
        SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.0, log_rate_std=1.0),
    )


def sparse_scenario() -> Scenario:
    """A 500 m x 500 m domain, 2 m/s wind towards +x, class F (very stable), rural.

    The plume is narrow (crosswind s.d. about 8 m at 200 m downwind) and the sensor's noise
    floor is 0.2 mg/m^3 with 10 % relative noise, so outside the plume's core a reading is
    noise around zero. Prior: uniform over the domain, ``log_rate ~ N(0, 1)`` (log g/s).
    """
    return Scenario(
        GaussianPlume(wind_speed=2.0, wind_direction=0.0, stability="F", release_height=2.0,
                      sensor_height=1.5),
        GaussianSensor(sigma=2e-4, relative=0.1),
        SourcePrior(((0.0, 500.0), (0.0, 500.0)), log_rate_mean=0.0, log_rate_std=1.0),
    )


def _default() -> NamedScenario:
    return NamedScenario("default", default_scenario(), "downwind", 2.0,
                         ((10.0, 60.0), (20.0, 80.0)), 30.0,
                         "100 m domain, class C, agents on the downwind edge (dense)")


def _sparse() -> NamedScenario:
    return NamedScenario("sparse", sparse_scenario(), "upwind", 5.0,
                         ((100.0, 300.0), (100.0, 400.0)), 150.0,
                         "500 m domain, class F narrow plume, agents on the upwind edge, most "
                         "readings background (the paper's Figure 3 regime)")


SCENARIOS = {"default": _default, "sparse": _sparse}


def get_scenario(name: str) -> NamedScenario:
    """The named scenario ``name`` (one of :data:`SCENARIOS`).

    Raises:
        ValueError: an unknown name.
    """
    if not isinstance(name, str) or name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose from {tuple(SCENARIOS)}")
    return SCENARIOS[name]()

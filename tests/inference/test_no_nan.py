"""No NaN, ever: beliefs, weights, log-evidence and information gain stay finite over
scenarios with extreme plume parameters, all four sensors, measurement values at their
extremes, and positions on, beside and far from the source (a hypothesis property test,
derandomized; the benchmark ``benchmarks/particle_filter.py nonan`` runs many more cases)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from infomarl.inference import particle_filter as pf
from infomarl.plumes import (
    GaussianPlume,
    GaussianSensor,
    LogNormalSensor,
    PoissonSensor,
    Scenario,
    SourcePrior,
    ThresholdSensor,
)

#: Per sensor: the sensor, and measurement values at the extremes of what it can produce.
SENSORS = {
    "gaussian": (GaussianSensor(sigma=1e-3, relative=0.1), (-1e6, 0.0, 1e-30, 1e6)),
    "lognormal": (LogNormalSensor(sigma=0.3, floor=1e-6), (1e-30, 1e-6, 1.0, 1e30)),
    "poisson": (PoissonSensor(dt=1.0, background=0.0), (0.0, 1.0, 1e6)),
    "threshold": (ThresholdSensor(threshold=1e-3, false_alarm=0.0, miss=0.0), (0.0, 1.0)),
}
#: Offsets (m) of the measurement from a particle's source: on it, within ``min_distance``
#: downwind and upwind, on the boundary's neighbourhood, and far away.
OFFSETS = ((0.0, 0.0), (1e-4, 0.0), (-1e-4, 0.0), (0.5, 1e-3), (1.0, 0.0), (300.0, -200.0))


def check_finite(state, info):
    lw = np.asarray(state.belief.log_weights)
    assert not np.isnan(lw).any() and np.isfinite(lw).any() and not (lw == np.inf).any()
    for v in state.belief.particles:
        assert np.isfinite(np.asarray(v)).all()
    for name in ("log_evidence",):
        assert np.isfinite(float(getattr(state, name))), name
    for name in ("ess", "log_evidence_increment", "information_gain"):
        assert np.isfinite(float(getattr(info, name))), name


@settings(derandomize=True, max_examples=12, deadline=None)
@given(
    sensor=st.sampled_from(sorted(SENSORS)),
    wind_speed=st.sampled_from([0.05, 3.0, 50.0]),
    wind_direction=st.floats(-np.pi, np.pi),
    heights=st.sampled_from([(0.0, 0.0), (2.0, 1.5), (30.0, 0.0)]),
    log_rate_mean=st.sampled_from([-20.0, 0.0, 20.0]),
    offset=st.sampled_from(OFFSETS),
    values=st.lists(st.integers(0, 3), min_size=3, max_size=3),
)
@pytest.mark.slow
def test_filter_stays_finite(sensor, wind_speed, wind_direction, heights, log_rate_mean,
                             offset, values):
    model, extremes = SENSORS[sensor]
    scenario = Scenario(
        GaussianPlume(wind_speed=wind_speed, wind_direction=wind_direction, stability="C",
                      release_height=heights[0], sensor_height=heights[1]),
        model, SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean, 1.0))
    state = pf.init(jax.random.key(0), scenario, 64, capacity=4)
    source = np.array([float(state.belief.particles.x[0]), float(state.belief.particles.y[0])])
    xy = jnp.asarray(source + np.asarray(offset), jnp.float32)
    for t, v in enumerate(values):
        y = extremes[v % len(extremes)]
        state, info = pf.update(jax.random.key(t + 1), state, scenario, xy, y)
        check_finite(state, info)

"""Simulation-based calibration of the particle filter on long, spatially clustered runs.

For each release a source is drawn from the prior, a hovering team's clustered measurements
are simulated from it, and the filter's posterior CDF at the true value (the probability
integral transform, PIT) is recorded per parameter. A calibrated posterior makes the PIT
uniform on [0, 1] (Talts et al. 2018). ``benchmarks/particle_filter.py sbc`` runs the full
check (>= 100 releases of >= 1000 measurements).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from infomarl.inference import particle_filter as pf
from infomarl.plumes import GaussianPlume, GaussianSensor, Scenario, SourcePrior


def clustered_scenario():
    # A 20 m x 20 m prior box upwind of the team's hovering patch (x 45-55 m), so every
    # prior source reaches the sensors: the measurements inform all three parameters.
    return Scenario(GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="C",
                                  release_height=2.0, sensor_height=1.5),
                    GaussianSensor(sigma=1e-3, relative=0.1),
                    SourcePrior(((20.0, 40.0), (45.0, 65.0)), log_rate_mean=0.0,
                                log_rate_std=1.0))


def hovering_positions(key, num_steps, num_agents=4):
    """``[T, 2]`` positions of ``num_agents`` agents hovering at fixed stations in a 10 m patch
    (independent of the source, as SBC requires), taking turns."""
    key_station, key_jitter = jax.random.split(key)
    stations = jnp.array([45.0, 50.0]) + 10.0 * jax.random.uniform(key_station, (num_agents, 2))
    jitter = 0.5 * jax.random.normal(key_jitter, (num_steps, 2))
    return stations[jnp.arange(num_steps) % num_agents] + jitter


def sbc_pit(key, scenario, num_releases, num_steps, num_particles, options=None):
    """``[R, 3]`` PIT values of the filter's final posterior at the true source."""
    key_src, key_xy, key_y, key_init, key_run = jax.random.split(key, 5)
    truth = scenario.sample_prior(key_src, num_releases)
    xy = jax.vmap(lambda k: hovering_positions(k, num_steps))(
        jax.random.split(key_xy, num_releases))
    y = jax.vmap(scenario.simulate)(jax.random.split(key_y, num_releases), truth, xy)
    team_step = pf.build_kernel(options).team_step
    states = jax.vmap(lambda k: pf.init(k, scenario, num_particles, num_steps))(
        jax.random.split(key_init, num_releases))

    @jax.jit
    def go(states, xy, y):
        def body(states, inputs):
            k, xy_t, y_t = inputs
            keys = jax.random.split(k, num_releases)
            return team_step(keys, states, scenario, xy_t[:, None], y_t[:, None],
                             jnp.ones((num_releases, 1), bool))[0], None

        keys = jax.random.split(key_run, num_steps)
        return jax.lax.scan(body, states, (keys, jnp.swapaxes(xy, 0, 1), y.T))[0]

    final = go(states, xy, y)
    w = np.asarray(jax.vmap(lambda b: b.weights())(final.belief))
    pit = []
    for field, true in zip(final.belief.particles, truth, strict=True):
        below = np.asarray(field) < np.asarray(true)[:, None]
        pit.append(np.sum(w * below, axis=1))
    return np.stack(pit, -1), final


@pytest.mark.slow
def test_long_clustered_runs_are_calibrated():
    # 48 releases x 200 clustered measurements, 512 particles (a few minutes on 2 busy
    # cores). The PIT of each parameter is tested for uniformity with a Kolmogorov-Smirnov
    # test at the Bonferroni level 0.01 / 3 (measured: p = 0.47, 0.056, 0.91).
    pit, _ = sbc_pit(jax.random.key(0), clustered_scenario(), 48, 200, 512)
    assert np.isfinite(pit).all()
    for j, name in enumerate(("x", "y", "log_rate")):
        p = stats.kstest(pit[:, j], "uniform").pvalue
        assert p > 0.01 / 3, f"{name}: PIT not uniform (KS p = {p:.4f})"

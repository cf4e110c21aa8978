"""A sensor and a plume written by a user, in a few lines each, through the filter, NUTS and EIG.

The sensor implements only ``distribution`` and ``check_measurement``; everything the filter,
NUTS and the expected information gain ask of it comes from ``AbstractSensor``'s defaults.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest

from infomarl.inference import GridBelief, expected_information_gain, mcmc, particle_filter
from infomarl.inference.belief import ParticleBelief
from infomarl.plumes import (
    AbstractPlume,
    AbstractSensor,
    IsotropicPlume,
    PoissonSensor,
    Scenario,
    SourceParams,
    SourcePrior,
)


# -- the user's models ------------------------------------------------------------------------
class LinearNoiseSensor(AbstractSensor):
    """Gaussian noise whose standard deviation grows linearly: ``sigma = a + b * mean``."""

    a: float = 0.05
    b: float = 0.1

    def distribution(self, mean):
        return dist.Normal(mean, self.a + self.b * jnp.abs(mean))

    def check_measurement(self, y, name="y"):
        if not isinstance(y, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(y))):
            raise ValueError(f"`{name}` must be finite")


class DriftingBlob(AbstractPlume):
    """A smooth blob carried ``offset`` m downwind (along +x) of the source."""

    offset: float = 20.0
    length: float = 15.0
    width: float = 8.0

    def concentration(self, params, xy):
        u = jnp.asarray(xy)[..., 0] - params.x - self.offset  # along the wind, from the blob
        v = jnp.asarray(xy)[..., 1] - params.y
        return jnp.exp(params.log_rate - 0.5 * (u / self.length) ** 2
                       - 0.5 * (v / self.width) ** 2)

    def mean(self, params, xy):
        return self.concentration(params, xy)


class PlainPoisson(AbstractSensor):
    """Counts, written as a user would: the exact EIG needs nothing more than this."""

    discrete = True

    def distribution(self, mean):
        return dist.Poisson(2.0 * jnp.maximum(mean, 0.0))

    def check_measurement(self, y, name="y"):
        pass


PRIOR = SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.0, log_rate_std=0.5)
SCENARIO = Scenario(DriftingBlob(), LinearNoiseSensor(), PRIOR)
TRUTH = SourceParams(jnp.array(35.0), jnp.array(60.0), jnp.array(0.3))
# A 6 x 6 lattice of sensors over the box: several of them in the blob of the truth.
AXIS = np.linspace(10.0, 90.0, 6, dtype=np.float32)
XY = jnp.asarray(np.stack(np.meshgrid(AXIS, AXIS, indexing="ij"), -1).reshape(-1, 2))


@pytest.fixture(scope="module")
def data():
    return SCENARIO.simulate(jax.random.key(11), TRUTH, XY)


@pytest.fixture(scope="module")
def filtered(data):
    state = particle_filter.init(jax.random.key(0), SCENARIO, 512, XY.shape[0])
    state, _ = particle_filter.run(jax.random.key(1), state, SCENARIO, XY, data)
    return state.belief


def test_a_ten_line_sensor_and_plume_localize_the_source(filtered):
    mean, sd = np.asarray(filtered.mean()), np.asarray(filtered.std())
    prior_sd = np.array([100.0 / math.sqrt(12.0)] * 2 + [0.5])
    # The data must inform (else "near the truth" would hold for the prior too) ...
    assert np.all(sd < prior_sd / 3), sd
    # ... and the posterior cover the truth: under the model the posterior mean is off the
    # truth by about one posterior sd, so 4 sd fail with probability ~1e-4 per axis.
    assert np.all(np.abs(mean - np.asarray(TRUTH.stack())) <= 4.0 * sd), (mean, sd)


@pytest.mark.slow  # NUTS, as the other NUTS tests (tests/inference/test_mcmc.py)
def test_nuts_agrees_with_the_filter(data, filtered):
    result = mcmc.nuts(jax.random.key(2), SCENARIO, XY, data, num_samples=200,
                       num_warmup=200, num_chains=2, init=filtered, warn=False)
    # No divergence, and chains that mixed: R-hat below 1.05, the usual bar for a short run
    # (the library's MAX_RHAT of 1.01 is for reference runs of 1000 draws per chain).
    diag = result.diagnostics
    assert diag.num_divergent == 0 and max(diag.rhat.values()) < 1.05, diag.message
    pf_mean, pf_sd = np.asarray(filtered.mean()), np.asarray(filtered.std())
    nuts_mean = np.asarray(result.belief.mean())
    # Two approximations of one posterior: each mean's Monte Carlo error is ~sd / sqrt(ESS),
    # with ESS >= 50 for both (a 512-particle filter, 400 NUTS draws), so the two differ by
    # sd * sqrt(2 / 50) = 0.2 sd at one standard error; 0.8 sd is four.
    assert np.all(np.abs(nuts_mean - pf_mean) <= 0.8 * pf_sd), (nuts_mean, pf_mean, pf_sd)


def test_eig_is_larger_in_the_plume_than_far_upwind():
    # Before any data (prior particles): in the middle of the box, where the blobs of many
    # particles pass, against far upwind of the whole box, where no particle gives a signal.
    belief = ParticleBelief.from_prior(jax.random.key(3), SCENARIO, 512)
    cands = jnp.array([[60.0, 50.0], [-400.0, 50.0]])
    res = expected_information_gain(jax.random.key(4), belief, SCENARIO, cands, 256)
    eig, se = np.asarray(res.eig), np.asarray(res.stderr)
    assert np.all(np.isfinite(eig)) and np.all(np.isfinite(se))
    assert abs(eig[1]) <= 4 * se[1] + 1e-6  # ~0 far upwind (4 standard errors)
    assert eig[0] > eig[1] + 4 * math.hypot(se[0], se[1]), (eig, se)
    # The Monte Carlo EIG is unbiased for a quantity >= 0: 4 standard errors below 0 is a bug.
    assert np.all(eig >= -4 * se)


def test_the_default_tables_reproduce_a_built_in_sensor(key):
    # The user's Poisson sensor (default tables, support read from the distribution) against
    # PoissonSensor (hand-written tables): the same exact sum on the same particles.
    plume = IsotropicPlume(wind_speed=0.5, lifetime=400.0, detector_radius=0.5)
    prior = SourcePrior(((0.0, 20.0), (0.0, 10.0)), log_rate_mean=0.5, log_rate_std=0.5)
    user, built_in = Scenario(plume, PlainPoisson(), prior), Scenario(plume, PoissonSensor(2.0),
                                                                       prior)
    belief = ParticleBelief.from_prior(key, user, 256)
    cands = jnp.array([[2.0, 2.0], [9.0, 5.0], [15.0, 8.0]])
    mine = expected_information_gain(key, belief, user, cands)
    theirs = expected_information_gain(key, belief, built_in, cands)
    assert float(jnp.min(theirs.eig)) > 1e-3  # informative candidates, so equality says much
    np.testing.assert_allclose(np.asarray(mine.eig), np.asarray(theirs.eig), rtol=1e-4)
    np.testing.assert_allclose(np.asarray(mine.tail_mass), np.asarray(theirs.tail_mass),
                               atol=1e-7)
    # The exact grid posterior sums over the same outcomes through the same defaults.
    grid = GridBelief.from_prior(user, (10, 5), log_rates=[0.0, 1.0])
    grid = grid.update(user, jnp.array([10.0, 5.0]), 3.0)
    on_grid = expected_information_gain(None, grid, user, cands)
    on_atoms = expected_information_gain(key, grid.to_particles(), built_in, cands,
                                         method="exact")
    np.testing.assert_allclose(np.asarray(on_grid.eig), np.asarray(on_atoms.eig), rtol=1e-3,
                               atol=1e-6)


@pytest.mark.slow  # compiles a filter of its own: tens of seconds on 2 cores
def test_a_user_plume_drives_the_filter_with_a_built_in_sensor():
    # The blob with PoissonSensor counts: the filter must end near the truth as well.
    scenario = Scenario(DriftingBlob(), PoissonSensor(dt=5.0), PRIOR)
    y = scenario.simulate(jax.random.key(5), TRUTH, XY)
    state = particle_filter.init(jax.random.key(6), scenario, 512, XY.shape[0])
    state, _ = particle_filter.run(jax.random.key(7), state, scenario, XY, y)
    mean, sd = np.asarray(state.belief.mean()), np.asarray(state.belief.std())
    assert np.all(sd[:2] < 10.0), sd  # informed: the prior sd is 29 m
    assert np.all(np.abs(mean - np.asarray(TRUTH.stack())) <= 4.0 * sd), (mean, sd)

"""Priors, scenarios, and agreement between the numpyro model and Scenario densities."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats as st
from numpyro.infer.util import log_density

from infomarl.plumes import (
    GaussianPlume,
    GaussianSensor,
    IsotropicPlume,
    LogNormalSensor,
    PoissonSensor,
    Scenario,
    SourceParams,
    SourcePrior,
    ThresholdSensor,
)

PRIOR = SourcePrior(((0.0, 100.0), (-20.0, 80.0)), log_rate_mean=1.0, log_rate_std=0.5)


def test_prior_log_prob_matches_scipy_and_is_minus_inf_outside():
    p = SourceParams(jnp.array([10.0, 50.0]), jnp.array([0.0, 70.0]), jnp.array([0.3, 1.7]))
    expected = (st.uniform(0, 100).logpdf([10, 50]) + st.uniform(-20, 100).logpdf([0, 70])
                + st.norm(1.0, 0.5).logpdf([0.3, 1.7]))
    np.testing.assert_allclose(PRIOR.log_prob(p), expected, rtol=1e-5)
    outside = SourceParams(jnp.array([-1.0, 50.0]), jnp.array([0.0, 81.0]), jnp.zeros(2))
    assert np.all(np.isneginf(np.asarray(PRIOR.log_prob(outside))))


def test_prior_samples_cover_the_box():
    s = PRIOR.sample(jax.random.key(0), 20_000)
    assert float(s.x.min()) >= 0 and float(s.x.max()) <= 100
    assert float(s.y.min()) >= -20 and float(s.y.max()) <= 80
    # s.e. of the mean of N(1, 0.5^2) over 20000 draws: 0.5 / 141 = 0.0035; 4 s.e. = 0.014.
    assert abs(float(s.log_rate.mean()) - 1.0) < 0.014


@pytest.mark.parametrize(
    ("bounds", "kwargs", "match"),
    [(((0, 1), (1, 1)), {}, "bounds"),
     (((2, 1), (0, 1)), {}, "bounds"),
     (((0, 1),), {}, "bounds"),
     (((0, np.nan), (0, 1)), {}, "bounds"),
     (((0, 1), (0, 1)), {"log_rate_std": 0.0}, "log_rate_std"),
     (((0, 1), (0, 1)), {"log_rate_mean": np.inf}, "log_rate_mean")],
)
def test_bad_prior_raises(bounds, kwargs, match):
    with pytest.raises(ValueError, match=match):
        SourcePrior(bounds, **kwargs)


SCENARIOS = [
    Scenario(GaussianPlume(), GaussianSensor(sigma=0.01, relative=0.2), PRIOR),
    Scenario(GaussianPlume(stability="B"), LogNormalSensor(sigma=0.5, floor=1e-4), PRIOR),
    Scenario(IsotropicPlume(), PoissonSensor(dt=2.0, background=0.1), PRIOR),
    Scenario(GaussianPlume(), ThresholdSensor(threshold=1e-3), PRIOR),
]


@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda s: type(s.sensor).__name__)
def test_numpyro_log_density_equals_prior_plus_likelihood(scenario):
    key_src, key_y = jax.random.split(jax.random.key(0))
    truth = SourceParams(*(v[0] for v in scenario.sample_prior(key_src, 1)))
    xy = jnp.stack([jnp.linspace(5, 95, 12), jnp.linspace(0, 60, 12)], -1)
    y = scenario.simulate(key_y, truth, xy)
    assert y.shape == (12,)
    for params in scenario.sample_prior(jax.random.key(1), 5).stack():
        p = SourceParams.unstack(params)
        ld, _ = log_density(scenario.numpyro_model, (xy, y), {}, p._asdict())
        ours = scenario.log_prior(p) + scenario.log_likelihood(p, xy, y)
        # float32: both sum the same ~15 terms of size O(10); agree to a few ulps of the sum.
        np.testing.assert_allclose(ld, ours, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(scenario.log_joint(p, xy, y), ours, rtol=1e-6)


def test_log_likelihood_mask_and_terms():
    scenario = SCENARIOS[0]
    p = SourceParams(jnp.array(20.0), jnp.array(30.0), jnp.array(1.0))
    xy = jnp.array([[40.0, 30.0], [60.0, 31.0], [80.0, 29.0]])
    y = jnp.array([0.1, 0.05, 0.02])
    terms = scenario.log_likelihood_terms(p, xy, y)
    assert terms.shape == (3,)
    masked = scenario.log_likelihood(p, xy, y, mask=jnp.array([True, False, True]))
    np.testing.assert_allclose(masked, terms[0] + terms[2], rtol=1e-6)


def test_scenario_bad_inputs():
    scenario = SCENARIOS[0]
    p = SourceParams(jnp.array(20.0), jnp.array(30.0), jnp.array(1.0))
    with pytest.raises(ValueError, match="xy"):
        scenario.log_likelihood(p, jnp.ones((3, 3)), jnp.ones(3))
    with pytest.raises(ValueError, match="y"):
        scenario.log_likelihood(p, jnp.ones((3, 2)), jnp.ones(2))
    with pytest.raises(ValueError, match="xy"):
        scenario.simulate(jax.random.key(0), p, jnp.array([[np.nan, 1.0]]))
    with pytest.raises(ValueError, match="num_samples"):
        scenario.sample_prior(jax.random.key(0), 0)
    with pytest.raises(TypeError, match="sensor"):
        Scenario(GaussianPlume(), "gaussian", PRIOR)
    with pytest.raises(TypeError, match="prior"):
        Scenario(GaussianPlume(), GaussianSensor(sigma=1.0), ((0, 1), (0, 1)))


def test_stack_roundtrip():
    p = SourceParams(jnp.arange(3.0), jnp.arange(3.0) + 1, jnp.arange(3.0) + 2)
    np.testing.assert_array_equal(SourceParams.unstack(p.stack()).log_rate, p.log_rate)


def test_masked_padding_neither_validated_nor_differentiated():
    # A log-normal sensor cannot produce y = 0, the padding of an empty MeasurementLog slot.
    scenario = Scenario(GaussianPlume(), LogNormalSensor(sigma=0.5, floor=1e-4), PRIOR)
    xy = jnp.array([[60.0, 40.0], [0.0, 0.0]])
    y = jnp.array([0.01, 0.0])
    mask = jnp.array([True, False])
    p = SourceParams(jnp.array(30.0), jnp.array(40.0), jnp.array(1.0))
    ll = scenario.log_likelihood(p, xy, y, mask)
    np.testing.assert_allclose(ll, scenario.log_likelihood(p, xy[:1], y[:1]), rtol=1e-6)
    grad = jax.jit(jax.grad(
        lambda t, y: scenario.log_likelihood(SourceParams.unstack(t), xy, y, mask)))(p.stack(), y)
    assert np.all(np.isfinite(np.asarray(grad)))

"""Nested Monte Carlo EIG and the linear-Gaussian closed form, against float64 references."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from scipy import integrate

from infomarl.inference.belief import ParticleBelief
from infomarl.inference.information import (
    expected_information_gain,
    linear_gaussian_eig,
    nmc_eig,
)
from infomarl.plumes import GaussianSensor, Scenario
from tests.inference._models import LinearPositionPlume
from tests.inference.information._cases import (
    DESIGN_3X2,
    PRIOR,
    PRIOR_COV,
    SINGLE_ROWS,
    linear_gaussian_model,
    nmc_bias_coefficient,
    reference_lg_eig,
)


@pytest.mark.slow
def test_linear_gaussian_eig_closed_form():
    np.testing.assert_allclose(linear_gaussian_eig(PRIOR_COV, DESIGN_3X2, 1.0),
                               reference_lg_eig(DESIGN_3X2), rtol=1e-5)
    # scalar, diagonal and full noise covariances agree; a single row is [1, P]
    d = DESIGN_3X2
    for noise in (2.0, np.full(3, 2.0), 2.0 * np.eye(3)):
        ref = 0.5 * np.linalg.slogdet(np.eye(3) + d @ PRIOR_COV @ d.T / 2.0)[1]
        np.testing.assert_allclose(linear_gaussian_eig(PRIOR_COV, d, noise), ref, rtol=1e-5)
    np.testing.assert_allclose(linear_gaussian_eig(np.eye(1), np.ones(1), 1.0),
                               0.5 * np.log(2.0), rtol=1e-6)
    batch = linear_gaussian_eig(PRIOR_COV, SINGLE_ROWS[:, None, :], 1.0)
    np.testing.assert_allclose(batch, [reference_lg_eig(r) for r in SINGLE_ROWS], rtol=1e-5)


@pytest.mark.parametrize("design", [SINGLE_ROWS[:1], SINGLE_ROWS[3:], DESIGN_3X2],
                         ids=["row10", "row2-1", "3x2"])
def test_nmc_eig_matches_linear_gaussian(design):
    # NMC is biased high by ~ c / M (c <= 6.6 for these designs, nmc_bias_coefficient): with
    # M = 1000 at most 0.0066 nats, well inside 3 s.e. (~0.05-0.08 at N = 2000).
    num_outer, num_inner = 2000, 1000
    assert nmc_bias_coefficient(design) / num_inner < 0.01
    res = nmc_eig(jax.random.key(4), linear_gaussian_model, jnp.asarray(design), num_outer,
                  num_inner)
    assert abs(float(res.eig) - reference_lg_eig(design)) < 3 * float(res.stderr)


@pytest.mark.slow
def test_nmc_eig_of_a_scenario_agrees_with_particle_eig():
    # The same model two ways: nmc_eig on scenario.numpyro_model, and the particle EIG of a
    # belief of prior draws. Both errors are Monte Carlo (the biases c/M and c/N are <= 0.01
    # for an EIG ~ 0.6, c ~ 1-2, at M = 200), so |difference| < 4 s.e. of the difference.
    # (Shapes as in the linear-Gaussian test above, so its compilation is reused.)
    scenario = Scenario(LinearPositionPlume(), GaussianSensor(sigma=20.0), PRIOR)
    rows = jnp.asarray(SINGLE_ROWS)
    nested = nmc_eig(jax.random.key(5), scenario.numpyro_model, rows[2:3], 1000, 200)
    belief = ParticleBelief.from_prior(jax.random.key(6), scenario, 4096)
    particle = expected_information_gain(jax.random.key(7), belief, scenario, rows, 2000)
    se = math.hypot(float(nested.stderr), float(particle.stderr[2]))
    assert abs(float(nested.eig) - float(particle.eig[2])) < 4 * se


def test_bad_nmc_and_closed_form_inputs():
    with pytest.raises(ValueError, match="prior_cov"):
        linear_gaussian_eig(-np.eye(2), DESIGN_3X2, 1.0)
    with pytest.raises(ValueError, match="design"):
        linear_gaussian_eig(np.eye(3), DESIGN_3X2, 1.0)
    with pytest.raises(ValueError, match="noise_cov"):
        linear_gaussian_eig(PRIOR_COV, DESIGN_3X2, np.ones(2))
    key = jax.random.key(0)
    for kw in ({"num_outer": 0}, {"num_inner": -5}):
        args = {"num_outer": 10, "num_inner": 10, **kw}
        with pytest.raises(ValueError, match=next(iter(kw))):
            nmc_eig(key, linear_gaussian_model, jnp.asarray(DESIGN_3X2), **args)
    with pytest.raises(ValueError, match="observation_site"):
        nmc_eig(key, linear_gaussian_model, jnp.asarray(DESIGN_3X2), 10, 10, "y")
    with pytest.raises(TypeError, match="model"):
        nmc_eig(key, "model", jnp.asarray(DESIGN_3X2), 10, 10)


def uniform_scale_model(design, y=None):
    """``theta ~ U(1, 2)``, ``y ~ U(0, design * theta)``: the support of ``y`` moves with theta."""
    theta = numpyro.sample("theta", dist.Uniform(1.0, 2.0))
    numpyro.sample("obs", dist.Uniform(0.0, design * theta), obs=y)


def test_nmc_eig_where_the_support_depends_on_the_latents():
    # EIG = E[-log theta] - H(y) with p(y) = log 2 (y <= 1), log(2 / y) (1 < y < 2): 0.1590 by
    # quadrature. An inner draw theta' < y must score -inf (numpyro's support check, kept for a
    # parameter-dependent support); scoring it 1/theta' instead gives -0.02. NMC bias c / M with
    # c = (E_y[E_theta p(y|theta)^2 / p(y)^2] - 1) / 2 = 0.155 (quadrature): 3e-4 at M = 500,
    # inside 3 s.e. (~0.026 at N = 2000).
    def p(y):
        return math.log(2.0) if y <= 1 else math.log(2.0 / y)

    entropy_y = sum(integrate.quad(lambda y: -p(y) * math.log(p(y)), a, b)[0]
                    for a, b in ((0.0, 1.0), (1.0, 2.0)))
    ref = (1.0 - 2.0 * math.log(2.0)) + entropy_y
    res = nmc_eig(jax.random.key(0), uniform_scale_model, jnp.asarray(1.0), 2000, 500)
    assert abs(float(res.eig) - ref) < 3 * float(res.stderr)

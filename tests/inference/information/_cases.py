"""Shared cases of the information tests: a Gaussian linear model and its closed forms."""

import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from infomarl.inference.belief import ParticleBelief
from infomarl.plumes import GaussianSensor, Scenario, SourcePrior
from tests.inference._models import LinearPositionPlume

PRIOR = SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.0, log_rate_std=1.0)
PRIOR_SDS = np.array([1.0, 1.5])
PRIOR_COV = np.diag(PRIOR_SDS**2)
SINGLE_ROWS = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [2.0, -1.0]], np.float32)
DESIGN_3X2 = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], np.float32)


def gaussian_prior_belief(n, seed=0):
    """``n`` draws of (x, y) ~ N(0, diag(1, 1.5)^2), log_rate = 0: a belief of prior samples."""
    rng = np.random.default_rng(seed)
    theta = np.zeros((n, 3), np.float32)
    theta[:, :2] = rng.standard_normal((n, 2)) * PRIOR_SDS
    return ParticleBelief.from_samples(theta)


def linear_scenario(sigma=1.0):
    """``y = d . (x, y) + N(0, sigma^2)``: a candidate position is a design row."""
    return Scenario(LinearPositionPlume(), GaussianSensor(sigma=sigma), PRIOR)


def linear_gaussian_model(design, y=None):
    theta = numpyro.sample("theta", dist.Normal(0.0, jnp.asarray(PRIOR_SDS, jnp.float32))
                           .to_event(1))
    numpyro.sample("obs", dist.Normal(design @ theta, 1.0).to_event(1), obs=y)


def reference_lg_eig(design):
    design = np.atleast_2d(np.asarray(design, np.float64))
    return 0.5 * np.linalg.slogdet(np.eye(len(design)) + design @ PRIOR_COV @ design.T)[1]


def nmc_bias_coefficient(design):
    """``c`` with NMC bias ~ c / M: ``(E_y[E_theta p(y|theta)^2 / p(y)^2] - 1) / 2``.

    For y = D theta + N(0, I): E_theta p(y|theta)^2 = (4 pi)^(-K/2) N(y; 0, I/2 + D S D^T).
    """
    design = np.atleast_2d(np.asarray(design, np.float64))
    k = len(design)
    s = np.eye(k) + design @ PRIOR_COV @ design.T
    a = np.eye(k) / 2 + design @ PRIOR_COV @ design.T
    c = np.linalg.inv(a) - np.linalg.inv(s)
    e = 2 ** (-k / 2) * np.sqrt(np.linalg.det(s) / np.linalg.det(a) / np.linalg.det(c))
    return (e - 1.0) / 2.0

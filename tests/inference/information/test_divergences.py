"""Entropy and KL divergence against closed forms and exact sums; the filter's information gain.

Statistical checks use fixed seeds; each tolerance is derived from the estimator's spread (or
measured against scipy's references) and commented.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from infomarl.inference import particle_filter as pf
from infomarl.inference.belief import ParticleBelief
from infomarl.inference.information import (
    entropy,
    gaussian_entropy,
    gaussian_kl,
    information_gain,
    kl_divergence,
)
from infomarl.plumes import GaussianPlume, GaussianSensor, Scenario, SourceParams
from tests.inference.information._cases import PRIOR, gaussian_prior_belief


def random_weights(n, seed):
    return np.random.default_rng(seed).normal(size=n).astype(np.float32)


def test_exact_kl_is_the_discrete_kl():
    rng = np.random.default_rng(1)
    particles = SourceParams.unstack(jnp.asarray(rng.normal(size=(50, 3)), jnp.float32))
    lp, lq = random_weights(50, 2), random_weights(50, 3)
    lp[:5] = -np.inf  # p gives no mass to some particles: they contribute 0
    p = ParticleBelief(particles, jnp.asarray(lp))
    q = ParticleBelief(particles, jnp.asarray(lq))
    wp = np.exp(lp.astype(np.float64) - np.max(lp))
    wp /= wp.sum()
    wq = np.exp(lq.astype(np.float64) - lq.max())
    wq /= wq.sum()
    ref = np.sum(wp[5:] * np.log(wp[5:] / wq[5:]))
    for method in ("auto", "exact"):
        np.testing.assert_allclose(kl_divergence(p, q, method), ref, rtol=1e-5)
    np.testing.assert_allclose(information_gain(p, q), ref, rtol=1e-5)
    # equal particle values in different arrays are still the same support
    copy = ParticleBelief(SourceParams(*(jnp.array(v) for v in particles)), jnp.asarray(lq))
    np.testing.assert_allclose(kl_divergence(p, copy, "exact"), ref, rtol=1e-5)
    # q gives no mass where p does: infinite
    zero_q = ParticleBelief(particles, jnp.asarray(lq).at[10].set(-jnp.inf))
    assert float(kl_divergence(p, zero_q, "exact")) == np.inf
    # under jit: "exact" trusts the caller, "auto" recognises the very same particle arrays
    np.testing.assert_allclose(jax.jit(lambda a, b: kl_divergence(a, b, "exact"))(p, q), ref,
                               rtol=1e-5)
    reweighted = jax.jit(lambda b, lw: kl_divergence(ParticleBelief(b.particles, lw), b))
    np.testing.assert_allclose(reweighted(q, p.log_weights), ref, rtol=1e-5)


@pytest.mark.slow
def test_information_gain_equals_the_filters_update_info():
    # A pure reweighting update (no move): the filter's information_gain estimate is exactly
    # the KL between the weightings of the same particles.
    scenario = Scenario(GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="C"),
                        GaussianSensor(sigma=1e-3, relative=0.1), PRIOR)
    state = pf.init(jax.random.key(0), scenario, 500, capacity=4)
    new, upd = pf.update(jax.random.key(1), state, scenario, jnp.array([45.0, 52.0]), 0.02,
                         ess_threshold=1e-9)
    assert not bool(upd.resampled)
    gain = information_gain(new.belief, state.belief)
    np.testing.assert_allclose(gain, upd.information_gain, rtol=1e-3, atol=1e-5)


def test_gaussian_kl_and_entropy_closed_forms():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3))
    b = rng.normal(size=(3, 3))
    cp, cq = a @ a.T + np.eye(3), b @ b.T + 0.5 * np.eye(3)
    mp, mq = rng.normal(size=3), rng.normal(size=3)
    iq = np.linalg.inv(cq)
    ref = 0.5 * (np.trace(iq @ cp) + (mq - mp) @ iq @ (mq - mp) - 3
                 + np.linalg.slogdet(cq)[1] - np.linalg.slogdet(cp)[1])
    np.testing.assert_allclose(gaussian_kl(mp, cp, mq, cq), ref, rtol=1e-5)
    np.testing.assert_allclose(gaussian_kl(mp, cp, mp, cp), 0.0, atol=1e-6)
    np.testing.assert_allclose(gaussian_entropy(cp), stats.multivariate_normal(mp, cp).entropy(),
                               rtol=1e-5)


def knn_kl_case(d, seed):
    """p = N(0, Sp), q = N(mq, Sq), q the wider (the prior-to-posterior orientation)."""
    if d == 2:
        sp, mq, sq = np.diag([0.5, 0.8]), np.array([0.5, -0.3]), np.array([[2.0, 0.5],
                                                                          [0.5, 1.5]])
    else:
        sp = np.diag([0.5, 0.8, 1.0])
        mq = np.array([0.5, -0.3, 0.2])
        sq = np.array([[2.0, 0.5, 0.0], [0.5, 1.5, 0.2], [0.0, 0.2, 1.2]])
    rng = np.random.default_rng(seed)
    x = rng.multivariate_normal(np.zeros(d), sp, 5000).astype(np.float32)
    y = rng.multivariate_normal(mq, sq, 5000).astype(np.float32)
    return x, y, float(gaussian_kl(np.zeros(d), sp, mq, sq))


@pytest.mark.parametrize("d", [2, 3])
def test_knn_kl_matches_gaussian_closed_form(d):
    # KL ~ 0.52 (2-D) and 0.56 (3-D). Over 10 seeds the estimator (k = 3, n = m = 5000) has
    # s.d. 0.014-0.023 and bias +0.01-0.02 (scipy cKDTree reference), so the 0.05 is
    # ~2-3 s.d. beyond the bias.
    x, y, ref = knn_kl_case(d, seed=0)
    est = float(kl_divergence(x, y, "knn"))
    assert abs(est - ref) < 0.05
    assert float(kl_divergence(x, y)) == est  # different supports: "auto" is kNN


def test_knn_kl_weighted_and_resampled():
    # q = N(0, 4 I) samples; p = the same samples weighted by N(0, I) / q (importance weights,
    # ESS ~ 2200 of 5000), and a resampled copy of p (duplicates). KL(N(0,I) || N(0,4I)) in 2-D
    # = log 4 - 1 + 1/4 = 0.636. The exact path gives the plug-in weighting; the weighted kNN
    # is within ~3 s.d. of the equal-weight estimator's spread at the ESS (0.02 at n = 2200).
    rng = np.random.default_rng(0)
    z = (2.0 * rng.standard_normal((5000, 2))).astype(np.float32)
    log_w = -0.5 * np.sum(z**2, 1) + 0.5 * np.sum((z / 2) ** 2, 1)
    theta = np.concatenate([z, np.zeros((5000, 1), np.float32)], 1)
    q = ParticleBelief.from_samples(theta)
    p = ParticleBelief.from_samples(theta, log_w)
    ref = math.log(4.0) - 1.0 + 0.25
    assert abs(float(kl_divergence((z, log_w), z, "knn")) - ref) < 0.06
    resampled = p.resample(jax.random.key(0))
    # duplicates are collapsed into weighted atoms, so the estimate stays on target
    est = float(kl_divergence((resampled.array()[:, :2], resampled.log_weights), z, "knn"))
    assert abs(est - ref) < 0.06
    assert abs(float(kl_divergence(p, q)) - ref) < 0.06  # exact path


@pytest.mark.parametrize("method", ["knn", "kde", "gaussian"])
def test_entropy_of_gaussian_samples(method):
    # 3-D Gaussian, n = 2000: the estimators' s.e. is ~ sqrt(Var log p / n) = sqrt(1.5 / 2000)
    # = 0.027; the kNN bias at this n is < 0.03 and the KDE's (oversmoothing) ~ +0.05, so 0.1.
    rng = np.random.default_rng(0)
    cov = np.array([[4.0, 1.0, 0.0], [1.0, 2.0, 0.3], [0.0, 0.3, 0.5]])
    x = rng.multivariate_normal([50.0, 40.0, 0.0], cov, 2000).astype(np.float32)
    ref = float(gaussian_entropy(cov))
    assert abs(float(entropy(x, method)) - ref) < 0.1
    belief = ParticleBelief.from_samples(x)
    assert float(entropy(belief, method)) == pytest.approx(float(entropy(x, method)), abs=1e-5)


def test_weighted_entropy():
    # importance-weighted samples of N(0, I) (2-D, H = 1 + log 2 pi = 2.838) from N(0, 4 I),
    # ESS ~ 2200: within 0.1 (~4 s.e. at that ESS, plus the small-k bias).
    rng = np.random.default_rng(1)
    z = (2.0 * rng.standard_normal((5000, 2))).astype(np.float32)
    log_w = -0.5 * np.sum(z**2, 1) + 0.5 * np.sum((z / 2) ** 2, 1)
    ref = 1.0 + math.log(2 * math.pi)
    for method in ("knn", "kde", "gaussian"):
        assert abs(float(entropy((z, log_w), method)) - ref) < 0.1, method


def test_bad_kl_and_entropy_inputs():
    belief = gaussian_prior_belief(64)
    other = gaussian_prior_belief(64, seed=1)
    with pytest.raises(ValueError, match="`q`"):
        kl_divergence(belief, other, "exact")  # different supports
    with pytest.raises(ValueError, match="`q`"):
        kl_divergence(belief, np.zeros((10, 2)))  # different dimension
    with pytest.raises(ValueError, match="method"):
        kl_divergence(belief, other, "nearest")
    for k in (0, -1, 64):
        with pytest.raises(ValueError, match="`k`"):
            kl_divergence(belief, other, "knn", k=k)
        with pytest.raises(ValueError, match="`k`"):
            entropy(belief, k=k)
    with pytest.raises(ValueError, match="method"):
        entropy(belief, "histogram")
    with pytest.raises(ValueError, match="belief"):
        entropy(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="cov"):
        gaussian_entropy(np.array([[1.0, 2.0], [2.0, 1.0]]))

"""Information measures against closed forms: EIG, nested MC, KL, entropy, action MI, bad input.

Statistical checks use fixed keys; each tolerance is derived from the estimator's standard
error (or, where the issue fixes it, checked against the measured spread) and commented.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from infomarl.inference import information as info
from infomarl.inference import particle_filter as pf
from infomarl.inference.belief import ParticleBelief
from infomarl.inference.information import (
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
from infomarl.plumes import (
    AbstractSensor,
    GaussianPlume,
    GaussianSensor,
    PoissonSensor,
    Scenario,
    SourceParams,
    SourcePrior,
    ThresholdSensor,
)
from tests.inference._models import LinearPositionPlume, LinearRatePlume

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


# =============================================================================================
# Linear-Gaussian closed form
# =============================================================================================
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


def test_eig_matches_linear_gaussian_single_and_joint():
    # Belief of N = 4096 prior samples: its EIG is the mutual information of the particle
    # mixture, a contrastive lower bound on the continuous EIG with bias ~ c / N <= 13.25 / 2 /
    # 4096 = 0.0016 nats (nmc_bias_coefficient, largest for the 3x2 design): negligible against
    # 3 s.e. ~ 0.05-0.08 at M = 2000 outcomes.
    belief = gaussian_prior_belief(4096)
    scenario = linear_scenario()
    res = expected_information_gain(jax.random.key(1), belief, scenario, SINGLE_ROWS, 2000)
    ref = np.array([reference_lg_eig(r) for r in SINGLE_ROWS])
    assert res.eig.shape == res.stderr.shape == (4,)
    assert np.all(np.abs(np.asarray(res.eig) - ref) < 3 * np.asarray(res.stderr))
    joint = expected_information_gain(jax.random.key(2), belief, scenario, DESIGN_3X2, 2000,
                                      joint=True)
    assert joint.eig.shape == ()
    assert abs(float(joint.eig) - reference_lg_eig(DESIGN_3X2)) < 3 * float(joint.stderr)
    # the joint gain is less than the sum of the single gains (shared information)
    assert float(joint.eig) < ref[:3].sum() - 0.2
    # a batch of joint sets [B, K, 2]
    sets = np.stack([DESIGN_3X2, DESIGN_3X2[::-1] * 0.5])
    batch = expected_information_gain(jax.random.key(3), belief, scenario, sets, 2000, joint=True)
    assert batch.eig.shape == (2,)
    refs = [reference_lg_eig(s) for s in sets]
    assert np.all(np.abs(np.asarray(batch.eig) - refs) < 3 * np.asarray(batch.stderr))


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


# =============================================================================================
# Discrete sensors: exact sums
# =============================================================================================
def binary_entropy(p):
    p = np.clip(p, 1e-300, 1.0)
    q = np.clip(1.0 - p, 1e-300, 1.0)
    return -(p * np.log(p) + q * np.log(q))


def test_bernoulli_eig_closed_form():
    # Threshold detector on the mean xy[0] * log_rate: p_i = fa + (1 - fa - miss) s(mean_i);
    # EIG = h(sum_i w_i p_i) - sum_i w_i h(p_i) (binary entropies), and for two detectors
    # taken together H(y1, y2) - sum_i w_i [h(p_i1) + h(p_i2)].
    sensor = ThresholdSensor(threshold=0.5, false_alarm=0.05, miss=0.1, softness=0.2)
    scenario = Scenario(LinearRatePlume(), sensor, PRIOR)
    rng = np.random.default_rng(0)
    n = 64
    theta = np.zeros((n, 3), np.float32)
    theta[:, 2] = rng.normal(0.5, 1.0, n)
    log_w = rng.normal(size=n).astype(np.float32)
    belief = ParticleBelief(SourceParams.unstack(theta), jnp.asarray(log_w))
    w = np.exp(log_w.astype(np.float64) - log_w.max())
    w /= w.sum()
    cands = np.array([[1.0, 0.0], [2.0, 0.0], [0.3, 0.0], [-1.0, 0.0]], np.float32)

    def probs(c):
        mean = c * theta[:, 2].astype(np.float64)
        return 0.05 + 0.85 / (1.0 + np.exp(-(mean - 0.5) / 0.2))

    res = expected_information_gain(jax.random.key(0), belief, scenario, cands)
    ref = [binary_entropy(w @ probs(c)) - w @ binary_entropy(probs(c)) for c in cands[:, 0]]
    np.testing.assert_allclose(res.eig, ref, atol=1e-6, rtol=0)
    assert np.all(np.asarray(res.stderr) == 0) and np.all(np.asarray(res.tail_mass) < 1e-6)

    joint = expected_information_gain(jax.random.key(0), belief, scenario, cands[:2], joint=True)
    p1, p2 = probs(cands[0, 0]), probs(cands[1, 0])
    joint_pmf = [w @ (a * b) for a in (p1, 1 - p1) for b in (p2, 1 - p2)]
    h_joint = -sum(p * np.log(p) for p in joint_pmf)
    ref_joint = h_joint - w @ (binary_entropy(p1) + binary_entropy(p2))
    np.testing.assert_allclose(joint.eig, ref_joint, atol=1e-6, rtol=0)


def poisson_scenario(dt=50.0):
    # Poisson counts over the Gaussian plume (counts per g/m^3 x dt): informative near a source.
    plume = GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="C")
    return Scenario(plume, PoissonSensor(dt=dt, background=0.01), PRIOR)


def test_poisson_exact_matches_monte_carlo_and_tail_bound():
    scenario = poisson_scenario()
    belief = ParticleBelief.from_prior(jax.random.key(0), scenario, 256)
    cands = jnp.array([[40.0, 50.0], [70.0, 30.0], [95.0, 60.0]])
    exact = expected_information_gain(jax.random.key(1), belief, scenario, cands)
    mc = expected_information_gain(jax.random.key(2), belief, scenario, cands, 4000, method="mc")
    # two estimates of the same quantity: exact (truncation error <= tail_mass * log N <= 1e-5)
    # vs unbiased Monte Carlo, so within 4 s.e. of the latter
    assert np.all(np.abs(np.asarray(exact.eig - mc.eig)) < 4 * np.asarray(mc.stderr) + 1e-5)
    assert np.all(np.asarray(exact.tail_mass) <= info.POISSON_TAIL_EPS)
    # under jit the count is static (max_count): one past the sensor's own bound at the
    # largest mean signal gives the same value
    means = jax.vmap(lambda p: scenario.mean(p, cands))(belief.particles)
    c = scenario.sensor.outcome_support(float(jnp.max(means)), info.POISSON_TAIL_EPS) - 1
    wide = jax.jit(lambda b: expected_information_gain(jax.random.key(1), b, scenario, cands,
                                                       max_count=c + 50))(belief)
    np.testing.assert_allclose(wide.eig, exact.eig, atol=1e-5)
    # a tiny one loses mass, and says so
    narrow = expected_information_gain(jax.random.key(1), belief, scenario, cands, max_count=1)
    assert float(jnp.max(narrow.tail_mass)) > 1e-3


@pytest.mark.parametrize("sensor", [PoissonSensor(dt=50.0), ThresholdSensor(threshold=0.01),
                                    GaussianSensor(sigma=1e-3, relative=0.1)],
                         ids=["poisson", "threshold", "gaussian"])
def test_eig_non_negative_and_zero_for_point_mass(sensor):
    plume = GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="C")
    scenario = Scenario(plume, sensor, PRIOR)
    belief = ParticleBelief.from_prior(jax.random.key(0), scenario, 256)
    cands = jnp.stack(jnp.meshgrid(jnp.linspace(5, 95, 4), jnp.linspace(5, 95, 4)), -1).reshape(
        -1, 2)
    res = expected_information_gain(jax.random.key(1), belief, scenario, cands, 256)
    if sensor.discrete:  # exact sums: non-negative by construction
        assert np.all(np.asarray(res.eig) >= 0.0)
    else:  # unbiased Monte Carlo: non-negative up to its noise
        assert np.all(np.asarray(res.eig) >= -3 * np.asarray(res.stderr) - 1e-6)
    assert float(jnp.max(res.eig)) > 0.01
    # a point mass: all particles at one source, or one particle carrying all the weight
    same = ParticleBelief.from_samples(jnp.tile(jnp.array([[30.0, 55.0, 0.5]]), (256, 1)))
    spike = ParticleBelief(belief.particles, jnp.full(256, -jnp.inf).at[7].set(0.0))
    for point in (same, spike):
        res = expected_information_gain(jax.random.key(2), point, scenario, cands, 256)
        np.testing.assert_allclose(res.eig, 0.0, atol=1e-5)


class PlainGaussianSensor(AbstractSensor):
    """A sensor added outside the library: the EIG needs only its own methods. Its tables are
    the plain ``(y,)`` and ``(mean,)`` and it offers no likelihood bound, so the Monte Carlo
    log-sum-exp takes its two-pass fallback."""

    sigma: float = 1.0

    def distribution(self, mean):
        return dist.Normal(jnp.asarray(mean), self.sigma)

    def check_measurement(self, y, name="y"):
        pass

    def outcome_support(self, max_mean=None, tail_eps=1e-6):
        return None

    def noise_table(self, mean):
        return (jnp.asarray(mean),)

    def outcome_table(self, y):
        return (jnp.asarray(y),)

    def grid_log_likelihood(self, outcomes, noise):
        return self.log_likelihood(outcomes[0], noise[0])

    def log_likelihood_bound(self, outcomes, noise):
        return None


def test_a_new_sensor_needs_only_its_own_methods():
    # Same outcomes (same key, same numpyro Normal) as GaussianSensor, so the same estimate up
    # to rounding, through the generic tables and the fallback log-sum-exp.
    belief = gaussian_prior_belief(256)
    known = expected_information_gain(jax.random.key(3), belief, linear_scenario(1.0),
                                      SINGLE_ROWS, 32)
    generic = Scenario(LinearPositionPlume(), PlainGaussianSensor(1.0), PRIOR)
    other = expected_information_gain(jax.random.key(3), belief, generic, SINGLE_ROWS, 32)
    np.testing.assert_allclose(other.eig, known.eig, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(other.stderr, known.stderr, rtol=1e-4, atol=1e-5)


# =============================================================================================
# Property: on a simulated release, the plume edge beats far upwind
# =============================================================================================
# derandomize: the same 10 examples on every run, so CI is reproducible (fixed keys, fixed cases).
@settings(max_examples=10, deadline=None, derandomize=True)
@given(wind=st.floats(0.0, 2 * math.pi), x0=st.floats(30.0, 70.0), y0=st.floats(30.0, 70.0),
       log_rate=st.floats(-1.0, 1.0), stability=st.sampled_from(["C", "D"]),
       seed=st.integers(0, 2**16))
def test_eig_edge_beats_upwind(wind, x0, y0, log_rate, stability, seed):
    plume = GaussianPlume(wind_speed=3.0, wind_direction=wind, stability=stability,
                          release_height=2.0, sensor_height=1.5)
    scenario = Scenario(plume, GaussianSensor(sigma=1e-3, relative=0.1), PRIOR)
    # A belief around the simulated release: positions within ~3 m, log_rate within ~0.3.
    rng = np.random.default_rng(seed)
    n = 256
    truth = np.array([x0, y0, log_rate])
    theta = (truth + rng.standard_normal((n, 3)) * [3.0, 3.0, 0.3]).astype(np.float32)
    belief = ParticleBelief.from_samples(theta)
    along = np.array([math.cos(wind), math.sin(wind)])
    across = np.array([-along[1], along[0]])
    sigma_y = float(plume.sigmas(20.0)[0])
    edge = truth[:2] + 20.0 * along + sigma_y * across  # one crosswind sigma off the axis
    upwind = truth[:2] - 30.0 * along  # upwind of every particle (they lie within ~15 m)
    cands = jnp.asarray(np.stack([edge, upwind]), jnp.float32)
    res = expected_information_gain(jax.random.key(seed), belief, scenario, cands, 64)
    eig, se = np.asarray(res.eig), np.asarray(res.stderr)
    assert np.all(eig >= -3 * se - 1e-6)
    assert abs(eig[1]) < 1e-5  # every particle predicts zero concentration upwind
    assert eig[0] > eig[1] + 3 * (se[0] + se[1])
    point = ParticleBelief.from_samples(np.tile(theta[:1], (n, 1)))
    np.testing.assert_allclose(
        expected_information_gain(jax.random.key(0), point, scenario, cands, 64).eig, 0.0,
        atol=1e-5)


# =============================================================================================
# jit, recompilation
# =============================================================================================
def test_eig_under_jit_and_no_recompile():
    scenario = linear_scenario()
    belief = gaussian_prior_belief(256)
    cands = jnp.asarray(SINGLE_ROWS)
    fn = jax.jit(lambda k, b, c: expected_information_gain(k, b, scenario, c, 32))
    eager = expected_information_gain(jax.random.key(0), belief, scenario, cands, 32)
    np.testing.assert_allclose(fn(jax.random.key(0), belief, cands).eig, eager.eig, rtol=1e-5)
    # the eager path compiles once per shape: new keys and weights reuse it
    size = info.eig._eig_mc._cache_size()
    other = ParticleBelief(belief.particles,
                           belief.log_weights + jnp.linspace(0, 1, 256, dtype=jnp.float32))
    expected_information_gain(jax.random.key(1), other, scenario, cands * 2.0, 32)
    assert info.eig._eig_mc._cache_size() == size


# =============================================================================================
# KL divergence and information gain
# =============================================================================================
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


def test_kl_of_a_belief_with_itself_is_zero():
    belief = gaussian_prior_belief(500)
    weighted = ParticleBelief(belief.particles, jnp.asarray(random_weights(500, 0)))
    for b in (belief, weighted):
        for method in ("auto", "exact", "knn"):
            assert float(kl_divergence(b, b, method)) == 0.0
        assert abs(float(kl_divergence(b, b, "gaussian"))) < 1e-6
    x = np.random.default_rng(0).normal(size=(300, 2))
    assert float(kl_divergence(x, x)) == 0.0


def test_information_gain_equals_the_filters_update_info():
    # A pure reweighting update (no move): the filter's information_gain estimate is exactly
    # the KL between the weightings of the same particles.
    scenario = Scenario(GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="C"),
                        GaussianSensor(sigma=1e-3, relative=0.1), PRIOR)
    state = pf.init(jax.random.key(0), scenario, 500, capacity=4)
    kernel = jax.jit(pf.build_kernel(ess_threshold=1e-9))
    new, upd = kernel(jax.random.key(1), state, scenario, jnp.array([45.0, 52.0]), 0.02)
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


# =============================================================================================
# Entropy
# =============================================================================================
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


# =============================================================================================
# Mutual information between actions
# =============================================================================================
def test_action_mi_discrete_plugin():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 4, 4000)
    # identical actions: I = H(a), the plug-in entropy
    p = np.bincount(a) / a.size
    np.testing.assert_allclose(action_mutual_information(jnp.asarray(a), jnp.asarray(a)),
                               -np.sum(p * np.log(p)), rtol=1e-5)
    # independent actions: plug-in bias ~ (4 - 1)(4 - 1) / (2 * 4000) = 0.0011; Miller-Madow
    # removes it to O(1/S^2) plus noise (s.d. ~ 0.0011 too).
    b = rng.integers(0, 4, 4000)
    plug = float(action_mutual_information(jnp.asarray(a), jnp.asarray(b)))
    mm = float(action_mutual_information(jnp.asarray(a), jnp.asarray(b), bias_correction=True))
    assert 0.0 <= plug < 0.006
    np.testing.assert_allclose(plug - mm, 9 / 8000, rtol=1e-4)
    # against a NumPy plug-in reference on a dependent pair
    c = np.where(rng.uniform(size=4000) < 0.7, a, b)
    joint = np.zeros((4, 4))
    np.add.at(joint, (a, c), 1)
    joint /= joint.sum()
    pa, pc = joint.sum(1), joint.sum(0)
    nz = joint > 0
    ref = np.sum(joint[nz] * np.log(joint[nz] / np.outer(pa, pc)[nz]))
    np.testing.assert_allclose(action_mutual_information(jnp.asarray(a), jnp.asarray(c),
                                                         num_actions=4), ref, rtol=1e-5)


def test_action_mi_ksg_gaussian():
    # rho = 0.8: I = -0.5 log(1 - rho^2) = 0.511. KSG at S = 2000, k = 3: s.d. ~ 0.015, bias
    # < 0.01 for Gaussians, so 0.05 is > 3 s.d.
    rng = np.random.default_rng(0)
    x = rng.standard_normal(2000)
    y = 0.8 * x + 0.6 * rng.standard_normal(2000)
    est = float(action_mutual_information(x.astype(np.float32), y.astype(np.float32),
                                          discrete=False))
    assert abs(est - (-0.5 * math.log(1 - 0.64))) < 0.05
    ind = float(action_mutual_information(x.astype(np.float32),
                                          rng.standard_normal((2000, 2)).astype(np.float32),
                                          discrete=False))
    assert abs(ind) < 0.03


# =============================================================================================
# Bad input
# =============================================================================================
def all_minus_inf(belief):
    """A belief whose weights are all -inf, built past the constructor's eager check."""
    leaves, treedef = jax.tree_util.tree_flatten(belief)
    leaves[-1] = jnp.full_like(leaves[-1], -jnp.inf)
    return jax.tree_util.tree_unflatten(treedef, leaves)


def test_bad_candidates_and_counts():
    scenario = linear_scenario()
    belief = gaussian_prior_belief(64)
    key = jax.random.key(0)
    eig = lambda c, **kw: expected_information_gain(key, belief, scenario, c, **kw)
    for cands in (jnp.zeros((0, 2)), jnp.zeros((3, 3)), jnp.zeros(2), jnp.zeros((2, 3, 2))):
        with pytest.raises(ValueError, match="candidates"):
            eig(cands)
    with pytest.raises(ValueError, match="candidates"):
        eig(jnp.zeros((2, 0, 2)), joint=True)
    with pytest.raises(ValueError, match="candidates"):
        eig(jnp.array([[0.0, jnp.nan]]))
    for n in (0, -3):
        with pytest.raises(ValueError, match="num_outcomes"):
            eig(SINGLE_ROWS, num_outcomes=n)
    with pytest.raises(TypeError, match="num_outcomes"):
        eig(SINGLE_ROWS, num_outcomes=2.5)
    with pytest.raises(ValueError, match="method"):
        eig(SINGLE_ROWS, method="exact")  # continuous sensor
    with pytest.raises(TypeError, match="scenario"):
        expected_information_gain(key, belief, "scenario", SINGLE_ROWS)
    with pytest.raises(TypeError, match="belief"):
        expected_information_gain(key, belief.array(), scenario, SINGLE_ROWS)
    pois = poisson_scenario()
    bp = ParticleBelief.from_prior(key, pois, 32)
    with pytest.raises(ValueError, match="max_count"):
        expected_information_gain(key, bp, pois, jnp.ones((1, 2)), max_count=-1)
    with pytest.raises(ValueError, match="max_count"):
        jax.jit(lambda b: expected_information_gain(key, b, pois, jnp.ones((1, 2))))(bp)
    with pytest.raises(ValueError, match="max_outcomes"):
        expected_information_gain(key, bp, pois, jnp.ones((3, 2)) * 40, joint=True,
                                  method="exact", max_count=30)


def test_all_minus_inf_weights_are_refused():
    scenario = linear_scenario()
    belief = gaussian_prior_belief(64)
    with pytest.raises(ValueError, match="log_weights"):  # the constructor's own check
        ParticleBelief(belief.particles, jnp.full(64, -jnp.inf))
    bad = all_minus_inf(belief)
    with pytest.raises(ValueError, match="`belief`"):
        expected_information_gain(jax.random.key(0), bad, scenario, SINGLE_ROWS)
    with pytest.raises(ValueError, match="`belief`"):
        entropy(bad)
    with pytest.raises(ValueError, match="`q`"):
        kl_divergence(belief, bad)
    with pytest.raises(ValueError, match="`p`"):
        information_gain(bad, belief)
    # under jit the check runs on the device (equinox.error_if) and still names the argument
    fn = jax.jit(lambda b: expected_information_gain(jax.random.key(0), b, scenario,
                                                     SINGLE_ROWS).eig)
    with pytest.raises(Exception, match="belief"):
        jax.block_until_ready(fn(bad))


def test_bad_kl_entropy_nmc_mi_inputs():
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
    with pytest.raises(TypeError, match="a_i"):
        action_mutual_information(np.zeros(5), np.zeros(5, int))
    with pytest.raises(ValueError, match="a_j"):
        action_mutual_information(np.zeros(5, int), np.zeros(6, int))
    with pytest.raises(ValueError, match="a_i"):
        action_mutual_information(-np.ones(5, int), np.zeros(5, int))
    with pytest.raises(ValueError, match="a_j"):
        action_mutual_information(np.zeros(5), np.zeros(6), discrete=False)

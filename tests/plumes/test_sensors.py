"""Sensor likelihoods against scipy.stats, sampling moments, and input validation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from scipy import stats
from scipy.special import expit

from infomarl.plumes import (
    AbstractSensor,
    GaussianSensor,
    LogNormalSensor,
    PoissonSensor,
    ThresholdSensor,
)

RTOL = 1e-5
# A log-likelihood is a sum of O(1-10) terms, each rounded in float32 (eps 1.2e-7); near a
# zero of the log-likelihood only an absolute bound of ~10 eps ~ 1e-6 is meaningful (e.g.
# float32 gammaln(1) = -4.8e-7, not 0, in the Poisson log-pmf).
ATOL = 1e-6
NUM_DRAWS = 20_000


def f64(x):
    """The float32 value the library sees, as float64 (references are evaluated there)."""
    return np.asarray(x, np.float32).astype(np.float64)


def threshold_probability(mean, threshold, false_alarm, miss, softness):
    """Float64 P(y = 1 | mean) of the detector: hard step or logistic."""
    s = (mean > threshold).astype(float) if softness == 0 else expit((mean - threshold) / softness)
    return false_alarm + (1 - false_alarm - miss) * s


# ---------------------------------------------------------------------------------------------
# Log-likelihoods against scipy.stats
# ---------------------------------------------------------------------------------------------
Y_CONT = np.array([0.02, 0.5, 1.0, 2.5, 3.0, 7.0])
MEAN_CONT = np.array([0.0, 0.4, 1.2, 2.0, 3.5, 5.0])


@pytest.mark.parametrize("jit", [False, True])
@pytest.mark.parametrize(("sigma", "relative"), [(0.1, 0.0), (0.5, 0.0), (0.2, 0.3), (1.5, 1.0)])
def test_gaussian_log_likelihood(sigma, relative, jit):
    sensor = GaussianSensor(sigma=sigma, relative=relative)
    y, mean = np.concatenate([Y_CONT, [-0.3]]), np.concatenate([MEAN_CONT, [0.1]])
    ll = jax.jit(sensor.log_likelihood) if jit else sensor.log_likelihood
    got = ll(jnp.asarray(y, jnp.float32), jnp.asarray(mean, jnp.float32))
    std = np.sqrt(sigma**2 + (relative * f64(mean)) ** 2)
    want = stats.norm.logpdf(f64(y), loc=f64(mean), scale=std)
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("jit", [False, True])
@pytest.mark.parametrize(("sigma", "floor"), [(0.1, 1e-6), (0.5, 1e-3), (1.2, 0.1)])
def test_lognormal_log_likelihood(sigma, floor, jit):
    sensor = LogNormalSensor(sigma=sigma, floor=floor)
    ll = jax.jit(sensor.log_likelihood) if jit else sensor.log_likelihood
    got = ll(jnp.asarray(Y_CONT, jnp.float32), jnp.asarray(MEAN_CONT, jnp.float32))
    # scipy's lognorm(s, scale): log(y) ~ Normal(log(scale), s).
    want = stats.lognorm.logpdf(f64(Y_CONT), s=sigma, scale=f64(MEAN_CONT) + np.float32(floor))
    # With floor = 1e-6 at mean 0 the log-density is ~ -1e4 and float32 keeps ~1e-7 of it.
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("jit", [False, True])
@pytest.mark.parametrize(("dt", "background"), [(1.0, 0.0), (0.5, 0.2), (3.0, 1.5)])
def test_poisson_log_likelihood(dt, background, jit):
    sensor = PoissonSensor(dt=dt, background=background)
    y = np.array([0.0, 0.0, 1.0, 3.0, 7.0, 12.0, 30.0])
    mean = np.array([0.0, 2.0, 0.3, 2.5, 4.0, 6.0, 10.0])
    ll = jax.jit(sensor.log_likelihood) if jit else sensor.log_likelihood
    got = ll(jnp.asarray(y, jnp.float32), jnp.asarray(mean, jnp.float32))
    want = stats.poisson.logpmf(y, mu=(f64(mean) + background) * dt)
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)


def test_poisson_count_at_zero_rate_is_impossible():
    got = PoissonSensor().log_likelihood(jnp.array([0.0, 2.0]), jnp.array([0.0, 0.0]))
    assert abs(float(got[0])) < ATOL and float(got[1]) == -np.inf


@pytest.mark.parametrize("jit", [False, True])
@pytest.mark.parametrize(("threshold", "false_alarm", "miss", "softness"), [
    (1.0, 0.01, 0.01, 0.0),
    (0.5, 0.1, 0.2, 0.0),
    (1.0, 0.05, 0.1, 0.25),
    (2.0, 0.0, 0.3, 1.0),
])
def test_threshold_log_likelihood(threshold, false_alarm, miss, softness, jit):
    sensor = ThresholdSensor(threshold=threshold, false_alarm=false_alarm, miss=miss,
                             softness=softness)
    mean = np.array([0.0, 0.3, 0.9, 1.1, 2.0, 3.5])
    ll = jax.jit(sensor.log_likelihood) if jit else sensor.log_likelihood
    p = threshold_probability(f64(mean), threshold, false_alarm, miss, softness)
    for outcome in (0.0, 1.0):
        y = np.full_like(mean, outcome)
        got = ll(jnp.asarray(y, jnp.float32), jnp.asarray(mean, jnp.float32))
        np.testing.assert_allclose(got, stats.bernoulli.logpmf(y, p), rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(sensor.detection_probability(mean), p, rtol=RTOL)


def test_log_likelihood_broadcasts():
    sensor = GaussianSensor(sigma=0.5)
    out = sensor.log_likelihood(jnp.zeros((4, 1)), jnp.ones((1, 3)))
    assert out.shape == (4, 3)


def test_poisson_gradient_finite_at_zero_rate():
    grad = jax.grad(lambda m: PoissonSensor().log_likelihood(0.0, m))(0.0)
    assert np.isfinite(grad)


@pytest.mark.parametrize("sensor", [
    GaussianSensor(sigma=0.1, relative=0.2),
    LogNormalSensor(sigma=0.5),
    PoissonSensor(dt=1.0, background=0.1),
    ThresholdSensor(threshold=1.0, softness=0.2),
], ids=["gaussian", "lognormal", "poisson", "threshold_soft"])
def test_gradient_finite_at_zero_mean(sensor):
    """Upwind of a Gaussian plume the mean is exactly 0: the likelihood must stay usable."""
    y = 1.0
    grad = jax.grad(lambda m: sensor.log_likelihood(y, m))(0.0)
    assert np.isfinite(grad)


# ---------------------------------------------------------------------------------------------
# Sampling: shapes and moments
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("sensor", [
    GaussianSensor(sigma=0.1),
    LogNormalSensor(sigma=0.3),
    PoissonSensor(dt=2.0),
    ThresholdSensor(threshold=0.5),
], ids=["gaussian", "lognormal", "poisson", "threshold"])
def test_sample_shape_and_validity(sensor, key):
    mean = jnp.linspace(0.1, 3.0, 12).reshape(3, 4)
    y = sensor.sample(key, mean)
    assert y.shape == (3, 4)
    sensor.check_measurement(y)  # samples are valid measurements


# Sample-moment checks: the sample mean of n i.i.d. draws has standard error sqrt(Var / n)
# (Var the analytic variance), so with n = 20000 it lies within 4 standard errors of the
# analytic mean except with probability 6e-5 (the CLT, n is large). The sample variance has
# standard error sqrt((mu4 - Var^2) / n), with mu4 the 4th central moment: 3 Var^2 for a
# normal, Var (1 + 3 Var) for a Poisson with Var = rate.
def assert_mean_within(draws, mean, var, k=4.0):
    se = math.sqrt(var / draws.size)
    assert abs(float(np.mean(draws)) - mean) < k * se, (float(np.mean(draws)), mean, se)


def assert_var_within(draws, var, mu4, k=4.0):
    se = math.sqrt((mu4 - var**2) / draws.size)
    got = float(np.var(draws, ddof=1))
    assert abs(got - var) < k * se, (got, var, se)


@pytest.mark.parametrize(("sigma", "relative", "mean"), [(0.3, 0.0, 2.0), (0.3, 0.1, 2.0),
                                                         (0.05, 0.5, 0.0)])
def test_gaussian_moments(sigma, relative, mean, key):
    sensor = GaussianSensor(sigma=sigma, relative=relative)
    draws = np.asarray(sensor.sample(key, jnp.full(NUM_DRAWS, mean)), np.float64)
    var = sigma**2 + (relative * mean) ** 2
    assert_mean_within(draws, mean, var)
    assert_var_within(draws, var, 3 * var**2)
    np.testing.assert_allclose(sensor.noise_std(mean), math.sqrt(var), rtol=RTOL)


@pytest.mark.parametrize(("sigma", "floor", "mean"), [(0.4, 0.01, 1.5), (0.1, 1e-3, 0.2)])
def test_lognormal_moments(sigma, floor, mean, key):
    sensor = LogNormalSensor(sigma=sigma, floor=floor)
    draws = np.asarray(sensor.sample(key, jnp.full(NUM_DRAWS, mean)), np.float64)
    scale = mean + floor
    m = scale * math.exp(sigma**2 / 2)
    var = (math.exp(sigma**2) - 1) * scale**2 * math.exp(sigma**2)
    assert_mean_within(draws, m, var)
    # log(y) is normal with mean log(scale) and variance sigma^2.
    assert_mean_within(np.log(draws), math.log(scale), sigma**2)
    assert_var_within(np.log(draws), sigma**2, 3 * sigma**4)
    np.testing.assert_allclose(sensor.noise_std(mean), math.sqrt(var), rtol=RTOL)


@pytest.mark.parametrize(("dt", "background", "mean"), [(1.0, 0.0, 3.0), (2.0, 0.5, 2.5),
                                                        (0.1, 0.0, 4.0)])
def test_poisson_moments(dt, background, mean, key):
    sensor = PoissonSensor(dt=dt, background=background)
    draws = np.asarray(sensor.sample(key, jnp.full(NUM_DRAWS, mean)), np.float64)
    rate = (mean + background) * dt
    assert np.all(draws == np.round(draws)) and np.all(draws >= 0)
    assert_mean_within(draws, rate, rate)
    assert_var_within(draws, rate, rate * (1 + 3 * rate))
    np.testing.assert_allclose(sensor.noise_std(mean), math.sqrt(rate), rtol=RTOL)


@pytest.mark.parametrize(("softness", "mean"), [(0.0, 2.0), (0.0, 0.5), (0.3, 1.2), (0.3, 0.8)])
def test_threshold_moments(softness, mean, key):
    sensor = ThresholdSensor(threshold=1.0, false_alarm=0.05, miss=0.1, softness=softness)
    draws = np.asarray(sensor.sample(key, jnp.full(NUM_DRAWS, mean)), np.float64)
    p = float(threshold_probability(np.float64(mean), 1.0, 0.05, 0.1, softness))
    assert set(np.unique(draws)) <= {0.0, 1.0}
    assert_mean_within(draws, p, p * (1 - p))
    np.testing.assert_allclose(sensor.noise_std(mean), math.sqrt(p * (1 - p)), rtol=RTOL)


# ---------------------------------------------------------------------------------------------
# What the EIG asks of a sensor: outcome support, tables, grid log-likelihood, bound
# ---------------------------------------------------------------------------------------------
TABLE_CASES = [
    (GaussianSensor(sigma=0.3, relative=0.2), np.array([-0.5, 0.0, 0.7, 1.0, 2.5, 4.0])),
    (LogNormalSensor(sigma=0.4), np.array([1e-3, 0.1, 0.7, 1.0, 2.5, 4.0])),
    (PoissonSensor(dt=2.0), np.arange(7.0)),
    (PoissonSensor(dt=2.0, background=0.1), np.arange(7.0)),
    (ThresholdSensor(threshold=1.0, false_alarm=0.0, miss=0.0), np.array([0.0, 1.0])),
    (ThresholdSensor(threshold=1.0, softness=0.3), np.array([0.0, 1.0])),
]
TABLE_IDS = ["gaussian", "lognormal", "poisson", "poisson_bg", "threshold_hard", "threshold_soft"]


@pytest.mark.parametrize(("sensor", "y"), TABLE_CASES, ids=TABLE_IDS)
def test_grid_log_likelihood_and_bound(sensor, y):
    # On a grid of outcomes [Y, 1] x means [1, 21] (zero mean included): the tables combined
    # equal log_likelihood, except that impossible outcomes score a finite <= -1e30 (exp = 0),
    # and the bound a(mean) + b(y) is above every entry.
    mean = np.concatenate([[0.0], np.random.default_rng(0).uniform(0, 3, 20)])
    y, mean = jnp.asarray(y, jnp.float32)[:, None], jnp.asarray(mean, jnp.float32)[None, :]
    outcomes, noise = sensor.outcome_table(y), sensor.noise_table(mean)
    got = np.asarray(sensor.grid_log_likelihood(outcomes, noise))
    ref = np.asarray(sensor.log_likelihood(y, mean))
    impossible = np.isneginf(ref)
    assert np.all(got[impossible] <= -1e29) and np.all(np.isfinite(got))
    np.testing.assert_allclose(got[~impossible], ref[~impossible], rtol=RTOL, atol=10 * ATOL)
    a, b = sensor.log_likelihood_bound(outcomes, noise)
    assert np.all(ref <= np.asarray(a + b) + ATOL)


@pytest.mark.parametrize(("dt", "background", "max_mean", "eps"),
                         [(1.0, 0.0, 3.0, 1e-6), (50.0, 0.01, 0.4, 1e-6), (2.0, 0.5, 0.0, 1e-3)])
def test_poisson_outcome_support_is_the_tail_bound(dt, background, max_mean, eps):
    # V = C + 1 with C the smallest count with P(Y > C | rate(max_mean)) <= eps: scipy's
    # float64 Poisson tail on both sides of C.
    sensor = PoissonSensor(dt=dt, background=background)
    rate = (max_mean + background) * dt
    c = sensor.outcome_support(max_mean, eps) - 1
    assert stats.poisson.sf(c, rate) <= eps
    assert c == 0 or stats.poisson.sf(c - 1, rate) > eps
    # The default of a user's sensor, read from the distribution, finds the same cut.
    assert AbstractSensor.outcome_support(sensor, max_mean, eps) == c + 1
    assert sensor.outcome_support(None) is None  # unbounded without a bound on the mean
    with pytest.raises(ValueError, match="tail_eps"):
        sensor.outcome_support(1.0, 0.0)


def test_outcome_supports():
    assert ThresholdSensor(threshold=1.0).outcome_support(None) == 2
    assert GaussianSensor(sigma=1.0).outcome_support(5.0) is None
    assert LogNormalSensor(sigma=1.0).outcome_support(5.0) is None
    # The defaults, from the distribution's support: boolean, a bounded interval, none.
    assert AbstractSensor.outcome_support(ThresholdSensor(threshold=1.0), None) == 2
    assert AbstractSensor.outcome_support(BinomialSensor(), None) == 8
    assert AbstractSensor.outcome_support(GaussianSensor(sigma=1.0), 5.0) is None


class BinomialSensor(AbstractSensor):
    """Seven trials, each detecting with probability ``mean / (1 + mean)``."""

    discrete = True

    def distribution(self, mean):
        mean = jnp.maximum(jnp.asarray(mean), 0.0)
        return dist.Binomial(7, probs=mean / (1.0 + mean))

    def check_measurement(self, y, name="y"):
        pass


def test_default_tables_of_a_user_sensor_match_scipy():
    y, mean = np.arange(8.0)[:, None], np.array([[0.05, 0.3, 1.0, 4.0]])
    sensor = BinomialSensor()
    got = np.asarray(sensor.grid_log_likelihood(sensor.outcome_table(jnp.asarray(y)),
                                                sensor.noise_table(jnp.asarray(mean))))
    want = stats.binom.logpmf(y, 7, mean / (1.0 + mean))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert sensor.log_likelihood_bound((), (jnp.asarray(mean),)) == (0.0, 0.0)


@pytest.mark.parametrize(("sensor", "y"), TABLE_CASES, ids=TABLE_IDS)
def test_default_tables_agree_with_the_overrides(sensor, y):
    # The defaults of AbstractSensor (what a user's sensor gets) applied to each built-in
    # sensor give the same grid log-likelihood as its hand-written tables, and a bound that
    # holds: (0, 0) for probability masses, none for densities.
    mean = np.concatenate([[0.0], np.random.default_rng(1).uniform(0, 3, 20)])
    y, mean = jnp.asarray(y, jnp.float32)[:, None], jnp.asarray(mean, jnp.float32)[None, :]
    outcomes, noise = AbstractSensor.outcome_table(sensor, y), AbstractSensor.noise_table(
        sensor, mean)
    got = np.asarray(AbstractSensor.grid_log_likelihood(sensor, outcomes, noise))
    want = np.asarray(sensor.grid_log_likelihood(sensor.outcome_table(y),
                                                 sensor.noise_table(mean)))
    impossible = want <= -1e29
    assert np.all(got[impossible] <= -1e29) and np.all(np.isfinite(got))
    np.testing.assert_allclose(got[~impossible], want[~impossible], rtol=RTOL, atol=10 * ATOL)
    bound = AbstractSensor.log_likelihood_bound(sensor, outcomes, noise)
    assert (bound == (0.0, 0.0)) if sensor.discrete else bound is None


# ---------------------------------------------------------------------------------------------
# Measurement validation
# ---------------------------------------------------------------------------------------------
NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(("sensor", "bad"), [
    (GaussianSensor(sigma=0.1), [0.0, NAN]),
    (GaussianSensor(sigma=0.1), [INF]),
    (GaussianSensor(sigma=0.1), -INF),
    (LogNormalSensor(sigma=0.3), [1.0, NAN]),
    (LogNormalSensor(sigma=0.3), [1.0, 0.0]),
    (LogNormalSensor(sigma=0.3), -2.0),
    (LogNormalSensor(sigma=0.3), [INF]),
    (PoissonSensor(), [1.0, -1.0]),
    (PoissonSensor(), [1.5]),
    (PoissonSensor(), [NAN]),
    (PoissonSensor(), INF),
    (ThresholdSensor(threshold=1.0), [0.0, 0.5]),
    (ThresholdSensor(threshold=1.0), [2.0]),
    (ThresholdSensor(threshold=1.0), [-1.0]),
    (ThresholdSensor(threshold=1.0), [NAN]),
])
@pytest.mark.parametrize("name", ["y", "obs"])
def test_check_measurement_rejects(sensor, bad, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        sensor.check_measurement(np.asarray(bad, np.float32), name)


def test_check_measurement_default_name():
    with pytest.raises(ValueError, match="`y`"):
        PoissonSensor().check_measurement(np.array([2.5]))


@pytest.mark.parametrize(("sensor", "good"), [
    (GaussianSensor(sigma=0.1), [-1.0, 0.0, 3.0]),
    (LogNormalSensor(sigma=0.3), [1e-8, 2.0]),
    (PoissonSensor(), [0.0, 1.0, 25.0]),
    (ThresholdSensor(threshold=1.0), [0.0, 1.0, 1.0]),
])
def test_check_measurement_accepts(sensor, good):
    sensor.check_measurement(np.asarray(good, np.float32))
    # Traced values cannot be inspected and pass through.
    jax.jit(lambda y: (sensor.check_measurement(y), y)[1])(jnp.asarray(good))


# ---------------------------------------------------------------------------------------------
# Constructor validation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("make", "name"), [
    (lambda: GaussianSensor(sigma=0.0), "sigma"),
    (lambda: GaussianSensor(sigma=-1.0), "sigma"),
    (lambda: GaussianSensor(sigma=NAN), "sigma"),
    (lambda: GaussianSensor(sigma=0.1, relative=-0.1), "relative"),
    (lambda: LogNormalSensor(sigma=0.0), "sigma"),
    (lambda: LogNormalSensor(sigma=0.3, floor=0.0), "floor"),
    (lambda: PoissonSensor(dt=0.0), "dt"),
    (lambda: PoissonSensor(dt=-1.0), "dt"),
    (lambda: PoissonSensor(background=-0.5), "background"),
    (lambda: PoissonSensor(background=INF), "background"),
    (lambda: ThresholdSensor(threshold=-1.0), "threshold"),
    (lambda: ThresholdSensor(threshold=1.0, false_alarm=1.0), "false_alarm"),
    (lambda: ThresholdSensor(threshold=1.0, false_alarm=-0.1), "false_alarm"),
    (lambda: ThresholdSensor(threshold=1.0, miss=1.5), "miss"),
    (lambda: ThresholdSensor(threshold=1.0, false_alarm=0.5, miss=0.5), "false_alarm \\+ miss"),
    (lambda: ThresholdSensor(threshold=1.0, false_alarm=0.7, miss=0.4), "false_alarm \\+ miss"),
    (lambda: ThresholdSensor(threshold=1.0, softness=-0.1), "softness"),
])
def test_invalid_constructor_arguments(make, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        make()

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
    CoarsenedSensor,
    GaussianSensor,
    IntermittentSensor,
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


# ---------------------------------------------------------------------------------------------
# IntermittentSensor: the robust mixture around a base sensor
# ---------------------------------------------------------------------------------------------
def intermittent_reference(y, mean, base_logpdf, gamma, spread, stray, level, nodes):
    """Float64 log-likelihood of the mixture, written from the docstring's definition."""
    q = (np.arange(1, nodes + 1) - 0.5) / nodes
    e = np.exp(spread * stats.norm.ppf(q))
    e = e / e.mean()
    y, mean = np.broadcast_arrays(f64(y), f64(mean))
    terms = [np.log1p(-(gamma + stray)) + base_logpdf(y, 0.0 * mean)]
    terms += [np.log(gamma / nodes) + base_logpdf(y, mean * ek / gamma) for ek in e]
    if stray > 0:
        terms += [np.log(stray / nodes) + base_logpdf(y, level * ek + 0.0 * mean) for ek in e]
    return np.logaddexp.reduce(np.stack(terms), axis=0)


def gaussian_logpdf(sigma, relative):
    return lambda y, m: stats.norm.logpdf(y, m, np.sqrt(sigma**2 + (relative * m) ** 2))


@pytest.mark.parametrize(("gamma", "spread", "stray", "nodes"),
                         [(0.3, 1.0, 0.0, 8), (0.15, 1.5, 0.01, 8), (0.9, 0.2, 0.05, 3)])
def test_intermittent_log_likelihood_against_its_definition(gamma, spread, stray, nodes):
    base = GaussianSensor(0.1, relative=0.2)
    sensor = IntermittentSensor(base, gamma, spread, stray, 0.7, nodes)
    y = np.array([-0.1, 0.0, 0.3, 1.5, 4.0, 12.0])
    mean = np.array([0.0, 2.0, 0.3, 1.0, 0.5, 3.0])
    ref = intermittent_reference(y, mean, gaussian_logpdf(0.1, 0.2), gamma, spread, stray,
                                 0.7, nodes)
    # float32 nodes (ndtri, exp) and log-sum-exp: a relative error of ~1e-5 on O(1-10) terms
    np.testing.assert_allclose(sensor.log_likelihood(y, mean), ref, rtol=1e-4, atol=1e-4)
    # the numpyro distribution (sampling, NUTS) is the same model as the likelihood
    np.testing.assert_allclose(sensor.distribution(mean).log_prob(y),
                               sensor.log_likelihood(y, mean), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("base", [GaussianSensor(0.1, relative=0.2), LogNormalSensor(0.3, 0.01),
                                  PoissonSensor(dt=2.0, background=0.1),
                                  ThresholdSensor(0.5, softness=0.1)])
def test_intermittent_with_one_full_component_is_its_base(base):
    sensor = IntermittentSensor(base, intermittency=1.0, spread=0.0, stray=0.0)
    y = np.array([1.0, 0.0, 1.0, 3.0]) if base.discrete else np.array([0.2, 0.9, 1.5, 3.0])
    mean = np.array([0.0, 0.4, 1.2, 2.0])
    np.testing.assert_allclose(sensor.log_likelihood(y, mean), base.log_likelihood(y, mean),
                               rtol=1e-6, atol=1e-6)
    assert sensor.discrete == base.discrete and sensor.fill_value == base.fill_value


def test_intermittent_mean_reading_is_the_plumes_plus_the_strays(key):
    # E[y | mean] = mean (the plume's share, exactly) + stray * stray_level, for any spread
    base = GaussianSensor(0.05)
    sensor = IntermittentSensor(base, intermittency=0.2, spread=1.2, stray=0.02, stray_level=3.0)
    mean = jnp.array([0.0, 0.5, 4.0])
    np.testing.assert_allclose(sensor.distribution(mean).mean, mean + 0.06, rtol=1e-5, atol=1e-6)
    draws = sensor.sample(key, jnp.broadcast_to(mean, (NUM_DRAWS, 3)))
    se = np.asarray(sensor.noise_std(mean)) / math.sqrt(NUM_DRAWS)
    # the sample mean within 4 standard errors (a heavy-tailed mixture: 4, not 3)
    assert np.all(np.abs(np.mean(draws, 0) - (mean + 0.06)) <= 4 * se), (np.mean(draws, 0), se)
    # mostly empty: about 1 - 0.2 - 0.02 of the readings are noise around 0
    empty = np.mean(np.abs(np.asarray(draws[:, 2])) < 0.2)
    assert abs(empty - 0.78) < 4 * math.sqrt(0.78 * 0.22 / NUM_DRAWS) + 0.01, empty


def test_intermittent_threshold_converges_to_the_continuous_lognormal():
    # P(detect | mean) with a step detector: the empty and in-puff parts in closed form,
    # P(U > thr) = Phi((log(mean / gamma) - spread^2 / 2 - log thr) / spread) for the
    # continuous log-normal; the 512 equal-probability nodes are within 1 / 512 of it.
    gamma, spread, fa, miss, thr = 0.3, 1.0, 0.01, 0.02, 0.5
    sensor = IntermittentSensor(ThresholdSensor(thr, false_alarm=fa, miss=miss), gamma, spread,
                                nodes=512)
    mean = np.array([0.05, 0.2, 0.5, 2.0, 10.0])
    above = stats.norm.cdf((np.log(mean / gamma) - spread**2 / 2 - np.log(thr)) / spread)
    p = (1 - gamma) * fa + gamma * (fa + (1 - fa - miss) * above)
    got = np.exp(np.asarray(sensor.log_likelihood(1.0, mean), np.float64))
    np.testing.assert_allclose(got, p, atol=1.0 / 512)
    assert sensor.outcome_support(10.0) == 2


@pytest.mark.slow  # three L-BFGS fits and a Hessian: ~15-35 s on 2 cores
def test_intermittent_fit_recovers_its_parameters():
    truth = (0.3, 1.0, 0.01, 0.5)
    base = GaussianSensor(0.05, relative=0.1)
    k1, k2 = jax.random.split(jax.random.key(1))
    mean = jnp.exp(jax.random.uniform(k1, (20_000,), minval=-4.0, maxval=2.0))
    y = IntermittentSensor(base, *truth).sample(k2, mean)
    fitted = IntermittentSensor.fit(base, mean, y)
    got = np.array([fitted.intermittency, fitted.spread, fitted.stray, fitted.stray_level])

    # Standard errors from the observed information at the fit (the Hessian of the total
    # negative log-likelihood in the four parameters): an ML estimate is within 4 of them.
    def nll(theta):
        return -jnp.sum(IntermittentSensor(base, *theta).log_likelihood(y, mean))

    hess = np.asarray(jax.hessian(nll)(jnp.asarray(got, jnp.float32)), np.float64)
    se = np.sqrt(np.diag(np.linalg.inv(hess)))
    assert np.all(np.isfinite(se)) and np.all(se < 0.2 * np.array(truth)), se
    assert np.all(np.abs(got - np.array(truth)) <= 4 * se), (got, se)


def test_intermittent_fit_rejects_bad_input():
    base = GaussianSensor(0.05)
    with pytest.raises(ValueError, match="`y` and `mean`"):
        IntermittentSensor.fit(base, np.ones(20), np.ones(21))
    with pytest.raises(ValueError, match="at least 10"):
        IntermittentSensor.fit(base, np.ones(5), np.ones(5))
    with pytest.raises(ValueError, match="`mean`"):
        IntermittentSensor.fit(base, -np.ones(20), np.ones(20))
    with pytest.raises(ValueError, match="`y`"):
        IntermittentSensor.fit(LogNormalSensor(0.3), np.ones(20), np.zeros(20))


@pytest.mark.parametrize(("kwargs", "error", "name"), [
    ({"intermittency": 0.0}, ValueError, "intermittency"),
    ({"intermittency": 1.5}, ValueError, "intermittency"),
    ({"spread": -0.1}, ValueError, "spread"),
    ({"stray": -0.01}, ValueError, "stray"),
    ({"stray": 0.5, "intermittency": 0.6}, ValueError, "intermittency \\+ stray"),
    ({"stray_level": 0.0}, ValueError, "stray_level"),
    ({"nodes": 0}, ValueError, "nodes"),
    ({"nodes": 2.5}, TypeError, "nodes"),
    ({"base": "gaussian"}, TypeError, "base"),
    ({"base": IntermittentSensor(GaussianSensor(0.1))}, TypeError, "base"),
    ({"base": CoarsenedSensor(GaussianSensor(0.1), 0.5)}, TypeError, "base"),
])
def test_intermittent_invalid_arguments(kwargs, error, name):
    kwargs = {"base": GaussianSensor(0.1), **kwargs}
    with pytest.raises(error, match=f"`{name}`"):
        IntermittentSensor(**kwargs)


@pytest.mark.slow  # compiles a filter of its own: tens of seconds on 2 cores
def test_intermittent_sensor_drives_the_filter_and_the_eig():
    from infomarl.inference import expected_information_gain, particle_filter
    from infomarl.inference.belief import ParticleBelief
    from infomarl.plumes import Scenario, SourceParams, get_scenario

    named = get_scenario("default").scenario
    sensor = IntermittentSensor(GaussianSensor(1e-3, relative=0.1), 0.3, 1.0, 0.005, 0.05)
    scenario = Scenario(named.plume, sensor, named.prior)
    truth = SourceParams(jnp.array(30.0), jnp.array(50.0), jnp.array(named.prior.log_rate_mean))
    xy = jax.random.uniform(jax.random.key(5), (1500, 2), minval=jnp.array([30.0, 20.0]),
                            maxval=jnp.array([100.0, 80.0]))
    y = scenario.simulate(jax.random.key(6), truth, xy)
    state = particle_filter.init(jax.random.key(7), scenario, 1024, xy.shape[0])
    state, _ = particle_filter.run(jax.random.key(8), state, scenario, xy, y)
    mean, sd = np.asarray(state.belief.mean()), np.asarray(state.belief.std())
    # informative (well below the prior's 100 / sqrt(12) m sd in x and y) and covering: under
    # its own model the posterior mean is about one sd off the truth, 4 sd fail w.p. ~1e-4
    assert np.all(sd[:2] < 100.0 / math.sqrt(12.0) / 5), sd
    assert np.all(np.abs(mean - np.asarray(truth.stack())) <= 4.0 * sd), (mean, sd)
    # the EIG of a first reading (prior particles): mid-box, where many particles' plumes
    # pass, against far upwind of the whole box, where no particle gives a signal
    belief = ParticleBelief.from_prior(jax.random.key(9), scenario, 512)
    cands = jnp.array([[70.0, 50.0], [-400.0, 50.0]])
    res = expected_information_gain(jax.random.key(10), belief, scenario, cands, 4096)
    eig, se = np.asarray(res.eig), np.asarray(res.stderr)
    assert eig[0] > eig[1] + 4 * math.hypot(se[0], se[1]), (eig, se)


# ---------------------------------------------------------------------------------------------
# CoarsenedSensor: a power likelihood
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("base", [GaussianSensor(0.5, relative=0.1), LogNormalSensor(0.3, 0.1),
                                  ThresholdSensor(1.0, softness=0.2), PoissonSensor(2.0, 0.1),
                                  IntermittentSensor(GaussianSensor(0.1), 0.3, 1.0, 0.01, 0.5)])
def test_coarsened_tempers_the_likelihood_not_the_predictive(base, key):
    coarse = CoarsenedSensor(base, weight=0.3)
    y = jnp.asarray(Y_CONT if not base.discrete else np.array([0, 1, 0, 1, 1, 0]), jnp.float32)
    ll, ll_base = coarse.log_likelihood(y, MEAN_CONT), base.log_likelihood(y, MEAN_CONT)
    np.testing.assert_allclose(ll, 0.3 * np.asarray(ll_base), rtol=RTOL, atol=ATOL)
    assert coarse.likelihood_weight == 0.3 and base.likelihood_weight == 1.0
    assert coarse.discrete == base.discrete and coarse.fill_value == base.fill_value
    # the predictive is base's: the same draws from the same key, the same tables
    np.testing.assert_array_equal(coarse.sample(key, MEAN_CONT), base.sample(key, MEAN_CONT))
    np.testing.assert_array_equal(coarse.noise_std(MEAN_CONT), base.noise_std(MEAN_CONT))
    np.testing.assert_array_equal(
        coarse.grid_log_likelihood(coarse.outcome_table(y), coarse.noise_table(MEAN_CONT)),
        base.grid_log_likelihood(base.outcome_table(y), base.noise_table(MEAN_CONT)))


def test_coarsened_gaussian_posterior_is_the_wider_sensors():
    """Closed form: a Gaussian likelihood of sd sigma to the power w is, up to a constant, the
    Gaussian likelihood of sd sigma / sqrt(w), so the grid posteriors agree to rounding."""
    from infomarl.inference import GridBelief
    from infomarl.plumes import Scenario, get_scenario

    named = get_scenario("default").scenario
    coarse = Scenario(named.plume, CoarsenedSensor(GaussianSensor(0.01), 0.25), named.prior)
    wide = Scenario(named.plume, GaussianSensor(0.02), named.prior)
    xy = jnp.array([[60.0, 50.0], [70.0, 45.0], [80.0, 55.0]])
    y = jnp.array([0.03, 0.01, 0.0])
    beliefs = [GridBelief.from_prior(sc, (24, 24), log_rates=[0.0, 0.5]) for sc in (coarse, wide)]
    for i in range(3):
        beliefs = [b.update(sc, xy[i], y[i]) for b, sc in zip(beliefs, (coarse, wide),
                                                                 strict=True)]
    np.testing.assert_allclose(beliefs[0].probs(), beliefs[1].probs(), rtol=1e-4, atol=1e-7)
    assert float(beliefs[0].entropy()) < float(
        GridBelief.from_prior(coarse, (24, 24), log_rates=[0.0, 0.5]).entropy())


def test_coarsened_numpyro_model_scales_the_observed_site():
    """NUTS's target is the filter's: the model's log density is the prior's plus w times the
    base log-likelihood (``Scenario.log_joint``), and a prior draw (no ``y``) is base's."""
    from numpyro.infer.util import log_density

    from infomarl.plumes import Scenario, SourceParams, get_scenario

    named = get_scenario("default").scenario
    scenario = Scenario(named.plume, CoarsenedSensor(named.sensor, 0.4), named.prior)
    xy = jnp.array([[60.0, 50.0], [70.0, 45.0]])
    y = jnp.array([0.03, 0.001])
    params = {"x": jnp.array(40.0), "y": jnp.array(48.0), "log_rate": jnp.array(0.2)}
    lp, _ = log_density(scenario.numpyro_model, (xy, y), {}, params)
    src = SourceParams(*params.values())
    expected = scenario.log_joint(src, xy, y)
    np.testing.assert_allclose(float(lp), float(expected), rtol=1e-5)
    plain = float(named.log_prior(src)) + float(named.log_likelihood(src, xy, y))
    assert abs(float(lp) - plain) > 1.0  # the weight does change the target


@pytest.mark.parametrize(("kwargs", "error", "name"), [
    ({"weight": 0.0}, ValueError, "weight"),
    ({"weight": -0.5}, ValueError, "weight"),
    ({"weight": float("inf")}, ValueError, "weight"),
    ({"weight": float("nan")}, ValueError, "weight"),
    ({"base": "gaussian"}, TypeError, "base"),
    ({"base": CoarsenedSensor(GaussianSensor(0.1), 0.5)}, TypeError, "base"),
])
def test_coarsened_invalid_arguments(kwargs, error, name):
    kwargs = {"base": GaussianSensor(0.1), "weight": 0.5, **kwargs}
    with pytest.raises(error, match=f"`{name}`"):
        CoarsenedSensor(**kwargs)

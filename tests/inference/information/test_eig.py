"""Expected information gain against closed forms, exact sums, jit, dispatch and bad input.

Statistical checks use fixed keys; each tolerance is derived from the estimator's standard
error and commented.
"""

import logging
import math

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from infomarl.inference.belief import AbstractBelief, ParticleBelief
from infomarl.inference.information import (
    POISSON_TAIL_EPS,
    EIGResult,
    entropy,
    expected_information_gain,
    information_gain,
    kl_divergence,
)
from infomarl.plumes import (
    AbstractSensor,
    GaussianPlume,
    GaussianSensor,
    PoissonSensor,
    Scenario,
    SourceParams,
    ThresholdSensor,
)
from tests.inference._models import LinearPositionPlume, LinearRatePlume
from tests.inference.information._cases import (
    DESIGN_3X2,
    PRIOR,
    SINGLE_ROWS,
    gaussian_prior_belief,
    linear_scenario,
    reference_lg_eig,
)


@pytest.mark.slow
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


# ---------------------------------------------------------------------------------------------
# Discrete sensors: exact sums
# ---------------------------------------------------------------------------------------------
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
    assert np.all(np.asarray(res.tail_mass) < 1e-6)  # both outcomes summed: float rounding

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


@pytest.mark.slow
def test_poisson_exact_matches_monte_carlo_and_tail_bound():
    scenario = poisson_scenario()
    belief = ParticleBelief.from_prior(jax.random.key(0), scenario, 256)
    cands = jnp.array([[40.0, 50.0], [70.0, 30.0], [95.0, 60.0]])
    exact = expected_information_gain(jax.random.key(1), belief, scenario, cands)
    mc = expected_information_gain(jax.random.key(2), belief, scenario, cands, 4000, method="mc")
    # two estimates of the same quantity: exact (truncation error <= tail_mass * log N <= 1e-5)
    # vs unbiased Monte Carlo, so within 4 s.e. of the latter
    assert np.all(np.abs(np.asarray(exact.eig - mc.eig)) < 4 * np.asarray(mc.stderr) + 1e-5)
    assert np.all(np.asarray(exact.tail_mass) <= POISSON_TAIL_EPS)
    # under jit the count is static (max_count): one past the sensor's own bound at the
    # largest mean signal gives the same value
    means = jax.jit(jax.vmap(lambda p: scenario.mean(p, cands)))(belief.particles)
    c = scenario.sensor.outcome_support(float(jnp.max(means)), POISSON_TAIL_EPS) - 1
    wide = jax.jit(lambda b: expected_information_gain(jax.random.key(1), b, scenario, cands,
                                                       max_count=c + 50))(belief)
    np.testing.assert_allclose(wide.eig, exact.eig, atol=1e-5)
    # a tiny one loses mass, and says so
    narrow = expected_information_gain(jax.random.key(1), belief, scenario, cands, max_count=1)
    assert float(jnp.max(narrow.tail_mass)) > 1e-3


@pytest.mark.parametrize("sensor", [PoissonSensor(dt=50.0), ThresholdSensor(threshold=0.01),
                                    GaussianSensor(sigma=1e-3, relative=0.1)],
                         ids=["poisson", "threshold", "gaussian"])
def test_eig_informative_and_zero_for_point_mass(sensor):
    plume = GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="C")
    scenario = Scenario(plume, sensor, PRIOR)
    belief = ParticleBelief.from_prior(jax.random.key(0), scenario, 256)
    cands = jnp.stack(jnp.meshgrid(jnp.linspace(5, 95, 4), jnp.linspace(5, 95, 4)), -1).reshape(
        -1, 2)
    res = expected_information_gain(jax.random.key(1), belief, scenario, cands, 256)
    if not sensor.discrete:  # unbiased Monte Carlo: non-negative up to its noise
        assert np.all(np.asarray(res.eig) >= -3 * np.asarray(res.stderr) - 1e-6)
    assert float(jnp.max(res.eig)) > 0.01
    # a point mass: all particles at one source, or one particle carrying all the weight
    same = ParticleBelief.from_samples(jnp.tile(jnp.array([[30.0, 55.0, 0.5]]), (256, 1)))
    spike = ParticleBelief(belief.particles, jnp.full(256, -jnp.inf).at[7].set(0.0))
    for point in (same, spike):
        res = expected_information_gain(jax.random.key(2), point, scenario, cands, 256)
        np.testing.assert_allclose(res.eig, 0.0, atol=1e-5)


class PlainGaussianSensor(AbstractSensor):
    """A sensor added outside the library, with only the two required methods: the EIG runs on
    the default tables ``(y,)`` and ``(mean,)``, and without a likelihood bound (a density) the
    Monte Carlo log-sum-exp takes its two-pass fallback."""

    sigma: float = 1.0

    def distribution(self, mean):
        return dist.Normal(jnp.asarray(mean), self.sigma)

    def check_measurement(self, y, name="y"):
        pass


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


# ---------------------------------------------------------------------------------------------
# Property: on a simulated release, the plume edge beats far upwind
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# jit, recompilation, other beliefs
# ---------------------------------------------------------------------------------------------
def test_eig_under_jit_and_no_recompile(caplog):
    scenario = linear_scenario()
    belief = gaussian_prior_belief(256)
    cands = jnp.asarray(SINGLE_ROWS)
    fn = jax.jit(lambda k, b, c: expected_information_gain(k, b, scenario, c, 32))
    eager = expected_information_gain(jax.random.key(0), belief, scenario, cands, 32)
    np.testing.assert_allclose(fn(jax.random.key(0), belief, cands).eig, eager.eig, rtol=1e-5)
    # the eager path compiles once per shape: new keys, weights and candidates reuse it
    other = ParticleBelief(belief.particles,
                           belief.log_weights + jnp.linspace(0, 1, 256, dtype=jnp.float32))
    moved, key = cands * 2.0, jax.random.key(1)
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        expected_information_gain(key, other, scenario, moved, 32)
    assert not [r.message for r in caplog.records if "Compiling" in r.message]


class ExactOnly(AbstractBelief):
    """A belief that answers the EIG itself for one model: the dispatch must ask it first."""

    inner: ParticleBelief

    def mean(self):
        return self.inner.mean()

    def cov(self):
        return self.inner.cov()

    def entropy(self):
        return self.inner.entropy()

    def to_particles(self):
        return self.inner

    def exact_information_gain(self, model, candidates, *, joint=False, max_count=None,
                               tail_eps=POISSON_TAIL_EPS):
        if model != "known":
            return None
        n = jnp.shape(candidates)[0]
        return EIGResult(jnp.full(n, 0.5), jnp.zeros(n), jnp.zeros(n))


def test_beliefs_answer_first_then_the_estimators_run_on_their_particles():
    inner, scenario, key = gaussian_prior_belief(256), linear_scenario(), jax.random.key(0)
    belief = ExactOnly(inner)
    own = expected_information_gain(key, belief, "known", SINGLE_ROWS[:2])
    np.testing.assert_array_equal(np.asarray(own.eig), [0.5, 0.5])
    # No exact answer: the Monte Carlo estimate on ``to_particles()``, the same key and
    # particles giving the same numbers as the particle belief itself.
    via = expected_information_gain(key, belief, scenario, SINGLE_ROWS, 32)
    direct = expected_information_gain(key, inner, scenario, SINGLE_ROWS, 32)
    np.testing.assert_array_equal(np.asarray(via.eig), np.asarray(direct.eig))
    # method="mc" skips the belief's own answer; a model that is not a Scenario then fails.
    with pytest.raises(TypeError, match="scenario"):
        expected_information_gain(key, belief, "known", SINGLE_ROWS[:2], method="mc")


def test_particle_entropy_is_the_entropy_of_the_weights():
    belief = gaussian_prior_belief(64)
    np.testing.assert_allclose(float(belief.entropy()), math.log(64), rtol=1e-6)
    lw = jnp.log(jnp.array([0.5, 0.25, 0.25, 0.0]))
    two = ParticleBelief(SourceParams(*(jnp.zeros(4),) * 3), lw)
    np.testing.assert_allclose(float(two.entropy()), 1.5 * math.log(2), rtol=1e-6)
    grad = jax.grad(lambda w: ParticleBelief(two.particles, w).entropy())(lw)
    assert np.all(np.isfinite(np.asarray(grad)))


# ---------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------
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

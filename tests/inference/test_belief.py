"""ParticleBelief summaries against weighted NumPy references, and construction checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference.belief import MeasurementLog, ParticleBelief
from infomarl.plumes import SourceParams


def random_belief(n=50, seed=0):
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=(n, 3)).astype(np.float32) * [10, 5, 1] + [50, 40, 0]
    log_w = rng.normal(size=n).astype(np.float32)
    return ParticleBelief(SourceParams.unstack(theta), jnp.asarray(log_w)), theta, log_w


def test_summaries_match_weighted_numpy():
    belief, theta, log_w = random_belief()
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    np.testing.assert_allclose(belief.weights(), w, rtol=1e-5)
    np.testing.assert_allclose(belief.ess(), 1.0 / np.sum(w**2), rtol=1e-5)
    mean = w @ theta
    np.testing.assert_allclose(belief.mean(), mean, rtol=1e-5)
    cov = np.einsum("n,nd,ne->de", w, theta - mean, theta - mean)
    np.testing.assert_allclose(belief.cov(), cov, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(belief.std(), np.sqrt(np.diag(cov)), rtol=1e-4)
    np.testing.assert_allclose(belief.array(), theta)
    assert belief.num_particles == 50


def test_ess_bounds():
    n = 10
    uniform = ParticleBelief(SourceParams.unstack(jnp.zeros((n, 3))), jnp.zeros(n))
    np.testing.assert_allclose(uniform.ess(), n, rtol=1e-6)
    point = ParticleBelief(SourceParams.unstack(jnp.zeros((n, 3))),
                           jnp.full(n, -jnp.inf).at[3].set(0.0))
    np.testing.assert_allclose(point.ess(), 1.0, rtol=1e-6)


@pytest.mark.parametrize("method", ["systematic", "stratified", "multinomial", "residual"])
def test_resample_is_equal_weight_and_unbiased(method):
    # Two-atom belief with weights (0.3, 0.7): the resampled fraction of atom 0 over N = 10000
    # has s.e. <= sqrt(0.3 * 0.7 / 10000) = 0.0046 (multinomial; the others are lower), so
    # 4 s.e. = 0.018.
    n = 10_000
    theta = jnp.zeros((n, 3)).at[n // 2:, 0].set(1.0)
    log_w = jnp.where(jnp.arange(n) < n // 2, jnp.log(0.3), jnp.log(0.7))
    belief = ParticleBelief(SourceParams.unstack(theta), log_w)
    out = belief.resample(jax.random.key(0), method)
    np.testing.assert_allclose(out.weights(), 1.0 / n, rtol=1e-5)
    frac = float(jnp.mean(out.particles.x == 0.0))
    assert abs(frac - 0.3) < 0.018


def test_resample_unknown_method():
    belief, *_ = random_belief()
    with pytest.raises(ValueError, match="method"):
        belief.resample(jax.random.key(0), "bogus")


def test_from_samples_accepts_mappings_arrays_and_chains():
    rng = np.random.default_rng(1)
    draws = {k: rng.normal(size=(2, 30)) for k in ("x", "y", "log_rate")}
    b = ParticleBelief.from_samples(draws)
    assert b.num_particles == 60
    np.testing.assert_allclose(b.weights(), 1 / 60, rtol=1e-5)
    arr = np.stack([draws[k].ravel() for k in ("x", "y", "log_rate")], -1)
    np.testing.assert_allclose(ParticleBelief.from_samples(arr).mean(), arr.mean(0), rtol=1e-4,
                               atol=1e-5)
    with pytest.raises(ValueError, match="log_rate"):
        ParticleBelief.from_samples({"x": [1.0], "y": [1.0]})
    with pytest.raises(ValueError, match="samples"):
        ParticleBelief.from_samples(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="samples"):
        ParticleBelief.from_samples(np.full((4, 3), np.nan))


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [-np.inf, -np.inf], [np.inf, 0.0]])
def test_invalid_log_weights_raise(bad):
    with pytest.raises(ValueError, match="log_weights"):
        ParticleBelief(SourceParams.unstack(jnp.zeros((2, 3))), jnp.asarray(bad))


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="log_weights"):
        ParticleBelief(SourceParams.unstack(jnp.zeros((3, 3))), jnp.zeros(2))


def test_belief_is_a_vmappable_pytree():
    beliefs = jax.vmap(lambda k: ParticleBelief.from_samples(jax.random.normal(k, (20, 3))))(
        jax.random.split(jax.random.key(0), 4))
    means = jax.vmap(ParticleBelief.mean)(beliefs)
    assert means.shape == (4, 3)


def test_measurement_log_ring_buffer():
    log = MeasurementLog.empty(3)
    assert log.capacity == 3 and int(log.size) == 0 and not bool(log.is_full)
    for i in range(4):
        log = log.append(jnp.array([i, -i]), float(i))
    assert int(log.count) == 4 and int(log.size) == 3 and bool(log.is_full)
    # Slot 0 now holds the 4th measurement: the oldest (i = 0) was overwritten.
    np.testing.assert_array_equal(log.y, [3.0, 1.0, 2.0])
    xy, y, mask = log.ordered()
    np.testing.assert_array_equal(y, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(xy[:, 1], [-1.0, -2.0, -3.0])
    skipped = log.append(jnp.array([9.0, 9.0]), 9.0, valid=False)
    np.testing.assert_array_equal(skipped.y, log.y)
    assert int(skipped.count) == 4
    with pytest.raises(ValueError, match="capacity"):
        MeasurementLog.empty(0)

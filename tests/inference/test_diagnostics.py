"""`infomarl.inference.diagnostics`: arviz conversion, summary, R-hat and ESS on known draws."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference import ParticleBelief, diagnostics
from infomarl.plumes import SourceParams

CHAINS, DRAWS = 4, 500


def _iid(seed=0, shift=(0.0, 0.0, 0.0)):
    """``[chains, draws]`` independent N(shift_k, 1) draws of x, y, log_rate."""
    rng = np.random.default_rng(seed)
    return {name: rng.standard_normal((CHAINS, DRAWS)) + s
            for name, s in zip(("x", "y", "log_rate"), shift, strict=True)}


def test_iid_chains_have_rhat_one_and_full_ess():
    draws = _iid()
    rhat, ess = diagnostics.rhat(draws), diagnostics.ess(draws)
    assert set(rhat) == set(ess) == {"x", "y", "log_rate"}
    # Independent draws: split-R-hat is 1 up to O(1/sqrt(draws)) noise (~0.002 here; 1.01 is
    # the usual threshold), and the bulk ESS is the number of draws up to its own sampling
    # noise (about 10 % at 2000 draws).
    for name in rhat:
        assert abs(rhat[name] - 1.0) < 0.01, (name, rhat[name])
        assert 0.8 * CHAINS * DRAWS < ess[name] < 1.2 * CHAINS * DRAWS, (name, ess[name])


def test_disagreeing_chains_are_flagged():
    draws = _iid()
    draws["x"] = draws["x"] + 3.0 * np.arange(CHAINS)[:, None]  # chains 3 sd apart
    assert diagnostics.rhat(draws)["x"] > 1.5
    assert diagnostics.rhat(draws)["y"] < 1.01
    # Strongly autocorrelated chains (a random walk) have an ESS far below the draws.
    walk = {"x": np.cumsum(np.random.default_rng(1).standard_normal((CHAINS, DRAWS)), -1)}
    assert diagnostics.ess(walk)["x"] < 0.05 * CHAINS * DRAWS


def test_summary_reports_the_sample_moments():
    draws = _iid(shift=(10.0, -5.0, 0.5))
    table = diagnostics.summary(draws)
    # The mean of 2000 unit-variance draws has standard error 0.022: 0.1 is 4.5 se.
    np.testing.assert_allclose(table.loc[["x", "y", "log_rate"], "mean"].astype(float),
                               [10.0, -5.0, 0.5], atol=0.1)
    np.testing.assert_allclose(table.loc[["x", "y", "log_rate"], "sd"].astype(float),
                               1.0, atol=0.05)


def test_weighted_belief_is_resampled_to_its_weighted_moments():
    rng = np.random.default_rng(2)
    n = 4000
    theta = rng.standard_normal((n, 3)).astype(np.float32)
    # Weights exp(x) tilt N(0, 1) in x to N(1, 1): the converted draws must follow the tilt.
    belief = ParticleBelief.from_samples(theta, log_weights=jnp.asarray(theta[:, 0]))
    data = diagnostics.to_inference_data(belief)
    x = np.asarray(data["posterior"]["x"]).ravel()
    assert x.shape == (n,)
    # Tilted ESS ~ n / e ~ 1470: the resampled mean has se ~ 0.026; 0.1 is ~4 se.
    assert abs(x.mean() - 1.0) < 0.1
    ess_w = float(np.asarray(data["sample_stats"]["ess_weights"]).ravel()[0])
    assert ess_w == pytest.approx(float(belief.ess()), rel=1e-3)
    # With a key the resampling is random but the moments are the same.
    keyed = diagnostics.to_inference_data(belief, jax.random.key(0))
    assert np.asarray(keyed["posterior"]["x"]).size == n
    assert abs(np.asarray(keyed["posterior"]["x"]).mean() - 1.0) < 0.1


def test_without_a_key_the_resampling_is_offset_half_systematic():
    """Deterministic: two values weighted 1/4, 3/4 (each repeated 200 times) come out within
    one particle of those shares, and two particles weighted so keep both, once each."""
    theta = jnp.array([[1.0, 2.0, 0.0], [3.0, 4.0, 1.0]])
    log_w = jnp.log(jnp.array([0.25, 0.75]))
    big = ParticleBelief(SourceParams.unstack(jnp.repeat(theta, 200, axis=0)),
                         jnp.repeat(log_w, 200))
    x = np.asarray(diagnostics.to_inference_data(big)["posterior"]["x"]).ravel()
    assert abs(np.mean(x == 1.0) - 0.25) <= 1 / 400
    small = ParticleBelief(SourceParams.unstack(theta), log_w)
    x = np.asarray(diagnostics.to_inference_data(small)["posterior"]["x"]).ravel()
    np.testing.assert_array_equal(np.sort(x), [1.0, 3.0])


def test_source_params_and_bad_input():
    params = SourceParams(*(np.arange(6.0).reshape(2, 3) + k for k in range(3)))
    data = diagnostics.to_inference_data(params)
    assert np.asarray(data["posterior"]["log_rate"]).shape == (2, 3)
    with pytest.raises(TypeError, match="data"):
        diagnostics.to_inference_data([1.0, 2.0])

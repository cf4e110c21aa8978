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


# ---------------------------------------------------------------------------------------------
# coarsening_weight
# ---------------------------------------------------------------------------------------------
COV = np.array([[2.0, 0.3], [0.3, 1.0]])


def _errors(seed, w, num=4000):
    """``num`` posterior errors of a posterior with covariance COV whose data support COV / w:
    the errors are N(0, COV / w), as a likelihood counted 1 / w times too often gives."""
    chol = np.linalg.cholesky(COV)
    rng = np.random.default_rng(seed)
    return (chol @ rng.standard_normal((2, num))).T / np.sqrt(w), np.broadcast_to(COV, (num, 2, 2))


@pytest.mark.parametrize("w", [0.05, 0.3, 1.0])
@pytest.mark.parametrize("statistic", ["median", "mean"])
def test_coarsening_weight_recovers_the_overcounting(w, statistic):
    # z^2 ~ w^-1 chi2_2 (an exponential of mean 2 / w). The sample mean of R = 4000 has
    # relative sd 1 / sqrt(R) = 1.6 %; the sample median's relative sd is
    # sqrt(1/4 / R) / (f(m) m) = 1 / (sqrt(R) ln 2) = 2.3 % (f(m) = 1/4, m = 2 ln 2).
    # Tolerance: 4 of those (plus, at w = 1, the clip at 1 only lowers an estimate above 1).
    rel_sd = 0.016 if statistic == "mean" else 0.023
    est = diagnostics.coarsening_weight(*_errors(0, w), statistic=statistic)
    assert abs(est / w - 1.0) <= 4 * rel_sd and est <= 1.0, est


def test_coarsening_weight_iterates_from_the_current_power():
    # posteriors run at power 0.5 whose errors still say 0.2 of the data: 0.5 * 0.4 = 0.2
    errors, cov = _errors(1, 0.4)
    est = diagnostics.coarsening_weight(errors, cov, current=0.5)
    assert abs(est / 0.2 - 1.0) <= 4 * 0.023, est
    # a posterior too wide (errors smaller than it says) is never sharpened past 1
    assert diagnostics.coarsening_weight(*_errors(2, 4.0)) == 1.0


def test_coarsening_weight_ignores_one_wild_release():
    errors, cov = _errors(3, 0.3, num=200)
    errors = errors.copy()
    errors[0] = [1e4, -1e4]  # a release whose posterior is in the wrong place altogether
    med = diagnostics.coarsening_weight(errors, cov)
    assert 0.2 < med < 0.45, med  # the median barely moves (R = 200: 16 % sd)
    assert diagnostics.coarsening_weight(errors, cov, statistic="mean") < 0.01


@pytest.mark.parametrize(("args", "kwargs", "name"), [
    ((np.zeros((5, 2)), np.zeros((5, 3, 3))), {}, "errors"),
    ((np.zeros((1, 2)), np.eye(2)[None]), {}, "errors"),
    ((np.full((3, 2), np.nan), np.broadcast_to(np.eye(2), (3, 2, 2))), {}, "errors"),
    ((np.zeros((3, 2)), np.broadcast_to(-np.eye(2), (3, 2, 2))), {}, "covariances"),
    ((np.zeros((3, 2)), np.broadcast_to(np.eye(2), (3, 2, 2))), {"current": 0.0}, "current"),
    ((np.zeros((3, 2)), np.broadcast_to(np.eye(2), (3, 2, 2))), {"statistic": "mode"},
     "statistic"),
])
def test_coarsening_weight_rejects_bad_input(args, kwargs, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        diagnostics.coarsening_weight(*args, **kwargs)

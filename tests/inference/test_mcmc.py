"""NUTS on the scenario's numpyro model, and arviz interop for NUTS output and beliefs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference import diagnostics, mcmc
from infomarl.inference.mcmc import nuts
from infomarl.plumes import GaussianSensor, Scenario, SourceParams, SourcePrior
from tests.inference._models import LinearRatePlume

PRIOR = SourcePrior(((0.0, 10.0), (0.0, 10.0)), log_rate_mean=0.0, log_rate_std=2.0)


@pytest.fixture(scope="module")
def linear_run():
    scenario = Scenario(LinearRatePlume(), GaussianSensor(sigma=1.0), PRIOR)
    c = jnp.linspace(0.5, 2.0, 12)
    xy = jnp.stack([c, jnp.zeros_like(c)], -1)
    y = scenario.simulate(jax.random.key(0), SourceParams(5.0, 5.0, 1.0), xy)
    result = nuts(jax.random.key(1), scenario, xy, y, num_samples=1000, num_warmup=500,
                  num_chains=2)
    belief, idata = result
    return scenario, xy, y, belief, idata, result.diagnostics


@pytest.mark.slow
def test_nuts_reports_its_diagnostics(linear_run):
    *_, idata, d = linear_run
    # A 1-D Gaussian posterior (x, y flat in a box): no divergences, R-hat ~ 1.
    assert d.ok and d.message == "" and d.num_divergent == 0
    # Its R-hat is numpyro's split-R-hat; arviz's rank-normalized one agrees to 0.01 here.
    az_rhat = diagnostics.rhat(idata)
    for name in ("x", "y", "log_rate"):
        assert abs(d.rhat[name] - az_rhat[name]) < 0.01


@pytest.mark.slow
def test_failing_diagnostics_are_stated_and_warned():
    # A sharp-edged plume release (one detection 6 m downwind of the source): NUTS from the
    # prior diverges on the edge and the plateau (measured ~30 % of transitions).
    from infomarl.experiments.demo import default_scenario, lawnmower

    scenario = default_scenario()
    xy = jnp.asarray(lawnmower(300)[60:120], jnp.float32)
    y = scenario.simulate(jax.random.key(11), SourceParams(30.0, 55.0, 0.5), xy)
    with pytest.warns(mcmc.NutsDiagnosticsWarning, match="divergent"):
        result = nuts(jax.random.key(2), scenario, xy, y, num_samples=100, num_warmup=100,
                      init="prior")
    assert not result.diagnostics.ok and "divergent" in result.diagnostics.message


def test_nuts_matches_conjugate_posterior(linear_run):
    _, xy, y, belief, _, _ = linear_run
    c = np.asarray(xy[:, 0])
    precision = 1 / 4 + np.sum(c**2)
    mean = np.sum(c * np.asarray(y)) / precision
    sd = precision**-0.5
    # 2000 NUTS draws on a 1-D Gaussian: ESS >= 1000 conservatively, s.e. = sd/31.6; 4 s.e.
    assert abs(float(belief.mean()[2]) - mean) < 4 * sd / np.sqrt(1000)
    assert abs(float(belief.std()[2]) / sd - 1) < 4 * np.sqrt(1 / (2 * 1000))
    assert belief.num_particles == 2000


def test_arviz_summaries_work_on_nuts_and_beliefs(linear_run):
    _, _, _, belief, idata, _ = linear_run
    for data in (idata, belief):
        table = diagnostics.summary(data)
        assert {"x", "y", "log_rate"} <= set(table.index)
        r = diagnostics.rhat(data)
        e = diagnostics.ess(data)
        assert set(r) == {"x", "y", "log_rate"} and set(e) == set(r)
        assert all(np.isfinite(v) for v in e.values())
    rhat = diagnostics.rhat(idata)
    # Two chains on a well-identified 1-D Gaussian: split-R-hat within 1.01 (arviz guidance).
    assert rhat["log_rate"] < 1.01


def test_nuts_bad_input():
    scenario = Scenario(LinearRatePlume(), GaussianSensor(sigma=1.0), PRIOR)
    xy = jnp.ones((3, 2))
    with pytest.raises(ValueError, match="y"):
        nuts(jax.random.key(0), scenario, xy, jnp.array([1.0, jnp.nan, 2.0]))
    with pytest.raises(ValueError, match="y"):
        nuts(jax.random.key(0), scenario, xy, jnp.ones(4))
    with pytest.raises(ValueError, match="num_samples"):
        nuts(jax.random.key(0), scenario, xy, jnp.ones(3), num_samples=0)
    with pytest.raises(TypeError, match="scenario"):
        nuts(jax.random.key(0), None, xy, jnp.ones(3))
    with pytest.raises(ValueError, match="init"):
        nuts(jax.random.key(0), scenario, xy, jnp.ones(3), init="median")
    with pytest.raises(TypeError, match="init"):
        nuts(jax.random.key(0), scenario, xy, jnp.ones(3), init=jnp.zeros(3))

"""Consensus Monte Carlo: per-agent NUTS on tempered priors, combined by the Gaussian rule."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density, potential_energy

from infomarl.inference import diagnostics
from infomarl.inference.belief import ParticleBelief
from infomarl.inference.decentralized import (
    combine_subposteriors,
    consensus_monte_carlo,
    subposterior_model,
)
from infomarl.inference.mcmc import nuts
from infomarl.inference.particle_filter import from_unconstrained
from infomarl.plumes import GaussianSensor, Scenario, SourceParams, SourcePrior
from infomarl.plumes.base import AbstractPlume
from tests.inference._models import LinearPositionPlume

PRIOR = SourcePrior(((0.0, 10.0), (0.0, 10.0)), log_rate_mean=0.0, log_rate_std=2.0)
A, T = 4, 8


class RangePlume(AbstractPlume):
    """Mean signal = distance (m) from the sensor to the source: a range-only measurement.

    An agent that measures at one spot learns its range to the source but not the bearing, so
    its subposterior is a ring around it: the textbook non-Gaussian subposterior.
    """

    def mean(self, params, xy):
        xy = jnp.asarray(xy)
        return jnp.sqrt((xy[..., 0] - params.x) ** 2 + (xy[..., 1] - params.y) ** 2 + 1e-6)


# -- the Gaussian case -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def gaussian_case():
    """Linear-Gaussian design, 4 agents with 8 slots; agent 1 has 3 NaN-padded slots."""
    scenario = Scenario(LinearPositionPlume(), GaussianSensor(sigma=0.5), PRIOR)
    xy = jax.random.uniform(jax.random.key(2), (A, T, 2), minval=0.5, maxval=2.0)
    y = scenario.simulate(jax.random.key(3), SourceParams(4.0, 6.0, 1.0), xy)
    mask = jnp.ones((A, T), bool).at[1, 5:].set(False)
    xy = jnp.where(mask[..., None], xy, jnp.nan)
    y = jnp.where(mask, y, jnp.nan)
    ref, idata = nuts(jax.random.key(4), scenario, np.asarray(xy)[np.asarray(mask)],
                      np.asarray(y)[np.asarray(mask)], num_samples=2000, num_warmup=500,
                      num_chains=1, init="prior")  # a unimodal Gaussian posterior
    ref_ess = min(diagnostics.ess(idata).values())
    # Dense mass matrix: each agent's (x, y) posterior is strongly correlated (positive design).
    result = consensus_monte_carlo(jax.random.key(5), scenario, xy, y, mask, num_samples=2000,
                                   num_warmup=500, dense_mass=True)
    return scenario, xy, y, mask, ref, ref_ess, result


def _closed_form(xy, y, mask, sigma=0.5):
    """Exact Gaussian posterior of (x, y): flat prior, the box is > 25 posterior sd away."""
    design = np.asarray(xy)[np.asarray(mask)]
    obs = np.asarray(y)[np.asarray(mask)]
    precision = design.T @ design / sigma**2
    cov = np.linalg.inv(precision)
    return cov @ design.T @ obs / sigma**2, np.sqrt(np.diag(cov))


@pytest.mark.slow
def test_reference_nuts_is_the_closed_form(gaussian_case):
    _, xy, y, mask, ref, ref_ess, _ = gaussian_case
    mean, sd = _closed_form(xy, y, mask)
    assert ref_ess > 500
    # 2000 NUTS draws with ESS > 500: s.e. of the mean < sd/22.4, of the sd < 3.2%; 4 s.e.
    np.testing.assert_array_less(np.abs(np.asarray(ref.mean()[:2]) - mean) / sd, 4 / np.sqrt(500))
    np.testing.assert_array_less(np.abs(np.asarray(ref.std()[:2]) / sd - 1), 4 / np.sqrt(1000))


@pytest.mark.parametrize("method", ["consensus", "parametric"])
def test_consensus_matches_full_data_nuts(gaussian_case, method):
    scenario, _, _, _, ref, ref_ess, result = gaussian_case
    assert result.method == "consensus" and result.space == "constrained"
    if method == "parametric":  # same NUTS draws, other combination rule
        belief = combine_subposteriors(jax.random.key(6), result.subposteriors, scenario.prior,
                                       method="parametric")
    else:
        belief = result.belief
    assert belief.num_particles == 2000
    assert result.subposteriors.particles.x.shape == (A, 2000)
    # The Monte Carlo tolerances below assume mixed chains with a few hundred effective draws.
    assert np.all(result.divergences == 0) and np.all(result.rhat < 1.05)
    assert np.all(result.ess > 300) and ref_ess > 500
    ref_mean, ref_sd = np.asarray(ref.mean()), np.asarray(ref.std())
    err = np.abs(np.asarray(belief.mean()) - ref_mean) / ref_sd
    ratio = np.asarray(belief.std()) / ref_sd
    exact_mean, exact_sd = _closed_form(*gaussian_case[1:4])
    vs_exact = (np.asarray(belief.mean()[:2]) - exact_mean) / exact_sd
    print(f"{method}: |mean error| / sd = {np.round(err, 3)}, sd ratio = {np.round(ratio, 3)}; "
          f"(mean - exact) / sd: cmc {np.round(vs_exact, 3)}, "
          f"NUTS {np.round((ref_mean[:2] - exact_mean) / exact_sd, 3)}")
    # Issue 5 acceptance: within 0.2 posterior sd. The consensus mean sum_a W_a mean_a has s.e.
    # <= sd / sqrt(min_a ESS_a), so the difference has s.e. <= sd * sqrt(1/500 + 1/300) =
    # 0.073 sd and 0.2 sd is 2.7 s.e. The rule itself is exact here: the subposteriors are
    # Gaussian in theta (linear-Gaussian likelihood, flat prior, walls > 4 subposterior sd away).
    # (Combining in logit space instead biased y by 0.09-0.17 sd over 3 keys: not the default.)
    np.testing.assert_array_less(err, 0.2)
    # sd: s.e. of a sd ratio ~ sqrt(1/(2 ESS_ref) + 1/(2 ESS_cmc)) <= 0.052; 25% ~ 4.8 s.e.
    # It catches an untempered prior: log_rate (no data) would come out with ratio 1/sqrt(A).
    np.testing.assert_array_less(np.abs(ratio - 1), 0.25)
    assert result.outside_box == 0.0  # the walls are far: no combined draw leaves the box


# -- tempering: the product identity, exactly, in each space ---------------------------------------
def _split(xy, y):
    return [(xy[a], y[a], jnp.ones(y.shape[1], bool)) for a in range(xy.shape[0])]


@pytest.mark.slow
def test_tempered_subposteriors_multiply_to_the_posterior():
    scenario = Scenario(LinearPositionPlume(), GaussianSensor(sigma=0.5), PRIOR)
    xy = jax.random.uniform(jax.random.key(7), (3, 5, 2), minval=0.5, maxval=2.0)
    y = scenario.simulate(jax.random.key(8), SourceParams(4.0, 6.0, 1.0), xy)
    full = (xy.reshape(-1, 2), y.reshape(-1), jnp.ones(15, bool))
    team = _split(xy, y)
    z1 = {"x": jnp.array(0.3), "y": jnp.array(-1.0), "log_rate": jnp.array(0.5)}
    z2 = {"x": jnp.array(2.0), "y": jnp.array(-2.5), "log_rate": jnp.array(-1.5)}
    u_sub = jax.jit(lambda a, z: potential_energy(
        subposterior_model(scenario, 3, "unconstrained"), a, {}, z))
    u_full = jax.jit(lambda a, z: potential_energy(subposterior_model(scenario, 1), a, {}, z))
    # unconstrained: sum_a U_a(z) = U(z) + const (potential energies in z, Jacobian included)
    gap = [float(sum(u_sub(a, z) for a in team) - u_full(full, z)) for z in (z1, z2)]
    assert abs(gap[0] - gap[1]) < 1e-3  # float32 round-off on potentials of size ~1e2
    # constrained: sum_a log p_a(theta) = log p(theta | all) + const (densities in theta)
    th1 = {"x": jnp.array(3.0), "y": jnp.array(6.5), "log_rate": jnp.array(0.5)}
    th2 = {"x": jnp.array(4.5), "y": jnp.array(5.0), "log_rate": jnp.array(-1.5)}
    l_sub = jax.jit(lambda a, t: log_density(
        subposterior_model(scenario, 3, "constrained"), a, {}, t)[0])
    l_full = jax.jit(lambda a, t: log_density(
        subposterior_model(scenario, 1, "constrained"), a, {}, t)[0])
    gap = [float(sum(l_sub(a, t) for a in team) - l_full(full, t)) for t in (th1, th2)]
    assert abs(gap[0] - gap[1]) < 1e-3
    # The two temperings are not interchangeable: combining the theta-tempered subposteriors in
    # z is off by -(A - 1) log|d theta / d z|, which varies with z (here by 3.75 nats).
    u_sub_c = jax.jit(lambda a, z: potential_energy(
        subposterior_model(scenario, 3, "constrained"), a, {}, z))
    gap = [float(sum(u_sub_c(a, z) for a in team) - u_full(full, z)) for z in (z1, z2)]
    log_jac = [float(from_unconstrained(jnp.stack([z["x"], z["y"], z["log_rate"]]), PRIOR)[1])
               for z in (z1, z2)]
    np.testing.assert_allclose(gap[0] - gap[1], -2 * (log_jac[0] - log_jac[1]), atol=1e-3)
    assert abs(gap[0] - gap[1]) > 3


@pytest.mark.slow
def test_masked_slots_do_not_count():
    scenario = Scenario(LinearPositionPlume(), GaussianSensor(sigma=0.5), PRIOR)
    xy = jax.random.uniform(jax.random.key(9), (6, 2), minval=0.5, maxval=2.0)
    y = scenario.simulate(jax.random.key(10), SourceParams(4.0, 6.0, 1.0), xy)
    padded_xy = jnp.concatenate([xy, jnp.full((3, 2), jnp.nan)])
    padded_y = jnp.concatenate([y, jnp.array([jnp.nan, jnp.inf, 1e6])])
    mask = jnp.arange(9) < 6
    z = {"x": jnp.array(0.3), "y": jnp.array(-1.0), "log_rate": jnp.array(0.5)}
    model = subposterior_model(scenario, 2)
    u_and_g = jax.jit(jax.value_and_grad(lambda p, a: potential_energy(model, a, {}, p)))
    u_pad, g_pad = u_and_g(z, (padded_xy, padded_y, mask))
    u, g = u_and_g(z, (xy, y, mask[:6]))
    np.testing.assert_allclose(float(u_pad), float(u), rtol=1e-6)
    for n in z:
        assert np.isfinite(float(g_pad[n]))
        np.testing.assert_allclose(float(g_pad[n]), float(g[n]), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("diagonal", [False, True])
def test_combination_rules_on_exact_gaussian_draws(diagonal):
    """Known Gaussian subposteriors in theta: the product's moments are exact (for
    ``diagonal=True`` with uncorrelated subposteriors, where the diagonal rule is exact)."""
    rng = np.random.default_rng(0)
    means = np.array([[4.0, 5.0, 0.0], [4.5, 6.0, 1.0], [3.5, 5.5, -0.5]])
    covs = []
    for _ in range(3):
        m = rng.normal(size=(3, 3)) * 0.2
        c = m @ m.T + 0.05 * np.eye(3)
        covs.append(np.diag(np.diag(c)) if diagonal else c)
    n = 4000
    draws = np.stack([rng.multivariate_normal(mu, c, n) for mu, c in zip(means, covs, strict=True)])
    subs = ParticleBelief(SourceParams.unstack(jnp.asarray(draws, jnp.float32)),
                          jnp.full((3, n), -np.log(n)))
    prec = sum(np.linalg.inv(c) for c in covs)
    cov = np.linalg.inv(prec)
    mean = cov @ sum(np.linalg.inv(c) @ mu for mu, c in zip(means, covs, strict=True))
    sd = np.sqrt(np.diag(cov))
    for method in ("consensus", "parametric"):
        belief = combine_subposteriors(jax.random.key(11), subs, PRIOR, method=method,
                                       diagonal=diagonal, num_draws=3000)
        assert belief.num_particles == 3000
        # mean: draw noise sd/sqrt(3000) plus the fitted weights' and sub-means' error
        # (~ sd/sqrt(4000)): s.e. ~0.024 sd, 0.1 sd is 4 s.e.; sd: s.e. sqrt(1/6000 + 1/8000)
        # = 0.017, 0.08 is > 4 s.e.
        np.testing.assert_array_less(np.abs(np.asarray(belief.mean()) - mean) / sd, 0.1)
        np.testing.assert_array_less(np.abs(np.asarray(belief.std()) / sd - 1), 0.08)


# -- the documented failure: ring-shaped (range-only) subposteriors ------------------------------
@pytest.mark.slow
def test_consensus_fails_on_ring_subposteriors():
    """Three agents, each measuring the range to the source from one spot: the rings intersect
    at the source, but the Gaussian rule averages the ring centres (the agents' positions)."""
    scenario = Scenario(RangePlume(), GaussianSensor(sigma=0.3), PRIOR)
    spots = jnp.array([[2.0, 2.0], [8.0, 3.0], [3.0, 8.0]])
    xy = jnp.repeat(spots[:, None, :], 4, axis=1)  # [3, 4, 2]
    source = SourceParams(6.0, 6.0, 0.0)
    y = scenario.simulate(jax.random.key(12), source, xy)
    # Logit space here (the rings touch the walls), which also exercises that path end to end.
    result = consensus_monte_carlo(jax.random.key(13), scenario, xy, y, num_samples=300,
                                   num_warmup=300, space="unconstrained")
    assert result.outside_box == 0.0
    lo, hi = np.asarray(PRIOR.lo), np.asarray(PRIOR.hi)
    pos = np.asarray(result.belief.array()[:, :2])
    assert np.all((pos > lo) & (pos < hi))
    # The full posterior of (x, y) on a 0.033 m grid (log_rate does not enter the likelihood).
    g = jnp.linspace(0.01, 9.99, 300)
    gx, gy = jnp.meshgrid(g, g, indexing="ij")
    ll = jax.jit(jax.vmap(lambda px, py: scenario.log_likelihood(
        SourceParams(px, py, 0.0), xy.reshape(-1, 2), y.reshape(-1))))(gx.ravel(), gy.ravel())
    w = np.asarray(jax.nn.softmax(ll))
    pts = np.stack([np.asarray(gx).ravel(), np.asarray(gy).ravel()], -1)
    mean = w @ pts
    sd = np.sqrt(w @ (pts - mean) ** 2)
    assert np.all(np.abs(mean - 6.0) < 0.2)  # the full posterior does find the source
    err = np.abs(np.asarray(result.belief.mean()[:2]) - mean) / sd
    # Mass of the full posterior within 0.5 m of the consensus mean.
    near = np.sum(w[np.linalg.norm(pts - np.asarray(result.belief.mean()[:2]), axis=1) < 0.5])
    print(f"ring: |mean error| / sd = {np.round(err, 1)}, full-posterior mass near it = {near:.2g}")
    # Measured: 15.7 and 12.7 posterior sd off, and no full-posterior mass within 0.5 m. The
    # bounds leave a wide margin for other keys (the ring means move with the ring mixing):
    # 1 sd would already be a failure; 5 sd and 1e-3 are far outside Monte Carlo noise.
    assert np.max(err) > 5
    assert near < 1e-3


# -- bad input ------------------------------------------------------------------------------------
def test_bad_input():
    scenario = Scenario(LinearPositionPlume(), GaussianSensor(sigma=0.5), PRIOR)
    key = jax.random.key(0)
    xy, y = jnp.ones((2, 3, 2)), jnp.ones((2, 3))
    run = lambda *a, **k: consensus_monte_carlo(key, *a, **k)
    with pytest.raises(TypeError, match="scenario"):
        run(None, xy, y)
    with pytest.raises(ValueError, match="xy"):
        run(scenario, jnp.ones((3, 2)), jnp.ones(3))  # no agent axis
    with pytest.raises(ValueError, match="xy"):
        run(scenario, jnp.ones((0, 3, 2)), jnp.ones((0, 3)))  # A = 0
    with pytest.raises(ValueError, match="xy"):
        run(scenario, jnp.ones((2, 3, 3)), y)
    with pytest.raises(ValueError, match="y"):
        run(scenario, xy, jnp.ones((2, 4)))
    with pytest.raises(ValueError, match="y"):
        run(scenario, xy, y.at[1, 2].set(jnp.nan))
    with pytest.raises(ValueError, match="xy"):
        run(scenario, xy.at[0, 0, 1].set(jnp.inf), y)
    with pytest.raises(TypeError, match="y"):
        run(scenario, xy, "abc")
    with pytest.raises(ValueError, match="mask"):
        run(scenario, xy, y, jnp.ones((2, 2), bool))
    with pytest.raises(TypeError, match="mask"):
        run(scenario, xy, y, jnp.ones((2, 3)))
    with pytest.raises(ValueError, match="method"):
        run(scenario, xy, y, method="average")
    with pytest.raises(ValueError, match="space"):
        run(scenario, xy, y, space="logit")
    with pytest.raises(TypeError, match="diagonal"):
        run(scenario, xy, y, diagonal="yes")
    for name, bad in (("num_samples", 0), ("num_warmup", -1), ("num_chains", 0),
                      ("num_draws", 0)):
        with pytest.raises(ValueError, match=name):
            run(scenario, xy, y, **{name: bad})
    with pytest.raises(TypeError, match="num_samples"):
        run(scenario, xy, y, num_samples=10.5)
    with pytest.raises(ValueError, match="num_samples"):
        run(scenario, xy, y, num_samples=3)
    with pytest.raises(ValueError, match="target_accept_prob"):
        run(scenario, xy, y, target_accept_prob=1.5)
    subs = ParticleBelief(SourceParams.unstack(jnp.ones((2, 3, 3))), jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match="subposteriors"):
        combine_subposteriors(key, subs, PRIOR)  # 3 < 4 draws per agent
    flat = ParticleBelief(SourceParams.unstack(jnp.ones((8, 3))), jnp.zeros(8))
    with pytest.raises(ValueError, match="subposteriors"):
        combine_subposteriors(key, flat, PRIOR)  # no agent axis
    with pytest.raises(TypeError, match="subposteriors"):
        combine_subposteriors(key, jnp.ones((2, 8, 3)), PRIOR)
    with pytest.raises(TypeError, match="prior"):
        combine_subposteriors(key, subs, scenario)
    with pytest.raises(ValueError, match="num_agents"):
        subposterior_model(scenario, 0)
    with pytest.raises(TypeError, match="scenario"):
        subposterior_model(PRIOR, 2)
    with pytest.raises(ValueError, match="space"):
        subposterior_model(scenario, 2, "box")

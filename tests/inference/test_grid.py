"""GridBelief and HitModel: against brute-force Bayes, exact EIG sums, particles, OTTO's facts."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special, stats

from infomarl.inference import information
from infomarl.inference.grid import GridBelief
from infomarl.plumes import (
    IsotropicPlume,
    PoissonSensor,
    Scenario,
    SourceParams,
    SourcePrior,
    ThresholdSensor,
)
from infomarl.plumes.otto import HitModel, otto_mean_hits

RTOL = 2e-4 if jnp.result_type(float) == jnp.float32 else 1e-9


def _lumped(mu, num_hits):
    """Reference hit pmf with scipy: ``[H, *mu]``, the last value ``>= H - 1``."""
    p = [stats.poisson.pmf(h, mu) for h in range(num_hits - 1)]
    return np.stack(p + [stats.poisson.sf(num_hits - 2, mu)])


def _brute_hit_belief(n, dims, lam, r_dt, num_hits, measurements):
    """Bayes by enumeration in float64: uniform minus the centre, then each (cell, hit)."""
    cells = np.stack(np.meshgrid(*([np.arange(n)] * dims), indexing="ij"), -1)
    p = np.ones((n,) * dims)
    p[(n // 2,) * dims] = 0.0
    for cell, hit in measurements:
        r = np.linalg.norm(cells - np.asarray(cell), axis=-1)
        lik = _lumped(otto_mean_hits(dims, lam, r_dt, r), num_hits)[hit]
        lik[tuple(cell)] = 0.0
        p = p * lik
    return p / p.sum()


def _brute_hit_mi(p, n, dims, lam, r_dt, num_hits, cells):
    """I(source; outcomes of agents in ``cells``), outcomes {hit} + {found}, by enumeration."""
    grid = np.stack(np.meshgrid(*([np.arange(n)] * dims), indexing="ij"), -1).reshape(-1, dims)
    pf = p.reshape(-1)
    liks = []
    for c in cells:
        r = np.linalg.norm(grid - np.asarray(c), axis=-1)
        lik = _lumped(otto_mean_hits(dims, lam, r_dt, r), num_hits)  # [H, M]
        here = np.all(grid == np.asarray(c), -1)
        lik[:, here] = 0.0
        liks.append(np.concatenate([lik, here[None].astype(float)]))  # [H+1, M]
    mi = 0.0
    for combo in np.ndindex(*([num_hits + 1] * len(cells))):
        like = np.prod([lk[o] for lk, o in zip(liks, combo, strict=True)], axis=0)  # [M]
        joint = pf * like
        po = joint.sum()
        ok = joint > 0
        mi += np.sum(joint[ok] * np.log(like[ok] / po))
    return mi


# -- OTTO's model ---------------------------------------------------------------------------------
@pytest.mark.parametrize("dims", [1, 2, 3])
def test_mean_hits_match_the_formulas(dims):
    lam, r_dt = 2.5, 1.5
    r = np.array([0.0, 1.0, 2.0, 5.0, 10.0])
    got = otto_mean_hits(dims, lam, r_dt, r)
    rr = np.where(r == 0, 1.0, r)
    if dims == 1:
        want = r_dt * math.exp(-1) / (1 - 1 / (2 * lam)) * np.exp(1 - rr / lam)
    elif dims == 2:
        want = r_dt * special.k0(1.0) / math.log(2 * lam) * special.k0(rr / lam) / special.k0(1.0)
    else:
        want = r_dt * math.exp(-1) / (2 * lam) * (lam / rr) * np.exp(1 - rr / lam)
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_otto_reference_case_grid_and_hits():
    # The reference: 2-D, lambda_over_dx = 1, R_dt = 2 -> grid 19, H = 4.
    m = HitModel.otto(2, lambda_over_dx=1.0, r_dt=2.0)
    assert (m.grid_size, m.num_hits) == (19, 4)
    mu1 = otto_mean_hits(2, 1.0, 2.0, 1.0)
    assert m.num_hits == math.ceil(mu1 + math.sqrt(mu1)) + 1


def test_otto_grid_size_and_initial_hits_by_scipy():
    dims, lam, r_dt = 2, 2.0, 3.0
    m = HitModel.otto(dims, lam, r_dt)
    r = np.arange(1, int(1000 * lam), dtype=float)
    shell = math.pi * ((r + 0.5) ** 2 - (r - 0.5) ** 2)
    ph = _lumped(otto_mean_hits(dims, lam, r_dt, r), m.num_hits) * shell  # [H, R]
    init = np.concatenate([[0.0], ph[1:].sum(-1)])
    np.testing.assert_allclose(np.asarray(m.initial_hit_probs), init / init.sum(), rtol=1e-5)
    # N: smallest odd size whose inscribed ball misses the source with prob < 1e-3 after any h0.
    radius = max(int(np.argmax(1 - np.cumsum(row) / row.sum() < 1e-3)) + 1 for row in ph[1:])
    assert m.grid_size == 2 * radius + 1


@pytest.mark.parametrize("kwargs, match", [
    (dict(dims=2, lambda_over_dx=0.5, r_dt=2.0), "lambda_over_dx"),
    (dict(dims=2, lambda_over_dx=1.0, r_dt=0.0), "r_dt"),
    (dict(dims=2, lambda_over_dx=1.0, r_dt=-1.0), "r_dt"),
    (dict(dims=4, lambda_over_dx=1.0, r_dt=2.0), "dims"),
    (dict(dims=0, lambda_over_dx=1.0, r_dt=2.0), "dims"),
    (dict(dims=2, lambda_over_dx=1.0, r_dt=2.0, grid_size=1), "grid_size"),
    (dict(dims=2, lambda_over_dx=1.0, r_dt=2.0, grid_size=10), "grid_size"),
    (dict(dims=2, lambda_over_dx=1.0, r_dt=2.0, num_hits=1), "num_hits"),
    (dict(dims=2, lambda_over_dx=1.0, r_dt=2.0, num_hits=40), "num_hits"),
])
def test_otto_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        HitModel.otto(**kwargs)


# -- Bayes ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("dims", [1, 2, 3])
def test_update_equals_brute_force_bayes(dims):
    n, lam, r_dt = 7, 1.0, 2.0
    m = HitModel.otto(dims, lam, r_dt, grid_size=n)
    meas = [((3,) * dims, 2), ((2,) + (3,) * (dims - 1), 0), ((2,) + (4,) * (dims - 1), 1)]
    meas = [(c, min(h, m.num_hits - 1)) for c, h in meas]  # H = 2 in 3-D
    b = GridBelief.uniform((n,) * dims, exclude=(3,) * dims)
    for cell, hit in meas:
        b = b.update(m, jnp.array(cell), hit)
    want = _brute_hit_belief(n, dims, lam, r_dt, m.num_hits, meas)
    np.testing.assert_allclose(np.asarray(b.probs()), want, rtol=RTOL, atol=1e-7)
    # K measurements at once == one after the other; masked entries are ignored.
    b2 = GridBelief.uniform((n,) * dims, exclude=(3,) * dims).update(
        m, jnp.array([c for c, _ in meas] + [(0,) * dims]),
        jnp.array([h for _, h in meas] + [3]), mask=jnp.array([True, True, True, False]))
    np.testing.assert_allclose(np.asarray(b2.probs()), want, rtol=RTOL, atol=1e-7)
    # The initial belief of the model is the centre's update of the uniform.
    init = HitModel.otto(dims, lam, r_dt, grid_size=n).initial_log_belief()[2]
    np.testing.assert_allclose(np.exp(np.asarray(init)),
                               _brute_hit_belief(n, dims, lam, r_dt, m.num_hits, meas[:1]),
                               rtol=RTOL, atol=1e-7)


def _scenario(sensor=None):
    plume = IsotropicPlume(diffusivity=1.0, lifetime=400.0, wind_speed=0.5,
                           wind_direction=0.3, detector_radius=0.5)
    return Scenario(plume, sensor or PoissonSensor(dt=2.0),
                    SourcePrior(((0.0, 20.0), (0.0, 10.0)), log_rate_mean=0.5, log_rate_std=0.5))


def test_scenario_update_equals_brute_force_bayes():
    sc = _scenario()
    rates = np.array([0.0, 0.5, 1.2])
    b = GridBelief.from_prior(sc, (8, 5), log_rates=rates)
    xy = np.array([[3.0, 4.0], [12.0, 6.0]])
    y = np.array([2.0, 0.0])
    post = b.update(sc, xy, y)
    atoms = np.asarray(b.atoms(), np.float64)  # [M, 3]
    prior = stats.norm.pdf(atoms[:, 2], 0.5, 0.5)
    like = np.ones(len(atoms))
    for k in range(2):
        rate = np.array([float(sc.sensor.rate(sc.plume.mean(SourceParams(*a), xy[k])))
                         for a in atoms])
        like *= stats.poisson.pmf(y[k], rate)
    want = prior * like / np.sum(prior * like)
    np.testing.assert_allclose(np.asarray(post.probs()).reshape(-1), want, rtol=1e-3, atol=1e-8)
    assert post.mean().shape == (3,) and post.cov().shape == (3, 3)


# -- summaries ------------------------------------------------------------------------------------
def test_summaries_and_sampling(key):
    m = HitModel.otto(2, 1.0, 2.0)
    b = GridBelief(m.initial_log_belief()[1], (0.0, 0.0), (1.0, 1.0))
    p = np.asarray(b.probs(), np.float64)
    pos = np.stack(np.meshgrid(np.arange(19), np.arange(19), indexing="ij"), -1)
    mean = np.einsum("ij,ijd->d", p, pos)
    np.testing.assert_allclose(np.asarray(b.mean()), mean, rtol=1e-5)
    cov = np.einsum("ij,ijd,ije->de", p, pos - mean, pos - mean)
    np.testing.assert_allclose(np.asarray(b.cov()), cov, rtol=1e-4, atol=1e-5)
    ok = p > 0
    np.testing.assert_allclose(float(b.entropy()), -np.sum(p[ok] * np.log(p[ok])), rtol=1e-5)
    u = GridBelief.uniform((4, 5, 3))
    np.testing.assert_allclose(float(u.entropy()), math.log(60), rtol=1e-6)
    # Samples: each cell's frequency within 5 binomial standard errors (n = 20000).
    n = 20000
    cells = np.asarray(b.sample_cells(key, n))
    assert cells.shape == (n, 2) and not np.any(np.all(cells == 9, -1))  # centre excluded
    freq = np.zeros((19, 19))
    np.add.at(freq, (cells[:, 0], cells[:, 1]), 1.0 / n)
    se = np.sqrt(p * (1 - p) / n)
    assert np.all(np.abs(freq - p) <= 5 * se + 1e-4)
    assert b.sample(key, 3).shape == (3, 2)


# -- expected information gain --------------------------------------------------------------------
def test_hit_eig_equals_the_exact_sum():
    n, lam, r_dt = 9, 1.0, 2.0
    m = HitModel.otto(2, lam, r_dt, grid_size=n)
    meas = [((4, 4), 1), ((4, 5), 0)]
    b = GridBelief.uniform((n, n), exclude=(4, 4))
    for c, h in meas:
        b = b.update(m, jnp.array(c), h)
    p = _brute_hit_belief(n, 2, lam, r_dt, m.num_hits, meas)
    cand = np.array([[3, 5], [5, 5], [4, 6], [0, 0]])
    res = b.expected_information_gain(None, m, jnp.asarray(cand))
    want = [_brute_hit_mi(p, n, 2, lam, r_dt, m.num_hits, [c]) for c in cand]
    np.testing.assert_allclose(np.asarray(res.eig), want, rtol=1e-3, atol=1e-6)
    assert np.all(np.asarray(res.stderr) == 0)
    # Joint sets of two agents (B = 2 sets), including two agents in one cell.
    sets = np.array([[[3, 5], [5, 5]], [[4, 6], [4, 6]]])
    joint = b.expected_information_gain(None, m, jnp.asarray(sets), joint=True)
    want = [_brute_hit_mi(p, n, 2, lam, r_dt, m.num_hits, s) for s in sets]
    np.testing.assert_allclose(np.asarray(joint.eig), want, rtol=1e-3, atol=1e-6)
    # H(belief) - EIG is infotaxis' expected entropy after the move (found counted).
    one = b.expected_information_gain(None, m, jnp.asarray(cand[:1]), joint=True)
    np.testing.assert_allclose(float(one.eig), float(res.eig[0]), rtol=1e-5)


@pytest.mark.parametrize("sensor", [
    pytest.param(PoissonSensor(dt=2.0), marks=pytest.mark.slow),
    pytest.param(ThresholdSensor(threshold=0.05), marks=pytest.mark.slow)],
    ids=["poisson", "threshold"])
def test_scenario_eig_equals_particle_exact_and_mc(sensor):
    sc = _scenario(sensor)
    b = GridBelief.from_prior(sc, (10, 6), log_rates=[0.0, 1.0])
    b = b.update(sc, jnp.array([10.0, 5.0]),
                 1.0 if isinstance(sensor, PoissonSensor) else 1.0)
    cand = jnp.array([[2.0, 2.0], [9.0, 5.0], [15.0, 8.0]])
    grid = b.expected_information_gain(None, sc, cand)
    parts = b.to_particles()
    exact = information.expected_information_gain(jax.random.key(0), parts, sc, cand,
                                                  method="exact")
    np.testing.assert_allclose(np.asarray(grid.eig), np.asarray(exact.eig), rtol=1e-3,
                               atol=1e-6)
    # Monte Carlo on the same dense particle set (every atom a particle): unbiased for the
    # same mutual information, so within 4 of its standard errors (a 6e-5 false-alarm rate
    # per candidate), plus the Poisson tail left out of the exact sum (< 1e-5 here).
    mc = information.expected_information_gain(jax.random.key(1), parts, sc, cand, 4096,
                                               method="mc")
    err = np.abs(np.asarray(mc.eig) - np.asarray(grid.eig))
    assert np.all(err <= 4 * np.asarray(mc.stderr) + 1e-5), (err, mc.stderr)
    # Joint sets, exact on both sides.
    jg = b.expected_information_gain(None, sc, cand[:2], joint=True)
    jp = information.expected_information_gain(jax.random.key(0), parts, sc, cand[:2],
                                               joint=True, method="exact")
    np.testing.assert_allclose(float(jg.eig), float(jp.eig), rtol=1e-3, atol=1e-6)


def test_jit_matches_eager():
    m = HitModel.otto(2, 1.0, 2.0)
    b = GridBelief(m.initial_log_belief()[2], (0.0, 0.0), (1.0, 1.0))
    cand = jnp.array([[8, 9], [10, 9]])

    @jax.jit
    def f(b, cell, hit):
        b2 = b.update(m, cell, hit)
        return b2, b2.expected_information_gain(None, m, cand).eig

    b_jit, eig_jit = f(b, jnp.array([9, 10]), 1)
    b_eager = b.update(m, jnp.array([9, 10]), 1)
    np.testing.assert_allclose(np.asarray(b_jit.log_probs), np.asarray(b_eager.log_probs),
                               rtol=1e-5)
    np.testing.assert_allclose(np.asarray(eig_jit),
                               np.asarray(b_eager.expected_information_gain(None, m, cand).eig),
                               rtol=1e-5)


def test_bad_input():
    m = HitModel.otto(2, 1.0, 2.0)
    b = GridBelief(m.initial_log_belief()[1], (0.0, 0.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="where"):
        b.update(m, jnp.array([19, 0]), 1)
    with pytest.raises(ValueError, match="`y`"):
        b.update(m, jnp.array([3, 3]), 7)
    with pytest.raises(ValueError, match="where"):
        b.update(m, jnp.array([3, 3, 3]), 1)
    with pytest.raises(TypeError, match="model"):
        b.update("plume", jnp.array([3, 3]), 1)
    with pytest.raises(ValueError, match="HitModel"):
        GridBelief.uniform((5, 5)).update(m, jnp.array([1, 1]), 0)
    with pytest.raises(TypeError, match="integer"):
        b.expected_information_gain(None, m, jnp.array([[1.0, 2.0]]))
    with pytest.raises(ValueError, match="candidates"):
        b.expected_information_gain(None, m, jnp.array([1, 2]))
    with pytest.raises(ValueError, match="inside the grid"):
        b.expected_information_gain(None, m, jnp.array([[1, 40]]))
    with pytest.raises(ValueError, match="log_probs"):
        GridBelief(jnp.full((3, 3), -jnp.inf), (0.0, 0.0), (1.0, 1.0))
    with pytest.raises(ValueError, match="shape"):
        GridBelief.uniform((2, 2, 2, 2))
    with pytest.raises(ValueError, match="exclude"):
        GridBelief.uniform((3, 3), exclude=(3, 0))
    with pytest.raises(ValueError, match="to_particles"):
        b.to_particles()
    with pytest.raises(TypeError, match="Scenario"):
        GridBelief.from_prior(m, (4, 4))


def test_hit_model_from_the_library_scenario():
    sc = _scenario()  # IsotropicPlume with wind towards 0.3 rad, PoissonSensor(dt=2)
    m = HitModel.from_scenario(sc, grid_size=15, spacing=1.0)
    p = np.asarray(m.prob_table)  # [H, 31, 31], offset o = source - agent at o + N
    total = p.sum(0)
    off = np.ones_like(total, bool)
    off[15, 15] = False
    np.testing.assert_allclose(total[off], 1.0, rtol=1e-5)  # a pmf at every other offset
    assert np.all(p[:, 15, 15] == 0)  # the agent's own cell: found, no hit
    mean = np.tensordot(np.arange(m.num_hits), p, 1)
    # Downwind of the source (agent at +x from it: offset -x) gets more hits than upwind.
    assert mean[15 - 3, 15] > mean[15 + 3, 15]
    assert abs(float(np.asarray(m.initial_hit_probs).sum()) - 1) < 1e-5
    with pytest.raises(TypeError, match="PoissonSensor"):
        HitModel.from_scenario(_scenario(ThresholdSensor(threshold=0.1)), 15, 1.0)
    with pytest.raises(ValueError, match="grid_size"):
        HitModel.from_scenario(sc, 14, 1.0)


def test_public_eig_dispatches_to_the_grid_belief():
    m = HitModel.otto(2, 1.0, 2.0)
    b = GridBelief(m.initial_log_belief()[1], (0.0, 0.0), (1.0, 1.0))
    cand = jnp.array([[8, 9], [9, 10]])
    via = information.expected_information_gain(jax.random.key(0), b, m, cand)
    np.testing.assert_allclose(np.asarray(via.eig),
                               np.asarray(b.expected_information_gain(None, m, cand).eig))


def test_continuous_sensors_go_to_monte_carlo_on_the_atoms():
    from infomarl.plumes import GaussianSensor

    sc = _scenario(GaussianSensor(sigma=0.05))
    b = GridBelief.from_prior(sc, (6, 4))
    cand = jnp.array([[2.0, 2.0], [9.0, 5.0]])
    # The grid has no exact sum for a density: it says so, and where to go instead ...
    assert b.exact_information_gain(sc, cand) is None
    with pytest.raises(ValueError, match="information.expected_information_gain"):
        b.expected_information_gain(None, sc, cand)
    # ... which runs the particle Monte Carlo on the grid's atoms, the same numbers.
    key = jax.random.key(3)
    via = information.expected_information_gain(key, b, sc, cand, 64)
    direct = information.expected_information_gain(key, b.to_particles(), sc, cand, 64)
    np.testing.assert_array_equal(np.asarray(via.eig), np.asarray(direct.eig))


def test_hit_model_moved_to_plumes_with_a_warning():
    import infomarl.inference
    import infomarl.inference.grid as grid
    from infomarl import plumes

    for module, name in ((grid, "HitModel"), (grid, "otto_mean_hits"),
                         (infomarl.inference, "HitModel")):
        with pytest.warns(DeprecationWarning, match=f"infomarl.plumes.{name}"):
            assert getattr(module, name) is getattr(plumes, name)
    with pytest.raises(AttributeError):
        grid.NoSuchName  # noqa: B018

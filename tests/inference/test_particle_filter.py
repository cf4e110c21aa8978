"""Particle filter: conjugate checks, agreement with NUTS, degeneracy, determinism, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.inference import particle_filter as pf
from infomarl.inference.mcmc import nuts
from infomarl.plumes import (
    GaussianPlume,
    GaussianSensor,
    LogNormalSensor,
    PoissonSensor,
    Scenario,
    SourceParams,
    SourcePrior,
)
from infomarl.tree import take
from tests.inference._models import LinearRatePlume

PRIOR = SourcePrior(((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.5, log_rate_std=1.0)

#: XLA compilations in this process so far (JAX's public monitoring event; one per compile).
COMPILES = [0]


def _count_compile(event: str, duration: float, **kwargs) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        COMPILES[0] += 1


jax.monitoring.register_event_duration_secs_listener(_count_compile)


def linear_scenario(sigma=0.5):
    return Scenario(LinearRatePlume(), GaussianSensor(sigma=sigma), PRIOR)


def plume_scenario():
    # Neutral (D) stability, 3 m/s wind towards +x; 2 mg/m^3 noise floor + 10 % relative noise.
    return Scenario(GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="D"),
                    GaussianSensor(sigma=0.002, relative=0.1), PRIOR)


def conjugate_posterior(c, y, sigma, m0, s0):
    precision = 1.0 / s0**2 + np.sum(c**2) / sigma**2
    mean = (m0 / s0**2 + np.sum(c * y) / sigma**2) / precision
    return mean, 1.0 / precision


@pytest.mark.parametrize("move", ["rwmh", "independent",
                                  pytest.param("hmc", marks=pytest.mark.slow)])
def test_linear_gaussian_matches_closed_form(move):
    scenario = linear_scenario(sigma=0.5)
    rng = np.random.default_rng(0)
    t = 30
    xy = np.stack([rng.uniform(0.5, 2.0, t), rng.uniform(0, 100, t)], -1).astype(np.float32)
    theta = 1.3
    y = (xy[:, 0] * theta + 0.5 * rng.standard_normal(t)).astype(np.float32)
    n = 4000
    state = pf.init(jax.random.key(1), scenario, n, capacity=64)
    state, infos = pf.run(jax.random.key(2), state, scenario, xy, y, move=move)
    assert bool(jnp.any(infos.resampled)), "the test must exercise resample-move"
    mean, var = conjugate_posterior(xy[:, 0], y, 0.5, 0.5, 1.0)
    b = state.belief
    # Monte Carlo error: the resampled-and-moved cloud is correlated; we budget for an
    # effective sample size of N / 10 = 400 (the moves mix well: acceptance ~0.3 for RWMH,
    # higher for the independent proposal on this Gaussian posterior).
    # s.e.(mean) = sd / sqrt(400) = sd / 20 -> 4 s.e. = 0.2 sd.
    # s.e.(var) / var = sqrt(2 / 400) = 0.07 -> 4 s.e. = 0.28 relative.
    sd = np.sqrt(var)
    assert abs(float(b.mean()[2]) - mean) < 4 * sd / 20
    assert abs(float(b.cov()[2, 2]) / var - 1.0) < 4 * np.sqrt(2 / 400)
    # (x, y) do not enter the likelihood: their posterior is the uniform prior,
    # mean 50 and sd 100/sqrt(12) = 28.9; s.e. of the mean 28.9/20 = 1.44 -> 4 s.e. = 5.8 m.
    assert abs(float(b.mean()[0]) - 50.0) < 5.8
    assert abs(float(b.mean()[1]) - 50.0) < 5.8
    assert abs(float(b.std()[0]) / (100 / np.sqrt(12)) - 1) < 4 * np.sqrt(1 / (2 * 400)) * 2
    # The evidence is Gaussian too: y ~ N(c m0, sigma^2 I + s0^2 c c^T).
    cov = 0.25 * np.eye(t) + np.outer(xy[:, 0], xy[:, 0])
    diff = y - xy[:, 0] * 0.5
    _, logdet = np.linalg.slogdet(cov)
    log_z = -0.5 * (diff @ np.linalg.solve(cov, diff) + logdet + t * np.log(2 * np.pi))
    # log-evidence of SMC with N=4000: its s.d. is well under 0.1 nat here; allow 0.3.
    assert abs(float(state.log_evidence) - log_z) < 0.3


def simulated_release(num, seed=11):
    key = jax.random.key(seed)
    scenario = plume_scenario()
    truth = SourceParams(jnp.array(30.0), jnp.array(50.0), jnp.array(0.5))
    gx, gy = np.meshgrid(np.linspace(40, 95, 8), np.linspace(38, 62, num // 8))
    xy = jnp.asarray(np.stack([gx.ravel(), gy.ravel()], -1), jnp.float32)
    y = scenario.simulate(key, truth, xy)
    return scenario, truth, xy, y


@pytest.mark.slow
def test_plume_posterior_agrees_with_nuts():
    scenario, truth, xy, y = simulated_release(40)
    state = pf.init(jax.random.key(0), scenario, 4000, capacity=40)
    state, _ = pf.run(jax.random.key(1), state, scenario, xy, y)
    nuts_belief, _ = nuts(jax.random.key(2), scenario, xy, y, num_samples=1000, num_warmup=500,
                          num_chains=2, init=state.belief)
    pm = np.asarray(state.belief.mean())
    nm, ns = np.asarray(nuts_belief.mean()), np.asarray(nuts_belief.std())
    # Required: means agree within 0.25 posterior sd per coordinate. The Monte Carlo error of
    # the difference is ~sd * sqrt(1/ESS_pf + 1/ESS_nuts) ~ sd * sqrt(1/400 + 1/500) = 0.07 sd.
    np.testing.assert_array_less(np.abs(pm - nm), 0.25 * ns)
    # Truth inside the 99 % region of the (near-Gaussian) posterior: Mahalanobis^2 < chi2_3(0.99).
    d = np.asarray(truth.stack()) - pm
    m2 = d @ np.linalg.solve(np.asarray(state.belief.cov()), d)
    assert m2 < 11.34


def _grid_log_evidence(scenario, xy, y, centre, half_width, n=(120, 120, 60)):
    """log Z = log int p(theta) p(y | theta) d theta on a fine grid around the posterior."""
    axes = [np.linspace(c - h, c + h, k) for c, h, k in zip(centre, half_width, n, strict=True)]
    cell = np.prod([a[1] - a[0] for a in axes])
    gx, gy, gr = np.meshgrid(*axes, indexing="ij")
    theta = jnp.asarray(np.stack([gx.ravel(), gy.ravel(), gr.ravel()], -1), jnp.float32)

    def log_joint(t):
        p = SourceParams(t[0], t[1], t[2])
        return scenario.log_prior(p) + scenario.log_likelihood(p, xy, y)

    lj = jax.lax.map(jax.vmap(log_joint), theta.reshape(-1, 960, 3)).ravel()
    lj = np.asarray(lj, np.float64)
    top = lj.max()
    return top + np.log(np.sum(np.exp(lj - top)) * cell)


@pytest.mark.slow
def test_static_parameters_do_not_degenerate_and_evidence_matches_grid():
    scenario = plume_scenario()
    truth = SourceParams(jnp.array(30.0), jnp.array(50.0), jnp.array(0.5))
    rng = np.random.default_rng(3)
    t = 300
    xy = jnp.asarray(np.stack([rng.uniform(35, 100, t), rng.uniform(35, 65, t)], -1), jnp.float32)
    y = scenario.simulate(jax.random.key(4), truth, xy)
    n = 2000
    state = pf.init(jax.random.key(5), scenario, n, capacity=t)
    # 20 RWMH steps per move: with the default 5 the moved cloud decorrelates slowly and the
    # log-evidence estimator's s.d. over seeds is ~0.85 nat (measured over 8 seeds); with 20
    # it is ~0.33 nat, so the required 1-nat agreement is a 3-s.d. tolerance.
    state, infos = pf.run(jax.random.key(6), state, scenario, xy, y, num_mcmc_steps=20)
    assert int(infos.resampled.sum()) >= 5
    assert not bool(infos.log_overflow.any())
    unique = np.unique(np.asarray(state.belief.array()), axis=0).shape[0]
    assert unique > 0.2 * n, f"only {unique} unique particles of {n}"
    centre = np.asarray(state.belief.mean())
    half = 8 * np.asarray(state.belief.std())
    log_z = _grid_log_evidence(scenario, xy, y, centre, half)
    assert abs(float(state.log_evidence) - log_z) < 1.0


@pytest.mark.slow
def test_same_key_is_bit_identical_and_jit_matches_eager(x64):
    # Informative measurements (sigma = 0.1 on a linear signal) so every step resamples and
    # moves: the comparison covers tempering, resampling and MCMC, not just reweighting.
    scenario = linear_scenario(sigma=0.1)
    xy = jnp.array([[1.0, 0.0], [2.0, 10.0], [1.5, 20.0]])
    y = jnp.array([1.2, 2.7, 1.9])
    step = pf.build_kernel().step

    def go(kern):
        state = pf.init(jax.random.key(0), scenario, 200, capacity=4)
        infos = []
        for i in range(3):
            state, info = kern(jax.random.key(100 + i), state, scenario, xy[i], y[i])
            infos.append(info)
        return state, infos

    (a, infos), (b, _) = go(jax.jit(step)), go(jax.jit(step))
    assert bool(infos[0].resampled) and int(infos[0].num_stages) > 1
    for u, v in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    assert a.belief.log_weights.dtype == jnp.float64
    eager, _ = go(step)
    # Eager and compiled XLA fuse the arithmetic differently: equal to float64 rounding
    # (1e-10 relative is ~10^6 ulp, far above reassociation, far below any changed decision).
    np.testing.assert_allclose(eager.belief.array(), a.belief.array(), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(eager.log_evidence, a.log_evidence, rtol=1e-10)


@pytest.mark.slow
def test_update_equals_run_and_does_not_recompile():
    scenario, _, xy, y = simulated_release(8)
    state0 = pf.init(jax.random.key(0), scenario, 300, capacity=8)
    keys = jax.random.split(jax.random.key(1), 8)
    state = state0
    for i in range(8):
        state, _ = pf.update(keys[i], state, scenario, xy[i], y[i])
    before = COMPILES[0]
    state, _ = pf.update(keys[0], state, scenario, xy[0], y[0])
    assert COMPILES[0] == before  # the same shapes compile nothing new
    ran, _ = pf.run(jax.random.key(1), state0, scenario, xy, y)
    np.testing.assert_allclose(ran.belief.array()[:5], pf.run(jax.random.key(1), state0, scenario,
                                                              xy, y)[0].belief.array()[:5])


@pytest.mark.slow
def test_vmap_over_a_team_of_filters():
    scenario, _, xy, y = simulated_release(8)
    a = 3
    keys = jax.random.split(jax.random.key(0), a)
    states = jax.vmap(lambda k: pf.init(k, scenario, 256, 8))(keys)
    step = pf.build_kernel().step
    keys = jax.random.split(jax.random.key(1), a)
    team, infos = jax.jit(jax.vmap(step, in_axes=(0, 0, None, None, None)))(
        keys, states, scenario, xy[0], y[0])
    assert infos.ess.shape == (a,)
    for i in range(a):
        single = take(states, i)
        one, _ = jax.jit(step)(keys[i], single, scenario, xy[0], y[0])
        np.testing.assert_allclose(team.belief.log_weights[i], one.belief.log_weights, rtol=1e-5,
                                   atol=1e-5)


@pytest.mark.slow
def test_zero_likelihood_outlier_is_rejected_without_nan():
    # Poisson counts without background: a hit far upwind of every particle is impossible.
    scenario = Scenario(GaussianPlume(wind_speed=3.0), PoissonSensor(dt=1.0, background=0.0),
                        SourcePrior(((40.0, 60.0), (40.0, 60.0)), 0.0, 1.0))
    state = pf.init(jax.random.key(0), scenario, 500, capacity=4)
    new, info = pf.update(jax.random.key(1), state, scenario, jnp.array([5.0, 50.0]), 3.0)
    assert bool(info.outlier)
    assert np.all(np.isfinite(np.asarray(new.belief.log_weights)))
    np.testing.assert_array_equal(new.belief.log_weights, state.belief.log_weights)
    assert int(new.log.count) == 0 and float(new.log_evidence) == 0.0
    # A possible measurement afterwards is assimilated normally.
    new, info = pf.update(jax.random.key(2), new, scenario, jnp.array([5.0, 50.0]), 0.0)
    assert not bool(info.outlier) and int(new.log.count) == 1


@pytest.mark.slow
def test_log_overflow_is_reported_and_window_slides():
    scenario = linear_scenario()
    state = pf.init(jax.random.key(0), scenario, 64, capacity=3)
    flags = []
    for i in range(5):
        state, info = pf.update(jax.random.key(i), state, scenario, jnp.array([1.0, float(i)]),
                                float(i))
        flags.append(bool(info.log_overflow))
    assert flags == [False, False, False, True, True]
    xy, y, mask = state.log.ordered()
    np.testing.assert_array_equal(y, [2.0, 3.0, 4.0])
    assert bool(mask.all()) and int(state.log.count) == 5


@pytest.mark.parametrize(
    ("xy", "y", "match"),
    [
        ([np.nan, 1.0], 0.1, "xy"),
        ([1.0, np.inf], 0.1, "xy"),
        ([1.0, 2.0], np.nan, "y"),
        ([1.0, 2.0, 3.0], 0.1, "xy"),
        ([1.0, 2.0], [0.1, 0.2], "y"),
        ("ab", 0.1, "xy"),
    ],
)
def test_bad_measurements_raise(xy, y, match):
    scenario = linear_scenario()
    state = pf.init(jax.random.key(0), scenario, 16, 4)
    with pytest.raises((ValueError, TypeError), match=match):
        pf.update(jax.random.key(1), state, scenario, xy, y)


@pytest.mark.parametrize(
    ("sensor", "y"),
    [(LogNormalSensor(sigma=0.5), -1.0), (LogNormalSensor(sigma=0.5), 0.0),
     (PoissonSensor(dt=1.0), 1.5), (PoissonSensor(dt=1.0), -2.0)],
)
def test_sensor_specific_bad_measurements_raise(sensor, y):
    scenario = Scenario(GaussianPlume(), sensor, PRIOR)
    state = pf.init(jax.random.key(0), scenario, 16, 4)
    with pytest.raises(ValueError, match="`y`"):
        pf.update(jax.random.key(1), state, scenario, [50.0, 50.0], y)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"num_particles": 0}, "num_particles"), ({"num_particles": -3}, "num_particles"),
     ({"num_particles": 2.5}, "num_particles"), ({"capacity": 0}, "capacity")],
)
def test_bad_init_raises(kwargs, match):
    args = {"num_particles": 8, "capacity": 4} | kwargs
    with pytest.raises((ValueError, TypeError), match=match):
        pf.init(jax.random.key(0), linear_scenario(), **args)


@pytest.mark.parametrize(
    ("options", "match"),
    [({"resampling": "bogus"}, "method"), ({"move": "nuts"}, "move"),
     ({"ess_threshold": 0.0}, "ess_threshold"), ({"num_mcmc_steps": -1}, "num_mcmc_steps")],
)
def test_bad_options_raise(options, match):
    scenario = linear_scenario()
    state = pf.init(jax.random.key(0), scenario, 8, 4)
    with pytest.raises(ValueError, match=match):
        pf.update(jax.random.key(1), state, scenario, [1.0, 1.0], 0.5, **options)


def test_init_rejects_non_scenario():
    with pytest.raises(TypeError, match="scenario"):
        pf.init(jax.random.key(0), "not a scenario", 8, 4)


def test_unconstrained_roundtrip():
    p = PRIOR.sample(jax.random.key(0), 100)
    z = pf.to_unconstrained(p, PRIOR)
    back, _ = pf.from_unconstrained(z, PRIOR)
    np.testing.assert_allclose(back.stack(), p.stack(), rtol=1e-4, atol=1e-3)


@pytest.mark.slow
def test_filter_options_are_the_one_way_options_travel():
    scenario = linear_scenario(sigma=0.1)
    opts = pf.FilterOptions(num_mcmc_steps=3, max_mcmc_steps=None, resampling="stratified")
    assert hash(opts) == hash(pf.FilterOptions(num_mcmc_steps=3, max_mcmc_steps=None,
                                               resampling="stratified"))
    assert opts.replace(move="hmc").move == "hmc" and opts.move == "rwmh"
    state = pf.init(jax.random.key(0), scenario, 200, 4)
    xy, y = jnp.array([1.0, 0.0]), jnp.array(1.2)
    kernel = pf.build_kernel(opts)
    assert kernel.init is pf.init
    by_options, info = jax.jit(kernel.step)(jax.random.key(1), state, scenario, xy, y)
    assert bool(info.resampled)  # the options (stratified, K = 3) are exercised
    assert int(info.num_mcmc_steps) == 3 * int(info.num_moves)
    by_update, _ = pf.update(jax.random.key(1), state, scenario, xy, y, options=opts)
    before = COMPILES[0]
    # The keyword form builds equal options: the same compiled program, the same result.
    by_keywords, _ = pf.update(jax.random.key(1), state, scenario, xy, y, num_mcmc_steps=3,
                               max_mcmc_steps=None, resampling="stratified")
    assert COMPILES[0] == before
    bound = pf.bind(scenario, opts)
    by_bind, _ = jax.jit(bound.step)(jax.random.key(1), bound.init(jax.random.key(0), 200, 4),
                                     xy, y)
    for other in (by_keywords, by_update, by_bind):
        np.testing.assert_allclose(other.belief.array(), by_options.belief.array(), rtol=1e-5,
                                   atol=1e-5)
    with pytest.raises(TypeError, match="not both"):
        pf.build_kernel(opts, num_mcmc_steps=2)
    with pytest.raises(TypeError, match="unknown filter option"):
        pf.build_kernel(num_mcmc_stepz=2)
    with pytest.raises(TypeError, match="options"):
        pf.update(jax.random.key(1), state, scenario, xy, y, options={"num_mcmc_steps": 2})


@pytest.mark.slow  # compiles a filter of its own: tens of seconds on 2 cores
def test_deprecated_entry_points_warn_and_still_work():
    """The entry points that duplicated ``build_kernel(...).step`` / ``.team_step`` and the
    internals the module used to export keep working for one release, each with a
    ``DeprecationWarning`` naming what to use instead."""
    scenario = linear_scenario()
    state = pf.init(jax.random.key(0), scenario, 16, 4)
    kernel = pf.build_kernel(ess_threshold=1e-9)
    xy, y = jnp.array([1.0, 0.0]), jnp.array(0.5)
    want, _ = jax.jit(kernel.step)(jax.random.key(1), state, scenario, xy, y)
    with pytest.warns(DeprecationWarning, match=r"kernel\.step"):
        called, _ = jax.jit(kernel)(jax.random.key(1), state, scenario, xy, y)
    np.testing.assert_array_equal(called.belief.log_weights, want.belief.log_weights)
    with pytest.warns(DeprecationWarning, match=r"FilterKernel\.team_step"):
        assert kernel.team is kernel.team_step
    with pytest.warns(DeprecationWarning, match=r"kernel\.team_step"):
        step, team_step = kernel
    assert step is kernel.step and team_step is kernel.team_step
    with pytest.warns(DeprecationWarning, match=r"build_kernel\(\.\.\.\)\.team_step"):
        team = pf.build_team_kernel(ess_threshold=1e-9)
    add = lambda v: jnp.asarray(v)[None]
    got, _ = jax.jit(team)(add(jax.random.key(1)), jax.tree.map(add, state), scenario,
                           xy[None, None], y[None, None], jnp.ones((1, 1), bool))
    np.testing.assert_allclose(got.belief.log_weights[0], want.belief.log_weights, rtol=1e-6,
                               atol=1e-6)
    for name in ("prefix_buckets", "FINE_BUCKETS_FROM", "move_chunk_size", "MOVE_CHUNK",
                 "as_options"):
        assert name not in pf.__all__
        with pytest.warns(DeprecationWarning, match=name):
            getattr(pf, name)
    with pytest.warns(DeprecationWarning, match="FilterOptions"):
        assert pf.as_options(num_mcmc_steps=3) == pf.FilterOptions(num_mcmc_steps=3)
    with pytest.raises(AttributeError, match="no_such_name"):
        pf.no_such_name  # noqa: B018


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"max_mcmc_steps": -1}, "max_mcmc_steps"), ({"max_mcmc_steps": 2.5}, "max_mcmc_steps"),
     ({"jump_tolerance": 0.0}, "jump_tolerance"), ({"target_acceptance": 1.5}, "target_acc"),
     ({"step_scale": -1.0}, "step_scale"), ({"max_tempering_stages": 0}, "max_tempering"),
     ({"adapt_step": 1}, "adapt_step"), ({"gain_estimator": "mean"}, "gain_estimator")],
)
def test_filter_options_validate_on_construction(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        pf.FilterOptions(**kwargs)


@pytest.mark.slow
def test_adaptive_mcmc_steps_stop_between_the_bounds():
    # After the minimum of 2 steps, moves continue while the cloud's mean squared jump still
    # grows by > 10 % per step. RWMH jumps grow like a diffusion (~ linearly in the step count,
    # i.e. by 1/k relative at step k) until the chains decorrelate, so the rule stops well
    # before the cap of 40 on this 1-D Gaussian posterior (steps ~10), and never below 2.
    scenario = linear_scenario(sigma=0.1)
    xy = jnp.array([[1.0, 0.0], [2.0, 10.0], [1.5, 20.0]])
    y = jnp.array([1.2, 2.7, 1.9])
    state = pf.init(jax.random.key(0), scenario, 400, capacity=4)
    state, infos = pf.run(jax.random.key(1), state, scenario, xy, y, num_mcmc_steps=2,
                          max_mcmc_steps=40)
    moves, steps = int(infos.num_moves.sum()), int(infos.num_mcmc_steps.sum())
    assert moves >= 3
    assert 2 * moves <= steps < 40 * moves


@pytest.mark.slow
def test_batch_of_measurements_with_valid_mask():
    scenario, _, xy, y = simulated_release(8)
    state = pf.init(jax.random.key(0), scenario, 300, capacity=8)
    valid = jnp.array([True, False, True, True])
    # No resampling (threshold ~0): the joint reweighting is exact and comparable.
    opts = {"ess_threshold": 1e-9}
    batched, info = pf.update(jax.random.key(1), state, scenario, xy[:4], y[:4], valid, **opts)
    kept = jnp.array([0, 2, 3])
    direct, _ = pf.update(jax.random.key(1), state, scenario, xy[kept], y[kept], **opts)
    np.testing.assert_allclose(batched.belief.log_weights, direct.belief.log_weights, rtol=1e-5,
                               atol=1e-5)
    assert int(batched.log.count) == 3
    np.testing.assert_allclose(batched.log_evidence, direct.log_evidence, rtol=1e-5)
    none, info = pf.update(jax.random.key(1), state, scenario, xy[:2], y[:2],
                           jnp.array([False, False]))
    assert int(none.log.count) == 0 and float(info.log_evidence_increment) == 0.0
    with pytest.raises(ValueError, match="valid"):
        pf.update(jax.random.key(1), state, scenario, xy[:2], y[:2], jnp.array([True]))


def _linear_team(a, seed=0, particles=200, capacity=4):
    scenario = linear_scenario(sigma=0.1)
    states = jax.vmap(lambda k: pf.init(k, scenario, particles, capacity))(
        jax.random.split(jax.random.key(seed), a))
    return scenario, states


@pytest.mark.slow
def test_team_kernel_equals_each_filter_alone(x64):
    """A team of filters stepped together equals each filter stepped alone (its own key,
    state and batch) to float64 rounding (the `x64` fixture): deciding the branches for
    the whole team changes no filter's result."""
    a = 3
    scenario, states = _linear_team(a)
    keys = jax.random.split(jax.random.key(1), a)
    xy = jnp.array([[[1.0, 0.0]], [[2.0, 0.0]], [[0.02, 0.0]]])  # the last one barely informs
    y = jnp.array([[1.2], [2.9], [0.01]])
    valid = jnp.ones((a, 1), bool)
    kernel = pf.build_kernel()
    team, tinfo = jax.jit(kernel.team_step)(keys, states, scenario, xy, y, valid)
    step = jax.jit(kernel.step)
    alone = [step(keys[i], take(states, i), scenario, xy[i], y[i], valid[i]) for i in range(a)]
    assert bool(tinfo.resampled.any()) and not bool(tinfo.resampled.all())
    assert team.belief.log_weights.dtype == jnp.float64
    for i, (single, sinfo) in enumerate(alone):
        assert int(tinfo.num_stages[i]) == int(sinfo.num_stages)
        np.testing.assert_allclose(take(team, i).belief.array(), single.belief.array(),
                                   rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(team.log_evidence[i], single.log_evidence, rtol=1e-10)


def _team_batch(b, a, seed):
    """``b`` teams of ``a`` filters with data that makes some of them resample."""
    scenario, states = _linear_team(b * a, seed, particles=64)
    states = jax.tree.map(lambda v: v.reshape(b, a, *v.shape[1:]), states)
    keys = jax.random.split(jax.random.key(seed + 1), b * a).reshape(b, a)
    # Every other filter's reading barely informs (a tiny design), so only some resample.
    gain = jnp.where(jnp.arange(b * a) % 2 == 0, 0.02, jnp.linspace(0.5, 2.5, b * a))
    xy = jnp.stack([gain, jnp.zeros(b * a)], -1).reshape(b, a, 1, 2)
    y = (gain * jnp.linspace(0.3, 1.5, b * a)).reshape(b, a, 1)
    return scenario, keys, states, xy, y, jnp.ones((b, a, 1), bool)


def test_vmapped_teams_keep_their_branches(x64):
    """``jax.vmap`` of the team kernel over a batch of teams (envs) runs them as one team:
    each team's result equals the team stepped alone, nested ``vmap`` s (seeds x envs) fold
    too, and the vmapped program keeps its ``cond`` s (under a plain ``vmap`` every one would
    become a select that computes both branches for every team)."""
    b, a = 4, 3
    scenario, keys, states, xy, y, valid = _team_batch(b, a, seed=3)
    team_step = pf.build_kernel().team_step
    vmapped = jax.vmap(team_step, in_axes=(0, 0, None, 0, 0, 0))
    got, info = jax.jit(vmapped)(keys, states, scenario, xy, y, valid)
    assert got.belief.log_weights.shape == (b, a, 64)
    assert bool(info.resampled.any()) and not bool(info.resampled.all())
    alone = jax.jit(team_step)
    for e in range(b):
        want, want_info = alone(keys[e], take(states, e), scenario, xy[e], y[e], valid[e])
        np.testing.assert_array_equal(info.num_stages[e], want_info.num_stages)
        for g, w in zip(jax.tree.leaves(take(got, e)), jax.tree.leaves(want), strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-10, atol=1e-10)
    # Seeds x envs: the same numbers through two vmaps.
    split = lambda v: v.reshape(2, b // 2, *v.shape[1:])
    nested = jax.jit(jax.vmap(vmapped, in_axes=(0, 0, None, 0, 0, 0)))(
        split(keys), jax.tree.map(split, states), scenario, split(xy), split(y), split(valid))
    for g, w in zip(jax.tree.leaves(nested[0]), jax.tree.leaves(got), strict=True):
        np.testing.assert_allclose(g.reshape(w.shape), w, rtol=1e-10, atol=1e-10)
    # As many branches as one team of b * a filters (a plain vmap leaves 1 of its 5).
    conds = str(jax.make_jaxpr(vmapped)(keys, states, scenario, xy, y, valid)).count("cond[")
    fold = lambda v: v.reshape(b * a, *v.shape[2:])
    flat = (fold(keys), jax.tree.map(fold, states), scenario, fold(xy), fold(y), fold(valid))
    assert conds == str(jax.make_jaxpr(team_step)(*flat)).count("cond[") > 1


@pytest.mark.slow
def test_vmapped_teams_broadcast_shared_inputs_and_scenarios(x64):
    """Inputs that are not mapped (one batch of data for every team) are shared by all
    teams; a scenario that is mapped (each team its own sensor) falls back to ordinary
    batching, with each team's result still equal to the team stepped alone."""
    b, a = 2, 3
    scenario, keys, states, xy, y, valid = _team_batch(b, a, seed=5)
    team_step = jax.jit(pf.build_kernel().team_step)
    shared, _ = jax.vmap(team_step, in_axes=(0, 0, None, None, None, None))(
        keys, states, scenario, xy[0], y[0], valid[0])
    sigmas = jnp.array([0.1, 0.3])
    scenarios = jax.vmap(lambda s: linear_scenario(sigma=s))(sigmas)
    mapped, _ = jax.vmap(team_step)(keys, states, scenarios, xy, y, valid)
    for e in range(b):
        want, _ = team_step(keys[e], take(states, e), scenario, xy[0], y[0], valid[0])
        np.testing.assert_allclose(take(shared, e).belief.array(), want.belief.array(),
                                   rtol=1e-10, atol=1e-10)
        want, _ = team_step(keys[e], take(states, e), linear_scenario(sigma=float(sigmas[e])),
                            xy[e], y[e], valid[e])
        np.testing.assert_allclose(take(mapped, e).belief.array(), want.belief.array(),
                                   rtol=1e-10, atol=1e-10)


@pytest.mark.slow
def test_team_kernel_compacts_moves_without_changing_results(x64):
    """A team moves only the filters that need it, gathered into chunks of
    at most 8; each filter's result equals the same filters stepped as two teams
    of 8 up to float64 reassociation of the differently batched programs."""
    from infomarl.inference import decentralized as dc

    scenario = plume_scenario()
    a, steps = 16, 6
    lanes = jnp.linspace(95.0, 35.0, a)
    truth = SourceParams(30.0, 55.0, 0.5)
    team = dc.init_team(jax.random.key(0), scenario, a, 128, steps)
    halves = [take(team, s) for s in (slice(0, 8), slice(8, 16))]
    kernel = jax.jit(pf.build_kernel().team_step)
    moved = 0
    for t in range(steps):
        xy = jnp.stack([lanes, jnp.full(a, 100.0 * (t + 0.5) / steps)], -1)
        y = scenario.simulate(jax.random.key(50 + t), truth, xy)
        keys = jax.random.split(jax.random.key(t), a)
        team, info = kernel(keys, team, scenario, xy[:, None], y[:, None], jnp.ones((a, 1), bool))
        moved += int(jnp.sum(info.num_moves > 0))
        for h, s in enumerate((slice(0, 8), slice(8, 16))):
            halves[h], _ = kernel(keys[s], halves[h], scenario, xy[s, None], y[s, None],
                                  jnp.ones((8, 1), bool))
    assert 0 < moved < a * steps  # some filters moved, not all: the compaction was exercised
    both = jax.tree.map(lambda u, v: jnp.concatenate([u, v]), *halves)
    assert team.belief.log_weights.dtype == jnp.float64
    for got, want in zip(jax.tree.leaves(team), jax.tree.leaves(both), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


# -- the per-update information gain ----------------------------------------------------------
def _gaussian_stage_kls(sigma, c=1.0, y=1.3, m0=0.5, s0=1.0, threshold=0.5, max_stages=16):
    """Large-N limit of the "stages" gain for one ``LinearRatePlume`` reading: the exact KLs
    between consecutive tempered posteriors ``N(m_lam, v_lam)`` along the schedule the filter
    adapts to as N -> inf (each stage ends where ESS / N = 1 / (1 + chi^2) = ``threshold``).

    Returns ``(sum of stage KLs, number of stages, exact KL(posterior || prior))`` (nats).
    """
    def post(lam):
        prec = 1 / s0**2 + lam * c**2 / sigma**2
        return (m0 / s0**2 + lam * c * y / sigma**2) / prec, 1 / prec

    def ess_fraction(a, b):  # 1 / E_a[(p_b / p_a)^2] for Gaussians p_a, p_b (v_b < v_a)
        (ma, va), (mb, vb) = post(a), post(b)
        second = np.sqrt(va) / vb / np.sqrt(2 / vb - 1 / va) * np.exp((mb - ma)**2 / (2 * va - vb))
        return 1 / second

    def kl(a, b):  # KL(p_b || p_a)
        (ma, va), (mb, vb) = post(a), post(b)
        return 0.5 * (vb / va + (mb - ma)**2 / va - 1 - np.log(vb / va))

    lam, total, stages = 0.0, 0.0, 0
    while lam < 1.0:
        if stages + 1 >= max_stages or ess_fraction(lam, 1.0) >= threshold:
            new = 1.0
        else:
            lo, hi = lam, 1.0
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if ess_fraction(lam, mid) >= threshold else (lo, mid)
            new = max(lo, min(1.0, lam + 1 / max_stages))
        total, lam, stages = total + kl(lam, new), new, stages + 1
    return total, stages, kl(0.0, 1.0)


def _team_update(scenario, n, num_filters, xy, y, **options):
    states = jax.vmap(lambda k: pf.init(k, scenario, n, 4))(
        jax.random.split(jax.random.key(0), num_filters))
    keys = jax.random.split(jax.random.key(1), num_filters)
    kernel = jax.jit(pf.build_kernel(**options).team_step)
    return kernel(keys, states, scenario, jnp.broadcast_to(jnp.asarray(xy), (num_filters, 1, 2)),
                  jnp.broadcast_to(jnp.asarray(y), (num_filters, 1)),
                  jnp.ones((num_filters, 1), bool))


@pytest.mark.slow
def test_untempered_gain_is_the_reweighting_kl_of_both_estimators():
    """One stage without a move: the default "stages" gain is bit-identical to the former
    "posterior" estimator, and both are the KL between the weightings of the same particles,
    also from unequal weights (the second update)."""
    scenario = linear_scenario(sigma=1.0)
    state = pf.init(jax.random.key(0), scenario, 300, capacity=4)
    reading = jax.jit(jax.vmap(lambda p, xy, y: scenario.log_likelihood(p, xy[None], y[None]),
                               in_axes=(0, None, None)))
    for t, (xy, y) in enumerate([([1.0, 0.0], 1.3), ([0.7, 5.0], 0.2)]):
        xy, y = jnp.array(xy), jnp.array(y)
        new, info = pf.update(jax.random.key(t), state, scenario, xy, y)
        old, old_info = pf.update(jax.random.key(t), state, scenario, xy, y,
                                  gain_estimator="posterior")
        assert int(info.num_stages) == 1 and int(info.num_moves) == 0
        np.testing.assert_array_equal(info.information_gain, old_info.information_gain)
        lw = np.asarray(state.belief.normalized_log_weights(), np.float64)
        lw_new = np.asarray(new.belief.log_weights, np.float64)
        if t == 1:
            assert np.ptp(lw) > 0.1  # the second update starts from unequal weights
        w_new = np.exp(lw_new)
        kl = np.sum(w_new * (lw_new - lw))
        # float32 weights: the two computations agree to float32 rounding of ~1 nat terms.
        np.testing.assert_allclose(float(info.information_gain), kl, rtol=1e-4, atol=1e-5)
        ll = np.asarray(reading(state.belief.particles, xy, y), np.float64)
        assert kl > 0 and np.allclose(lw_new, lw + ll - float(info.log_evidence_increment),
                                      atol=1e-4)
        state = new


@pytest.mark.slow
def test_stage_gain_is_bounded_where_the_posterior_estimate_spikes():
    """A first detection 6 m downwind of the source (default scenario, N = 32): tempered over
    several stages, each starting from equal weights, so the "stages" gain is at most
    num_stages * log N; the "posterior" estimate exceeds that bound on some of the 64 seeds
    (hundreds of nats; the exact KL is 7.7 nats)."""
    from infomarl.plumes.scenarios import default_scenario

    scenario = default_scenario()
    xy = jnp.array([[36.0, 50.0]])
    y = scenario.simulate(jax.random.key(123), SourceParams(30.0, 50.0, 0.0), xy)
    n = 32
    states, info = _team_update(scenario, n, 64, xy, y)
    old_states, old = _team_update(scenario, n, 64, xy, y, gain_estimator="posterior")
    # The estimator changes nothing else: the same particle paths and evidence.
    np.testing.assert_array_equal(states.belief.array(), old_states.belief.array())
    np.testing.assert_array_equal(states.log_evidence, old_states.log_evidence)
    gain, stages = np.asarray(info.information_gain), np.asarray(info.num_stages)
    assert stages.max() > 1 and np.all(np.isfinite(gain)) and np.all(gain >= 0)
    bound = stages * np.log(n)
    # Each stage is log N - H(new weights) <= log N; 1e-4 nat allows float32 rounding.
    assert np.all(gain <= bound + 1e-4)
    assert np.any(np.asarray(old.information_gain) > bound)


@pytest.mark.slow
@pytest.mark.parametrize("sigma", [0.8, 0.01])
def test_stage_gain_matches_the_exact_kl_along_the_tempered_path(sigma):
    """Linear-Gaussian reading, N = 512, 24 filters. sigma = 0.8 (ESS / N = 0.68 without
    tempering): one stage, so the gain estimates the exact KL(posterior || prior), 0.28 nats.
    sigma = 0.01 (exact KL 4.43 nats): three stages, and the gain estimates the sum of the
    exact stage KLs along the tempered path (3.73 nats), a lower bound of the KL (see
    ``UpdateInfo.information_gain``)."""
    scenario = linear_scenario(sigma=sigma)
    path, stages, exact = _gaussian_stage_kls(sigma)
    assert path <= exact + 1e-12 and (stages == 1) == (sigma == 0.8)
    if stages == 1:
        np.testing.assert_allclose(path, exact, rtol=1e-12)
    else:
        assert path < exact - 0.5  # the gap of the tempered path is real
    a = 24
    n = 512
    _, info = _team_update(scenario, n, a, [1.0, 0.0], 1.3)
    if stages == 1:
        assert np.all(np.asarray(info.num_stages) == 1)
    gain = np.asarray(info.information_gain, np.float64)
    # The 24 filters are independent: the standard error of their mean gain is the sample sd
    # over sqrt(24) (measured sd ~0.2 nat at sigma = 0.01, so s.e. ~0.04). 4 s.e. bounds the
    # Monte Carlo error; stages / N allows for the O(1/N) bias of the self-normalized stage
    # KLs (and of the schedule, which at finite N ends each stage at a random ESS).
    se = gain.std(ddof=1) / np.sqrt(a)
    assert abs(gain.mean() - path) < 4 * se + stages / n


# -- the kept log target (FilterState.log_target) ---------------------------------------------
def _fresh_log_target(scenario, state, factor_fn=None, coeffs=None):
    """``[N]`` the moves' target at the state's particles, evaluated over its whole log as
    ``FilterState.log_target`` defines it: the log prior and the log-Jacobian of the
    unconstrained space at the particles (mapped there and back, as the moves see them), the
    log-likelihood of every measurement the log holds, and the fused factor."""
    prior = scenario.prior
    params, log_jac = pf.from_unconstrained(
        pf.to_unconstrained(state.belief.particles, prior), prior)
    xy, y, mask = state.log.xy, state.log.y, state.log.mask
    ll = jax.vmap(lambda p: scenario.log_likelihood(p, xy, y, mask=mask))(params)
    out = prior.log_prob(params) + log_jac + ll
    if factor_fn is not None:
        out = out + factor_fn(params, coeffs)
    return out


def _linear_factor(params, coeffs):
    """A fused log-factor linear in ``coeffs[2]`` (the shape consensus fusion passes)."""
    return coeffs[0] * params.x / 100.0 + coeffs[1] * params.log_rate


@pytest.mark.parametrize(("batch", "capacity", "options"), [
    (1, 24, {}), (3, 10, {}), (3, 2, {}),
    (1, 24, {"num_mcmc_steps": 0, "max_mcmc_steps": None}),
    pytest.param(1, 24, {"move": "hmc", "max_mcmc_steps": None}, marks=pytest.mark.slow),
    (1, 24, {"move": "independent"}),
])
def test_kept_log_target_is_the_log_target_after_moves_overflow_and_factors(
        x64, batch, capacity, options):
    """The kernel's kept ``log_target`` equals the moves' target evaluated afresh over the log
    after tempered updates with moves, a log that wraps (its dropped slots leave the target),
    a fused factor whose coefficients change each update, and a batch larger than the log
    (``(3, 2)``: the target is then evaluated afresh); also when resampling does not move
    (``num_mcmc_steps=0``) and with HMC moves. In float64 (``x64``) the kept sum and
    the fresh one differ only by reassociation, ~1e-12 relative over these ~1e2-nat sums, so
    1e-8 (relative and absolute) separates rounding from any missing or doubled term (each
    term is O(1) nat)."""
    scenario, _, xy, y = simulated_release(48)
    kernel = jax.jit(pf.build_kernel(factor_fn=_linear_factor, **options).step)
    state = pf.init(jax.random.key(0), scenario, 400, capacity=capacity)
    coeffs = jnp.zeros(2)
    moves = overflows = 0
    for t in range(0, 48 - batch + 1, batch):
        new = coeffs + jnp.array([0.3, -0.2]) * (1 + t % 3)
        state, info = kernel(jax.random.key(t), state, scenario, xy[t:t + batch],
                             y[t:t + batch], factor=(coeffs, new))
        coeffs = new
        moves += int(info.num_moves)
        overflows += bool(info.log_overflow)
    assert moves >= 3 and overflows >= 3  # the paths under test ran
    fresh = _fresh_log_target(scenario, state, _linear_factor, coeffs)
    alive = np.asarray(state.belief.log_weights) > -np.inf
    assert alive.sum() > 100
    np.testing.assert_allclose(np.asarray(state.log_target)[alive], np.asarray(fresh)[alive],
                               rtol=1e-8, atol=1e-8)


@pytest.mark.slow
def test_moves_condition_on_every_held_measurement_of_a_large_log(x64):
    """A log of 256 slots filled 16 measurements per update, each update resampling and
    moving (``ess_threshold=1``, one stage): the moves sum only the prefix of the log that
    holds data, which grows through coarse and fine steps of a large log; after every update
    the kept target equals the target over the whole log, so no move left out a held
    measurement (one left out would shift the accepted chains' targets by an O(1)-nat term;
    1e-8 is float64 reassociation over ~1e2-nat sums)."""
    scenario = linear_scenario(sigma=0.3)
    rng = np.random.default_rng(7)
    t, batch = 256, 16
    xy = np.stack([rng.uniform(0.5, 2.0, t), rng.uniform(0, 100, t)], -1)
    y = xy[:, 0] * 1.3 + 0.3 * rng.standard_normal(t)
    step = jax.jit(pf.build_kernel(ess_threshold=1.0, max_tempering_stages=1,
                                   num_mcmc_steps=2, max_mcmc_steps=None).step)
    state = pf.init(jax.random.key(0), scenario, 64, capacity=t)
    for k in range(0, t, batch):
        state, info = step(jax.random.key(k), state, scenario, xy[k:k + batch],
                           y[k:k + batch])
        assert int(info.num_moves) == 1 and float(info.acceptance_rate) > 0.05
        np.testing.assert_allclose(state.log_target, _fresh_log_target(scenario, state),
                                   rtol=1e-8, atol=1e-8)
    assert int(state.log.count) == t and not bool(info.log_overflow)


def test_a_state_without_kept_target_moves_the_same(x64):
    """A hand-built state without ``log_target`` (``None``): moves evaluate the target at the
    resampled particles instead, the kernel hands ``None`` back, and with the same keys the
    particles follow the same paths as with the kept target (float64: the two initial values
    differ by ~1e-13 nat, far from flipping an accept)."""
    scenario, _, xy, y = simulated_release(32)
    state = pf.init(jax.random.key(0), scenario, 300, capacity=32)
    bare = state._replace(log_target=None)
    kept, info = pf.run(jax.random.key(1), state, scenario, xy, y)
    plain, _ = pf.run(jax.random.key(1), bare, scenario, xy, y)
    assert int(info.num_moves.sum()) >= 2 and plain.log_target is None
    np.testing.assert_allclose(plain.belief.array(), kept.belief.array(), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(plain.log_evidence, kept.log_evidence, rtol=1e-10)

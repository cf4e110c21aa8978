"""PuffPlume: mass, advection, growth, meander statistics, the long-time average, intermittency,
jit/vmap and input validation."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from infomarl.plumes import SourceParams
from infomarl.plumes.puff import PuffPlume, PuffState

SRC = SourceParams(jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0))


def one_puff(plume, mass, age, centre=(3.0, -2.0)) -> PuffState:
    """A state holding a single puff (the other slots empty)."""
    state = plume.init(jax.random.key(0), SRC)
    return state._replace(xy=state.xy.at[0].set(jnp.asarray(centre)),
                          age=state.age.at[0].set(age), mass=state.mass.at[0].set(mass))


def run_steps(plume, key, state, num_steps, record):
    """``num_steps`` steps in a scan, recording ``record(state)`` after each."""
    def body(s, k):
        s = plume.step(k, s)
        return s, record(s)

    return jax.lax.scan(body, state, jax.random.split(key, num_steps))


# -- one puff ---------------------------------------------------------------------------------
@pytest.mark.parametrize("release_height", [0.0, 2.0])
@pytest.mark.parametrize("age", [0.0, 5.0, 40.0])
def test_puff_integrates_to_its_mass(release_height, age):
    # The integral over the half-space z >= 0 of the ground-reflected puff is its mass. The
    # grid covers +-7 puff sd; the integrand is even in z about the ground and smooth, so the
    # trapezoid sums are spectrally accurate (spacing s/6: error ~exp(-2 pi^2 36), nil), the
    # tails beyond 7 sd hold ~1e-11, and float32 sums of ~3e5 terms keep ~1e-6: 1e-4 relative.
    plume = PuffPlume(release_height=release_height, growth=0.3, initial_sd=0.5, max_puffs=4)
    mass = 0.37
    state = one_puff(plume, mass, age)
    s = float(plume.puff_sd(age))
    h = s / 6.0
    gx = 3.0 + np.arange(-42, 43) * h
    gy = -2.0 + np.arange(-42, 43) * h
    gz = np.arange(0, int(np.ceil((release_height + 7 * s) / h)) + 1) * h
    xy = jnp.asarray(np.stack(np.meshgrid(gx, gy, indexing="ij"), -1), jnp.float32)
    conc = jax.vmap(lambda z: plume.concentration(state, xy, height=z))(jnp.asarray(gz))
    wz = np.full(len(gz), h)
    wz[0] = h / 2  # trapezoid end at the ground
    total = float(np.einsum("zxy,z->", np.asarray(conc, np.float64), wz) * h * h)
    assert total == pytest.approx(mass, rel=1e-4)


def test_puff_grows_as_sqrt_of_age():
    # The horizontal second moment of one puff's concentration is puff_sd(age)^2 =
    # initial_sd^2 + growth * age; the grid quadrature is exact to ~1e-6 as above (1e-4).
    plume = PuffPlume(growth=0.25, initial_sd=0.4, max_puffs=4)
    for age in (0.0, 3.0, 30.0):
        s = math.sqrt(0.4**2 + 0.25 * age)
        assert float(plume.puff_sd(age)) == pytest.approx(s, rel=1e-6)
        state = one_puff(plume, 1.0, age, centre=(0.0, 0.0))
        g = np.arange(-42, 43) * s / 6.0
        xy = jnp.asarray(np.stack(np.meshgrid(g, g, indexing="ij"), -1), jnp.float32)
        c = np.asarray(plume.concentration(state, xy), np.float64)
        var_x = float((c * g[:, None] ** 2).sum() / c.sum())
        assert var_x == pytest.approx(s * s, rel=1e-4)


# -- transport --------------------------------------------------------------------------------
@pytest.mark.parametrize("rate", [10.0, 2.5, 25.0])  # 1, 1/4 and 2.5 puffs per step
def test_advection_without_noise(rate):
    # No meander, no turbulence: each puff sits at source + u * age * (cos, sin)(direction).
    # Positions are sums of <= 100 float32 steps of ~0.2 m up to ~25 m: rounding <= 100 ulp(25)
    # ~ 2e-4 m, so 1e-3 m.
    u, theta = 2.5, 0.7
    plume = PuffPlume(wind_speed=u, wind_direction=theta, release_rate=rate, meander_sd=0.0,
                      turbulence_sd=0.0, max_puffs=512)
    src = SourceParams(jnp.asarray(4.0), jnp.asarray(-3.0), jnp.asarray(math.log(2.0)))
    state = plume.advance(jax.random.key(1), plume.init(jax.random.key(0), src), 100)  # 10 s
    live = np.asarray(state.mass) > 0
    # Releases at 1/rate, 2/rate, ... <= 10 s: floor(10 rate) puffs, each Q / rate grams.
    assert live.sum() == int(np.floor(10.0 * rate + 1e-6))
    np.testing.assert_allclose(np.asarray(state.mass)[live], 2.0 / rate, rtol=1e-6)
    ages = np.sort(np.asarray(state.age)[live])
    expected_ages = np.sort(10.0 - np.arange(1, live.sum() + 1) / rate)
    np.testing.assert_allclose(ages, expected_ages, atol=1e-4)  # float32 sums of 100 dt
    age = np.asarray(state.age)[live]
    expected = np.stack([4.0 + u * age * math.cos(theta), -3.0 + u * age * math.sin(theta)], -1)
    np.testing.assert_allclose(np.asarray(state.xy)[live], expected, atol=1e-3)


def test_ring_buffer_drops_the_oldest_puffs():
    # 64 slots at 10 puffs/s: a puff lives 6.4 s; after 10 s every slot holds one of the 64
    # latest puffs (ages 0 ... 6.3 s, up to float32 rounding of 100 additions of dt).
    plume = PuffPlume(meander_sd=0.0, turbulence_sd=0.0, max_puffs=64)
    assert plume.lifetime == pytest.approx(6.4)
    state = plume.advance(jax.random.key(1), plume.init(jax.random.key(0), SRC), 100)
    assert np.all(np.asarray(state.mass) > 0)
    np.testing.assert_allclose(np.sort(np.asarray(state.age)), np.arange(64) * 0.1, atol=1e-4)
    assert float(plume.reach) == pytest.approx(3.0 * 6.4)


def test_turbulent_spread_of_puff_centres():
    # Without meander a puff's crosswind offset after an age t is N(0, turbulence_sd^2 t),
    # independent across puffs: offset / sqrt(t) over the 500 puffs older than 1 s has sd
    # turbulence_sd; the sd estimate of n normals has standard error sd / sqrt(2 n): 4 SE.
    walk = 0.3
    plume = PuffPlume(meander_sd=0.0, turbulence_sd=walk, max_puffs=512)
    state = plume.advance(jax.random.key(3), plume.init(jax.random.key(0), SRC), 510)
    age = np.asarray(state.age)
    keep = age > 1.0
    z = np.asarray(state.xy)[keep, 1] / np.sqrt(age[keep])
    se = walk / math.sqrt(2 * keep.sum())
    assert abs(z.mean()) < 4 * walk / math.sqrt(keep.sum())
    assert abs(z.std() - walk) < 4 * se


def test_meander_statistics():
    # The wind direction's offset is a stationary Ornstein-Uhlenbeck process: sd meander_sd,
    # correlation exp(-lag / meander_time). 32 chains x 2000 steps of 0.5 s (100 correlation
    # times each). For an AR(1) with coefficient a, var(mean of phi^2) = 2 sd^4 (1 + a^2) /
    # ((1 - a^2) n), so the sd's standard error is sd / 2 * sqrt(2 (1 + a^2) / ((1 - a^2) n))
    # (1.3 % here); Bartlett's formula gives the lag-k correlation's (0.014 here). 4 SE each.
    sd, tau, dt = 0.2, 10.0, 0.5
    plume = PuffPlume(meander_sd=sd, meander_time=tau, dt=dt, release_rate=2.0, max_puffs=4)
    chains, n = 32, 2000

    def chain(key):
        key_init, key_run = jax.random.split(key)
        state = plume.init(key_init, SRC)
        return run_steps(plume, key_run, state, n, lambda s: s.meander)[1]

    phi = np.asarray(jax.jit(jax.vmap(chain))(jax.random.split(jax.random.key(5), chains)),
                     np.float64)
    a = math.exp(-dt / tau)
    total = chains * n
    se_sd = sd / 2 * math.sqrt(2 * (1 + a * a) / ((1 - a * a) * total))
    assert abs(math.sqrt(np.mean(phi**2)) - sd) < 4 * se_sd
    k = int(tau / dt)
    rho = np.sum(phi[:, :-k] * phi[:, k:]) / np.sum(phi[:, :-k] ** 2)
    a2k = a ** (2 * k)
    se_rho = math.sqrt(((1 + a * a) * (1 - a2k) / (1 - a * a) - 2 * k * a2k) / total)
    assert abs(rho - math.exp(-1.0)) < 4 * se_rho


# -- the long-time average and intermittency --------------------------------------------------
RUNS, SECONDS = 16, 400
DISTANCES = (15.0, 40.0)
OFFSETS = np.arange(-25.0, 26.0, 1.0)


@pytest.fixture(scope="module")
def long_run():
    """``RUNS`` independent 400 s records (one reading per s after 40 s of spin-up) on two
    crosswind lines, 15 and 40 m downwind of a source at the origin: ``[RUNS, T, 2, 51]``.
    A 10 s meander time puts 40 independent wind directions in each record."""
    plume = PuffPlume(turbulence_sd=0.0, meander_sd=0.2, meander_time=10.0)
    line = np.stack(np.broadcast_arrays(np.asarray(DISTANCES)[:, None], OFFSETS[None]), -1)
    xy_t = jnp.broadcast_to(jnp.asarray(line, jnp.float32), (SECONDS, *line.shape))
    sim = jax.jit(jax.vmap(lambda k: plume.simulate(k, SRC, xy_t, spin_up_s=40.0)))
    return plume, np.asarray(sim(jax.random.split(jax.random.key(11), RUNS)), np.float64)


def test_time_average_approaches_the_mean_plume(long_run):
    # Each run's time average is one draw; the runs are independent, so the standard error of
    # their mean is their sd / sqrt(RUNS) (a t-distribution with 15 dof: 4 SE is a 0.1 %
    # two-sided tail). Checked: the centreline decays with distance, the crosswind centroid is
    # on the mean wind axis, and the centreline matches `PuffPlume.mean` within 4 SE plus 5 %
    # for its slender-plume, small-angle approximation (the cos(meander) slowing alone is
    # meander_sd^2 / 2 = 2 %).
    plume, c = long_run
    avg = c.mean(1)  # [RUNS, 2, 51]
    centre = avg[:, :, OFFSETS == 0.0][..., 0]  # [RUNS, 2]
    se = centre.std(0, ddof=1) / math.sqrt(RUNS)
    drop = centre[:, 0] - centre[:, 1]
    assert drop.mean() > 4 * drop.std(ddof=1) / math.sqrt(RUNS)
    centroid = (avg * OFFSETS).sum(-1) / avg.sum(-1)  # [RUNS, 2]
    assert np.all(np.abs(centroid.mean(0)) < 4 * centroid.std(0, ddof=1) / math.sqrt(RUNS))
    model = np.asarray(plume.mean(SRC, jnp.asarray([[d, 0.0] for d in DISTANCES])))
    np.testing.assert_array_less(np.abs(centre.mean(0) - model), 4 * se + 0.05 * model)


def test_instantaneous_readings_are_intermittent(long_run):
    # The intermittency factor gamma (the fraction of time a reading exceeds 10 % of the local
    # mean) against its value for a straight, Gaussian instantaneous plume of sd s = puff_sd(t)
    # whose axis wanders by Y ~ N(0, meander_variance(t)): the reading at offset y0 is
    # c_peak exp(-(Y - y0)^2 / 2 s^2), c_peak / mean(y0) = (sy / s) exp(y0^2 / 2 sy^2), so
    # gamma = P(|Y - y0| < w), w = s sqrt(2 log(c_peak / (0.1 mean(y0)))). Standard error from
    # the spread over runs (4 SE) plus 0.03 for the straight-plume idealization. Readings are
    # intermittent: most readings off the axis are near zero, and the peaks far exceed the mean.
    plume, c = long_run
    mean = c.mean((0, 1))  # [2, 51]
    for i, d in enumerate(DISTANCES):
        t = d / plume.wind_speed
        s = float(plume.puff_sd(t))
        sy = float(plume.mean_sigmas(d)[0])
        sm = math.sqrt(float(plume.meander_variance(t)))
        for y0 in (0.0, round(sy)):
            j = int(np.argmin(np.abs(OFFSETS - y0)))
            peak_over_mean = sy / s * math.exp(y0**2 / (2 * sy**2))
            w = s * math.sqrt(2 * math.log(peak_over_mean / 0.1))
            predicted = stats.norm.cdf((y0 + w) / sm) - stats.norm.cdf((y0 - w) / sm)
            gamma = (c[:, :, i, j] > 0.1 * mean[i, j]).mean(1)  # [RUNS]
            se = gamma.std(ddof=1) / math.sqrt(RUNS)
            assert abs(gamma.mean() - predicted) < 4 * se + 0.03, (d, y0, gamma, predicted)
            assert gamma.mean() < 0.75
        # Occasional high readings: the top 1 % of centreline readings exceed twice the mean.
        assert np.quantile(c[:, :, i, OFFSETS == 0.0], 0.99) > 2 * mean[i, OFFSETS == 0.0][0]
    # Off axis, at 2 mean-plume sds, most readings are below 1 % of the centreline mean.
    sy40 = float(plume.mean_sigmas(40.0)[0])
    j = int(np.argmin(np.abs(OFFSETS - 2 * sy40)))
    assert np.mean(c[:, :, 1, j] < 0.01 * mean[1, OFFSETS == 0.0][0]) > 0.5


# -- jit / vmap ---------------------------------------------------------------------------------
def test_simulate_jit_and_vmap():
    # The same program with and without an outer jit, and vmap over keys and sources, agree to
    # float32 rounding (different fusion: a few ulp of ~1e-2 g/m^3 readings).
    plume = PuffPlume(max_puffs=128)
    xy_t = jnp.asarray(np.random.default_rng(0).uniform(0, 30, (20, 3, 2)), jnp.float32)
    key = jax.random.key(2)
    direct = plume.simulate(key, SRC, xy_t, 5.0)
    jitted = jax.jit(plume.simulate, static_argnums=(3, 4))
    assert direct.shape == (20, 3)
    np.testing.assert_allclose(direct, jitted(key, SRC, xy_t, 5.0, 1.0), rtol=1e-5, atol=1e-9)
    keys = jax.random.split(key, 3)
    srcs = SourceParams(jnp.asarray([0.0, 2.0, -1.0]), jnp.asarray([0.0, 1.0, 3.0]),
                        jnp.asarray([0.0, 0.5, -0.5]))
    batched = jax.jit(jax.vmap(lambda k, p: plume.simulate(k, p, xy_t, 5.0)))(keys, srcs)
    for b in range(3):
        one = jitted(keys[b], SourceParams(*(v[b] for v in srcs)), xy_t, 5.0, 1.0)
        np.testing.assert_allclose(batched[b], one, rtol=1e-5, atol=1e-9)
    assert float(jnp.max(direct)) > 0.0


def test_step_compiles_once():
    plume = PuffPlume(max_puffs=32)
    traces = []

    @jax.jit
    def step(key, state):
        traces.append(1)
        return plume.step(key, state)

    state = plume.init(jax.random.key(0), SRC)
    for t in range(3):
        state = step(jax.random.key(t), state)
    assert len(traces) == 1


def test_mean_is_zero_upwind_and_beyond_reach():
    plume = PuffPlume(max_puffs=100)  # reach 30 m
    c = plume.mean(SRC, jnp.asarray([[-5.0, 0.0], [10.0, 0.0], [29.0, 0.0], [31.0, 0.0]]))
    assert float(c[0]) == 0.0 and float(c[3]) == 0.0
    assert float(c[1]) > float(c[2]) > 0.0


# -- bad input ----------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, name", [
    ({"release_rate": 0.0}, "release_rate"),
    ({"release_rate": -1.0}, "release_rate"),
    ({"meander_sd": -0.1}, "meander_sd"),
    ({"meander_time": 0.0}, "meander_time"),
    ({"turbulence_sd": -1.0}, "turbulence_sd"),
    ({"growth": -0.1}, "growth"),
    ({"initial_sd": 0.0}, "initial_sd"),
    ({"wind_speed": 0.0}, "wind_speed"),
    ({"wind_direction": float("nan")}, "wind_direction"),
    ({"release_height": -1.0}, "release_height"),
    ({"sensor_height": -1.0}, "sensor_height"),
    ({"dt": 0.0}, "dt"),
    ({"max_puffs": 0}, "max_puffs"),
    ({"release_rate": 30.0, "max_puffs": 2}, "max_puffs"),
])
def test_bad_parameters_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        PuffPlume(**kwargs)


def test_bad_calls_name_the_argument():
    plume = PuffPlume(max_puffs=16)
    xy_t = jnp.zeros((4, 2, 2))
    with pytest.raises(TypeError, match="`max_puffs`"):
        PuffPlume(max_puffs=2.5)
    with pytest.raises(ValueError, match="`spin_up_s`"):
        plume.simulate(jax.random.key(0), SRC, xy_t, spin_up_s=0.05)
    with pytest.raises(ValueError, match="`spin_up_s`"):
        plume.simulate(jax.random.key(0), SRC, xy_t, spin_up_s=-1.0)
    with pytest.raises(ValueError, match="`interval_s`"):
        plume.simulate(jax.random.key(0), SRC, xy_t, interval_s=0.0)
    with pytest.raises(ValueError, match="`xy_t`"):
        plume.simulate(jax.random.key(0), SRC, jnp.zeros((4, 3)))
    with pytest.raises(ValueError, match="`xy_t`"):
        plume.simulate(jax.random.key(0), SRC, jnp.zeros((2,)))
    with pytest.raises(ValueError, match="`xy_t`"):
        plume.simulate(jax.random.key(0), SRC, jnp.full((4, 2, 2), jnp.nan))
    with pytest.raises(ValueError, match="`params.x`"):
        plume.init(jax.random.key(0), SourceParams(jnp.zeros(3), 0.0, 0.0))
    with pytest.raises(ValueError, match="`xy`"):
        plume.concentration(plume.init(jax.random.key(0), SRC), jnp.zeros((3, 3)))

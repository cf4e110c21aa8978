"""GaussianPlume against an independent float64 NumPy implementation of the Briggs plume."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.plumes import GaussianPlume, SourceParams

# float32 arithmetic: each factor of the plume carries a few ulp (~1e-7) of rounding and the
# exponents stay below ~20 in magnitude in these tables, so 1e-5 relative is comfortably met.
RTOL = 1e-5

# Briggs (1973), written out formula by formula (x in m), independently of the library's table.
_S = lambda x, a, b: a * x / np.sqrt(1.0 + b * x)  # a x (1 + b x)^-1/2
BRIGGS = {
    (False, "A"): (lambda x: _S(x, 0.22, 1e-4), lambda x: 0.20 * x),
    (False, "B"): (lambda x: _S(x, 0.16, 1e-4), lambda x: 0.12 * x),
    (False, "C"): (lambda x: _S(x, 0.11, 1e-4), lambda x: _S(x, 0.08, 2e-4)),
    (False, "D"): (lambda x: _S(x, 0.08, 1e-4), lambda x: _S(x, 0.06, 1.5e-3)),
    (False, "E"): (lambda x: _S(x, 0.06, 1e-4), lambda x: 0.03 * x / (1.0 + 3e-4 * x)),
    (False, "F"): (lambda x: _S(x, 0.04, 1e-4), lambda x: 0.016 * x / (1.0 + 3e-4 * x)),
    (True, "A"): (lambda x: _S(x, 0.32, 4e-4), lambda x: 0.24 * x * np.sqrt(1.0 + 1e-3 * x)),
    (True, "B"): (lambda x: _S(x, 0.32, 4e-4), lambda x: 0.24 * x * np.sqrt(1.0 + 1e-3 * x)),
    (True, "C"): (lambda x: _S(x, 0.22, 4e-4), lambda x: 0.20 * x),
    (True, "D"): (lambda x: _S(x, 0.16, 4e-4), lambda x: _S(x, 0.14, 3e-4)),
    (True, "E"): (lambda x: _S(x, 0.11, 4e-4), lambda x: _S(x, 0.08, 1.5e-3)),
    (True, "F"): (lambda x: _S(x, 0.11, 4e-4), lambda x: _S(x, 0.08, 1.5e-3)),
}
CLASSES = sorted(BRIGGS)
CLASS_IDS = [f"{'urban' if u else 'rural'}-{s}" for u, s in CLASSES]


def reference_concentration(xy, src, *, u, theta, urban, stability, release_height,
                            sensor_height, min_distance=1.0):
    """Float64 Gaussian plume with ground reflection; zero for downwind distance <= 0."""
    xy = np.asarray(xy, np.float64)
    x0, y0, log_q = (float(v) for v in src)
    dx, dy = xy[..., 0] - x0, xy[..., 1] - y0
    d = dx * math.cos(theta) + dy * math.sin(theta)
    c = -dx * math.sin(theta) + dy * math.cos(theta)
    fy, fz = BRIGGS[(urban, stability)]
    x = np.maximum(d, min_distance)
    sy, sz = fy(x), fz(x)
    z, h = sensor_height, release_height
    conc = (math.exp(log_q) / (2 * math.pi * u * sy * sz) * np.exp(-(c**2) / (2 * sy**2))
            * (np.exp(-((z - h) ** 2) / (2 * sz**2)) + np.exp(-((z + h) ** 2) / (2 * sz**2))))
    return np.where(d > 0, conc, 0.0)


def wind_frame_to_xy(src, theta, downwind, crosswind):
    """World positions (rounded to float32, as the library sees them) from wind coordinates."""
    downwind, crosswind = np.asarray(downwind, float), np.asarray(crosswind, float)
    x = src[0] + downwind * math.cos(theta) - crosswind * math.sin(theta)
    y = src[1] + downwind * math.sin(theta) + crosswind * math.cos(theta)
    return np.stack([x, y], -1).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Dispersion coefficients
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("urban", "stability"), CLASSES, ids=CLASS_IDS)
def test_sigmas_match_briggs(urban, stability):
    x = np.array([1.0, 10.0, 100.0, 1000.0, 10000.0], np.float32)
    sigma_y, sigma_z = GaussianPlume(stability=stability, urban=urban).sigmas(x)
    fy, fz = BRIGGS[(urban, stability)]
    np.testing.assert_allclose(sigma_y, fy(x.astype(np.float64)), rtol=RTOL)
    np.testing.assert_allclose(sigma_z, fz(x.astype(np.float64)), rtol=RTOL)


def test_urban_and_rural_tables_differ():
    rural = GaussianPlume(stability="D").sigmas(500.0)
    urban = GaussianPlume(stability="D", urban=True).sigmas(500.0)
    assert float(urban[0]) > float(rural[0]) and float(urban[1]) > float(rural[1])


# ---------------------------------------------------------------------------------------------
# Concentration against the reference
# ---------------------------------------------------------------------------------------------
# (downwind, crosswind) in m: centreline, off-axis, both sides, near and far.
WIND_FRAME_POINTS = np.array([
    (5.0, 0.0), (50.0, 0.0), (50.0, 3.0), (200.0, -10.0), (1000.0, 40.0), (3000.0, -120.0),
])


@pytest.mark.parametrize(("urban", "stability"), CLASSES, ids=CLASS_IDS)
def test_concentration_matches_reference(urban, stability):
    src, theta = (10.0, -5.0, 1.5), 0.3
    kwargs = dict(u=4.0, theta=theta, urban=urban, stability=stability, release_height=2.0,
                  sensor_height=1.5)
    plume = GaussianPlume(wind_speed=4.0, wind_direction=theta, stability=stability,
                          release_height=2.0, sensor_height=1.5, urban=urban)
    xy = wind_frame_to_xy(src, theta, WIND_FRAME_POINTS[:, 0], WIND_FRAME_POINTS[:, 1])
    got = plume.concentration(SourceParams(*src), xy)
    want = reference_concentration(xy, src, **kwargs)
    assert got.shape == (len(xy),)
    assert np.all(want > 0)
    np.testing.assert_allclose(got, want, rtol=RTOL)


@pytest.mark.parametrize("jit", [False, True])
def test_mean_is_concentration(jit):
    plume = GaussianPlume(stability="B")
    src = SourceParams(0.0, 0.0, 0.0)
    xy = jnp.array([[30.0, 1.0], [80.0, -4.0], [-3.0, 0.0]])
    mean = eqx.filter_jit(plume.mean) if jit else plume.mean
    np.testing.assert_allclose(mean(src, xy), plume.concentration(src, xy), rtol=RTOL)


@pytest.mark.parametrize("shape", [(), (4,), (3, 5)])
def test_output_shape(shape):
    xy = jnp.full((*shape, 2), 20.0)
    assert GaussianPlume().concentration(SourceParams(0.0, 0.0, 0.0), xy).shape == shape


@pytest.mark.parametrize("log_rate", [-3.0, 0.0, 2.5])
def test_linear_in_emission_rate(log_rate):
    plume = GaussianPlume()
    xy = jnp.array([[40.0, 2.0], [150.0, -6.0]])
    c1 = plume.concentration(SourceParams(0.0, 0.0, 0.0), xy)
    cq = plume.concentration(SourceParams(0.0, 0.0, log_rate), xy)
    np.testing.assert_allclose(cq, math.exp(log_rate) * np.asarray(c1), rtol=RTOL)


@pytest.mark.parametrize("distance", [20.0, 300.0, 2000.0])
@pytest.mark.parametrize("k", [0.5, 1.5, 3.0])
def test_crosswind_factor(distance, k):
    """C(d, c) / C(d, 0) = exp(-c^2 / (2 sy^2)) with the Briggs sigma_y, at c = k sigma_y."""
    plume = GaussianPlume(stability="C")
    src = SourceParams(0.0, 0.0, 0.0)
    sy = BRIGGS[(False, "C")][0](distance)
    crosswind = float(np.float32(k * sy))
    on, off = plume.concentration(src, jnp.array([[distance, 0.0], [distance, crosswind]]))
    np.testing.assert_allclose(off / on, math.exp(-(crosswind**2) / (2 * sy**2)), rtol=RTOL)


@pytest.mark.parametrize(("urban", "stability"), [(False, "A"), (False, "D"), (True, "F")])
@pytest.mark.parametrize("distance", [30.0, 500.0])
def test_ground_level_release_centreline(urban, stability, distance):
    """H = z = 0: the two images coincide, C = Q / (pi u sy sz) on the centreline."""
    plume = GaussianPlume(wind_speed=2.0, stability=stability, urban=urban, release_height=0.0,
                          sensor_height=0.0)
    got = plume.concentration(SourceParams(0.0, 0.0, 0.0), jnp.array([distance, 0.0]))
    fy, fz = BRIGGS[(urban, stability)]
    np.testing.assert_allclose(got, 1.0 / (math.pi * 2.0 * fy(distance) * fz(distance)),
                               rtol=RTOL)


@pytest.mark.parametrize("height", [1.0, 5.0, 20.0])
@pytest.mark.parametrize("distance", [50.0, 400.0])
def test_ground_reflection(height, distance):
    """Sensor at the release height: direct term 1, image term exp(-2 H^2 / sz^2)."""
    plume = GaussianPlume(stability="D", release_height=height, sensor_height=height)
    got = plume.concentration(SourceParams(0.0, 0.0, 0.0), jnp.array([distance, 0.0]))
    fy, fz = BRIGGS[(False, "D")]
    sy, sz = fy(distance), fz(distance)
    direct = 1.0 / (2 * math.pi * 3.0 * sy * sz)
    np.testing.assert_allclose(got, direct * (1.0 + math.exp(-2 * height**2 / sz**2)), rtol=RTOL)


def test_vertical_factor():
    """Moving the sensor from z1 to z2 scales C by the ratio of the reflected vertical factors."""
    fz = BRIGGS[(False, "D")][1]
    sz, h = fz(100.0), 3.0
    vertical = lambda z: math.exp(-((z - h) ** 2) / (2 * sz**2)) + math.exp(
        -((z + h) ** 2) / (2 * sz**2))
    src, xy = SourceParams(0.0, 0.0, 0.0), jnp.array([100.0, 0.0])
    c1 = GaussianPlume(release_height=h, sensor_height=0.5).concentration(src, xy)
    c2 = GaussianPlume(release_height=h, sensor_height=6.0).concentration(src, xy)
    np.testing.assert_allclose(c2 / c1, vertical(6.0) / vertical(0.5), rtol=RTOL)


# ---------------------------------------------------------------------------------------------
# Wind direction and upwind
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("theta", [math.pi / 2, math.pi, -math.pi / 2, 2.0, -2.7])
def test_wind_rotation(theta):
    """Rotating the wind rotates the plume: the plume is carried towards ``wind_direction``."""
    src = (3.0, -2.0, 0.0)
    d, c = np.array([10.0, 60.0, 250.0, 250.0]), np.array([0.0, 2.0, -8.0, 15.0])
    ref = GaussianPlume(wind_direction=0.0).concentration(
        SourceParams(*src), wind_frame_to_xy(src, 0.0, d, c))
    rotated = GaussianPlume(wind_direction=theta).concentration(
        SourceParams(*src), wind_frame_to_xy(src, theta, d, c))
    np.testing.assert_allclose(rotated, ref, rtol=RTOL)


def test_wind_towards_plus_y():
    plume = GaussianPlume(wind_direction=math.pi / 2)
    src = SourceParams(0.0, 0.0, 0.0)
    north, south, east = plume.concentration(src, jnp.array([[0.0, 100.0], [0.0, -100.0],
                                                             [100.0, 0.0]]))
    assert float(north) > 0
    assert float(south) == 0.0
    assert float(east) == 0.0  # 100 m crosswind at the source: underflows


@pytest.mark.parametrize("xy", [(-1e-3, 0.0), (-5.0, 0.0), (-200.0, 3.0), (0.0, 0.0),
                                (0.0, 5.0), (0.0, -5.0), (-1e6, 0.0)])
def test_zero_upwind(xy):
    plume = GaussianPlume(wind_direction=0.0, release_height=0.0, sensor_height=0.0)
    assert float(plume.concentration(SourceParams(0.0, 0.0, 5.0), jnp.array(xy))) == 0.0


def test_clamped_within_min_distance():
    """Downwind closer than ``min_distance`` the plume is evaluated at ``min_distance``."""
    plume = GaussianPlume(release_height=0.0, sensor_height=0.0, min_distance=2.0)
    src = SourceParams(0.0, 0.0, 0.0)
    near = plume.concentration(src, jnp.array([[1e-4, 0.1], [0.5, 0.1], [1.999, 0.1]]))
    at = plume.concentration(src, jnp.array([2.0, 0.1]))
    np.testing.assert_allclose(near, np.full(3, float(at)), rtol=RTOL)
    assert np.all(np.isfinite(near))


# ---------------------------------------------------------------------------------------------
# Gradients (finite everywhere: tests/plumes/test_plumes.py)
# ---------------------------------------------------------------------------------------------
def test_gradient_matches_finite_difference():
    """The gradient w.r.t. the source position agrees with central differences (float64)."""
    with jax.enable_x64(True):
        plume = GaussianPlume(stability="D")
        xy = jnp.array([[60.0, 3.0], [140.0, -5.0]], dtype=jnp.float64)
        f = jax.jit(lambda p: jnp.sum(plume.concentration(SourceParams(*p), xy)))
        p0 = jnp.array([1.0, -0.5, 0.3], dtype=jnp.float64)
        grad = np.asarray(jax.grad(f)(p0))
        eps = 1e-5
        fd = np.array([(f(p0.at[i].add(eps)) - f(p0.at[i].add(-eps))) / (2 * eps)
                       for i in range(3)])
        # Central differences have O(eps^2) truncation error: 1e-6 relative is loose enough.
        np.testing.assert_allclose(grad, fd, rtol=1e-6)


def test_vmap_over_sources_matches_loop():
    plume = GaussianPlume(wind_direction=0.4, stability="C")
    sources = SourceParams(jnp.array([0.0, 5.0, -10.0, 2.0]), jnp.array([0.0, -3.0, 4.0, 1.0]),
                           jnp.array([0.0, 1.0, -0.5, 2.0]))
    xy = jnp.array([[50.0, 20.0], [120.0, 40.0], [-5.0, 0.0]])
    batched = jax.vmap(plume.concentration, in_axes=(0, None))(sources, xy)
    looped = np.stack([plume.concentration(SourceParams(*(f[i] for f in sources)), xy)
                       for i in range(4)])
    assert batched.shape == (4, 3)
    np.testing.assert_allclose(batched, looped, rtol=RTOL)


def test_vmap_over_wind_direction():
    """Numeric fields are pytree leaves: a plume can be vmapped over its wind direction."""
    thetas = jnp.array([0.0, math.pi / 2, math.pi])
    plumes = jax.vmap(lambda t: GaussianPlume(wind_direction=t))(thetas)
    conc = eqx.filter_vmap(lambda p: p.concentration(SourceParams(0.0, 0.0, 0.0),
                                                     jnp.array([0.0, 100.0])))(plumes)
    assert float(conc[0]) == 0.0 and float(conc[1]) > 0 and float(conc[2]) == 0.0


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("kwargs", "name"), [
    (dict(stability="G"), "stability"),
    (dict(stability="d"), "stability"),
    (dict(stability=4), "stability"),
    (dict(wind_speed=0.0), "wind_speed"),
    (dict(wind_speed=-1.0), "wind_speed"),
    (dict(wind_speed=float("nan")), "wind_speed"),
    (dict(wind_direction=float("inf")), "wind_direction"),
    (dict(release_height=-1.0), "release_height"),
    (dict(sensor_height=-0.5), "sensor_height"),
    (dict(min_distance=0.0), "min_distance"),
    (dict(min_distance=-2.0), "min_distance"),
])
def test_invalid_arguments(kwargs, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        GaussianPlume(**kwargs)


def test_urban_must_be_bool():
    with pytest.raises(TypeError, match="`urban`"):
        GaussianPlume(urban="yes")


@pytest.mark.parametrize("shape", [(3,), (4, 3), (2, 1)])
def test_xy_trailing_axis(shape):
    with pytest.raises(ValueError, match="`xy`"):
        GaussianPlume().concentration(SourceParams(0.0, 0.0, 0.0), jnp.zeros(shape))


def test_upwind_taper_is_a_smooth_onset():
    sharp = GaussianPlume(wind_speed=3.0, stability="C")
    smooth = GaussianPlume(wind_speed=3.0, stability="C", upwind_taper=2.0)
    src = SourceParams(0.0, 0.0, 0.0)
    d = jnp.array([-1.0, 0.5, 1.0, 1.5, 2.0, 10.0])
    xy = jnp.stack([d, jnp.zeros_like(d)], -1)
    c0, c1 = sharp.concentration(src, xy), smooth.concentration(src, xy)
    t = np.clip(np.asarray(d) / 2.0, 0, 1)
    np.testing.assert_allclose(c1, c0 * t**2 * (3 - 2 * t), rtol=1e-6)
    assert float(c1[0]) == 0.0 and float(c1[-1]) == float(c0[-1])
    # The onset is continuous at d = 0 (the sharp plume jumps there) and differentiable.
    eps = jnp.array([[1e-3, 0.0], [-1e-3, 0.0]])
    assert float(smooth.concentration(src, eps)[0]) < 1e-5 * float(sharp.concentration(src, eps)[0])
    g = jax.grad(lambda x: smooth.concentration(SourceParams(x, 0.0, 0.0), jnp.array([0.5, 0.0])))
    assert np.isfinite(float(g(0.0))) and np.isfinite(float(g(0.5)))
    with pytest.raises(ValueError, match="upwind_taper"):
        GaussianPlume(upwind_taper=-1.0)


# -- a meandering wind direction ----------------------------------------------------------------
def test_meander_widens_the_plume_and_keeps_its_mass():
    src = SourceParams(0.0, 0.0, 0.0)
    narrow = GaussianPlume(3.0, 0.0, "C")
    wide = GaussianPlume(3.0, 0.0, "C", wind_direction_sd=0.15, wind_direction_time=30.0)
    c = np.linspace(-80.0, 80.0, 4001, dtype=np.float32)
    for d in (20.0, 50.0, 80.0):
        xy = jnp.stack([jnp.full(c.shape, d), jnp.asarray(c)], -1)
        a, b = np.asarray(narrow.concentration(src, xy)), np.asarray(wide.concentration(src, xy))
        # the crosswind integral (the flux through the cross-section, / u) is the same: the
        # meander spreads the plume, it does not add or remove material (Riemann sum on a
        # 0.04 m grid, at most 1e-4 relative error against a sigma of >= 2 m)
        np.testing.assert_allclose(b.sum(), a.sum(), rtol=1e-4)
        assert b.max() < a.max()
        sy0, sy1 = float(narrow.sigmas(d)[0]), float(wide.sigmas(d)[0])
        np.testing.assert_allclose(sy1**2, sy0**2 + float(wide.meander_variance(d)), rtol=1e-5)


def test_meander_variance_is_taylors():
    # against the puff world's own formula (written in time, not distance: the same Taylor
    # (1921) variance of an Ornstein-Uhlenbeck direction's integral), and its two limits
    from infomarl.plumes import PuffPlume

    puff = PuffPlume()
    plume = GaussianPlume(puff.wind_speed, 0.0, "C", wind_direction_sd=puff.meander_sd,
                          wind_direction_time=puff.meander_time)
    d = jnp.array([0.0, 1e-3, 0.5, 10.0, 90.0, 1000.0])
    np.testing.assert_allclose(plume.meander_variance(d),
                               puff.meander_variance(d / puff.wind_speed), rtol=1e-5, atol=1e-9)
    short = GaussianPlume(3.0, 0.0, "C", wind_direction_sd=0.15)  # T = inf: (sd d)^2
    np.testing.assert_allclose(short.meander_variance(d), (0.15 * d) ** 2, rtol=1e-6)
    # long times: 2 (u s T)^2 (t / T - 1), a random walk of the crosswind offset
    far = plume.meander_variance(1e5)
    np.testing.assert_allclose(far, 2 * (3.0 * 0.15 * 30.0) ** 2 * (1e5 / 90.0 - 1), rtol=1e-4)
    assert float(GaussianPlume(3.0).meander_variance(50.0)) == 0.0


def test_meander_gradient_is_finite_near_the_source():
    plume = GaussianPlume(3.0, 0.0, "C", wind_direction_sd=0.2, wind_direction_time=20.0)
    xy = jnp.array([[0.5, 0.1], [1.0 + 1e-4, 0.0], [30.0, 2.0]])
    g = jax.grad(lambda x: plume.concentration(SourceParams(x, 0.0, 0.0), xy).sum())(0.0)
    assert np.isfinite(float(g))


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"wind_direction_sd": -0.1}, "wind_direction_sd"),
    ({"wind_direction_time": 0.0}, "wind_direction_time"),
    ({"wind_direction_time": -5.0}, "wind_direction_time"),
])
def test_meander_invalid_arguments(kwargs, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        GaussianPlume(3.0, **kwargs)

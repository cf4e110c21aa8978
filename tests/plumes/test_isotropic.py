"""IsotropicPlume (Vergassola et al. 2007) and its K0 against float64 SciPy references."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special as ss

from infomarl.plumes import IsotropicPlume, SourceParams
from infomarl.plumes.isotropic import k0, log_k0

RTOL = 1e-5
TINY32 = np.finfo(np.float32).tiny  # smallest normal float32, ~1.2e-38


def f32(x):
    """The float32 value the library sees, as float64 (references are evaluated there)."""
    return np.asarray(x, np.float32).astype(np.float64)


def reference_log_rate(xy, src, *, diffusivity, lifetime, wind_speed, wind_direction,
                       detector_radius, dim):
    """Float64 log hit rate of the infotaxis model, with r clamped to >= the detector radius."""
    xy = np.asarray(xy, np.float64)
    x0, y0, log_r = (float(v) for v in src)
    d, tau, v, a = diffusivity, lifetime, wind_speed, detector_radius
    lam = math.sqrt(d * tau / (1 + v**2 * tau / (4 * d)))
    dx, dy = xy[..., 0] - x0, xy[..., 1] - y0
    r = np.maximum(np.hypot(dx, dy), a)
    u = dx * math.cos(wind_direction) + dy * math.sin(wind_direction)
    if dim == 2:
        # log K0(x) = log(k0e(x)) - x: no underflow for large x.
        shape = np.log(ss.k0e(r / lam)) - r / lam - math.log(math.log(lam / a))
    else:
        shape = math.log(a) - np.log(r) - r / lam
    return log_r + u * v / (2 * d) + shape


# ---------------------------------------------------------------------------------------------
# K0
# ---------------------------------------------------------------------------------------------
def test_k0_matches_scipy():
    x = f32(np.logspace(-6, 2, 801))
    want = ss.k0(x)
    got = np.asarray(k0(jnp.asarray(x, jnp.float32)), np.float64)
    normal = want > TINY32  # below the float32 normal range K0 underflows (x > ~87)
    assert normal.sum() > 700
    np.testing.assert_allclose(got[normal], want[normal], rtol=RTOL)
    assert np.all(got[~normal] < 1e-37)


def test_log_k0_matches_scipy():
    x = f32(np.logspace(-6, 4, 1001))
    want = np.log(ss.k0e(x)) - x
    got = np.asarray(log_k0(jnp.asarray(x, jnp.float32)), np.float64)
    # log K0 ~ -x is stored in float32 with absolute spacing ~6e-8 |log K0|, so the error is
    # relative to max(1, |log K0|); 1e-5 of that is the same 1e-5 relative error in K0 for
    # |log K0| <= 1.
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=RTOL)
    np.testing.assert_array_less(np.abs(got - want), RTOL * np.maximum(1.0, np.abs(want)))


@pytest.mark.parametrize("x", [1e-6, 1e-2, 0.5, 1.999, 2.0, 2.001, 10.0, 50.0])
def test_k0_gradient(x):
    """d K0 / dx = -K1(x); d log K0 / dx = -K1 / K0."""
    xf = f32(x)
    np.testing.assert_allclose(jax.grad(k0)(jnp.float32(x)), -ss.k1(xf), rtol=RTOL)
    np.testing.assert_allclose(jax.grad(log_k0)(jnp.float32(x)), -ss.k1e(xf) / ss.k0e(xf),
                               rtol=RTOL)


@pytest.mark.parametrize("x", [1e-30, 1e4, 1e30])
def test_log_k0_finite_gradient_at_extremes(x):
    assert np.isfinite(log_k0(jnp.float32(x)))
    assert np.isfinite(jax.grad(log_k0)(jnp.float32(x)))


# ---------------------------------------------------------------------------------------------
# Hit rate against the formulas
# ---------------------------------------------------------------------------------------------
# (diffusivity m^2/s, lifetime s, wind speed m/s, wind direction rad, detector radius m):
# the paper's defaults, weak wind, no wind, strong wind (short correlation length).
PLUME_CASES = [
    dict(diffusivity=1.0, lifetime=2500.0, wind_speed=1.0, wind_direction=0.0,
         detector_radius=1.0),
    dict(diffusivity=0.5, lifetime=100.0, wind_speed=0.2, wind_direction=1.0,
         detector_radius=0.1),
    dict(diffusivity=2.0, lifetime=500.0, wind_speed=0.0, wind_direction=0.0,
         detector_radius=0.5),
    dict(diffusivity=1.0, lifetime=50.0, wind_speed=3.0, wind_direction=-2.0,
         detector_radius=0.2),
]
CASE_IDS = ["paper", "weak_wind", "no_wind", "strong_wind"]


def polar_points(src, radii, angles):
    r, t = np.meshgrid(radii, angles)
    xy = np.stack([src[0] + r * np.cos(t), src[1] + r * np.sin(t)], -1).reshape(-1, 2)
    return xy.astype(np.float32)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("case", PLUME_CASES, ids=CASE_IDS)
def test_hit_rate_matches_formula(case, dim):
    src = (4.0, -3.0, 1.2)
    plume = IsotropicPlume(**case, dim=dim)
    # Radii inside the detector (clamped), on its edge, and out to 12 m, in six directions.
    a = case["detector_radius"]
    xy = polar_points(src, [0.5 * a, a, 1.5 * a, 3.0, 7.0, 12.0], np.linspace(0, 5.5, 6))
    want = reference_log_rate(xy, src, **case, dim=dim)
    got_log = plume.log_hit_rate(SourceParams(*src), xy)
    got = plume.hit_rate(SourceParams(*src), xy)
    # 1e-5 relative in the rate is 1e-5 absolute in its log. The log is a sum of terms of up
    # to ~40 in magnitude (r / lambda = 12 / 0.33 in the strong-wind case), each rounded to
    # float32 (half-spacing 1.9e-6 at 32), so a few roundings stay below 1e-5.
    np.testing.assert_allclose(got_log, want, atol=RTOL, rtol=0)
    np.testing.assert_allclose(got, np.exp(want), rtol=RTOL)
    np.testing.assert_allclose(plume.mean(SourceParams(*src), xy), got, rtol=RTOL)


def test_hit_rate_with_scipy_k0_directly():
    """The 2-D rate at a few points, written with scipy.special.k0 itself (no log space)."""
    d, tau, v, a = 1.0, 2500.0, 1.0, 1.0
    lam = math.sqrt(d * tau / (1 + v**2 * tau / (4 * d)))
    xy = np.array([[3.0, 0.0], [-3.0, 0.0], [0.0, 6.0], [10.0, -2.0]])
    u = xy[:, 0]  # wind along +x, source at the origin
    want = (math.exp(0.5) / math.log(lam / a) * np.exp(u * v / (2 * d))
            * ss.k0(np.hypot(xy[:, 0], xy[:, 1]) / lam))
    got = IsotropicPlume().hit_rate(SourceParams(0.0, 0.0, 0.5), jnp.asarray(xy, jnp.float32))
    np.testing.assert_allclose(got, want, rtol=RTOL)


def test_correlation_length():
    plume = IsotropicPlume(diffusivity=0.7, lifetime=300.0, wind_speed=0.4)
    want = math.sqrt(0.7 * 300.0 / (1 + 0.4**2 * 300.0 / (4 * 0.7)))
    np.testing.assert_allclose(plume.correlation_length, want, rtol=RTOL)


@pytest.mark.parametrize("dim", [2, 3])
def test_inside_detector_clamped(dim):
    """Within the detector radius r is clamped to a; only the wind factor still varies."""
    plume = IsotropicPlume(wind_speed=0.0, detector_radius=0.5, dim=dim)
    src = SourceParams(1.0, 1.0, 0.0)
    inside = plume.hit_rate(src, jnp.array([[1.0, 1.0], [1.2, 1.1], [0.7, 1.0]]))
    edge = plume.hit_rate(src, jnp.array([1.5, 1.0]))
    np.testing.assert_allclose(inside, np.full(3, float(edge)), rtol=RTOL)


# ---------------------------------------------------------------------------------------------
# Wind direction
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("theta", [0.0, math.pi / 2, 2.5, -1.0])
@pytest.mark.parametrize("distance", [2.0, 6.0])
def test_downwind_gets_more_hits(theta, distance, dim):
    """Points at +-distance along the wind: ratio exp(2 u V / (2 D)) = exp(distance V / D)."""
    plume = IsotropicPlume(diffusivity=1.5, lifetime=400.0, wind_speed=0.5, wind_direction=theta,
                           detector_radius=0.5, dim=dim)
    e = np.array([math.cos(theta), math.sin(theta)])
    down, up = plume.hit_rate(SourceParams(0.0, 0.0, 0.0),
                              jnp.asarray(np.stack([distance * e, -distance * e]), jnp.float32))
    assert float(down) > float(up)
    np.testing.assert_allclose(down / up, math.exp(distance * 0.5 / 1.5), rtol=RTOL)


def test_paper_convention_wind_along_minus_y():
    """The paper's factor exp((y0 - y) V / 2D) is wind_direction = -pi/2 (blowing towards -y)."""
    d, tau, v, a = 1.0, 2500.0, 1.0, 1.0
    lam = math.sqrt(d * tau / (1 + v**2 * tau / (4 * d)))
    x0, y0 = 2.0, 5.0
    xy = np.array([[2.0, 1.0], [2.0, 9.0], [6.0, 5.0], [-1.0, 2.0]])
    r = np.hypot(xy[:, 0] - x0, xy[:, 1] - y0)
    want = 1.0 / math.log(lam / a) * np.exp((y0 - xy[:, 1]) * v / (2 * d)) * ss.k0(r / lam)
    plume = IsotropicPlume(wind_direction=-math.pi / 2)
    got = plume.hit_rate(SourceParams(x0, y0, 0.0), jnp.asarray(xy, jnp.float32))
    np.testing.assert_allclose(got, want, rtol=RTOL)
    assert float(got[0]) > float(got[1])  # downwind (smaller y) beats upwind


def test_no_wind_is_isotropic():
    plume = IsotropicPlume(wind_speed=0.0)
    xy = polar_points((0.0, 0.0), [4.0], np.linspace(0, 6, 7))
    rate = plume.hit_rate(SourceParams(0.0, 0.0, 0.0), xy)
    np.testing.assert_allclose(rate, np.full(7, float(rate[0])), rtol=RTOL)


# ---------------------------------------------------------------------------------------------
# Overflow and batching (finite values and gradients everywhere: tests/plumes/test_plumes.py)
# ---------------------------------------------------------------------------------------------
def test_far_downwind_no_overflow():
    """Strong wind: exp(u V / 2D) alone overflows float32 (e^150), the log-space rate does not."""
    case = dict(diffusivity=1.0, lifetime=100.0, wind_speed=6.0, wind_direction=0.0,
                detector_radius=0.05)
    plume = IsotropicPlume(**case)
    xy = np.array([[50.0, 0.0], [50.0, 0.5], [100.0, 0.0]], np.float32)
    got = plume.log_hit_rate(SourceParams(0.0, 0.0, 0.0), xy)
    want = reference_log_rate(xy, (0.0, 0.0, 0.0), **case, dim=2)
    assert np.all(np.isfinite(plume.hit_rate(SourceParams(0.0, 0.0, 0.0), xy)))
    # Here the log is the difference of terms of ~300 (u V / 2D and r / lambda); float32
    # spacing at 300 is 3e-5, and a few such roundings enter: allow 8 ulp of 300.
    np.testing.assert_allclose(got, want, rtol=0, atol=8 * np.spacing(np.float32(300.0)))


def test_vmap_over_sources_matches_loop():
    plume = IsotropicPlume(wind_direction=0.7)
    sources = SourceParams(jnp.array([0.0, 5.0, -10.0]), jnp.array([0.0, -3.0, 4.0]),
                           jnp.array([0.0, 1.0, -0.5]))
    xy = jnp.array([[5.0, 2.0], [12.0, 4.0], [-5.0, 0.0], [0.0, 0.0]])
    batched = jax.vmap(plume.hit_rate, in_axes=(0, None))(sources, xy)
    looped = np.stack([plume.hit_rate(SourceParams(*(f[i] for f in sources)), xy)
                       for i in range(3)])
    assert batched.shape == (3, 4)
    np.testing.assert_allclose(batched, looped, rtol=RTOL)


@pytest.mark.parametrize("jit", [False, True])
def test_jit_matches_eager(jit):
    plume = IsotropicPlume(dim=3)
    src = SourceParams(1.0, 2.0, 0.3)
    xy = jnp.array([[[3.0, 2.0], [1.0, 6.0]], [[-4.0, 2.0], [1.0, 2.0]]])
    fn = eqx.filter_jit(plume.hit_rate) if jit else plume.hit_rate
    out = fn(src, xy)
    assert out.shape == (2, 2)
    np.testing.assert_allclose(out, plume.hit_rate(src, xy), rtol=RTOL)


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("kwargs", "name"), [
    (dict(diffusivity=0.0), "diffusivity"),
    (dict(diffusivity=-1.0), "diffusivity"),
    (dict(lifetime=0.0), "lifetime"),
    (dict(lifetime=float("inf")), "lifetime"),
    (dict(detector_radius=0.0), "detector_radius"),
    (dict(detector_radius=-0.5), "detector_radius"),
    (dict(wind_speed=-1.0), "wind_speed"),
    (dict(wind_direction=float("nan")), "wind_direction"),
    (dict(dim=1), "dim"),
    (dict(dim=4), "dim"),
    (dict(dim=2.0), "dim"),
    # dim=2 needs ln(lambda / a) > 0; the default lambda is ~2.0 m.
    (dict(detector_radius=2.5), "detector_radius"),
])
def test_invalid_arguments(kwargs, name):
    with pytest.raises(ValueError, match=f"`{name}`"):
        IsotropicPlume(**kwargs)


def test_large_detector_allowed_in_3d():
    assert np.isfinite(IsotropicPlume(detector_radius=2.5, dim=3).hit_rate(
        SourceParams(0.0, 0.0, 0.0), jnp.array([5.0, 0.0])))


@pytest.mark.parametrize("shape", [(3,), (4, 1)])
def test_xy_trailing_axis(shape):
    with pytest.raises(ValueError, match="`xy`"):
        IsotropicPlume().hit_rate(SourceParams(0.0, 0.0, 0.0), jnp.zeros(shape))


def test_batched_fields_vmap():
    """Numeric fields are pytree leaves: a batch of plumes is validated and vmapped."""
    plumes = IsotropicPlume(diffusivity=jnp.array([1.0, 2.0]), wind_speed=jnp.array([0.5, 1.0]))
    rate = eqx.filter_vmap(lambda p: p.hit_rate(SourceParams(0.0, 0.0, 0.0),
                                                jnp.array([3.0, 0.0])))(plumes)
    singles = [IsotropicPlume(diffusivity=d, wind_speed=v).hit_rate(
        SourceParams(0.0, 0.0, 0.0), jnp.array([3.0, 0.0])) for d, v in ((1.0, 0.5), (2.0, 1.0))]
    np.testing.assert_allclose(rate, singles, rtol=RTOL)
    with pytest.raises(ValueError, match="`detector_radius`"):
        IsotropicPlume(detector_radius=jnp.array([0.5, 3.0]))

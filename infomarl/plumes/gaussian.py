"""Steady point-source Gaussian plume with ground reflection and Briggs dispersion."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infomarl._validation import (
    as_float_array,
    check_finite,
    check_positive,
    check_shape_last,
    is_concrete,
)
from infomarl.plumes.base import AbstractPlume
from infomarl.plumes.source import SourceParams
from infomarl.types import Array, ArrayLike

__all__ = ["GaussianPlume", "STABILITY_CLASSES", "taylor_meander_variance"]

#: Pasquill-Gifford stability classes, from very unstable (``"A"``) to moderately stable (``"F"``).
STABILITY_CLASSES = ("A", "B", "C", "D", "E", "F")

# Briggs (1973) dispersion coefficients, downwind distance x in metres:
#   sigma_y = ay * x * (1 + by * x) ** -0.5
#   sigma_z = az * x * (1 + bz * x) ** pz
# as (ay, by, az, bz, pz). Rural: open country; urban: rough, built-up terrain.
_BRIGGS_RURAL = {
    "A": (0.22, 0.0001, 0.20, 0.0, 0.0),
    "B": (0.16, 0.0001, 0.12, 0.0, 0.0),
    "C": (0.11, 0.0001, 0.08, 0.0002, -0.5),
    "D": (0.08, 0.0001, 0.06, 0.0015, -0.5),
    "E": (0.06, 0.0001, 0.03, 0.0003, -1.0),
    "F": (0.04, 0.0001, 0.016, 0.0003, -1.0),
}
_BRIGGS_URBAN = {
    "A": (0.32, 0.0004, 0.24, 0.001, 0.5),
    "B": (0.32, 0.0004, 0.24, 0.001, 0.5),
    "C": (0.22, 0.0004, 0.20, 0.0, 0.0),
    "D": (0.16, 0.0004, 0.14, 0.0003, -0.5),
    "E": (0.11, 0.0004, 0.08, 0.0015, -0.5),
    "F": (0.11, 0.0004, 0.08, 0.0015, -0.5),
}



def _power(base: Array, exponent: float) -> Array:
    """``base ** exponent`` for the static Briggs exponents, without a general ``pow``."""
    if exponent == 0.0:
        return jnp.ones_like(base)
    if exponent == -0.5:
        return jax.lax.rsqrt(base)
    if exponent == 0.5:
        return jnp.sqrt(base)
    if exponent == -1.0:
        return 1.0 / base
    return base**exponent


def taylor_meander_variance(distance: ArrayLike, wind_speed, direction_sd,
                            direction_time) -> Array:
    """Crosswind variance (m^2) at ``distance`` (m, >= 0) downwind of a release carried by a
    wind of speed ``wind_speed`` (m/s) whose direction is an Ornstein-Uhlenbeck process of sd
    ``direction_sd`` (rad) and integral time scale ``direction_time`` (s; ``inf``: the
    short-time limit). Taylor (1921) in the small-angle limit: ``(s d)^2 h(d / (u T))``,
    ``h(t) = 2 (t - 1 + exp(-t)) / t^2`` (``1 - t/3 + t^2/12`` near 0, where the difference
    would cancel), i.e. ``2 (u s T)^2 (t - 1 + exp(-t))`` at travel time ``t T``."""
    d = jnp.asarray(distance)
    t = d / (wind_speed * direction_time)
    small = t < 1e-2
    safe = jnp.where(small, 1.0, t)
    h = jnp.where(small, 1.0 - t / 3.0 + t * t / 12.0,
                  2.0 * (safe - 1.0 + jnp.exp(-safe)) / (safe * safe))
    return (direction_sd * d) ** 2 * h


def _check(name: str, value, *, allow_zero: bool) -> None:
    if is_concrete(value):
        check_positive(name, value, allow_zero=allow_zero)


class GaussianPlume(AbstractPlume):
    """Steady-state Gaussian plume of a continuous point release, reflected at the ground.

    The mean concentration at a sensor a downwind distance ``d`` and crosswind offset ``c``
    from the source is

    ``C = Q / (2 pi u sy sz) exp(-c^2 / (2 sy^2))
    [exp(-(z - H)^2 / (2 sz^2)) + exp(-(z + H)^2 / (2 sz^2))]``

    with ``Q = exp(params.log_rate)`` (g/s), ``u = wind_speed`` (m/s), ``z = sensor_height``,
    ``H = release_height`` (m), and ``sy, sz = sigmas(d)`` the Briggs (1973) dispersion
    coefficients of the stability class (rural or urban table). The concentration is exactly
    zero upwind and crosswind of the source (``d <= 0``). Within ``min_distance`` downwind of
    the source the plume is evaluated at ``d = min_distance``: this keeps the concentration
    bounded at the source, where the point-source model is singular.

    Everything is computed in log space and behind double ``where`` guards, so values and
    ``jax.grad`` (with respect to the source, the positions and the numeric fields) are finite
    everywhere: at the source, upwind, on the boundary ``d = 0`` and far away.

    Args:
        wind_speed: mean wind speed ``u`` (m/s, > 0).
        wind_direction: direction the wind blows **towards** (radians, counter-clockwise from
            the +x axis): ``0`` carries the plume along +x, ``pi / 2`` along +y. Note that this
            is the mathematical convention, not the meteorological "wind from" bearing.
        stability: Pasquill-Gifford stability class, one of ``"A"`` ... ``"F"`` (upper case).
            Static.
        release_height: effective release height ``H`` above ground (m, >= 0).
        sensor_height: sensor height ``z`` above ground (m, >= 0).
        urban: use the Briggs urban coefficients instead of the rural (open country) ones.
            Static.
        min_distance: downwind distance (m, > 0) below which the plume is evaluated at
            ``min_distance``.
        upwind_taper: width ``w`` (m, >= 0) of a smooth onset of the plume at the source. With
            ``w = 0`` (default) the concentration jumps from its value at ``min_distance`` to
            exactly zero as a sensor crosses from downwind to upwind of the source: a sharp
            edge of the likelihood in the source position, on which gradient-based samplers
            (NUTS, HMC moves) diverge. With ``w > 0`` the concentration is multiplied by the
            smoothstep ``s(t) = t^2 (3 - 2 t)``, ``t = clip(downwind / w, 0, 1)``: still exactly
            zero upwind, unchanged beyond ``w`` downwind, continuously differentiable in
            between. A modelling choice (it changes the likelihood within ``w`` of the source):
            keep ``w`` well below the posterior's spread in the downwind direction.
        wind_direction_sd: standard deviation ``s`` (rad, >= 0) of a wind direction that
            turns around its mean more than the stability class assumes (a meandering wind,
            read off a wind vane): the plume's crosswind variance grows by Taylor's
            ``(s d)^2 h(d / (u T))``, ``h(t) = 2 (t - 1 + exp(-t)) / t^2`` (1 for ``t -> 0``),
            the spread of a direction with integral time scale ``T``. ``0`` (default): the
            Briggs ``sigma_y`` alone. A time average over the meander: pair it with a sensor
            that expects intermittent readings (:class:`~infomarl.plumes.IntermittentSensor`).
        wind_direction_time: the wind direction's integral time scale ``T`` (s, > 0);
            ``inf`` (default) is the short-time limit, ``(s d)^2``.

    Example:
        >>> import jax.numpy as jnp
        >>> plume = GaussianPlume(wind_speed=3.0, wind_direction=0.0, stability="D")
        >>> src = SourceParams(x=0.0, y=0.0, log_rate=0.0)
        >>> c = plume.concentration(src, jnp.array([[100.0, 0.0], [-100.0, 0.0]]))
        >>> c.shape, bool(c[0] > 0), float(c[1])
        ((2,), True, 0.0)
    """

    wind_speed: float | Array = 3.0
    wind_direction: float | Array = 0.0
    stability: str = eqx.field(default="D", static=True)
    release_height: float | Array = 2.0
    sensor_height: float | Array = 1.0
    urban: bool = eqx.field(default=False, static=True)
    min_distance: float | Array = 1.0
    upwind_taper: float | Array = 0.0
    wind_direction_sd: float | Array = 0.0
    wind_direction_time: float | Array = math.inf

    def __check_init__(self):
        if not isinstance(self.stability, str) or self.stability not in STABILITY_CLASSES:
            raise ValueError(
                f"`stability` must be one of {', '.join(STABILITY_CLASSES)} (upper case), "
                f"got {self.stability!r}")
        if not isinstance(self.urban, bool | np.bool_):
            raise TypeError(f"`urban` must be a bool, got {type(self.urban).__name__}")
        _check("wind_speed", self.wind_speed, allow_zero=False)
        if is_concrete(self.wind_direction):
            check_finite("wind_direction", self.wind_direction)
        _check("release_height", self.release_height, allow_zero=True)
        _check("sensor_height", self.sensor_height, allow_zero=True)
        _check("min_distance", self.min_distance, allow_zero=False)
        _check("upwind_taper", self.upwind_taper, allow_zero=True)
        _check("wind_direction_sd", self.wind_direction_sd, allow_zero=True)
        if is_concrete(self.wind_direction_time) and not bool(
                np.all(np.asarray(self.wind_direction_time) > 0)):
            raise ValueError("`wind_direction_time` must be > 0 (s; inf for the short-time "
                             f"limit), got {self.wind_direction_time!r}")

    def sigmas(self, downwind_distance: ArrayLike) -> tuple[Array, Array]:
        """Horizontal and vertical dispersion coefficients: Briggs (1973), plus the meander.

        Args:
            downwind_distance: downwind distance from the source ``x`` (m, > 0), any shape.
                Not clamped: :meth:`concentration` clamps to ``min_distance`` before calling.

        Returns:
            ``(sigma_y, sigma_z)`` in metres, each of the shape of ``downwind_distance``;
            ``sigma_y`` includes :meth:`meander_variance` where ``wind_direction_sd > 0``.
        """
        x = jnp.asarray(downwind_distance)
        table = _BRIGGS_URBAN if self.urban else _BRIGGS_RURAL
        ay, by, az, bz, pz = table[self.stability]
        sigma_y = ay * x * jax.lax.rsqrt(1.0 + by * x)
        sigma_z = az * x * _power(1.0 + bz * x, pz)
        if not (is_concrete(self.wind_direction_sd)
                and bool(np.all(np.asarray(self.wind_direction_sd) == 0))):
            sigma_y = jnp.sqrt(sigma_y**2 + self.meander_variance(x))
        return sigma_y, sigma_z

    def meander_variance(self, downwind_distance: ArrayLike) -> Array:
        """Crosswind variance (m^2) the meander adds at a downwind distance ``d`` (m, >= 0):
        :func:`taylor_meander_variance` of this plume's wind; zero for
        ``wind_direction_sd = 0``."""
        return taylor_meander_variance(downwind_distance, self.wind_speed,
                                       self.wind_direction_sd, self.wind_direction_time)

    def wind_coordinates(self, params: SourceParams, xy: ArrayLike) -> tuple[Array, Array]:
        """Downwind and crosswind coordinates of ``xy`` relative to the source.

        Args:
            params: one source (scalar fields; positions in m).
            xy: positions ``[..., 2]`` (m).

        Returns:
            ``(downwind, crosswind)`` (m), each of shape ``xy.shape[:-1]``: the displacement
            ``xy - (params.x, params.y)`` rotated into the wind frame (``downwind`` along the
            direction the wind blows towards, ``crosswind`` 90 degrees counter-clockwise of it).
        """
        xy = jnp.asarray(xy)
        dx = xy[..., 0] - params.x
        dy = xy[..., 1] - params.y
        cos, sin = jnp.cos(self.wind_direction), jnp.sin(self.wind_direction)
        return dx * cos + dy * sin, -dx * sin + dy * cos

    def concentration(self, params: SourceParams, xy: ArrayLike) -> Array:
        """Mean concentration at ``xy`` from one source.

        Args:
            params: one source: position ``(x, y)`` (m) and ``log_rate`` (log g/s), scalar
                fields; ``jax.vmap`` over a batch of sources.
            xy: sensor positions ``[..., 2]`` (m), at height ``sensor_height``.

        Returns:
            Concentration (g/m^3), shape ``xy.shape[:-1]``; zero where ``downwind <= 0``.
        """
        xy = as_float_array("xy", xy)
        check_shape_last("xy", xy, 2)
        downwind, crosswind = self.wind_coordinates(params, xy)
        is_downwind = downwind > 0.0
        # Clamped distance: finite, positive sigmas on every branch (also upwind, where the
        # result is discarded), so neither branch of the final `where` can produce NaN grads.
        dist = jnp.where(downwind > self.min_distance, downwind, self.min_distance)
        sigma_y, sigma_z = self.sigmas(dist)
        inv_sy, inv_sz = 1.0 / sigma_y, 1.0 / sigma_z
        z, h = self.sensor_height, self.release_height
        # The two ground-reflection Gaussians share a factor: exp(-(z+h)^2 / 2sz^2) =
        # exp(-(z-h)^2 / 2sz^2) * exp(-2zh / sz^2), so one exponential holds the source term,
        # the crosswind and the direct vertical Gaussian, and one more the reflection.
        exponent = (jnp.asarray(params.log_rate) - 0.5 * (crosswind * inv_sy) ** 2
                    - 0.5 * ((z - h) * inv_sz) ** 2)
        # Double where: the exponential is only evaluated where it is used (no overflow, so
        # no NaN gradient, from an upwind branch that is discarded).
        exponent = jnp.where(is_downwind, exponent, 0.0)
        reflection = 1.0 + jnp.exp(-2.0 * z * h * inv_sz**2)
        c = jnp.exp(exponent) * reflection * (inv_sy * inv_sz / (2.0 * math.pi * self.wind_speed))
        taper = jnp.asarray(self.upwind_taper)
        t = jnp.clip(downwind / jnp.where(taper > 0, taper, 1.0), 0.0, 1.0)
        c = c * jnp.where(taper > 0, t * t * (3.0 - 2.0 * t), 1.0)
        return jnp.where(is_downwind, c, 0.0)

    def mean(self, params: SourceParams, xy: ArrayLike) -> Array:
        """Mean signal: the :meth:`concentration` (g/m^3), shape ``xy.shape[:-1]``."""
        return self.concentration(params, xy)

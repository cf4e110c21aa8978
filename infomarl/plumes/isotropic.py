"""Turbulent-encounter (infotaxis) plume of Vergassola, Villermaux & Shraiman (Nature 2007)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import jax.scipy.special as jsp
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

__all__ = ["IsotropicPlume", "k0", "log_k0"]

# Abramowitz & Stegun 9.8.5, 0 < x <= 2, t = (x / 2)^2, |error| < 1e-8:
#   K0(x) = -ln(x / 2) I0(x) + sum_k c_k t^k
_K0_SMALL = (-0.57721566, 0.42278420, 0.23069756, 0.03488590, 0.00262698, 0.00010750,
             0.00000740)
# Abramowitz & Stegun 9.8.6, x >= 2, s = 2 / x, |error| < 1.9e-7:
#   sqrt(x) exp(x) K0(x) = sum_k c_k s^k
_K0_LARGE = (1.25331414, -0.07832358, 0.02189568, -0.01062446, 0.00587872, -0.00251540,
             0.00053208)


def _horner(coeffs: tuple[float, ...], t: Array) -> Array:
    out = jnp.full_like(t, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * t + c
    return out


def _k0_parts(x: ArrayLike) -> tuple[Array, Array, Array, Array]:
    """Both A&S branches of ``K0``, each fed only inputs inside its own range (double where).

    Returns ``(small, k0_small, x_large, poly_large)``: the mask ``x <= 2``, ``K0`` by 9.8.5
    (valid where ``small``), and the argument and polynomial of 9.8.6
    (``K0 = exp(-x) / sqrt(x) * poly``, valid elsewhere).
    """
    x = jnp.asarray(x)
    x = x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))
    small = x <= 2.0
    xs = jnp.where(small, x, 1.0)
    xl = jnp.where(small, 2.0, x)
    half = 0.5 * xs
    k0_small = -jnp.log(half) * jsp.i0(xs) + _horner(_K0_SMALL, half * half)
    return small, k0_small, xl, _horner(_K0_LARGE, 2.0 / xl)


def log_k0(x: ArrayLike) -> Array:
    """Natural log of the modified Bessel function of the second kind ``K0(x)``, ``x > 0``.

    Abramowitz & Stegun 9.8.5 (``x <= 2``) and 9.8.6 (``x > 2``, evaluated in log space so it
    does not underflow for large ``x``), about 2e-7 relative accuracy in ``K0`` (in float32
    the result is further limited by the spacing of floats near ``log K0 ~ -x``). The
    gradient is finite for all ``x > 0``. Elementwise; returns the shape of ``x``.
    """
    small, k0_small, xl, poly = _k0_parts(x)
    log_large = -xl - 0.5 * jnp.log(xl) + jnp.log(poly)
    return jnp.where(small, jnp.log(k0_small), log_large)


def k0(x: ArrayLike) -> Array:
    """Modified Bessel function of the second kind of order zero, ``K0(x)`` for ``x > 0``.

    JAX has no ``K0``; this uses the Abramowitz & Stegun polynomial approximations 9.8.5 and
    9.8.6 (about 2e-7 relative accuracy) and has finite gradients for all ``x > 0``.

    Args:
        x: argument (dimensionless, > 0), any shape.

    Returns:
        ``K0(x)``, the shape of ``x``; underflows to 0 beyond ``x`` of about 87 in float32
        (use :func:`log_k0` for the logarithm).

    Example:
        >>> round(float(k0(1.0)), 6)
        0.421024
    """
    small, k0_small, xl, poly = _k0_parts(x)
    return jnp.where(small, k0_small, jnp.exp(-xl) * poly / jnp.sqrt(xl))


class IsotropicPlume(AbstractPlume):
    """Mean encounter rate of a detector with patches emitted by a source in turbulent flow.

    The model of Vergassola, Villermaux & Shraiman, "Infotaxis as a strategy for searching
    without gradients", Nature 445, 406 (2007): patches are released at rate ``R`` (per s),
    diffuse with effective diffusivity ``D``, are advected by a mean wind ``V`` and live a
    time ``tau``. A detector of radius ``a`` at distance ``r = |xy - r0|`` from the source
    ``r0`` registers hits at the rate

    - ``dim=2``: ``R / ln(lambda / a) * exp(u V / (2 D)) * K0(r / lambda)``,
    - ``dim=3``: ``R * a / r * exp(u V / (2 D)) * exp(-r / lambda)`` (a 3-D medium, the
      detector in the source's horizontal plane; positions are still 2-D),

    with the correlation length ``lambda = sqrt(D tau / (1 + V^2 tau / (4 D)))`` and
    ``u = (xy - r0) . (cos(wind_direction), sin(wind_direction))`` the displacement from the
    source along the wind. The wind blows **towards** ``wind_direction`` (radians,
    counter-clockwise from +x, as for :class:`GaussianPlume`), so positions downwind
    (``u > 0``) get more hits. In the paper the wind blows along ``-y`` and the factor reads
    ``exp((y0 - y) V / (2 D))``, which is ours with ``wind_direction = -pi / 2``.

    Within the detector radius of the source the rate is evaluated at ``r = a`` (the model is
    singular at ``r = 0``). Rates are computed in log space (see :meth:`log_hit_rate`), so they
    are finite far downwind where ``exp(u V / 2D)`` alone would overflow, underflow gracefully
    to 0 far away, and have finite gradients everywhere.

    Args:
        diffusivity: effective (turbulent) diffusivity ``D`` (m^2/s, > 0).
        lifetime: patch lifetime ``tau`` (s, > 0).
        wind_speed: mean wind speed ``V`` (m/s, >= 0).
        wind_direction: direction the wind blows towards (radians, counter-clockwise from +x).
        detector_radius: detector size ``a`` (m, > 0); for ``dim=2`` it must be smaller than
            the correlation length ``lambda``.
        dim: dimension of the medium, 2 or 3 (static).

    Example:
        >>> import jax.numpy as jnp
        >>> plume = IsotropicPlume(wind_speed=1.0, wind_direction=0.0)
        >>> src = SourceParams(x=0.0, y=0.0, log_rate=0.0)
        >>> rate = plume.hit_rate(src, jnp.array([[5.0, 0.0], [-5.0, 0.0]]))
        >>> bool(rate[0] > rate[1])  # downwind gets more hits
        True
    """

    diffusivity: float | Array = 1.0
    lifetime: float | Array = 2500.0
    wind_speed: float | Array = 1.0
    wind_direction: float | Array = 0.0
    detector_radius: float | Array = 1.0
    dim: int = eqx.field(default=2, static=True)

    def __check_init__(self):
        if isinstance(self.dim, bool) or not isinstance(self.dim, int) or self.dim not in (2, 3):
            raise ValueError(f"`dim` must be 2 or 3, got {self.dim!r}")
        for name in ("diffusivity", "lifetime", "detector_radius"):
            value = getattr(self, name)
            if is_concrete(value):
                check_positive(name, value)
        if is_concrete(self.wind_speed):
            check_positive("wind_speed", self.wind_speed, allow_zero=True)
        if is_concrete(self.wind_direction):
            check_finite("wind_direction", self.wind_direction)
        values = (self.diffusivity, self.lifetime, self.wind_speed, self.detector_radius)
        if self.dim == 2 and is_concrete(values):
            lam = np.asarray(self.correlation_length)
            radius = np.asarray(self.detector_radius)
            if not bool(np.all(radius < lam)):
                raise ValueError(
                    f"`detector_radius` must be smaller than the correlation length "
                    f"lambda = {lam} m for dim=2 (ln(lambda / a) > 0), got {radius}")

    @property
    def correlation_length(self) -> Array:
        """``lambda = sqrt(D tau / (1 + V^2 tau / (4 D)))`` (m), the plume's decay length."""
        d, tau, v = self.diffusivity, self.lifetime, self.wind_speed
        return jnp.sqrt(d * tau / (1.0 + v**2 * tau / (4.0 * d)))

    def log_hit_rate(self, params: SourceParams, xy: ArrayLike) -> Array:
        """Natural log of :meth:`hit_rate`.

        Args:
            params: one source: position ``(x, y)`` (m) and ``log_rate`` (log particles/s),
                scalar fields; ``jax.vmap`` over a batch of sources.
            xy: detector positions ``[..., 2]`` (m).

        Returns:
            ``log`` of the hit rate (log hits/s), shape ``xy.shape[:-1]``; finite everywhere
            (very negative far from the source).
        """
        xy = as_float_array("xy", xy)
        check_shape_last("xy", xy, 2)
        dx = xy[..., 0] - params.x
        dy = xy[..., 1] - params.y
        a = self.detector_radius
        lam = self.correlation_length
        along = dx * jnp.cos(self.wind_direction) + dy * jnp.sin(self.wind_direction)
        # Safe distance: sqrt is never evaluated at 0 and r >= a (the detector radius).
        r2 = dx * dx + dy * dy
        inside = r2 <= a * a
        r = jnp.where(inside, a, jnp.sqrt(jnp.where(inside, 1.0, r2)))
        log_drift = along * self.wind_speed / (2.0 * self.diffusivity)
        if self.dim == 2:
            log_shape = log_k0(r / lam) - jnp.log(jnp.log(lam / a))
        else:
            log_shape = jnp.log(a) - jnp.log(r) - r / lam
        return jnp.asarray(params.log_rate) + log_drift + log_shape

    def hit_rate(self, params: SourceParams, xy: ArrayLike) -> Array:
        """Mean hit rate of a detector at ``xy`` from one source.

        Args:
            params: one source: position ``(x, y)`` (m) and ``log_rate`` (log particles/s),
                scalar fields; ``jax.vmap`` over a batch of sources.
            xy: detector positions ``[..., 2]`` (m).

        Returns:
            Hit rate (hits/s, >= 0), shape ``xy.shape[:-1]``.
        """
        return jnp.exp(self.log_hit_rate(params, xy))

    def mean(self, params: SourceParams, xy: ArrayLike) -> Array:
        """Mean signal: the :meth:`hit_rate` (hits/s), shape ``xy.shape[:-1]``."""
        return self.hit_rate(params, xy)

"""Turbulent-encounter (infotaxis) plume of Vergassola, Villermaux & Shraiman (Nature 2007)."""

from __future__ import annotations

import equinox as eqx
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
from infomarl.plumes.bessel import k0, log_k0
from infomarl.plumes.source import SourceParams
from infomarl.types import Array, ArrayLike

__all__ = ["IsotropicPlume", "k0", "log_k0"]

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

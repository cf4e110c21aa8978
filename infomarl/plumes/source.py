"""Source parameters, the prior over them, and the `Scenario` that ties plume, sensor and prior."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist

from infomarl._validation import (
    as_float_array,
    check_finite,
    check_positive_int,
    check_shape_last,
    is_concrete,
)
from infomarl.plumes.base import AbstractPlume, AbstractSensor
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["SourceParams", "SourcePrior", "Scenario", "PARAM_NAMES"]

#: Field order of :class:`SourceParams`, also the column order of ``stack``/``mean``/``cov``.
PARAM_NAMES = ("x", "y", "log_rate")


class SourceParams(NamedTuple):
    """Parameters of a point source.

    Attributes:
        x: east coordinate of the source (m).
        y: north coordinate of the source (m).
        log_rate: natural log of the emission rate (log g/s for the Gaussian plume, log
            particles/s for the isotropic plume).

    A batch of ``N`` sources is the same tuple with fields of shape ``[N]``.
    """

    x: Array
    y: Array
    log_rate: Array

    def stack(self) -> Array:
        """The parameters as one array ``[..., 3]`` in the order ``(x, y, log_rate)``."""
        return jnp.stack([jnp.asarray(self.x), jnp.asarray(self.y), jnp.asarray(self.log_rate)], -1)

    @classmethod
    def unstack(cls, theta: ArrayLike) -> SourceParams:
        """Inverse of :meth:`stack`: ``theta[..., 3] -> SourceParams``."""
        theta = jnp.asarray(theta)
        return cls(theta[..., 0], theta[..., 1], theta[..., 2])


class SourcePrior(eqx.Module):
    """Prior over a source: uniform position in a box, Gaussian log emission rate.

    Args:
        bounds: ``((x_lo, x_hi), (y_lo, y_hi))`` in metres, with ``lo < hi``.
        log_rate_mean: prior mean of ``log_rate``.
        log_rate_std: prior standard deviation of ``log_rate`` (> 0).
    """

    lo: Array
    hi: Array
    log_rate_mean: Array
    log_rate_std: Array

    def __init__(self, bounds: ArrayLike = ((0.0, 100.0), (0.0, 100.0)), log_rate_mean=0.0,
                 log_rate_std=1.0):
        b = as_float_array("bounds", bounds)
        if jnp.shape(b) != (2, 2):
            raise ValueError(f"`bounds` must be ((x_lo, x_hi), (y_lo, y_hi)), got shape {b.shape}")
        check_finite("bounds", b)
        if is_concrete(b) and not bool(np.all(np.asarray(b[:, 0]) < np.asarray(b[:, 1]))):
            raise ValueError(f"`bounds` must have lo < hi on each axis, got {np.asarray(b)!r}")
        mean = as_float_array("log_rate_mean", log_rate_mean)
        std = as_float_array("log_rate_std", log_rate_std)
        check_finite("log_rate_mean", mean)
        if is_concrete(std) and not (np.isfinite(std) and float(std) > 0):
            raise ValueError(f"`log_rate_std` must be finite and > 0, got {std!r}")
        self.lo, self.hi = b[:, 0], b[:, 1]
        self.log_rate_mean, self.log_rate_std = mean, std

    @property
    def bounds(self) -> Array:
        """``[[x_lo, x_hi], [y_lo, y_hi]]`` (m)."""
        return jnp.stack([self.lo, self.hi], -1)

    def distributions(self) -> SourceParams:
        """The independent numpyro priors of each parameter, as a ``SourceParams``."""
        return SourceParams(
            dist.Uniform(self.lo[0], self.hi[0]),
            dist.Uniform(self.lo[1], self.hi[1]),
            dist.Normal(self.log_rate_mean, self.log_rate_std),
        )

    def sample(self, key: PRNGKey, num_samples: int) -> SourceParams:
        """``num_samples`` independent draws; fields of shape ``[num_samples]``."""
        keys = jax.random.split(key, 3)
        return SourceParams(*(d.sample(k, (num_samples,))
                              for d, k in zip(self.distributions(), keys, strict=True)))

    def log_prob(self, params: SourceParams) -> Array:
        """Log prior density of ``params`` (any batch shape); ``-inf`` outside the box."""
        x, y, log_rate = (jnp.asarray(v) for v in params)
        inside = (x >= self.lo[0]) & (x <= self.hi[0]) & (y >= self.lo[1]) & (y <= self.hi[1])
        log_area = jnp.log(self.hi[0] - self.lo[0]) + jnp.log(self.hi[1] - self.lo[1])
        lp_rate = dist.Normal(self.log_rate_mean, self.log_rate_std).log_prob(log_rate)
        return jnp.where(inside, lp_rate - log_area, -jnp.inf)

    def sample_numpyro(self) -> SourceParams:
        """Inside a numpyro model: the sample sites ``x``, ``y``, ``log_rate``."""
        return SourceParams(*(numpyro.sample(name, d)
                              for name, d in zip(PARAM_NAMES, self.distributions(), strict=True)))


class Scenario(eqx.Module):
    """The joint model of a release: forward model, sensor and prior.

    ``p(theta, y | xy) = p(theta) prod_m p(y_m | plume.mean(theta, xy_m))``.

    Args:
        plume: a forward model (``GaussianPlume`` or ``IsotropicPlume``).
        sensor: a sensor model (``GaussianSensor``, ``PoissonSensor``, ...).
        prior: the ``SourcePrior``.
    """

    plume: AbstractPlume
    sensor: AbstractSensor
    prior: SourcePrior

    def __check_init__(self):
        for name, value, kind in (("plume", self.plume, AbstractPlume),
                                  ("sensor", self.sensor, AbstractSensor),
                                  ("prior", self.prior, SourcePrior)):
            if not isinstance(value, kind):
                raise TypeError(f"`{name}` must be a {kind.__name__}, got {type(value).__name__}")

    # -- validation ------------------------------------------------------------------------
    def check_inputs(self, xy: ArrayLike, y: ArrayLike | None = None) -> tuple[Array, Array | None]:
        """Validate measurement positions ``xy[..., 2]`` and values ``y[...]`` eagerly.

        Returns them as arrays. Raises ``ValueError``/``TypeError`` naming the argument for a
        wrong shape, NaN/inf, or values the sensor cannot produce. Traced values pass through.
        """
        xy = as_float_array("xy", xy)
        check_shape_last("xy", xy, 2)
        check_finite("xy", xy)
        if y is None:
            return xy, None
        y = as_float_array("y", y)
        if jnp.shape(y) != jnp.shape(xy)[:-1]:
            raise ValueError(
                f"`y` must have shape xy.shape[:-1] = {jnp.shape(xy)[:-1]}, got {jnp.shape(y)}")
        self.sensor.check_measurement(y, "y")
        return xy, y

    # -- the model -------------------------------------------------------------------------
    def mean(self, params: SourceParams, xy: ArrayLike) -> Array:
        """Mean signal of one source at ``xy[..., 2]``; shape ``xy.shape[:-1]``."""
        return self.plume.mean(params, xy)

    def log_likelihood(self, params: SourceParams, xy: ArrayLike, y: ArrayLike,
                       mask: ArrayLike | None = None) -> Array:
        """Total log-likelihood ``sum_m log p(y_m | theta)`` of one source ``params``.

        Args:
            params: one source (scalar fields); ``jax.vmap`` over particles.
            xy: measurement positions ``[..., 2]`` (m).
            y: measured values, shape ``xy.shape[:-1]``.
            mask: optional boolean, shape ``xy.shape[:-1]``; ``False`` entries contribute 0
                (and are neither validated nor differentiated: padding may hold anything).

        Returns:
            A scalar (nats).
        """
        return jnp.sum(self.log_likelihood_terms(params, xy, y, mask))

    def log_likelihood_terms(self, params: SourceParams, xy: ArrayLike, y: ArrayLike,
                             mask: ArrayLike | None = None) -> Array:
        """Per-measurement ``log p(y_m | theta)`` of one source; shape ``xy.shape[:-1]``.

        Masked-out entries (``mask`` False) are 0.
        """
        if mask is not None:
            mask = jnp.asarray(mask, bool)
            y = jnp.where(mask, jnp.asarray(y), self.sensor.fill_value)
            xy = jnp.where(mask[..., None], jnp.asarray(xy), 0.0)
        if is_concrete(xy, y):
            xy, y = self.check_inputs(xy, y)
        ll = self.sensor.log_likelihood(y, self.plume.mean(params, xy))
        if mask is not None:
            ll = jnp.where(mask, ll, 0.0)
        return ll

    def log_prior(self, params: SourceParams) -> Array:
        """Log prior density of ``params`` (any batch shape)."""
        return self.prior.log_prob(params)

    def log_joint(self, params: SourceParams, xy: ArrayLike, y: ArrayLike,
                  mask: ArrayLike | None = None) -> Array:
        """``log p(theta) + log p(y | theta, xy)`` of one source (scalar, nats)."""
        return self.log_prior(params) + self.log_likelihood(params, xy, y, mask)

    def sample_prior(self, key: PRNGKey, num_samples: int) -> SourceParams:
        """``num_samples`` sources from the prior; fields of shape ``[num_samples]``."""
        num_samples = check_positive_int("num_samples", num_samples)
        return self.prior.sample(key, num_samples)

    def simulate(self, key: PRNGKey, params: SourceParams, xy: ArrayLike) -> Array:
        """Noisy measurements at ``xy[..., 2]`` (m) from the source ``params``.

        Returns an array of shape ``xy.shape[:-1]``.
        """
        if is_concrete(xy):
            xy, _ = self.check_inputs(xy)
        return self.sensor.sample(key, self.plume.mean(params, xy))

    def numpyro_model(self, xy: ArrayLike, y: ArrayLike | None = None) -> None:
        """The joint model as a numpyro model function.

        Sample sites ``x``, ``y``, ``log_rate`` (the source) and ``obs`` (the measurements,
        observed when ``y`` is given). Used by NUTS, prior predictive checks and nested Monte
        Carlo EIG; its log density equals ``log_prior + log_likelihood`` (with a
        :class:`~infomarl.plumes.CoarsenedSensor`, the observed site is scaled by its weight).
        """
        params = self.prior.sample_numpyro()
        mean = self.plume.mean(params, xy)
        weight = self.sensor.likelihood_weight
        if y is None or (isinstance(weight, int | float) and weight == 1):
            numpyro.sample("obs", self.sensor.distribution(mean), obs=y)
        else:  # a CoarsenedSensor: the observed site's log density times its weight
            with numpyro.handlers.scale(scale=weight):
                numpyro.sample("obs", self.sensor.distribution(mean), obs=y)

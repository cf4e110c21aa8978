"""Sensor models: the likelihood of a measurement given the plume's mean signal.

Each sensor is an ``equinox.Module`` whose :meth:`distribution` returns a numpyro
distribution; ``log_likelihood``, ``sample`` and ``Scenario.numpyro_model`` all use it, so the
filter, NUTS and the EIG estimators share one definition of the measurement model.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from jax.scipy.special import gammaln, xlogy

from infomarl._validation import check_finite, check_positive, is_concrete
from infomarl.plumes.base import AbstractSensor
from infomarl.types import Array, ArrayLike

__all__ = ["GaussianSensor", "LogNormalSensor", "PoissonSensor", "ThresholdSensor"]


def _check_param(name: str, value, *, allow_zero: bool = False) -> None:
    if is_concrete(value):
        check_positive(name, value, allow_zero=allow_zero)


class _Poisson(dist.Poisson):
    """numpyro's Poisson with an exact, gradient-safe log-pmf at zero rate.

    ``log p(0 | 0) = 0`` and ``log p(k > 0 | 0) = -inf``; the gradient stays finite where
    the rate is zero (numpyro's ``xlogy(k, rate)`` gives 0/0 there).
    """

    def log_prob(self, value):
        rate = self.rate
        positive = rate > 0
        safe = jnp.where(positive, rate, 1.0)
        lp = xlogy(value, safe) - safe - gammaln(value + 1.0)
        at_zero = jnp.where(value == 0, -rate, -jnp.inf)
        return jnp.where(positive, lp, at_zero)


class _Bernoulli(dist.BernoulliProbs):
    """numpyro's Bernoulli without probability clamping: impossible outcomes score ``-inf``."""

    def log_prob(self, value):
        p = self.probs
        log_p = jnp.where(p > 0, jnp.log(jnp.where(p > 0, p, 1.0)), -jnp.inf)
        log_q = jnp.where(p < 1, jnp.log1p(-jnp.where(p < 1, p, 0.0)), -jnp.inf)
        return jnp.where(value == 1, log_p, log_q)


class GaussianSensor(AbstractSensor):
    """Additive plus proportional Gaussian noise.

    ``y ~ Normal(mean, sqrt(sigma**2 + (relative * mean)**2))``: ``sigma`` is the noise floor in
    the units of the plume's signal (e.g. g/m^3), ``relative`` a dimensionless fraction of the
    signal. Measurements may be negative (a zero-mean sensor read-out around zero).

    Example:
        >>> import jax.numpy as jnp
        >>> sensor = GaussianSensor(sigma=0.1)
        >>> sensor.log_likelihood(jnp.array(1.0), jnp.array(1.0))  # doctest: +ELLIPSIS
        Array(1.38..., dtype=float32)
    """

    sigma: float | Array
    relative: float | Array = 0.0
    discrete: ClassVar[bool] = False

    def __check_init__(self):
        _check_param("sigma", self.sigma)
        _check_param("relative", self.relative, allow_zero=True)

    def std(self, mean: ArrayLike) -> Array:
        """Noise standard deviation at mean signal ``mean`` (same units as ``mean``)."""
        mean = jnp.asarray(mean)
        return jnp.sqrt(self.sigma**2 + (self.relative * mean) ** 2)

    def distribution(self, mean: ArrayLike) -> dist.Distribution:
        mean = jnp.asarray(mean)
        return dist.Normal(mean, self.std(mean))

    def noise_std(self, mean: ArrayLike) -> Array:
        return self.std(mean)

    def check_measurement(self, y: ArrayLike, name: str = "y") -> None:
        check_finite(name, y)


class LogNormalSensor(AbstractSensor):
    """Multiplicative (log-normal) noise around the signal plus a floor.

    ``log(y) ~ Normal(log(mean + floor), sigma)``. ``sigma`` is dimensionless (the s.d. of
    ``log y``); ``floor`` (> 0, signal units) is the background/detection floor that keeps the
    likelihood proper where the plume's mean is zero. Measurements must be strictly positive.
    """

    sigma: float | Array
    floor: float | Array = 1e-6
    discrete: ClassVar[bool] = False
    fill_value: ClassVar[float] = 1.0

    def __check_init__(self):
        _check_param("sigma", self.sigma)
        _check_param("floor", self.floor)

    def distribution(self, mean: ArrayLike) -> dist.Distribution:
        mean = jnp.asarray(mean)
        return dist.LogNormal(jnp.log(jnp.maximum(mean, 0.0) + self.floor), self.sigma)

    def check_measurement(self, y: ArrayLike, name: str = "y") -> None:
        check_finite(name, y)
        if is_concrete(y) and not bool(np.all(np.asarray(y) > 0)):
            raise ValueError(
                f"`{name}` must be strictly positive for a LogNormalSensor, got {np.asarray(y)!r}"
            )


class PoissonSensor(AbstractSensor):
    """Hit counts over an exposure of ``dt`` seconds.

    ``y ~ Poisson((mean + background) * dt)`` where ``mean`` is a rate (hits/s, e.g.
    ``IsotropicPlume.hit_rate``, or a concentration times a detector's sensitivity) and
    ``background`` a dark-count rate (hits/s, >= 0). With ``background = 0`` a count > 0 where
    the plume's mean is zero has zero likelihood; the particle filter reports and survives that.
    """

    dt: float | Array = 1.0
    background: float | Array = 0.0
    discrete: ClassVar[bool] = True

    def __check_init__(self):
        _check_param("dt", self.dt)
        _check_param("background", self.background, allow_zero=True)

    def rate(self, mean: ArrayLike) -> Array:
        """Expected count per exposure: ``(mean + background) * dt`` (dimensionless)."""
        return (jnp.maximum(jnp.asarray(mean), 0.0) + self.background) * self.dt

    def distribution(self, mean: ArrayLike) -> dist.Distribution:
        return _Poisson(self.rate(mean))

    def check_measurement(self, y: ArrayLike, name: str = "y") -> None:
        check_finite(name, y)
        if not is_concrete(y):
            return
        arr = np.asarray(y)
        if not bool(np.all(arr >= 0)):
            raise ValueError(
                f"`{name}` must be non-negative counts for a PoissonSensor, got {arr!r}")
        if not bool(np.all(arr == np.round(arr))):
            raise ValueError(f"`{name}` must be integer counts for a PoissonSensor, got {arr!r}")


class ThresholdSensor(AbstractSensor):
    """A binary detector: fires (``y = 1``) when the signal exceeds ``threshold``.

    ``P(y = 1 | mean) = false_alarm + (1 - false_alarm - miss) * s(mean)`` where ``s`` is the
    step ``mean > threshold`` (``softness = 0``, the default) or the logistic
    ``sigmoid((mean - threshold) / softness)`` (``softness > 0``, signal units), which gives
    gradient-based samplers such as NUTS something to follow. ``false_alarm`` and ``miss`` are
    probabilities with ``false_alarm + miss < 1``.
    """

    threshold: float | Array
    false_alarm: float | Array = 0.01
    miss: float | Array = 0.01
    softness: float | Array = 0.0
    discrete: ClassVar[bool] = True

    def __check_init__(self):
        _check_param("threshold", self.threshold, allow_zero=True)
        _check_param("softness", self.softness, allow_zero=True)
        for name in ("false_alarm", "miss"):
            value = getattr(self, name)
            if is_concrete(value) and not np.all((np.asarray(value) >= 0)
                                                 & (np.asarray(value) < 1)):
                raise ValueError(f"`{name}` must be a probability in [0, 1), got {value!r}")
        if is_concrete(self.false_alarm, self.miss) and not np.all(
            np.asarray(self.false_alarm) + np.asarray(self.miss) < 1.0
        ):
            raise ValueError("`false_alarm + miss` must be < 1 for an informative detector")

    def detection_probability(self, mean: ArrayLike) -> Array:
        """``P(y = 1 | mean)``, elementwise."""
        mean = jnp.asarray(mean)
        soft = jnp.asarray(self.softness)
        safe_soft = jnp.where(soft > 0, soft, 1.0)
        smooth = jax.nn.sigmoid((mean - self.threshold) / safe_soft)
        step = (mean > self.threshold).astype(smooth.dtype)
        s = jnp.where(soft > 0, smooth, step)
        return self.false_alarm + (1.0 - self.false_alarm - self.miss) * s

    def distribution(self, mean: ArrayLike) -> dist.Distribution:
        return _Bernoulli(probs=self.detection_probability(mean))

    def check_measurement(self, y: ArrayLike, name: str = "y") -> None:
        check_finite(name, y)
        if is_concrete(y):
            arr = np.asarray(y)
            if not bool(np.all((arr == 0) | (arr == 1))):
                raise ValueError(f"`{name}` must be 0 or 1 for a ThresholdSensor, got {arr!r}")

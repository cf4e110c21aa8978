"""Sensor models: the likelihood of a measurement given the plume's mean signal.

Each sensor is an ``equinox.Module`` whose :meth:`distribution` returns a numpyro
distribution; ``log_likelihood``, ``sample`` and ``Scenario.numpyro_model`` all use it, so the
filter, NUTS and the EIG estimators share one definition of the measurement model.

A sensor of one's own needs only ``distribution`` and ``check_measurement``
(:class:`~infomarl.plumes.base.AbstractSensor` derives the rest). The sensors here also
override what the expected-information-gain estimators
(:func:`infomarl.inference.expected_information_gain`) ask of a sensor, with tables that
split the likelihood:

* ``outcome_support(max_mean, tail_eps)``: the number ``V`` of outcomes ``0..V-1`` an exact
  sum runs over (discrete sensors), ``None`` for continuous ones;
* ``noise_table(mean)`` / ``outcome_table(y)``: the factors of ``log p(y | mean)`` that depend
  on the mean only (noise scale, log rate, ...) and on the outcome only (``log y!``, ...), so
  the EIG computes them once per (candidate, particle) and once per outcome;
* ``grid_log_likelihood(outcomes, noise)``: ``log p(y | mean)`` from the two tables broadcast
  against each other (a grid of outcomes by particles), a few multiply-adds without ``where``
  selects (which stop XLA's CPU backend from vectorising the inner loop); an impossible
  outcome scores a finite ``<= -1e30`` instead of ``-inf``, so ``exp`` of it is exactly 0 and
  ``0 * log p`` stays 0;
* ``log_likelihood_bound(outcomes, noise)``: ``(a, b)`` with ``log p(y | mean) <= a(mean) +
  b(y)``, which lets the EIG stabilise a log-sum-exp in one pass.
"""

from __future__ import annotations

import math
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from jax.scipy.special import gammaln, xlogy

from infomarl._validation import check_finite, check_positive, is_concrete
from infomarl.plumes.base import IMPOSSIBLE_LOG_LIKELIHOOD, AbstractSensor
from infomarl.types import Array, ArrayLike

__all__ = ["GaussianSensor", "LogNormalSensor", "PoissonSensor", "ThresholdSensor"]


_LOG_2PI = math.log(2.0 * math.pi)
_IMPOSSIBLE = IMPOSSIBLE_LOG_LIKELIHOOD


def _check_param(name: str, value, *, allow_zero: bool = False) -> None:
    if is_concrete(value):
        check_positive(name, value, allow_zero=allow_zero)


def _safe_log(p: Array) -> Array:
    """``log p`` floored at ``_IMPOSSIBLE`` (``log 0`` is finite), without a ``where``."""
    return jnp.maximum(jnp.log(jnp.maximum(p, 0.0)), _IMPOSSIBLE)


def _poisson_max_count(rate: float, tail_eps: float) -> int:
    """Smallest ``C`` with ``P(Y > C) <= tail_eps`` for ``Y ~ Poisson(rate)`` (float64)."""
    if not rate > 0:
        return 0
    hi = int(math.ceil(rate + 12.0 * math.sqrt(rate) + 40.0))
    ks = np.arange(hi + 1, dtype=np.float64)
    log_fact = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, hi + 1, dtype=np.float64)))])
    pmf = np.exp(ks * math.log(rate) - rate - log_fact)
    upper = np.cumsum(pmf[::-1])[::-1]  # upper[c] = P(Y >= c), up to a negligible tail past hi
    above = np.append(upper[1:], 0.0)  # above[c] = P(Y > c)
    return int(np.argmax(above <= tail_eps))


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
        >>> float(sensor.log_likelihood(jnp.array(1.0), jnp.array(1.0)))  # doctest: +ELLIPSIS
        1.38...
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

    def noise_table(self, mean: ArrayLike) -> tuple[Array, Array, Array]:
        """``(mean, 1 / std, -log std - log(2 pi) / 2)``, elementwise in ``mean``."""
        mean = jnp.asarray(mean)
        std = self.std(mean)
        return mean, 1.0 / std, -jnp.log(std) - 0.5 * _LOG_2PI

    def outcome_table(self, y: ArrayLike) -> tuple[Array]:
        """``(y,)``."""
        return (jnp.asarray(y),)

    def grid_log_likelihood(self, outcomes: tuple, noise: tuple) -> Array:
        """``log p(y | mean) = const - z^2 / 2``, ``z = (y - mean) / std``, broadcast."""
        mean, inv_std, const = noise
        z = (outcomes[0] - mean) * inv_std
        return const - 0.5 * z * z

    def log_likelihood_bound(self, outcomes: tuple, noise: tuple) -> tuple[Array, float]:
        """``log p(y | mean) <= -log std(mean) - log(2 pi) / 2``."""
        return noise[2], 0.0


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

    def noise_table(self, mean: ArrayLike) -> tuple[Array]:
        """``(log(max(mean, 0) + floor),)``: the location of ``log y``."""
        return (jnp.log(jnp.maximum(jnp.asarray(mean), 0.0) + self.floor),)

    def outcome_table(self, y: ArrayLike) -> tuple[Array]:
        """``(log y,)``."""
        return (jnp.log(jnp.asarray(y)),)

    def grid_log_likelihood(self, outcomes: tuple, noise: tuple) -> Array:
        """``log p(y | mean) = -z^2 / 2 - log sigma - log(2 pi) / 2 - log y``, broadcast."""
        (log_y,), (loc,) = outcomes, noise
        z = (log_y - loc) / self.sigma
        return -0.5 * z * z - jnp.log(self.sigma) - 0.5 * _LOG_2PI - log_y

    def log_likelihood_bound(self, outcomes: tuple, noise: tuple) -> tuple[float, Array]:
        """``log p(y | mean) <= -log sigma - log(2 pi) / 2 - log y``."""
        return 0.0, -jnp.log(jnp.asarray(self.sigma)) - 0.5 * _LOG_2PI - outcomes[0]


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

    def outcome_support(self, max_mean: float | None = None,
                        tail_eps: float = 1e-6) -> int | None:
        """Counts ``0..C`` to sum over: ``C + 1`` for the smallest ``C`` with
        ``P(Y > C) <= tail_eps`` at the largest expected count ``rate(max_mean)`` (the tail grows
        with the rate, so it holds for every mean ``<= max_mean``); ``None`` when ``max_mean``
        is ``None`` (counts are unbounded). Needs concrete values (float64 on the host)."""
        if max_mean is None:
            return None
        if not (0.0 < float(tail_eps) < 1.0):
            raise ValueError(f"`tail_eps` must be in (0, 1), got {tail_eps!r}")
        return _poisson_max_count(float(self.rate(max_mean)), float(tail_eps)) + 1

    def noise_table(self, mean: ArrayLike) -> tuple[Array, Array]:
        """``(log rate, rate)`` of the expected count, ``log 0`` floored (finite)."""
        rate = self.rate(mean)
        return _safe_log(rate), rate

    def outcome_table(self, y: ArrayLike) -> tuple[Array, Array]:
        """``(y, log y!)``."""
        y = jnp.asarray(y)
        return y, gammaln(y + 1.0)

    def grid_log_likelihood(self, outcomes: tuple, noise: tuple) -> Array:
        """``log p(y | mean) = y log rate - rate - log y!`` (``y = 0`` gives ``-rate``)."""
        (y, log_fact), (log_rate, rate) = outcomes, noise
        return y * log_rate - rate - log_fact

    def log_likelihood_bound(self, outcomes: tuple, noise: tuple) -> tuple[float, float]:
        """A probability mass is ``<= 1``: ``(0, 0)``."""
        return 0.0, 0.0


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

    def outcome_support(self, max_mean: float | None = None, tail_eps: float = 1e-6) -> int:
        """``2``: the detector reads 0 or 1, whatever the mean."""
        return 2

    def noise_table(self, mean: ArrayLike) -> tuple[Array, Array]:
        """``(log P(y = 1 | mean), log P(y = 0 | mean))``, ``log 0`` floored (finite)."""
        p = self.detection_probability(mean)
        return _safe_log(p), _safe_log(1.0 - p)

    def outcome_table(self, y: ArrayLike) -> tuple[Array]:
        """``(y,)``."""
        return (jnp.asarray(y),)

    def grid_log_likelihood(self, outcomes: tuple, noise: tuple) -> Array:
        """``log p(y | mean) = y log p + (1 - y) log(1 - p)``, broadcast."""
        y = outcomes[0]
        return y * noise[0] + (1.0 - y) * noise[1]

    def log_likelihood_bound(self, outcomes: tuple, noise: tuple) -> tuple[float, float]:
        """A probability mass is ``<= 1``: ``(0, 0)``."""
        return 0.0, 0.0

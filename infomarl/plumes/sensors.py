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

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from jax.scipy.special import gammaln, logsumexp, ndtri, xlogy

from infomarl._validation import check_finite, check_positive, check_positive_int, is_concrete
from infomarl.plumes.base import IMPOSSIBLE_LOG_LIKELIHOOD, AbstractSensor
from infomarl.types import Array, ArrayLike

__all__ = [
    "CoarsenedSensor",
    "GaussianSensor",
    "IntermittentSensor",
    "LogNormalSensor",
    "PoissonSensor",
    "ThresholdSensor",
]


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


class _WrappedSensor(AbstractSensor):
    """A sensor built around another, ``base``: its outcomes (``discrete``, ``fill_value``) and
    the readings it accepts are ``base``'s."""

    base: AbstractSensor

    @property
    def discrete(self) -> bool:  # type: ignore[override]
        """The base sensor's (a mixture or a power of detections is about detections)."""
        return self.base.discrete

    @property
    def fill_value(self) -> float:  # type: ignore[override]
        return self.base.fill_value

    def check_measurement(self, y: ArrayLike, name: str = "y") -> None:
        self.base.check_measurement(y, name)


class IntermittentSensor(_WrappedSensor):
    """A robust observation model for intermittent plumes: any sensor read at an
    instantaneous signal that is mostly zero, occasionally far above the mean, and now and
    then present where the plume's mean says there is nothing.

    A steady plume model (:class:`~infomarl.plumes.GaussianPlume`) gives the *time-averaged*
    signal ``mean``; a real plume is a meandering train of puffs, so an instantaneous reading
    sees nothing most of the time, a peak several times the mean when a puff passes, and
    sometimes a stray puff the meander carried outside the modelled plume. Read with the plain
    ``base`` sensor, each is near-impossible and the posterior becomes confidently wrong
    (``benchmarks/mismatch.py``). Here ``base`` reads an instantaneous signal ``u``::

        u = mean / intermittency * e_k   w.p. intermittency / nodes   (a puff of this plume)
        u = stray_level * e_k            w.p. stray / nodes           (a stray puff)
        u = 0                            w.p. 1 - intermittency - stray

    with ``e_k = exp(spread * Phi^-1((k - 1/2) / nodes)) / mean_j(...)``, ``k = 1..nodes``:
    the in-puff signal is log-normal with log-sd ``spread`` (the puffs' peak-to-mean
    variability plus any error of the plume's mean; dimensionless), taken at ``nodes``
    equal-probability quantiles and scaled to average 1, so that the plume's share of ``E[u]``
    is ``mean`` exactly. The model is this finite mixture of ``base`` distributions, so the
    filter, NUTS, sampling and the EIG all use one definition; ``intermittency = 1, spread =
    0, stray = 0`` is ``base`` itself. :meth:`fit` sets the four numbers by maximum likelihood
    from readings at a known release (a calibration run or a simulation).

    Args:
        base: the sensor's own noise model (e.g. ``GaussianSensor(1e-3, relative=0.1)``).
        intermittency: the fraction of time a puff of the plume is at the sensor, in ``(0, 1]``.
        spread: log-sd of the in-puff signal around its mean, ``>= 0``.
        stray: the probability of a stray puff, in ``[0, 1 - intermittency]``.
        stray_level: the mean signal of a stray puff (signal units, ``> 0``).
        nodes: quantile nodes of the in-puff distribution (a positive int).

    Example:
        >>> import jax.numpy as jnp
        >>> robust = IntermittentSensor(GaussianSensor(0.1), intermittency=0.3, spread=1.0)
        >>> plain = GaussianSensor(0.1)
        >>> # a zero reading where the mean is 5: impossible for the plain sensor, likely here
        >>> bool(plain.log_likelihood(0.0, 5.0) < -1000), bool(robust.log_likelihood(0.0, 5.0) > -1)
        (True, True)
    """

    base: AbstractSensor
    intermittency: float | Array = 0.3
    spread: float | Array = 1.0
    stray: float | Array = 0.0
    stray_level: float | Array = 1.0
    nodes: int = eqx.field(static=True, default=8)

    def __check_init__(self):
        if not isinstance(self.base, AbstractSensor):
            raise TypeError(f"`base` must be an AbstractSensor, got {type(self.base).__name__}")
        if isinstance(self.base, IntermittentSensor):
            raise TypeError("`base` must not itself be an IntermittentSensor")
        if isinstance(self.base, CoarsenedSensor):
            raise TypeError("`base` must not be a CoarsenedSensor: wrap the IntermittentSensor "
                            "in the CoarsenedSensor instead")
        check_positive_int("nodes", self.nodes)
        _check_param("spread", self.spread, allow_zero=True)
        _check_param("stray_level", self.stray_level)
        if is_concrete(self.intermittency):
            g = np.asarray(self.intermittency)
            if not (np.all(np.isfinite(g)) and np.all(g > 0) and np.all(g <= 1)):
                raise ValueError(f"`intermittency` must be in (0, 1], got {self.intermittency!r}")
        if is_concrete(self.stray):
            e = np.asarray(self.stray)
            if not (np.all(np.isfinite(e)) and np.all(e >= 0) and np.all(e < 1)):
                raise ValueError(f"`stray` must be a probability in [0, 1), got {self.stray!r}")
            if is_concrete(self.intermittency) and not np.all(
                    e + np.asarray(self.intermittency) <= 1.0):
                raise ValueError("`intermittency + stray` must be <= 1, got "
                                 f"{self.intermittency!r} + {self.stray!r}")

    def _has_stray(self) -> bool:
        return not (is_concrete(self.stray) and bool(np.all(np.asarray(self.stray) == 0)))

    def scales(self) -> tuple[Array, Array, Array]:
        """``(a, b, log w)``, each ``[M]``: the instantaneous signal is ``a * mean + b`` with
        probability ``w``. Component 0 is the empty one (``a = b = 0``), then ``nodes`` puffs
        of the plume, then (where ``stray`` may be non-zero) ``nodes`` stray puffs."""
        dtype = jnp.result_type(float)
        k = jnp.arange(1, self.nodes + 1, dtype=dtype)
        e = jnp.exp(jnp.asarray(self.spread, dtype) * ndtri((k - 0.5) / self.nodes))
        e = e / jnp.mean(e)
        gamma = jnp.asarray(self.intermittency, dtype)
        stray = jnp.asarray(self.stray, dtype)
        zero = jnp.zeros(1, dtype)
        a, b = [zero, e / gamma], [zero, jnp.zeros_like(e)]
        log_w = [jnp.reshape(jnp.log1p(-(gamma + stray)), (1,)),
                 jnp.full(self.nodes, jnp.log(gamma / self.nodes))]
        if self._has_stray():
            a.append(jnp.zeros_like(e))
            b.append(jnp.asarray(self.stray_level, dtype) * e)
            log_w.append(jnp.full(self.nodes, jnp.log(stray / self.nodes)))
        return jnp.concatenate(a), jnp.concatenate(b), jnp.concatenate(log_w)

    def _components(self, mean: ArrayLike) -> tuple[Array, Array]:
        a, b, log_w = self.scales()
        return jnp.asarray(mean)[..., None] * a + b, log_w

    def distribution(self, mean: ArrayLike) -> dist.Distribution:
        u, log_w = self._components(mean)
        mixing = dist.Categorical(logits=jnp.broadcast_to(log_w, u.shape))
        return dist.MixtureSameFamily(mixing, self.base.distribution(u))

    def log_likelihood(self, y: ArrayLike, mean: ArrayLike) -> Array:
        """``log sum_k w_k p_base(y | u_k)``, elementwise (broadcasting ``y`` against
        ``mean``); a component of weight 0 scores ``-inf`` and drops out."""
        u, log_w = self._components(mean)
        return logsumexp(self.base.log_likelihood(jnp.asarray(y)[..., None], u) + log_w, axis=-1)

    def noise_std(self, mean: ArrayLike) -> Array:
        return self.distribution(mean).variance ** 0.5


    @classmethod
    def fit(cls, base: AbstractSensor, mean: ArrayLike, y: ArrayLike, *, nodes: int = 8,
            stray: bool = True) -> IntermittentSensor:
        """Maximum-likelihood ``intermittency``, ``spread``, ``stray`` and ``stray_level``
        from readings ``y`` taken where the plume model's mean signal is ``mean``.

        A calibration: readings at known positions from a release whose source is known (a
        field trial, a tracer release, or a simulation of the site), ``mean`` the plume
        model's prediction there. The four numbers are fitted by L-BFGS on an unconstrained
        parametrisation (a softmax over the empty, plume and stray probabilities, logs of
        ``spread`` and ``stray_level``) from three starts; ``base`` is kept as given.

        Args:
            base: the sensor's own noise model.
            mean: the plume model's mean signal at each reading, any shape.
            y: the readings, the shape of ``mean`` (checked by ``base``).
            nodes: quantile nodes of the fitted sensor.
            stray: also fit stray puffs (``False``: ``stray = 0``).

        Returns:
            The fitted :class:`IntermittentSensor`.

        Raises:
            ValueError: ``mean`` and ``y`` of different shapes, fewer than 10 readings, a
                non-finite or negative ``mean``, or readings ``base`` rejects.
        """
        import scipy.optimize

        mean = np.asarray(mean, np.float64).ravel()
        y_arr = np.asarray(y)
        if y_arr.size != mean.size:
            raise ValueError(f"`y` and `mean` must have the same size, got {y_arr.size} and "
                             f"{mean.size}")
        if mean.size < 10:
            raise ValueError(f"`y` needs at least 10 readings to fit, got {mean.size}")
        if not (np.all(np.isfinite(mean)) and np.all(mean >= 0)):
            raise ValueError("`mean` must be finite and >= 0")
        base.check_measurement(y_arr, "y")
        nodes = check_positive_int("nodes", nodes)
        dtype = jnp.result_type(float)
        m, yy = jnp.asarray(mean, dtype), jnp.asarray(y_arr.ravel(), dtype)

        def unpack(theta):
            probs = jax.nn.softmax(jnp.concatenate([jnp.zeros(1, theta.dtype), theta[:2]]))
            e = probs[2] if stray else jnp.zeros((), theta.dtype)
            g = probs[1] if stray else jax.nn.sigmoid(theta[0])
            return cls(base, g, jnp.exp(theta[2]), e, jnp.exp(theta[3]), nodes)

        def loss(theta):
            return -jnp.mean(unpack(theta).log_likelihood(yy, m))

        grad = jax.jit(jax.value_and_grad(loss))

        def fun(t):
            v, g = grad(jnp.asarray(t, dtype))
            return float(v), np.asarray(g, np.float64)

        signal = np.abs(np.asarray(yy))
        level = float(np.quantile(signal, 0.99)) or float(np.max(signal)) or 1.0
        best = None
        for g0, s0, e0 in ((0.3, 1.0, 0.01), (0.1, 1.5, 0.003), (0.6, 0.5, 0.03)):
            t0 = np.array([np.log(g0 / (1 - g0 - e0)), np.log(e0 / (1 - g0 - e0)),
                           np.log(s0), np.log(level)])
            res = scipy.optimize.minimize(fun, t0, jac=True, method="L-BFGS-B")
            if np.isfinite(res.fun) and (best is None or res.fun < best.fun):
                best = res
        if best is None:
            raise ValueError("the fit diverged from every start: are `y` and `mean` in the "
                             "same units?")
        fitted = unpack(jnp.asarray(best.x, dtype))
        return cls(base, float(fitted.intermittency), float(fitted.spread),
                   float(fitted.stray), float(fitted.stray_level), nodes)


class CoarsenedSensor(_WrappedSensor):
    """A power (coarsened) likelihood: ``base``'s log-likelihood times ``weight``.

    Readings from a real plume are not independent given the source: the meandering wind
    moves the whole plume for tens of seconds, so a minute of readings shares one error of the
    plume model, and a likelihood that multiplies them as if independent counts that error
    hundreds of times (a posterior far narrower than what the data support). Raising the
    likelihood to a power ``weight < 1`` (the power or *coarsened* posterior, Miller & Dunson
    2019, "Robust Bayesian inference via coarsening", JASA; Grünwald's safe Bayes) keeps the
    shape of the likelihood and widens the posterior by about ``1 / weight`` in variance: each
    reading counts as ``weight`` of one. :func:`infomarl.inference.diagnostics.coarsening_weight`
    sets ``weight`` from calibration releases with a known source; on data from the model
    itself it comes out near 1.

    Only inference is tempered: :meth:`log_likelihood` (the particle filter, the grid belief,
    and through :attr:`likelihood_weight` ``Scenario.numpyro_model``, so NUTS and consensus
    Monte Carlo). What a reading is expected to be, :meth:`distribution`, :meth:`sample` and
    the tables the expected information gain uses, stays ``base``'s: a planner's EIG is the
    base sensor's.

    Args:
        base: any sensor (including an :class:`IntermittentSensor`).
        weight: the power, ``> 0`` (``<= 1`` to coarsen; 1 is ``base`` itself).

    Example:
        >>> import jax.numpy as jnp
        >>> plain = GaussianSensor(0.1)
        >>> coarse = CoarsenedSensor(plain, weight=0.25)
        >>> lp_plain, lp_coarse = plain.log_likelihood(0.3, 0.0), coarse.log_likelihood(0.3, 0.0)
        >>> bool(jnp.isclose(lp_coarse, 0.25 * lp_plain))
        True
    """

    base: AbstractSensor
    weight: float | Array = 1.0

    def __check_init__(self):
        if not isinstance(self.base, AbstractSensor):
            raise TypeError(f"`base` must be an AbstractSensor, got {type(self.base).__name__}")
        if isinstance(self.base, CoarsenedSensor):
            raise TypeError("`base` must not itself be a CoarsenedSensor: multiply the weights")
        _check_param("weight", self.weight)

    @property
    def likelihood_weight(self) -> float | Array:
        return self.weight

    def distribution(self, mean: ArrayLike) -> dist.Distribution:
        """``base``'s distribution (the predictive; not tempered)."""
        return self.base.distribution(mean)

    def log_likelihood(self, y: ArrayLike, mean: ArrayLike) -> Array:
        """``weight * base.log_likelihood(y, mean)``, elementwise."""
        return jnp.asarray(self.weight) * self.base.log_likelihood(y, mean)

    def sample(self, key, mean: ArrayLike) -> Array:
        return self.base.sample(key, mean)

    def noise_std(self, mean: ArrayLike) -> Array:
        return self.base.noise_std(mean)


    # The expected information gain asks for the predictive: base's tables, untempered.
    def outcome_support(self, max_mean: float | None = None,
                        tail_eps: float = 1e-6) -> int | None:
        return self.base.outcome_support(max_mean, tail_eps)

    def noise_table(self, mean: ArrayLike) -> tuple:
        return self.base.noise_table(mean)

    def outcome_table(self, y: ArrayLike) -> tuple:
        return self.base.outcome_table(y)

    def grid_log_likelihood(self, outcomes: tuple, noise: tuple) -> Array:
        return self.base.grid_log_likelihood(outcomes, noise)

    def log_likelihood_bound(self, outcomes: tuple, noise: tuple) -> tuple | None:
        return self.base.log_likelihood_bound(outcomes, noise)

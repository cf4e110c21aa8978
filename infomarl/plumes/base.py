"""Abstract interfaces of forward models (plumes) and sensors."""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
from numpyro.distributions import constraints

from infomarl._compat import restore_submodule_attributes
from infomarl.types import Array, ArrayLike, PRNGKey

# The first numpyro import of every infomarl module goes through here (inference imports plumes
# before it samples anything), so one repair covers arviz having made numpyro a lazy module.
restore_submodule_attributes("numpyro")

if TYPE_CHECKING:
    from infomarl.plumes.source import SourceParams

__all__ = ["AbstractPlume", "AbstractSensor", "IMPOSSIBLE_LOG_LIKELIHOOD"]


class AbstractPlume(eqx.Module):
    """A forward model: the mean signal a sensor at ``xy`` sees from a source ``params``.

    Subclasses implement :meth:`mean` for one source (scalar fields of ``SourceParams``) and
    positions ``xy[..., 2]`` (m); batching over sources is ``jax.vmap``.
    """

    @abc.abstractmethod
    def mean(self, params: SourceParams, xy: ArrayLike) -> Array:
        """Mean signal at ``xy[..., 2]`` (m) from the source ``params``; shape ``xy.shape[:-1]``."""


class AbstractSensor(eqx.Module):
    """A measurement model ``p(y | mean)`` around the plume's mean signal.

    A sensor needs two methods: :meth:`distribution`, a numpyro distribution of one
    measurement given the mean signal (the single definition behind :meth:`log_likelihood`,
    :meth:`sample`, ``Scenario.numpyro_model`` and every estimator), and
    :meth:`check_measurement`. What the expected information gain asks of a sensor
    (:meth:`outcome_support`, :meth:`noise_table`, :meth:`outcome_table`,
    :meth:`grid_log_likelihood`, :meth:`log_likelihood_bound`) has defaults derived from
    :meth:`distribution`; the built-in sensors override them with tables that split
    ``log p(y | mean)`` into a part per mean and a part per outcome.

    Set the class variable ``discrete = True`` for integer outcomes (counts, detections): the
    EIG then sums exactly over the outcomes where the distribution's support says which they
    are; otherwise it uses Monte Carlo outcomes drawn with :meth:`sample`.

    Example:
        A Gaussian sensor whose noise grows linearly with the signal::

            class LinearNoiseSensor(AbstractSensor):
                floor: float = 0.1
                slope: float = 0.05

                def distribution(self, mean):
                    return dist.Normal(mean, self.floor + self.slope * jnp.abs(mean))

                def check_measurement(self, y, name="y"):
                    check_finite(name, y)
    """

    #: ``True`` for sensors whose outcomes are integers (counts, detections).
    discrete: ClassVar[bool] = False
    #: A measurement value every sensor state can produce, substituted in masked-out slots
    #: so their (discarded) likelihood terms and gradients stay finite.
    fill_value: ClassVar[float] = 0.0

    @abc.abstractmethod
    def distribution(self, mean: ArrayLike) -> dist.Distribution:
        """Numpyro distribution of a measurement given the plume's mean signal ``mean``."""

    @property
    def likelihood_weight(self) -> float | Array:
        """The power ``w`` on this sensor's likelihood in inference: :meth:`log_likelihood`
        is ``w log p(y | mean)`` with ``p`` the density of :meth:`distribution` (the
        predictive, what a reading is expected to be). 1 for every sensor but
        :class:`~infomarl.plumes.CoarsenedSensor`; ``Scenario.numpyro_model`` scales its
        observation site by it, so NUTS targets what the filter does."""
        return 1.0

    @abc.abstractmethod
    def check_measurement(self, y: ArrayLike, name: str = "y") -> None:
        """Raise ``ValueError``/``TypeError`` (naming ``name``) if concrete ``y`` is invalid."""

    def log_likelihood(self, y: ArrayLike, mean: ArrayLike) -> Array:
        """Elementwise ``log p(y | mean)``; broadcasting ``y`` against ``mean``."""
        return self.distribution(mean).log_prob(y)

    def sample(self, key: PRNGKey, mean: ArrayLike) -> Array:
        """Draw one measurement per element of ``mean``."""
        return self.distribution(mean).sample(key)

    def noise_std(self, mean: ArrayLike) -> Array:
        """Standard deviation of a measurement given ``mean`` (for 1-sigma bands in plots)."""
        return self.distribution(mean).variance ** 0.5

    # -- what the expected information gain needs ----------------------------------------
    def outcome_support(self, max_mean: float | None = None,
                        tail_eps: float = 1e-6) -> int | None:
        """The number ``V`` of outcomes ``0..V-1`` an exact EIG sums over, or ``None``.

        Continuous sensors (``discrete`` False): ``None`` (the EIG uses Monte Carlo).
        Discrete ones, read from the support of ``distribution(max_mean)``: a boolean
        support gives 2, a bounded integer interval ``0..U`` gives ``U + 1`` (whatever
        ``max_mean``); the non-negative integers (counts) give, for a concrete ``max_mean``,
        the smallest ``C + 1`` with ``P(Y > C | max_mean) <= tail_eps`` and ``None`` without
        one. That cut holds for every mean ``<= max_mean`` when larger means shift the counts
        up (as for Poisson or binomial counts); a sensor for which it does not should
        override this method. Other supports give ``None``. Needs concrete values.

        Args:
            max_mean: the largest mean signal the sum must cover, or ``None``.
            tail_eps: the probability an unbounded support may leave out, in ``(0, 1)``.

        Raises:
            ValueError: ``tail_eps`` outside ``(0, 1)``, or counts whose tail does not fall
                below ``tail_eps`` within ``2**20`` values.
        """
        if not self.discrete:
            return None
        mean = jnp.asarray(0.0 if max_mean is None else max_mean, jnp.result_type(float))
        support = self.distribution(mean).support
        if support is constraints.boolean:
            return 2
        if not support.is_discrete or getattr(support, "lower_bound", None) is None \
                or not np.all(np.asarray(support.lower_bound) == 0):
            return None
        upper = getattr(support, "upper_bound", None)
        if upper is not None:
            return int(np.max(np.asarray(upper))) + 1
        if max_mean is None:
            return None
        if not 0.0 < float(tail_eps) < 1.0:
            raise ValueError(f"`tail_eps` must be in (0, 1), got {tail_eps!r}")
        return _count_support(self, mean, float(tail_eps))

    def noise_table(self, mean: ArrayLike) -> tuple[Array, ...]:
        """The factors of ``log p(y | mean)`` that depend on the mean only, elementwise.

        Default: ``(mean,)``, the mean itself (:meth:`grid_log_likelihood` rebuilds the
        distribution from it).
        """
        return (jnp.asarray(mean),)

    def outcome_table(self, y: ArrayLike) -> tuple[Array, ...]:
        """The factors of ``log p(y | mean)`` that depend on the outcome only, elementwise.

        Default: ``(y,)``.
        """
        return (jnp.asarray(y),)

    def grid_log_likelihood(self, outcomes: tuple, noise: tuple) -> Array:
        """``log p(y | mean)`` from ``outcome_table(y)`` and ``noise_table(mean)`` broadcast
        together; an impossible outcome scores a finite value <= -1e30 (so ``exp`` of it is
        exactly 0 and ``0 * log p`` stays 0).

        Default: :meth:`log_likelihood` of the default tables, with ``-inf`` and NaN (an
        outcome outside the support) floored at ``-1e30``.
        """
        ll = self.log_likelihood(outcomes[0], noise[0])
        return jnp.where(ll > IMPOSSIBLE_LOG_LIKELIHOOD, ll, IMPOSSIBLE_LOG_LIKELIHOOD)

    def log_likelihood_bound(self, outcomes: tuple, noise: tuple) -> tuple | None:
        """``(a, b)`` with ``log p(y | mean) <= a(mean) + b(y)``, or ``None`` (no bound).

        Default: ``(0, 0)`` for a discrete support (a probability mass is at most 1),
        ``None`` for a density (the EIG then stabilises its log-sum-exp in two passes).
        """
        if self.distribution(noise[0]).support.is_discrete:
            return 0.0, 0.0
        return None


#: The finite score of an impossible outcome in ``grid_log_likelihood``: exp of it is 0.
IMPOSSIBLE_LOG_LIKELIHOOD = -1e30
# The most count values the default ``outcome_support`` tries before giving up.
_MAX_COUNT_VALUES = 2**20


def _count_support(sensor: AbstractSensor, mean: Array, tail_eps: float) -> int:
    """Smallest ``C + 1`` with ``P(Y > C) <= tail_eps`` for counts ``Y ~ distribution(mean)``.

    The pmf over ``0..hi`` is summed from the top, so the upper tail has no cancellation;
    ``hi`` doubles until the last quarter of the values holds less than ``tail_eps / 100``
    (the tail beyond ``hi`` is then negligible for the light-tailed counts of a sensor).
    """
    d = sensor.distribution(mean)
    try:
        hi = int(np.ceil(float(d.mean) + 12.0 * float(d.variance) ** 0.5 + 40.0))
    except (NotImplementedError, TypeError, ValueError, OverflowError):
        hi = 64
    hi = min(max(hi, 8), _MAX_COUNT_VALUES)
    while True:
        values = jnp.arange(hi + 1, dtype=mean.dtype)
        pmf = np.exp(np.asarray(d.log_prob(values), np.float64))
        pmf = np.where(np.isfinite(pmf), pmf, 0.0)
        if np.sum(pmf[(3 * hi) // 4:]) <= 0.01 * tail_eps or hi >= _MAX_COUNT_VALUES:
            break
        hi = min(2 * hi, _MAX_COUNT_VALUES)
    above = np.append(np.cumsum(pmf[::-1])[::-1][1:], 0.0)  # P(c < Y <= hi), c = 0 .. hi
    ok = above <= tail_eps
    if np.sum(pmf[(3 * hi) // 4:]) > 0.01 * tail_eps:
        raise ValueError(f"the counts of {type(sensor).__name__} at mean {float(mean)!r} keep "
                         f"more than `tail_eps` = {tail_eps} beyond {hi}")
    return int(np.argmax(ok)) + 1

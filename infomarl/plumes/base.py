"""Abstract interfaces of forward models (plumes) and sensors."""

from __future__ import annotations

import abc
from typing import TYPE_CHECKING, ClassVar

import equinox as eqx
import numpyro.distributions as dist

from infomarl._compat import restore_submodule_attributes
from infomarl.types import Array, ArrayLike, PRNGKey

# The first numpyro import of every infomarl module goes through here (inference imports plumes
# before it samples anything), so one repair covers arviz having made numpyro a lazy module.
restore_submodule_attributes("numpyro")

if TYPE_CHECKING:
    from infomarl.plumes.source import SourceParams

__all__ = ["AbstractPlume", "AbstractSensor"]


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

    Each concrete sensor defines :meth:`distribution`, a numpyro distribution of one
    measurement given the mean signal, which is the single definition used by
    :meth:`log_likelihood`, :meth:`sample` and ``Scenario.numpyro_model``.
    """

    #: ``True`` for sensors whose outcomes are integers (counts, detections).
    discrete: ClassVar[bool] = False
    #: A measurement value every sensor state can produce, substituted in masked-out slots
    #: so their (discarded) likelihood terms and gradients stay finite.
    fill_value: ClassVar[float] = 0.0

    @abc.abstractmethod
    def distribution(self, mean: ArrayLike) -> dist.Distribution:
        """Numpyro distribution of a measurement given the plume's mean signal ``mean``."""

    @abc.abstractmethod
    def check_measurement(self, y: ArrayLike, name: str = "y") -> None:
        """Raise ``ValueError``/``TypeError`` (naming ``name``) if concrete ``y`` is invalid."""

    # -- what the expected information gain needs (each final sensor answers for itself) --
    @abc.abstractmethod
    def outcome_support(self, max_mean: float | None = None,
                        tail_eps: float = 1e-6) -> int | None:
        """Discrete sensors: the number ``V`` of outcomes ``0..V-1`` an exact EIG sums over
        (with ``max_mean=None``: the support if it does not depend on the mean, else
        ``None``); continuous sensors: ``None``."""

    @abc.abstractmethod
    def noise_table(self, mean: ArrayLike) -> tuple[Array, ...]:
        """The factors of ``log p(y | mean)`` that depend on the mean only, elementwise."""

    @abc.abstractmethod
    def outcome_table(self, y: ArrayLike) -> tuple[Array, ...]:
        """The factors of ``log p(y | mean)`` that depend on the outcome only, elementwise."""

    @abc.abstractmethod
    def grid_log_likelihood(self, outcomes: tuple, noise: tuple) -> Array:
        """``log p(y | mean)`` from ``outcome_table(y)`` and ``noise_table(mean)`` broadcast
        together; an impossible outcome scores a finite value <= -1e30."""

    @abc.abstractmethod
    def log_likelihood_bound(self, outcomes: tuple, noise: tuple) -> tuple | None:
        """``(a, b)`` with ``log p(y | mean) <= a(mean) + b(y)``, or ``None`` (no bound)."""

    def log_likelihood(self, y: ArrayLike, mean: ArrayLike) -> Array:
        """Elementwise ``log p(y | mean)``; broadcasting ``y`` against ``mean``."""
        return self.distribution(mean).log_prob(y)

    def sample(self, key: PRNGKey, mean: ArrayLike) -> Array:
        """Draw one measurement per element of ``mean``."""
        return self.distribution(mean).sample(key)

    def noise_std(self, mean: ArrayLike) -> Array:
        """Standard deviation of a measurement given ``mean`` (for 1-sigma bands in plots)."""
        return self.distribution(mean).variance ** 0.5

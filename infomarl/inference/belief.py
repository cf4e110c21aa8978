"""Beliefs over a source: the abstract belief, weighted particles, and the measurement log.

:class:`AbstractBelief` is what the information utilities (:mod:`infomarl.inference.information`)
ask of a belief; :class:`ParticleBelief` (here) and :class:`~infomarl.inference.GridBelief`
(:mod:`infomarl.inference.grid`) implement it. Neither imports the information module: it
dispatches on them.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import logsumexp

from infomarl._validation import (
    as_float_array,
    check_finite,
    check_positive_int,
    check_shape_last,
    is_concrete,
)
from infomarl.inference.resampling import get_resampler
from infomarl.plumes.source import PARAM_NAMES, Scenario, SourceParams
from infomarl.tree import take
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["AbstractBelief", "EIGResult", "MeasurementLog", "POISSON_TAIL_EPS", "ParticleBelief"]

#: Default truncation of an unbounded outcome sum (Poisson counts): counts are summed up to the
#: smallest ``C`` with ``P(Y > C | largest mean) <= POISSON_TAIL_EPS``.
POISSON_TAIL_EPS = 1e-6


class EIGResult(NamedTuple):
    """An expected-information-gain estimate.

    Attributes:
        eig: the EIG (nats); shape ``[K]`` for ``K`` single candidates, ``[]`` for one joint
            set, ``[B]`` for ``B`` joint sets.
        stderr: its Monte Carlo standard error (nats), same shape; ``0`` for exact sums.
        tail_mass: for exact sums over truncated outcomes (Poisson), the probability under the
            belief of the outcomes left out; ``0`` otherwise. The truncated sum
            under-estimates the EIG by at most ``tail_mass * max_i log(1 / w_i)``.
    """

    eig: Array
    stderr: Array
    tail_mass: Array


class AbstractBelief(eqx.Module):
    """A belief over a source: what the information utilities need of it.

    The moments and the entropy summarise it; :meth:`to_particles` gives it as weighted atoms
    over :class:`~infomarl.plumes.SourceParams`, on which the EIG estimators of
    :func:`~infomarl.inference.information.expected_information_gain` run; and
    :meth:`exact_information_gain` lets a belief that can sum the EIG exactly itself (a grid)
    answer first. Subclasses implement all five.
    """

    @abc.abstractmethod
    def mean(self) -> Array:
        """Posterior mean ``[D]`` (``(x, y, log_rate)`` for a source, or cell coordinates)."""

    @abc.abstractmethod
    def cov(self) -> Array:
        """Posterior covariance ``[D, D]``."""

    @abc.abstractmethod
    def entropy(self) -> Array:
        """Shannon entropy (nats, scalar) of the belief's atoms, the discrete distribution it
        holds: exact for a grid posterior; for particles ``-sum_i w_i log w_i`` (``log N`` for
        equal weights), not an estimate of a density's differential entropy (that is
        :func:`infomarl.inference.information.entropy`)."""

    @abc.abstractmethod
    def to_particles(self) -> ParticleBelief:
        """The belief as a :class:`ParticleBelief`, one particle per atom."""

    @abc.abstractmethod
    def exact_information_gain(self, model, candidates: ArrayLike, *, joint: bool = False,
                               max_count: int | None = None,
                               tail_eps: float = POISSON_TAIL_EPS) -> EIGResult | None:
        """The exact EIG (nats) of measurements at ``candidates`` under ``model``, where this
        belief sums it itself; ``None`` to leave it to the estimators on
        :meth:`to_particles`. Arguments and shapes as
        :func:`~infomarl.inference.information.expected_information_gain`."""


class ParticleBelief(AbstractBelief):
    """A weighted particle approximation of a posterior over a source.

    Attributes:
        particles: ``SourceParams`` with fields of shape ``[N]``.
        log_weights: ``[N]`` log-weights (need not be normalized; ``-inf`` = zero weight).

    Stack many beliefs (e.g. one per agent) with a leading axis and ``jax.vmap`` the methods.
    """

    particles: SourceParams
    log_weights: Array

    def __check_init__(self):
        shapes = {jnp.shape(f) for f in self.particles}
        if len(shapes) != 1:
            raise ValueError(f"`particles` fields must share one shape, got {shapes}")
        if next(iter(shapes)) != jnp.shape(self.log_weights):
            raise ValueError(
                f"`log_weights` shape {jnp.shape(self.log_weights)} must match the particles' "
                f"shape {next(iter(shapes))}")
        if is_concrete(self.log_weights) and jnp.ndim(self.log_weights) == 1:
            lw = np.asarray(self.log_weights)
            if np.any(np.isnan(lw)) or not np.any(np.isfinite(lw)) or np.any(lw == np.inf):
                raise ValueError(
                    "`log_weights` must be finite or -inf, with at least one finite entry "
                    "(got NaN, +inf, or all -inf)")

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_prior(cls, key: PRNGKey, scenario: Scenario, num_particles: int) -> ParticleBelief:
        """``num_particles`` equally weighted draws from ``scenario.prior``."""
        num_particles = check_positive_int("num_particles", num_particles)
        particles = scenario.sample_prior(key, num_particles)
        return cls(particles, jnp.full((num_particles,), -np.log(num_particles),
                                       dtype=particles.x.dtype))

    @classmethod
    def from_samples(cls, samples, log_weights: ArrayLike | None = None) -> ParticleBelief:
        """A belief from samples: a ``SourceParams``, a mapping with keys ``x``, ``y``,
        ``log_rate`` (e.g. ``numpyro.infer.MCMC.get_samples()``), or an array ``[N, 3]``.

        Extra leading axes (chains) are flattened. Equal weights unless ``log_weights`` given.
        """
        if isinstance(samples, SourceParams):
            params = samples
        elif isinstance(samples, Mapping):
            missing = [n for n in PARAM_NAMES if n not in samples]
            if missing:
                raise ValueError(f"`samples` is missing the sites {missing}")
            params = SourceParams(*(jnp.asarray(samples[n]) for n in PARAM_NAMES))
        else:
            arr = as_float_array("samples", samples)
            check_shape_last("samples", arr, 3)
            params = SourceParams.unstack(arr)
        params = SourceParams(*(as_float_array(n, jnp.ravel(v))
                                for n, v in zip(PARAM_NAMES, params, strict=True)))
        n = params.x.shape[0]
        if n == 0:
            raise ValueError("`samples` must hold at least one sample")
        for name, v in zip(PARAM_NAMES, params, strict=True):
            check_finite(f"samples[{name!r}]", v)
        if log_weights is None:
            log_weights = jnp.full((n,), -np.log(n), dtype=params.x.dtype)
        return cls(params, jnp.ravel(jnp.asarray(log_weights)))

    # -- summaries --------------------------------------------------------------------------
    @property
    def num_particles(self) -> int:
        """``N``, the number of particles (static)."""
        return self.log_weights.shape[-1]

    def array(self) -> Array:
        """Particles as an array ``[N, 3]`` in the order ``(x, y, log_rate)``."""
        return self.particles.stack()

    def normalized_log_weights(self) -> Array:
        """``[N]`` log-weights that logsumexp to 0."""
        return self.log_weights - logsumexp(self.log_weights, axis=-1, keepdims=True)

    def weights(self) -> Array:
        """``[N]`` normalized weights summing to 1."""
        return jax.nn.softmax(self.log_weights, axis=-1)

    def ess(self) -> Array:
        """Effective sample size ``1 / sum w_i^2``, in ``[1, N]`` (scalar)."""
        lw = self.normalized_log_weights()
        return jnp.exp(-logsumexp(2.0 * lw, axis=-1))

    def mean(self) -> Array:
        """Posterior mean ``[3]`` of ``(x, y, log_rate)`` (m, m, log rate)."""
        return jnp.einsum("n,nd->d", self.weights(), self.array())

    def cov(self) -> Array:
        """Posterior covariance ``[3, 3]`` of ``(x, y, log_rate)`` (weighted, biased)."""
        w = self.weights()
        centred = self.array() - self.mean()
        return jnp.einsum("n,nd,ne->de", w, centred, centred)

    def std(self) -> Array:
        """Posterior standard deviations ``[3]`` of ``(x, y, log_rate)``."""
        return jnp.sqrt(jnp.diagonal(self.cov()))

    def entropy(self) -> Array:
        """``-sum_i w_i log w_i`` (nats): the entropy of the weights, ``log N`` for equal
        weights and 0 for one particle of weight 1. A property of the particle set, not of
        the density it approximates: :func:`infomarl.inference.information.entropy`
        estimates that."""
        lw = self.normalized_log_weights()
        alive = lw > -jnp.inf
        safe = jnp.where(alive, lw, 0.0)  # no 0 * inf in the unused branch (finite gradients)
        return -jnp.sum(jnp.where(alive, jnp.exp(safe) * safe, 0.0), axis=-1)

    def to_particles(self) -> ParticleBelief:
        """The belief itself."""
        return self

    def exact_information_gain(self, model, candidates: ArrayLike, *, joint: bool = False,
                               max_count: int | None = None,
                               tail_eps: float = POISSON_TAIL_EPS) -> None:
        """``None``: the EIG estimators (exact sums over discrete outcomes, Monte Carlo over
        continuous ones) work on the particles directly."""
        return None

    def resample(self, key: PRNGKey, method: str = "systematic",
                 num_samples: int | None = None) -> ParticleBelief:
        """An equally weighted belief drawn from this one.

        Args:
            key: PRNG key.
            method: ``"systematic"`` (default), ``"stratified"``, ``"multinomial"`` or
                ``"residual"``, or a callable ``(key, weights, num_samples) -> indices``.
            num_samples: number of particles of the result (default ``N``).
        """
        resampler = get_resampler(method)
        n = self.num_particles if num_samples is None else check_positive_int(
            "num_samples", num_samples)
        idx = resampler(key, self.weights(), n)
        particles = take(self.particles, idx)
        return ParticleBelief(particles, jnp.full((n,), -np.log(n), self.log_weights.dtype))


class MeasurementLog(NamedTuple):
    """A fixed-capacity history of measurements (static shapes under ``jit``).

    Attributes:
        xy: ``[C, 2]`` measurement positions (m).
        y: ``[C]`` measured values.
        mask: ``[C]`` ``True`` where a slot holds a measurement.
        count: scalar int, the number of measurements ever appended.

    At capacity the log is a ring buffer: appending overwrites the *oldest* measurement. The
    particle weights still carry every measurement, but MCMC rejuvenation then targets the
    posterior given the last ``C`` measurements only (a sliding window). Choose ``capacity``
    at least the number of updates of a run to keep rejuvenation exact; ``is_full`` and the
    filter's ``UpdateInfo.log_overflow`` say when this happens.
    """

    xy: Array
    y: Array
    mask: Array
    count: Array

    @classmethod
    def empty(cls, capacity: int, dtype=None) -> MeasurementLog:
        """An empty log of ``capacity`` slots."""
        capacity = check_positive_int("capacity", capacity)
        dtype = jnp.result_type(float) if dtype is None else dtype
        return cls(jnp.zeros((capacity, 2), dtype), jnp.zeros((capacity,), dtype),
                   jnp.zeros((capacity,), bool), jnp.zeros((), jnp.int32))

    @property
    def capacity(self) -> int:
        """``C``, the number of slots (static)."""
        return self.mask.shape[-1]

    @property
    def size(self) -> Array:
        """Number of measurements held, ``min(count, C)``."""
        return jnp.minimum(self.count, self.capacity)

    @property
    def is_full(self) -> Array:
        """``True`` once ``count >= C`` (the next append drops the oldest measurement)."""
        return self.count >= self.capacity

    def append(self, xy: ArrayLike, y: ArrayLike, valid: ArrayLike = True) -> MeasurementLog:
        """Add one measurement (``xy[2]``, scalar ``y``); a no-op where ``valid`` is False."""
        slot = self.count % self.capacity
        valid = jnp.asarray(valid)
        new_xy = self.xy.at[slot].set(jnp.asarray(xy, self.xy.dtype))
        new_y = self.y.at[slot].set(jnp.asarray(y, self.y.dtype))
        new_mask = self.mask.at[slot].set(True)
        return MeasurementLog(
            jnp.where(valid, new_xy, self.xy), jnp.where(valid, new_y, self.y),
            jnp.where(valid, new_mask, self.mask), self.count + valid.astype(jnp.int32))

    def ordered(self) -> tuple[Array, Array, Array]:
        """``(xy, y, mask)`` with the held measurements oldest first (for plotting)."""
        shift = jnp.where(self.is_full, self.count % self.capacity, 0)
        roll = lambda a: jnp.roll(a, -shift, axis=0)
        return roll(self.xy), roll(self.y), roll(self.mask)

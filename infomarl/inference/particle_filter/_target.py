"""The rejuvenation target: the posterior given the measurement log, in unconstrained space.

Measurements fill a log from slot 0, so until it wraps only a prefix is in use; the target sums
the smallest of a few static prefix lengths that covers it (a ``lax.switch``), so a move costs
what the log holds rather than its capacity. The kernel keeps each particle's target in
``FilterState.log_target`` and updates it term by term; the helpers here also evaluate it
afresh.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from infomarl.inference.belief import MeasurementLog
from infomarl.inference.particle_filter._state import from_unconstrained, to_unconstrained
from infomarl.plumes.source import Scenario, SourceParams, SourcePrior
from infomarl.types import Array

#: Log capacity from which :func:`_prefix_buckets` adds the eighths above ``C/4``.
_FINE_BUCKETS_FROM = 256


def _prefix_buckets(capacity: int) -> tuple[int, ...]:
    """Static prefix lengths the target may sum the log over: ``C/16, C/8, C/4, C/2, C``,
    and for logs of ``_FINE_BUCKETS_FROM`` slots or more also ``3C/8, 5C/8, 3C/4, 7C/8``
    (rounded up to multiples of 8).

    Each bucket is one more branch to compile, so small logs keep the five powers of two,
    whose waste (slots summed beyond those held) is at most 2x; the eighths cap the waste
    above ``C/4`` at 1.5x.
    """
    fractions = ((1, 16), (1, 8), (1, 4), (1, 2))
    if capacity >= _FINE_BUCKETS_FROM:
        fractions += ((3, 8), (5, 8), (3, 4), (7, 8))
    sizes = {min(capacity, max(8, -(-capacity * m // d // 8) * 8)) for m, d in fractions}
    return tuple(sorted(sizes | {capacity}))


def _bucket_index(prefixes: tuple[int, ...], size: Array) -> Array:
    """Index of the smallest prefix bucket ``>= size``."""
    return jnp.sum(jnp.asarray(prefixes)[:-1] < size).astype(jnp.int32)


def _prior_term(z: Array, prior: SourcePrior) -> tuple[SourceParams, Array]:
    """``(params, log prior density in unconstrained space)`` at ``z[..., 3]``: the prior part
    of :func:`_log_target`."""
    params, log_jac = from_unconstrained(z, prior)
    # The uniform box prior is constant inside; z-space never leaves the box.
    return params, prior.log_prob(params) + log_jac


def _prior_target(params: SourceParams, prior: SourcePrior) -> Array:
    """``[N]`` the particles' log target of an empty log (through ``z`` and back, as the
    moves compute it)."""
    _, out = _prior_term(to_unconstrained(params, prior), prior)
    return jnp.where(jnp.isnan(out), -jnp.inf, out)


def _prefix_log_likelihood(size: int, _operand, *, params: SourceParams, scenario: Scenario,
                           log: MeasurementLog, log_temper: Array) -> Array:
    """The tempered log-likelihood of the first ``size`` slots of the log (a static size;
    ``_operand`` is the unused operand of a ``lax.switch`` branch)."""
    temper = log_temper[:size]
    active = temper > 0
    terms = scenario.log_likelihood_terms(params, log.xy[:size], log.y[:size], mask=active)
    return jnp.sum(jnp.where(active, temper * terms, 0.0))


def _log_target(z: Array, scenario: Scenario, log: MeasurementLog, log_temper: Array,
                bucket: Array | None = None, factor_fn=None, factor_coeffs=None) -> Array:
    """Log posterior density at ``z[3]`` (unconstrained space) given the log.

    Args:
        z: one point ``[3]``.
        scenario: the ``Scenario``.
        log: the ``MeasurementLog`` of capacity ``C``.
        log_temper: ``[C]`` each slot's weight (0: not in the target; the batch being
            assimilated enters at its tempering exponent).
        bucket: an index into :func:`_prefix_buckets` whose prefix holds every weighted
            slot; ``None`` sums all slots.
        factor_fn: optional ``factor_fn(params, coeffs)``, an extra log-likelihood factor
            (e.g. the fused likelihood of teammates' data), at ``factor_coeffs``.

    Returns:
        ``[]`` the log target (nats; ``-inf`` where NaN).
    """
    params, lp = _prior_term(z, scenario.prior)
    if factor_fn is not None:
        lp = lp + factor_fn(params, factor_coeffs)
    terms = partial(_prefix_log_likelihood, params=params, scenario=scenario, log=log,
                    log_temper=log_temper)
    if bucket is None:
        ll = terms(log.capacity, None)
    else:
        ll = jax.lax.switch(bucket, [partial(terms, p) for p in _prefix_buckets(log.capacity)],
                            None)
    out = lp + ll
    return jnp.where(jnp.isnan(out), -jnp.inf, out)


def _without_overwritten(target: Array, particles: SourceParams, scenario: Scenario,
                         gone: tuple[Array, Array, Array]) -> Array:
    """``[A, N]`` the kept targets less the log-likelihood of the slots a batch overwrites.

    ``gone = (xy[A, B, 2], y[A, B], mask[A, B])``: the measurements the batch's accepted
    entries push out of each filter's log (``mask`` False where a slot was empty).
    """
    gone_xy, gone_y, gone_mask = gone
    d = jax.vmap(lambda ps, gx, gy, gm: jax.vmap(
        lambda p: scenario.log_likelihood(p, gx, gy, mask=gm))(ps))(
        particles, gone_xy, gone_y, gone_mask)
    # A term that was not finite made the particle's target -inf: it stays so.
    d = jnp.where(jnp.isfinite(d), d, jnp.inf)
    return jnp.where(jnp.isfinite(target), target - d, target)


def _fresh_log_targets(particles: SourceParams, scenario: Scenario, logs: MeasurementLog,
                       factor_fn, coeffs: Array, dtype) -> Array:
    """``[A, N]`` every filter's target at its particles, evaluated over its whole log (a
    batch larger than the log, whose dropped entries the kept target cannot follow)."""
    return jax.vmap(lambda p, lg, cf: jax.vmap(partial(
        _log_target, scenario=scenario, log=lg, log_temper=lg.mask.astype(dtype),
        factor_fn=factor_fn, factor_coeffs=cf))(to_unconstrained(p, scenario.prior)))(
        particles, logs, coeffs)


def _batch_ll(params: SourceParams, scenario: Scenario, xy: Array, y: Array,
              valid: Array) -> Array:
    """``[N]`` joint log-likelihood of a measurement batch for each particle (NaN -> -inf)."""
    ll = jax.vmap(lambda p: scenario.log_likelihood(p, xy, y, mask=valid))(params)
    return jnp.where(jnp.isnan(ll), -jnp.inf, ll)


def _batch_factor_ll(factor_fn, params: SourceParams, scenario: Scenario, xy: Array, y: Array,
                     valid: Array, increment: Array) -> Array:
    """``[N]`` what a batch adds to each particle's target: its joint log-likelihood, plus the
    fused factor at the coefficient ``increment`` when ``factor_fn`` is given."""
    ll = _batch_ll(params, scenario, xy, y, valid)
    if factor_fn is not None:
        extra = factor_fn(params, increment)
        ll = ll + jnp.where(jnp.isnan(extra), -jnp.inf, extra)
    return ll

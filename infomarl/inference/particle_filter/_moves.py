"""Resample-move rejuvenation: resampling, then MCMC chains targeting the log's posterior.

Chains run in the unconstrained space with a random-walk Metropolis proposal scaled by the
resampled cloud's covariance (every chain in one batched step), an independent
Metropolis-Hastings proposal from a multivariate t fitted to that cloud, or blackjax's HMC,
for an adaptive number of steps. A team moves only the filters that need it, gathered a chunk at a
time, so a large team pays for the filters that move.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import blackjax
import jax
import jax.numpy as jnp

from infomarl.inference.belief import MeasurementLog
from infomarl.inference.particle_filter._state import (
    _Batch,
    _Carry,
    _Config,
    from_unconstrained,
    to_unconstrained,
)
from infomarl.inference.particle_filter._target import (
    _batch_factor_ll,
    _bucket_index,
    _log_target,
    _prefix_buckets,
)
from infomarl.plumes.source import Scenario, SourceParams
from infomarl.types import Array

#: The largest number of filters moved together by the team kernel (:func:`_move_chunk_size`).
_MOVE_CHUNK = 8


def _move_chunk_size(num_filters: int) -> int:
    """Filters per resample-move batch in a team of ``num_filters``: ``min(_MOVE_CHUNK, A)``.

    The team kernel gathers the filters that need a move and moves them ``chunk`` at a time,
    as many chunks as they fill, so a team of many filters (a batch of envs folded into one
    team) pays for the filters that move, rounded up to a chunk.
    """
    return min(_MOVE_CHUNK, num_filters)


class _ChainsState(NamedTuple):
    """Every chain of a batched random walk: positions ``[n, d]`` and log densities ``[n]``."""

    position: Array
    logdensity: Array


def _random_walk_init(logdensity: Callable, z: Array) -> _ChainsState:
    """Chains at ``z[n, d]``, their log densities evaluated."""
    return _ChainsState(z, jax.vmap(logdensity)(z))


def _random_walk_step(logdensity: Callable, scale_tril: Array, key,
                      state: _ChainsState) -> tuple[_ChainsState, Array]:
    """One random-walk Metropolis step of every chain at once.

    The same transition as blackjax's additive random walk with a ``N(0, L L^T)`` proposal
    (``L = scale_tril``), but batched: one normal draw ``[n, d]`` and one uniform draw ``[n]``
    per step for every chain, where ``vmap`` over blackjax's kernel splits a key and draws
    twice per chain, which costs likelihood passes. Returns the new state and each chain's
    acceptance probability ``min(1, p(z') / p(z))`` (0 where non-finite).
    """
    key_noise, key_accept = jax.random.split(key)
    z, lp = state
    proposal = z + jax.random.normal(key_noise, z.shape, z.dtype) @ scale_tril.T
    lp_new = jax.vmap(logdensity)(proposal)
    return _metropolis(key_accept, state, proposal, lp_new, lp_new - lp)


def _metropolis(key, state: _ChainsState, proposal: Array, lp_new: Array,
                log_ratio: Array) -> tuple[_ChainsState, Array]:
    """Accept each chain's ``proposal`` with probability ``min(1, exp(log_ratio))`` (a NaN
    ratio, both densities ``-inf``, is never accepted): the new state and the acceptance
    probabilities."""
    log_ratio = jnp.where(jnp.isnan(log_ratio), -jnp.inf, log_ratio)
    log_u = jnp.log(jax.random.uniform(key, state.logdensity.shape, state.logdensity.dtype))
    accept = log_u < log_ratio
    state = _ChainsState(jnp.where(accept[:, None], proposal, state.position),
                         jnp.where(accept, lp_new, state.logdensity))
    return state, jnp.exp(jnp.minimum(log_ratio, 0.0))


#: Degrees of freedom of the independent proposal's multivariate t (``move="independent"``):
#: heavier tails than the cloud's Gaussian, so a posterior wider than the resampled cloud (a
#: cloud that tempering left narrow) is still reached.
_INDEPENDENT_DOF = 5.0


def _t_log_kernel(mean: Array, whiten: Array, z: Array) -> Array:
    """``[n]`` the multivariate t log density (``_INDEPENDENT_DOF``, location ``mean``, scale
    ``inv(whiten) inv(whiten)^T``) at ``z[n, d]``, up to a constant."""
    d = z.shape[-1]
    m = jnp.sum(((z - mean) @ whiten.T) ** 2, -1)
    return -0.5 * (_INDEPENDENT_DOF + d) * jnp.log1p(m / _INDEPENDENT_DOF)


def _independent_step(logdensity: Callable, mean: Array, scale_tril: Array, whiten: Array,
                      key, state: _ChainsState) -> tuple[_ChainsState, Array]:
    """One independent Metropolis-Hastings step of every chain at once.

    Proposals are drawn from one multivariate t fitted to the resampled cloud (location its
    mean, scale its covariance, ``_INDEPENDENT_DOF`` degrees of freedom), whatever the
    chain's position, and accepted with ``min(1, p(z') q(z) / (p(z) q(z')))``: on a
    posterior the cloud already resembles almost every proposal is accepted, so each step
    is nearly a fresh draw. Returns the new state and each chain's acceptance probability.
    """
    key_g, key_chi, key_accept = jax.random.split(key, 3)
    z, lp = state
    n, d = z.shape
    g = jax.random.normal(key_g, (n, d), z.dtype)
    chi2 = 2.0 * jax.random.gamma(key_chi, _INDEPENDENT_DOF / 2.0, (n, 1), z.dtype)
    proposal = mean + (g * jnp.sqrt(_INDEPENDENT_DOF / chi2)) @ scale_tril.T
    lp_new = jax.vmap(logdensity)(proposal)
    log_ratio = (lp_new - lp + _t_log_kernel(mean, whiten, z)
                 - _t_log_kernel(mean, whiten, proposal))
    return _metropolis(key_accept, state, proposal, lp_new, log_ratio)


def _hmc_init(logdensity: Callable, z: Array):
    """blackjax HMC states at ``z[n, d]`` (log densities and their gradients)."""
    return jax.vmap(lambda p: blackjax.mcmc.hmc.init(p, logdensity))(z)


def _hmc_step(logdensity: Callable, step_size: Array, inverse_mass_matrix: Array,
              num_integration_steps: int, key, states):
    """One blackjax HMC step of every chain (``vmap``-ed, a key per chain)."""
    kernel = blackjax.mcmc.hmc.build_kernel()

    def one(k, st):
        return kernel(k, st, logdensity, step_size, inverse_mass_matrix, num_integration_steps)

    states, info = jax.vmap(one)(jax.random.split(key, states.position.shape[0]), states)
    return states, info.acceptance_rate


def _run_chains(key, states, step_fn: Callable, steps: tuple[int, int], whiten: Array,
                tolerance: float):
    """MCMC transitions from each chain of ``states`` (all chains in one batched step).

    ``states`` holds every chain at once (``states.position`` ``[n, d]``, ``states.logdensity``
    ``[n]``) and ``step_fn(key, states) -> (states, acceptance[n])`` advances them all. Runs
    ``steps[0]`` transitions, then (if ``steps[1] > steps[0]``) more while the mean squared
    whitened jump ``mean_i |whiten @ (z_i - z0_i)|^2`` grows by more than ``tolerance`` per
    step, up to ``steps[1]``. Returns ``(final states, mean acceptance, number of steps)``.
    """
    lo, hi = steps
    z = states.position
    zero = jnp.zeros((), z.dtype)
    _, states, count, acc_sum, _, _ = jax.lax.while_loop(
        partial(_chains_continue, lo, hi, tolerance),
        partial(_chains_advance, step_fn, z, whiten, lo, hi),
        (key, states, jnp.zeros((), jnp.int32), zero, zero, zero))
    return states, acc_sum / jnp.maximum(count, 1), count


def _chains_advance(step_fn: Callable, z0: Array, whiten: Array, lo: int, hi: int, carry):
    """One transition of :func:`_run_chains`, with the mean squared whitened jump from
    ``z0`` when the number of steps adapts."""
    key, states, count, acc_sum, msd, _ = carry
    key, key_step = jax.random.split(key)
    states, acc = step_fn(key_step, states)
    acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
    new_msd = msd
    if hi > lo:
        jump = (states.position - z0) @ whiten.T
        new_msd = jnp.mean(jnp.sum(jump**2, -1))
    return key, states, count + 1, acc_sum + jnp.mean(acc), new_msd, msd


def _chains_continue(lo: int, hi: int, tolerance: float, carry) -> Array:
    """Whether :func:`_run_chains` takes another step."""
    _, _, count, _, msd, prev = carry
    more = count < lo
    if hi > lo:
        more = more | ((count < hi) & (msd > (1.0 + tolerance) * prev))
    return more


def _resample_move(cfg: _Config, bucket: Array, scenario: Scenario, key, params: SourceParams,
                   log_w: Array, log: MeasurementLog, temper: Array, log_step_scale: Array,
                   coeffs: Array | None = None, target: Array | None = None):
    """Resample one filter's ``N`` particles, then run the MCMC chains from them.

    Args:
        cfg: the kernel's resolved options.
        bucket: the prefix bucket of the log the target sums (see :func:`_log_target`).
        scenario: the ``Scenario``.
        key: PRNG key (split into resampling and moves).
        params: the particles (``[N]`` leaves); ``log_w``: their ``[N]`` log-weights.
        log: the filter's ``MeasurementLog``; ``temper``: ``[C]`` its slot weights.
        log_step_scale: the adapted log multiplier of the step size.
        coeffs: the fused factor's coefficients at this stage (with ``cfg.factor_fn``).
        target: ``[N]`` the particles' current log target (the chains start from it), or
            ``None`` (evaluated at the resampled particles).

    Returns:
        ``(moved particles, mean acceptance, new log_step_scale, steps, log target [N])``,
        the target at the moved particles.
    """
    key_resample, key_move = jax.random.split(key)
    n = log_w.shape[0]
    idx = cfg.resampler(key_resample, jax.nn.softmax(log_w), n)
    z = z0 = to_unconstrained(params, scenario.prior)[idx]
    dtype = z.dtype
    logdensity = partial(_log_target, scenario=scenario, log=log, log_temper=temper,
                         bucket=bucket, factor_fn=cfg.factor_fn, factor_coeffs=coeffs)
    if cfg.steps[1] == 0:
        moved, _ = from_unconstrained(z, scenario.prior)
        # Without a kept target nobody reads it: no pass over the log for it.
        lp = jnp.zeros((n,), dtype) if target is None else target[idx]
        return moved, jnp.zeros((), dtype), log_step_scale, jnp.zeros((), jnp.int32), lp
    # Proposal geometry from the resampled cloud; a relative jitter keeps it positive
    # definite when the particles have (nearly) collapsed.
    cov = jnp.cov(z, rowvar=False).astype(dtype)
    scale = jnp.maximum(jnp.diagonal(cov), 1e-8)
    cov = cov + jnp.diag(1e-4 * scale + 1e-10)
    chol = jnp.linalg.cholesky(cov)
    whiten = jax.scipy.linalg.solve_triangular(chol, jnp.eye(3, dtype=dtype), lower=True)
    s = cfg.step_scale * jnp.exp(log_step_scale)
    if cfg.move in ("rwmh", "independent"):
        if cfg.move == "rwmh":
            step_fn = partial(_random_walk_step, logdensity, s * chol)
        else:  # the proposal's scale is the cloud's covariance times s^2
            step_fn = partial(_independent_step, logdensity, jnp.mean(z, 0), s * chol,
                              whiten / s)
        # The kept log target saves the chains' initial pass over the log.
        states = (_random_walk_init(logdensity, z) if target is None
                  else _ChainsState(z, target[idx]))
    else:  # HMC needs the gradient at the start: blackjax's init evaluates it
        step_fn = partial(_hmc_step, logdensity, s, cov, cfg.num_integration_steps)
        states = _hmc_init(logdensity, z)
    lp0 = states.logdensity
    states, acc, count = _run_chains(key_move, states, step_fn, cfg.steps, whiten,
                                     cfg.jump_tolerance)
    # A non-finite proposal geometry (overflowing covariance) must not leak NaN particles:
    # such chains stay where resampling put them.
    finite = jnp.all(jnp.isfinite(states.position), -1)
    z = jnp.where(finite[:, None], states.position, z0)
    lp = jnp.where(finite, states.logdensity, lp0)
    acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
    if cfg.adapt_step:
        log_step_scale = jnp.clip(log_step_scale + 0.5 * (acc - cfg.target_acceptance), -5, 3)
    moved, _ = from_unconstrained(z, scenario.prior)
    return moved, acc, log_step_scale, count, lp


class _Moving(NamedTuple):
    """What a team's moves at one tempering stage read (leading axis ``A``)."""

    key: Array  # [A] each filter's move key
    log_w: Array  # [A, N] the stage's weights
    lam: Array  # [A] the tempering exponent reached
    temper: Array  # [A, C] the log's slot weights, the batch at lam
    coeffs: Array  # [A, R] the fused factor's coefficients at lam
    target: Array | None  # [A, N] the kept target plus lam of the batch, if kept
    bucket: Array  # the prefix bucket, one for the team


def _move_team(cfg: _Config, batch: _Batch, c: _Carry, key_move: Array, log_w: Array,
               lam: Array, temper: Array, do_move: Array):
    """Resample-move the filters of a team with ``do_move[A]`` set, a chunk at a time.

    The filters that need a move come first, and they move in chunks of
    :func:`_move_chunk_size` filters, as many chunks as they fill (a loop with a traced trip
    count), so the cost follows the number of filters that move, not the team's size.

    Returns:
        ``(params, ll[A, N], acceptance[A], log_step_scale[A], steps[A], target)``: moved
        filters updated, the others as in ``c`` (zero acceptance and steps); ``ll`` is the
        batch's log-likelihood at the moved particles and ``target`` their kept target
        without the batch (``None`` when none is kept).
    """
    logs = batch.logs
    num_filters = lam.shape[0]
    # One prefix bucket for the whole team: unbatched, so the switch stays a switch.
    bucket = _bucket_index(_prefix_buckets(logs.capacity), jnp.max(logs.size))
    # The factor is tempered with the batch: previous + lam * increment.
    coeffs = batch.prev_coeffs + lam[:, None] * batch.incr_coeffs
    # The move's target: the kept one plus lam of the batch (and factor increment).
    target = None if c.target is None else c.target + lam[:, None] * c.ll
    moving = _Moving(key_move, log_w, lam, temper, coeffs, target, bucket)
    chunk = _move_chunk_size(num_filters)
    order = jnp.argsort(~do_move, stable=True)
    count = jnp.sum(do_move.astype(jnp.int32))
    num_chunks = (count + chunk - 1) // chunk
    zeros = jnp.zeros((num_filters,), log_w.dtype)
    izeros = jnp.zeros((num_filters,), jnp.int32)
    return jax.lax.fori_loop(
        0, num_chunks, partial(_move_chunk, cfg, batch, c, moving, order, chunk),
        (c.params, c.ll, zeros, c.log_step_scale, izeros, c.target))


def _move_chunk(cfg: _Config, batch: _Batch, c: _Carry, moving: _Moving, order: Array,
                chunk: int, i: Array, out):
    """Move the ``i``-th chunk of the filters in ``order`` and write them into ``out``.

    The last chunk is shifted to stay in range; a filter it repeats is moved again from the
    same inputs and key, so with the same result.
    """
    num_filters = order.shape[0]
    first = jnp.minimum(i * chunk, num_filters - chunk)
    idx = jax.lax.dynamic_slice(order, (first,), (chunk,))
    take = lambda v: v[idx]  # noqa: E731
    params, acc, lss, steps, lp = jax.vmap(partial(_resample_move, cfg, moving.bucket,
                                                   batch.scenario))(
        moving.key[idx], jax.tree.map(take, c.params), moving.log_w[idx],
        jax.tree.map(take, batch.logs), moving.temper[idx], c.log_step_scale[idx],
        moving.coeffs[idx], None if moving.target is None else moving.target[idx])
    ll = jax.vmap(partial(_batch_factor_ll, cfg.factor_fn), in_axes=(0, None, 0, 0, 0, 0))(
        params, batch.scenario, batch.xy[idx], batch.y[idx], batch.valid[idx],
        batch.incr_coeffs[idx])
    put = lambda full, part: full.at[idx].set(part)  # noqa: E731
    o_params, o_ll, o_acc, o_lss, o_steps, o_target = out
    if c.target is not None:
        # Back to lam = 0: the move's target less lam of the batch.
        base = jnp.where(jnp.isfinite(lp), lp - moving.lam[idx, None] * ll, -jnp.inf)
        o_target = put(o_target, base)
    return (jax.tree.map(put, o_params, params), put(o_ll, ll), put(o_acc, acc),
            put(o_lss, lss), put(o_steps, steps), o_target)

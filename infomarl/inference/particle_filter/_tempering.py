"""Adaptive tempering: a measurement's likelihood enters in stages that keep the ESS up.

Each stage raises the tempering exponent by the largest ``delta`` that keeps the ESS at
``ess_threshold * N`` (blackjax's ``dichotomy`` on ``log_ess``) and is followed by a
resample-move; a measurement that keeps the ESS above the threshold takes one stage, the plain
bootstrap reweighting, without entering the loop. The stages of a team are decided together
(one ``lax.while_loop``, one ``lax.cond`` per branch), so branches stay branches.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from blackjax.smc.ess import log_ess
from blackjax.smc.solver import dichotomy
from jax.scipy.special import logsumexp

from infomarl.inference.particle_filter._moves import _move_team
from infomarl.inference.particle_filter._state import FilterState, _Batch, _Carry, _Config
from infomarl.inference.particle_filter._target import _batch_factor_ll
from infomarl.plumes.source import Scenario
from infomarl.types import Array


def _tempered(lw: Array, ll: Array, delta: Array) -> Array:
    """Log-weights ``lw`` times the likelihood ``exp(ll)`` to the power ``delta``."""
    return lw + jnp.where(delta > 0, delta * ll, 0.0)


def _reweighting_kl(log_w_new: Array, ll: Array, delta: Array, log_norm: Array) -> Array:
    """``KL(w' || w) = sum_i w'_i (log w'_i - log w_i)`` (nats) of one reweighting stage.

    ``w'_i = w_i exp(delta * ll_i - log_norm)``, so ``log w'_i - log w_i = delta * ll_i -
    log_norm`` and the KL needs no weights but the new ones: ``log_w_new[..., N]``
    (normalized), ``ll[..., N]``, ``delta[..., 1]`` and ``log_norm[...]`` (the stage's
    log-normalizer); returns ``[...]``, floored at 0 against round-off.
    """
    w = jnp.exp(log_w_new)
    expected = jnp.sum(jnp.where(w > 0, w * jnp.where(delta > 0, delta * ll, 0.0), 0.0), -1)
    return jnp.maximum(expected - log_norm, 0.0)


def _ess_of(log_w: Array) -> Array:
    """ESS of (unnormalized) log-weights, along the last axis (blackjax's ``log_ess``)."""
    return jnp.exp(jnp.vectorize(log_ess, signature="(n)->()")(log_w))


def _solve_delta(max_stages: int, lw: Array, ll: Array, remaining: Array,
                 threshold: float) -> Array:
    """Largest delta in (0, remaining] keeping ESS >= threshold, floored at 1/max_stages."""
    target = jnp.log(threshold)
    root = dichotomy(lambda d: log_ess(_tempered(lw, ll, d)) - target,
                     jnp.zeros((), lw.dtype), remaining)
    root = jnp.where(jnp.isnan(root), 0.0, root)
    # A floor on delta bounds the number of stages when few particles survive at all.
    return jnp.maximum(root, jnp.minimum(remaining, 1.0 / max_stages))


def _prepare(factor_fn, state: FilterState, scenario: Scenario, xy: Array, y: Array,
             valid: Array, increment: Array):
    """Per filter: the plain reweighting by the whole batch, the outlier check, and the log
    with the batch appended.

    Returns ``(log_w0, ll0, log_w_plain, inc_plain, plain_ess, outlier, accepted, log, slots,
    base_temper, log_overflow, gone)``: the weights before (normalized) and after the plain
    reweighting, its log-evidence increment and ESS, whether every particle rejected the
    batch, the entries appended, the new log and the slots they took, the log's slot weights,
    whether it overflowed, and ``(xy, y, mask)`` of the measurements pushed out of it.
    """
    belief = state.belief
    dtype = belief.log_weights.dtype
    batch = y.shape[0]
    ll0 = _batch_factor_ll(factor_fn, belief.particles, scenario, xy, y, valid, increment)
    log_w0 = belief.normalized_log_weights()
    unnorm = log_w0 + ll0
    inc = logsumexp(unnorm)
    outlier = ~jnp.isfinite(inc)
    plain_ess = jnp.exp(2.0 * inc - logsumexp(2.0 * unnorm))
    accepted = valid & ~outlier
    num_new = jnp.sum(accepted.astype(jnp.int32))
    log_overflow = (state.log.count + num_new > state.log.capacity) & (num_new > 0)
    log, slots, gone = state.log, [], []
    for b in range(batch):
        slot = log.count % log.capacity
        slots.append(slot)
        # An accepted entry that lands on a held slot drops that measurement from the log.
        gone.append((log.xy[slot], log.y[slot], log.mask[slot] & accepted[b]))
        log = log.append(xy[b], y[b], valid=accepted[b])
    slots = jnp.stack(slots)
    gone = tuple(jnp.stack(v) for v in zip(*gone, strict=True))
    return (log_w0, ll0, unnorm - inc, inc, plain_ess, outlier, accepted, log, slots,
            log.mask.astype(dtype), log_overflow, gone)


def _plain(batch: _Batch, start: _Carry, log_w_plain: Array, inc_plain: Array) -> _Carry:
    """Every filter keeps its ESS: one stage, no move, no tempering loop."""
    outlier = batch.outlier
    log_w = jnp.where(outlier[:, None], start.log_w, log_w_plain)
    increment = jnp.where(outlier, 0.0, inc_plain)
    ones = jnp.ones((outlier.shape[0], 1), log_w.dtype)
    kl = _reweighting_kl(log_w, start.ll, ones, increment)
    return start._replace(log_w=log_w, lam=jnp.ones_like(start.lam), increment=increment,
                          stage_kl=jnp.where(outlier, 0.0, kl),
                          stage=(~outlier).astype(jnp.int32))


def _temper(cfg: _Config, batch: _Batch, threshold: float, start: _Carry) -> _Carry:
    """Tempering stages from ``start`` (``lam = 0``) until every filter reaches ``lam = 1``."""
    return jax.lax.while_loop(partial(_stages_left, batch.outlier),
                              partial(_stage, cfg, batch, threshold), start)


def _stages_left(outlier: Array, c: _Carry) -> Array:
    """Whether some filter of the team still has likelihood to take in."""
    return jnp.any((c.lam < 1.0) & ~outlier)


def _stage(cfg: _Config, batch: _Batch, threshold: float, c: _Carry) -> _Carry:
    """One tempering stage of the team, with resample-moves for the filters that need one.

    Each active filter takes the largest step of its exponent that keeps its ESS at
    ``threshold`` (all that is left when the ESS stays above, or at the last stage); a
    filter whose stage ended at the threshold, or whose ESS fell below it, resamples and
    moves.
    """
    n = c.log_w.shape[-1]
    split = jax.vmap(jax.random.split)(c.key)
    key, key_move = split[:, 0], split[:, 1]
    active = (c.lam < 1.0) & ~batch.outlier
    remaining = 1.0 - c.lam
    last = c.stage + 1 >= cfg.max_tempering_stages
    full = _tempered(c.log_w, c.ll, remaining[:, None])
    need = active & ~last & (_ess_of(full) < threshold)
    # Bisection only when some filter needs it (decided for the team, so it stays a branch
    # rather than a select).
    solve = partial(_solve_delta, cfg.max_tempering_stages)
    delta = jax.lax.cond(
        jnp.any(need),
        lambda _: jax.vmap(solve, in_axes=(0, 0, 0, None))(c.log_w, c.ll, remaining, threshold),
        lambda _: remaining, None)
    delta = jnp.where(need, delta, remaining)
    unnorm = _tempered(c.log_w, c.ll, delta[:, None])
    inc = logsumexp(unnorm, axis=-1)
    log_w = jnp.where(active[:, None], unnorm - inc[:, None], c.log_w)
    # This stage's KL between the new and the previous weights of the same particles, taken
    # before any move: at most log N when the stage starts from equal weights.
    stage_kl = jnp.where(active, _reweighting_kl(log_w, c.ll, delta[:, None], inc), 0.0)
    partial_stage = delta < remaining
    lam = jnp.where(active, jnp.where(partial_stage, c.lam + delta, 1.0), c.lam)
    # A partial stage always ends at the threshold: it is followed by a move.
    do_move = active & (partial_stage | (_ess_of(log_w) < threshold * (1.0 + 1e-4)))
    inc = jnp.where(active, inc, 0.0)
    temper = jax.vmap(lambda b, s, a, lm: b.at[s].set(jnp.where(a, lm, b[s])))(
        batch.base_temper, batch.slots, batch.accepted, lam)
    m_params, m_ll, m_acc, m_lss, m_steps, m_target = jax.lax.cond(
        jnp.any(do_move),
        lambda _: _move_team(cfg, batch, c, key_move, log_w, lam, temper, do_move),
        lambda _: (c.params, c.ll, jnp.zeros_like(c.lam), c.log_step_scale,
                   jnp.zeros_like(c.stage), c.target),
        None)
    pick = lambda a, b: jnp.where(do_move.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
    params = jax.tree.map(pick, m_params, c.params)
    equal = jnp.full_like(log_w, -jnp.log(n))
    return _Carry(key, params, pick(equal, log_w), pick(m_ll, c.ll), lam,
                  c.increment + inc, c.stage_kl + stage_kl,
                  c.stage + active.astype(jnp.int32),
                  c.moves + do_move.astype(jnp.int32),
                  c.acc_sum + jnp.where(do_move, m_acc, 0.0),
                  pick(m_lss, c.log_step_scale),
                  c.mcmc_steps + jnp.where(do_move, m_steps, 0),
                  None if c.target is None else pick(m_target, c.target))

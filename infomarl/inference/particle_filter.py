"""Resample-move particle filter for static source parameters.

Each measurement reweights the particles by its likelihood. When the effective sample size
falls below ``ess_threshold * N`` the particles are resampled and then *moved* by a few MCMC
steps that leave the posterior given the whole measurement log invariant (Gilks & Berzuini
2001), so static parameters do not collapse onto a few values. Moves run in an unconstrained
space (logit of the position within the prior box, ``log_rate`` as is) with a random-walk
Metropolis proposal scaled by the particle covariance (default) or HMC, both from blackjax.

The structure follows blackjax: :func:`init`, :func:`build_kernel` returning a pure
``kernel(key, state, scenario, xy, y) -> (state, info)``, and :func:`update`, which checks its
inputs eagerly and runs one jitted step.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import blackjax
import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp

from infomarl._validation import check_positive_int, is_concrete
from infomarl.inference.belief import MeasurementLog, ParticleBelief
from infomarl.inference.resampling import get_resampler
from infomarl.plumes.source import Scenario, SourceParams, SourcePrior
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = [
    "FilterState",
    "UpdateInfo",
    "init",
    "build_kernel",
    "build_team_kernel",
    "update",
    "run",
    "to_unconstrained",
    "prefix_buckets",
    "move_batch_sizes",
    "from_unconstrained",
    "MOVE_METHODS",
]

MOVE_METHODS = ("rwmh", "hmc")


class FilterState(NamedTuple):
    """State of one particle filter.

    Attributes:
        belief: the current ``ParticleBelief`` (normalized log-weights).
        log: the ``MeasurementLog`` that rejuvenation moves condition on.
        log_evidence: running estimate of ``log p(y_1:t)`` (nats).
        log_step_scale: log of the adapted multiplier on the MCMC step size.
        num_updates: number of ``update`` calls made (int).
    """

    belief: ParticleBelief
    log: MeasurementLog
    log_evidence: Array
    log_step_scale: Array
    num_updates: Array


class UpdateInfo(NamedTuple):
    """What one update did.

    Attributes:
        ess: effective sample size after reweighting, before any resampling.
        acceptance_rate: mean MCMC acceptance over particles and steps (NaN if no move).
        resampled: whether the step resampled and moved.
        log_evidence_increment: ``log p(y_t | y_1:t-1)`` estimate (nats; 0 for an outlier).
        information_gain: ``D_KL(posterior || prior)`` of this update (nats), estimated as
            ``E_posterior[log p(y_t | theta)] - log p(y_t | y_1:t-1)``; without a move this is
            exactly the KL between the weightings of the same particles.
        outlier: every particle gave the measurement zero likelihood (or NaN); the
            measurement was rejected and the state left as it was.
        log_overflow: the log was full, so the oldest measurement was dropped from the
            rejuvenation target (see ``MeasurementLog``).
        num_stages: tempering stages used (1 for an ordinary reweighting, 0 for an outlier).
        num_moves: resample-move rounds performed.
    """

    ess: Array
    acceptance_rate: Array
    resampled: Array
    log_evidence_increment: Array
    information_gain: Array
    outlier: Array
    log_overflow: Array
    num_stages: Array
    num_moves: Array


# -- unconstrained parameterization -----------------------------------------------------------
def to_unconstrained(params: SourceParams, prior: SourcePrior) -> Array:
    """Map sources into ``R^3``: logit of the position within the prior box, ``log_rate``.

    Returns ``[..., 3]``.
    """
    x = jnp.asarray(params.x)
    span = prior.hi - prior.lo
    eps = jnp.finfo(x.dtype).eps
    u = jnp.stack([(x - prior.lo[0]) / span[0], (jnp.asarray(params.y) - prior.lo[1]) / span[1]],
                  -1)
    u = jnp.clip(u, eps, 1.0 - eps)
    return jnp.concatenate([jnp.log(u) - jnp.log1p(-u), jnp.asarray(params.log_rate)[..., None]],
                           -1)


def from_unconstrained(z: ArrayLike, prior: SourcePrior) -> tuple[SourceParams, Array]:
    """Inverse of :func:`to_unconstrained`.

    Returns ``(params, log_jac)`` with ``log_jac = log |d theta / d z|`` of shape
    ``z.shape[:-1]``.
    """
    z = jnp.asarray(z)
    span = prior.hi - prior.lo
    pos = prior.lo + span * jax.nn.sigmoid(z[..., :2])
    log_jac = jnp.sum(jnp.log(span) + jax.nn.log_sigmoid(z[..., :2])
                      + jax.nn.log_sigmoid(-z[..., :2]), -1)
    return SourceParams(pos[..., 0], pos[..., 1], z[..., 2]), log_jac


def prefix_buckets(capacity: int) -> tuple[int, ...]:
    """Static prefix lengths the MCMC target may sum the log over: ``C/16, C/8, ..., C``.

    Measurements fill a log from slot 0, so until it wraps only a prefix is in use; the
    rejuvenation target sums the smallest bucket that covers it (a ``lax.switch``), so a
    move costs what the log holds, not its capacity.
    """
    sizes = {min(capacity, max(8, -(-capacity // d // 8) * 8)) for d in (16, 8, 4, 2)}
    return tuple(sorted(sizes | {capacity}))


def move_batch_sizes(num_filters: int) -> tuple[int, ...]:
    """Static batch sizes the team kernel runs resample-moves at: ``A/4, A/2, A`` for teams of
    16 or more, else ``A``.

    Filters that need a move are gathered first and only the smallest size that holds them is
    computed (a ``lax.switch``), so the cost follows the number of filters that move rather
    than the team size; small teams keep one branch (less to compile).
    """
    if num_filters < 16:
        return (num_filters,)
    return tuple(sorted({-(-num_filters // 4), -(-num_filters // 2), num_filters}))


def _bucket_index(prefixes: tuple[int, ...], size: Array) -> Array:
    """Index of the smallest prefix bucket ``>= size``."""
    return jnp.sum(jnp.asarray(prefixes)[:-1] < size).astype(jnp.int32)


def _log_target(z: Array, scenario: Scenario, log: MeasurementLog, log_temper: Array,
                bucket: Array | None = None, factor_fn=None, factor_coeffs=None) -> Array:
    """Log posterior density in unconstrained space given the log; slot weights ``log_temper``.

    ``bucket`` (an index into :func:`prefix_buckets`) limits the sum to a prefix of the log
    holding every weighted slot; ``None`` sums all slots. ``factor_fn(params, coeffs)`` adds
    an extra log-likelihood factor (e.g. the fused likelihood of teammates' data).
    """
    params, log_jac = from_unconstrained(z, scenario.prior)
    # The uniform box prior is constant inside; z-space never leaves the box.
    lp = scenario.prior.log_prob(params) + log_jac
    if factor_fn is not None:
        lp = lp + factor_fn(params, factor_coeffs)

    def summed(p):
        def ll(_):
            temper = log_temper[:p]
            active = temper > 0
            terms = scenario.log_likelihood_terms(params, log.xy[:p], log.y[:p], mask=active)
            return jnp.sum(jnp.where(active, temper * terms, 0.0))

        return ll

    if bucket is None:
        ll = summed(log.capacity)(None)
    else:
        ll = jax.lax.switch(bucket, [summed(p) for p in prefix_buckets(log.capacity)], None)
    out = lp + ll
    return jnp.where(jnp.isnan(out), -jnp.inf, out)


def _tempered(lw: Array, ll: Array, delta: Array) -> Array:
    return lw + jnp.where(delta > 0, delta * ll, 0.0)


def _batch_ll(params: SourceParams, scenario: Scenario, xy: Array, y: Array,
              valid: Array) -> Array:
    """``[N]`` joint log-likelihood of a measurement batch for each particle (NaN -> -inf)."""
    ll = jax.vmap(lambda p: scenario.log_likelihood(p, xy, y, mask=valid))(params)
    return jnp.where(jnp.isnan(ll), -jnp.inf, ll)


def _ess_of(log_w: Array) -> Array:
    lw = log_w - logsumexp(log_w)
    return jnp.exp(-logsumexp(2.0 * lw))


# -- the filter -------------------------------------------------------------------------------
def init(key: PRNGKey, scenario: Scenario, num_particles: int, capacity: int) -> FilterState:
    """A filter holding ``num_particles`` prior draws and an empty log of ``capacity`` slots.

    Args:
        key: PRNG key for the prior draws.
        scenario: the ``Scenario`` (its prior is sampled).
        num_particles: ``N`` > 0.
        capacity: measurement-log capacity ``C`` > 0 (see ``MeasurementLog`` for overflow).
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    num_particles = check_positive_int("num_particles", num_particles)
    capacity = check_positive_int("capacity", capacity)
    belief = ParticleBelief.from_prior(key, scenario, num_particles)
    dtype = belief.log_weights.dtype
    return FilterState(belief, MeasurementLog.empty(capacity, dtype), jnp.zeros((), dtype),
                       jnp.zeros((), dtype), jnp.zeros((), jnp.int32))


def _run_chains(key, z, init, step, num_steps):
    """``num_steps`` MCMC transitions from each row of ``z``; ``(positions, mean acceptance)``."""

    def one_chain(key, z0):
        def body(state, k):
            state, info = step(k, state)
            return state, info.acceptance_rate

        state, acc = jax.lax.scan(body, init(z0), jax.random.split(key, num_steps))
        return state.position, jnp.mean(acc)

    return jax.vmap(one_chain)(jax.random.split(key, z.shape[0]), z)


def _rwmh_moves(key, z, scenario, log, temper, bucket, chol, num_steps, factor=(None, None)):
    kernel = blackjax.mcmc.random_walk.build_additive_step()
    logdensity = partial(_log_target, scenario=scenario, log=log, log_temper=temper,
                         bucket=bucket, factor_fn=factor[0], factor_coeffs=factor[1])
    proposal = blackjax.mcmc.random_walk.normal(chol)
    return _run_chains(key, z, lambda z0: blackjax.mcmc.random_walk.init(z0, logdensity),
                       lambda k, state: kernel(k, state, logdensity, proposal), num_steps)


def _hmc_moves(key, z, scenario, log, temper, bucket, inv_mass, step_size, num_steps,
               num_integration_steps, factor=(None, None)):
    kernel = blackjax.mcmc.hmc.build_kernel()
    logdensity = partial(_log_target, scenario=scenario, log=log, log_temper=temper,
                         bucket=bucket, factor_fn=factor[0], factor_coeffs=factor[1])
    return _run_chains(
        key, z, lambda z0: blackjax.mcmc.hmc.init(z0, logdensity),
        lambda k, state: kernel(k, state, logdensity, step_size, inv_mass,
                                num_integration_steps), num_steps)


def build_kernel(
    *,
    ess_threshold: float = 0.5,
    num_mcmc_steps: int = 5,
    move: str = "rwmh",
    resampling: str = "systematic",
    step_scale: float | None = None,
    num_integration_steps: int = 5,
    target_acceptance: float | None = None,
    adapt_step: bool = True,
    max_tempering_stages: int = 16,
    factor_fn=None,
):
    """Build the pure filter kernel ``kernel(key, state, scenario, xy, y) -> (state, info)``.

    One measurement is assimilated by adaptive tempering: its likelihood enters as
    ``p(y | theta)^delta`` in stages, each ``delta`` the largest that keeps the ESS at
    ``ess_threshold * N`` (bisection), with resample-move between stages. A measurement that
    keeps the ESS above the threshold takes one stage and no move — the plain bootstrap
    reweighting; a very informative one (the first detection of a plume) takes several, which
    keeps the particle cloud and the evidence estimate healthy.

    Args:
        ess_threshold: resample-move when ``ESS < ess_threshold * N`` (fraction in (0, 1]).
        num_mcmc_steps: ``K``, MCMC steps per particle after each resampling (>= 0).
        move: ``"rwmh"`` (random-walk Metropolis with covariance ``s^2 * Sigma`` where
            ``Sigma`` is the particle covariance in unconstrained space) or ``"hmc"``
            (inverse mass matrix ``Sigma``).
        resampling: ``"systematic"``, ``"stratified"``, ``"multinomial"`` or ``"residual"``.
        step_scale: initial ``s`` (RWMH default ``2.38 / sqrt(3)``; HMC step size, default
            ``0.5``), multiplied by ``exp(state.log_step_scale)``.
        num_integration_steps: leapfrog steps per HMC move.
        target_acceptance: acceptance the step scale adapts towards (RWMH 0.3, HMC 0.7).
        adapt_step: adapt ``log_step_scale`` by ``0.5 * (acceptance - target)`` per move.
        max_tempering_stages: at most this many stages per measurement (>= 1); the last one
            takes whatever of the likelihood is left. ``1`` disables tempering.
        factor_fn: optional ``factor_fn(params, coeffs[R]) -> log-factor`` (``params`` of any
            batch shape), *linear* in ``coeffs``: an extra log-likelihood term beyond the
            measurement log, e.g. teammates' likelihood fused by consensus
            (:mod:`infomarl.inference.decentralized`). The team kernel then takes
            ``factor=(previous[A, R], new[A, R])``: the target moves from ``previous`` to
            ``new`` coefficients (tempered with the batch), and MCMC moves target the log plus
            the factor.

    The kernel is pure and jittable with static shapes; ``jax.vmap`` it over a leading axis
    of states (e.g. one filter per agent).
    """
    if not 0.0 < float(ess_threshold) <= 1.0:
        raise ValueError(f"`ess_threshold` must be in (0, 1], got {ess_threshold!r}")
    if (isinstance(num_mcmc_steps, bool) or not isinstance(num_mcmc_steps, int)
            or num_mcmc_steps < 0):
        raise ValueError(f"`num_mcmc_steps` must be an integer >= 0, got {num_mcmc_steps!r}")
    if move not in MOVE_METHODS:
        raise ValueError(f"unknown `move` {move!r}; choose from {MOVE_METHODS}")
    resampler = get_resampler(resampling)
    num_integration_steps = check_positive_int("num_integration_steps", num_integration_steps)
    max_tempering_stages = check_positive_int("max_tempering_stages", max_tempering_stages)
    if step_scale is None:
        step_scale = 2.38 / 3**0.5 if move == "rwmh" else 0.5
    if not float(step_scale) > 0:
        raise ValueError(f"`step_scale` must be > 0, got {step_scale!r}")
    if target_acceptance is None:
        target_acceptance = 0.3 if move == "rwmh" else 0.7

    if factor_fn is not None and not callable(factor_fn):
        raise TypeError(f"`factor_fn` must be callable, got {type(factor_fn).__name__}")

    def resample_move(key, params, log_w, log, temper, bucket, scenario, log_step_scale,
                      coeffs=None):
        key_resample, key_move = jax.random.split(key)
        n = log_w.shape[0]
        idx = resampler(key_resample, jax.nn.softmax(log_w), n)
        z = z0 = to_unconstrained(params, scenario.prior)[idx]
        dtype = z.dtype
        if num_mcmc_steps == 0:
            moved, _ = from_unconstrained(z, scenario.prior)
            return moved, jnp.zeros((), dtype), log_step_scale
        # Proposal geometry from the resampled cloud; a relative jitter keeps it positive
        # definite when the particles have (nearly) collapsed.
        cov = jnp.cov(z, rowvar=False).astype(dtype)
        scale = jnp.maximum(jnp.diagonal(cov), 1e-8)
        cov = cov + jnp.diag(1e-4 * scale + 1e-10)
        s = step_scale * jnp.exp(log_step_scale)
        if move == "rwmh":
            chol = jnp.linalg.cholesky(cov)
            z, acc = _rwmh_moves(key_move, z, scenario, log, temper, bucket, s * chol,
                                 num_mcmc_steps, (factor_fn, coeffs))
        else:
            z, acc = _hmc_moves(key_move, z, scenario, log, temper, bucket, cov, s,
                                num_mcmc_steps, num_integration_steps, (factor_fn, coeffs))
        # A non-finite proposal geometry (overflowing covariance) must not leak NaN particles:
        # such chains stay where resampling put them.
        z = jnp.where(jnp.all(jnp.isfinite(z), -1, keepdims=True), z, z0)
        acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
        acc = jnp.mean(acc)
        if adapt_step:
            log_step_scale = jnp.clip(log_step_scale + 0.5 * (acc - target_acceptance), -5, 3)
        moved, _ = from_unconstrained(z, scenario.prior)
        return moved, acc, log_step_scale

    def batch_ll(params, scenario, xy, y, valid, increment):
        ll = _batch_ll(params, scenario, xy, y, valid)
        if factor_fn is not None:
            extra = factor_fn(params, increment)
            ll = ll + jnp.where(jnp.isnan(extra), -jnp.inf, extra)
        return ll

    def prepare(state: FilterState, scenario: Scenario, xy, y, valid, increment):
        """Per filter: first reweighting, outlier check, and the log with the batch appended."""
        belief = state.belief
        dtype = belief.log_weights.dtype
        batch = y.shape[0]
        ll0 = batch_ll(belief.particles, scenario, xy, y, valid, increment)
        log_w0 = belief.normalized_log_weights()
        outlier = ~jnp.isfinite(logsumexp(log_w0 + ll0))
        accepted = valid & ~outlier
        num_new = jnp.sum(accepted.astype(jnp.int32))
        log_overflow = (state.log.count + num_new > state.log.capacity) & (num_new > 0)
        log, slots = state.log, []
        for b in range(batch):
            slots.append(log.count % log.capacity)
            log = log.append(xy[b], y[b], valid=accepted[b])
        slots = jnp.stack(slots)
        return log_w0, ll0, outlier, accepted, log, slots, log.mask.astype(dtype), log_overflow

    def choose_delta(lw, ll, remaining, last, threshold):
        # Largest delta in (0, remaining] whose reweighting keeps ESS >= threshold.
        dtype = lw.dtype
        ok_all = _ess_of(_tempered(lw, ll, remaining)) >= threshold

        def bisect(_, bounds):
            lo, hi = bounds
            mid = 0.5 * (lo + hi)
            good = _ess_of(_tempered(lw, ll, mid)) >= threshold
            return jnp.where(good, mid, lo), jnp.where(good, hi, mid)

        lo, _ = jax.lax.fori_loop(0, 30, bisect, (jnp.zeros((), dtype), remaining))
        # A floor on delta bounds the number of stages when few particles survive at all.
        delta = jnp.maximum(lo, jnp.minimum(remaining, 1.0 / max_tempering_stages))
        return jnp.where(ok_all | last, remaining, delta)

    class Carry(NamedTuple):
        key: Array
        params: SourceParams
        log_w: Array
        ll: Array
        lam: Array
        increment: Array
        stage: Array
        moves: Array
        acc_sum: Array
        log_step_scale: Array

    def team_kernel(keys: PRNGKey, states: FilterState, scenario: Scenario, xy: ArrayLike,
                    y: ArrayLike, valid: ArrayLike,
                    factor: tuple[Array, Array] | None = None) -> tuple[FilterState, UpdateInfo]:
        n = states.belief.log_weights.shape[-1]
        dtype = states.belief.log_weights.dtype
        threshold = ess_threshold * n
        xy = jnp.asarray(xy, dtype)
        y = jnp.asarray(y, dtype)
        valid = jnp.asarray(valid, bool)
        num_filters = y.shape[0]
        if (factor is None) != (factor_fn is None):
            raise ValueError("pass `factor=(previous, new)` exactly when the kernel was built "
                             "with `factor_fn`")
        if factor is None:
            prev_c = new_c = jnp.zeros((num_filters, 0), dtype)
        else:
            prev_c, new_c = (jnp.asarray(f, dtype) for f in factor)
        incr_c = new_c - prev_c
        (log_w0, ll0, outlier, accepted, logs, slots, base_temper,
         log_overflow) = jax.vmap(prepare, in_axes=(0, None, 0, 0, 0, 0))(
            states, scenario, xy, y, valid, incr_c)

        def cond(c: Carry):
            return jnp.any((c.lam < 1.0) & ~outlier)

        def reweight(c: Carry, outlier_i, accepted_i, slots_i, base_i):
            active = (c.lam < 1.0) & ~outlier_i
            remaining = 1.0 - c.lam
            last = c.stage + 1 >= max_tempering_stages
            delta = choose_delta(c.log_w, c.ll, remaining, last, threshold)
            unnorm = _tempered(c.log_w, c.ll, delta)
            inc = logsumexp(unnorm)
            log_w = jnp.where(active, unnorm - inc, c.log_w)
            done = (delta >= remaining) | last
            lam = jnp.where(active, jnp.where(done, 1.0, c.lam + delta), c.lam)
            do_move = active & (_ess_of(log_w) < threshold * (1.0 + 1e-4))
            temper = base_i.at[slots_i].set(jnp.where(accepted_i, lam, base_i[slots_i]))
            return log_w, lam, jnp.where(active, inc, 0.0), active, do_move, temper

        def body(c: Carry) -> Carry:
            split = jax.vmap(jax.random.split)(c.key)
            key, key_move = split[:, 0], split[:, 1]
            log_w, lam, inc, active, do_move, temper = jax.vmap(reweight)(
                c, outlier, accepted, slots, base_temper)

            def moved(_):
                # One prefix bucket for the whole team: unbatched, so the switch stays a switch.
                bucket = _bucket_index(prefix_buckets(logs.capacity), jnp.max(logs.size))

                def one(k, params, lw, log, tmp, lss, coeffs):
                    return resample_move(k, params, lw, log, tmp, bucket, scenario, lss, coeffs)

                # The factor is tempered with the batch: previous + lam * increment.
                coeffs = prev_c + lam[:, None] * incr_c

                def move_some(size):
                    """Moves for the ``size`` filters that need them first (compaction)."""
                    def run(_):
                        idx = jnp.argsort(~do_move, stable=True)[:size]
                        take = lambda v: v[idx]
                        params, acc, lss = jax.vmap(one)(
                            key_move[idx], jax.tree.map(take, c.params), log_w[idx],
                            jax.tree.map(take, logs), temper[idx], c.log_step_scale[idx],
                            coeffs[idx])
                        ll = jax.vmap(batch_ll, in_axes=(0, None, 0, 0, 0, 0))(
                            params, scenario, xy[idx], y[idx], valid[idx], incr_c[idx])
                        put = lambda full, part: full.at[idx].set(part)
                        return (jax.tree.map(put, c.params, params), put(c.ll, ll),
                                put(jnp.zeros((num_filters,), dtype), acc),
                                put(c.log_step_scale, lss))

                    return run

                sizes = move_batch_sizes(num_filters)
                if len(sizes) == 1:
                    return move_some(num_filters)(None)
                count = jnp.sum(do_move.astype(jnp.int32))
                return jax.lax.switch(_bucket_index(sizes, count),
                                      [move_some(k) for k in sizes], None)

            def skipped(_):
                return c.params, c.ll, jnp.zeros((num_filters,), dtype), c.log_step_scale

            m_params, m_ll, m_acc, m_lss = jax.lax.cond(jnp.any(do_move), moved, skipped, None)
            pick = lambda a, b: jnp.where(do_move.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
            params = jax.tree.map(pick, m_params, c.params)
            equal = jnp.full_like(log_w, -jnp.log(n))
            return Carry(key, params, pick(equal, log_w), pick(m_ll, c.ll), lam,
                         c.increment + inc, c.stage + active.astype(jnp.int32),
                         c.moves + do_move.astype(jnp.int32),
                         c.acc_sum + jnp.where(do_move, m_acc, 0.0),
                         pick(m_lss, c.log_step_scale))

        zeros = jnp.zeros((num_filters,), dtype)
        izeros = jnp.zeros((num_filters,), jnp.int32)
        init_carry = Carry(jnp.asarray(keys), states.belief.particles, log_w0, ll0, zeros,
                           zeros, izeros, izeros, zeros, states.log_step_scale)
        c = jax.lax.while_loop(cond, body, init_carry)
        # D_KL(post || prior) = E_post[log p(y | theta)] - log p(y | past), valid after moves.
        w = jnp.exp(c.log_w)
        expected_ll = jnp.sum(jnp.where(w > 0, w * c.ll, 0.0), axis=-1)
        info_gain = jnp.where(outlier, 0.0, jnp.maximum(expected_ll - c.increment, 0.0))
        new_belief = ParticleBelief(c.params, c.log_w)
        # ESS the plain (untempered) reweighting would have had.
        plain_ess = jax.vmap(_ess_of)(log_w0 + ll0)
        ess = jnp.where(outlier, jax.vmap(ParticleBelief.ess)(states.belief), plain_ess)
        acc = jnp.where(c.moves > 0, c.acc_sum / jnp.maximum(c.moves, 1), jnp.nan)
        new_states = FilterState(new_belief, logs, states.log_evidence + c.increment,
                                 c.log_step_scale, states.num_updates + 1)
        info = UpdateInfo(ess, acc, c.moves > 0, c.increment, info_gain, outlier, log_overflow,
                          c.stage, c.moves)
        return new_states, info

    def kernel(key: PRNGKey, state: FilterState, scenario: Scenario, xy: ArrayLike,
               y: ArrayLike, valid: ArrayLike | None = None,
               factor: tuple[Array, Array] | None = None) -> tuple[FilterState, UpdateInfo]:
        dtype = state.belief.log_weights.dtype
        # One measurement (xy[2], y[]) or a batch taken together (xy[B, 2], y[B], valid[B]).
        xy = jnp.asarray(xy, dtype).reshape(-1, 2)
        y = jnp.asarray(y, dtype).reshape(-1)
        valid = (jnp.ones(y.shape, bool) if valid is None
                 else jnp.broadcast_to(jnp.asarray(valid, bool), y.shape))
        add = lambda v: jnp.asarray(v)[None]
        if factor is not None:
            factor = tuple(add(f) for f in factor)
        new, info = team_kernel(add(key), jax.tree.map(add, state), scenario, add(xy), add(y),
                                add(valid), factor)
        return jax.tree.map(lambda v: v[0], new), jax.tree.map(lambda v: v[0], info)

    kernel.team = team_kernel
    return kernel


def build_team_kernel(**options):
    """The kernel for a team of filters: ``team_kernel(keys[A], states[A], scenario, xy[A, B, 2],
    y[A, B], valid[A, B]) -> (states, infos)``, every output with a leading axis ``A``.

    Equivalent to ``jax.vmap(build_kernel(**options))`` but faster: the tempering loop and the
    resample-move branch are decided for the whole team (a move runs, batched, only when some
    filter needs one, and in teams of 16 or more only for the filters that need it, see
    :func:`move_batch_sizes`), whereas under a plain ``vmap`` every stage computes the moves
    of every filter. ``options`` are those of :func:`build_kernel`.
    """
    return build_kernel(**options).team


@partial(jax.jit, static_argnames=("options",))
def _jitted_update(key, state, scenario, xy, y, valid, options):
    return build_kernel(**dict(options))(key, state, scenario, xy, y, valid)


def update(key: PRNGKey, state: FilterState, scenario: Scenario, xy: ArrayLike, y: ArrayLike,
           valid: ArrayLike | None = None, **options) -> tuple[FilterState, UpdateInfo]:
    """Assimilate one measurement ``y`` taken at ``xy[2]`` (m): one jitted call.

    A batch of measurements taken together (several agents sensing at once) is assimilated
    jointly with ``xy[B, 2]``, ``y[B]`` and an optional boolean ``valid[B]`` (``False``
    entries are ignored: a message that did not arrive). If every particle gives the
    (joint) measurement zero likelihood the whole batch is rejected as an outlier.

    Reweights by the likelihood; if the ESS falls below the threshold, resamples and moves
    the particles with MCMC targeting the posterior given the whole log.

    Args:
        key: PRNG key.
        state: the ``FilterState``.
        scenario: the ``Scenario`` the particles live in.
        xy: position ``[2]`` (m), or ``[B, 2]``.
        y: the measured value (scalar; sensor units), or ``[B]``.
        valid: optional ``[B]`` mask of the batch entries to assimilate.
        **options: keyword arguments of :func:`build_kernel` (``ess_threshold``,
            ``num_mcmc_steps``, ``move``, ``resampling``, ...).

    Returns:
        ``(new_state, UpdateInfo)``.

    Raises:
        ValueError/TypeError: on NaN/inf or misshapen ``xy``/``y``, measurements the sensor
            cannot produce, or bad options.
    """
    if is_concrete(xy, y):
        xy, y = scenario.check_inputs(xy, y)
        if jnp.ndim(xy) not in (1, 2):
            raise ValueError(f"`xy` must have shape (2,) or (B, 2), got {jnp.shape(xy)}")
    if valid is not None and jnp.shape(valid) != jnp.shape(y):
        raise ValueError(f"`valid` must have the shape of `y` {jnp.shape(y)}, got "
                         f"{jnp.shape(valid)}")
    build_kernel(**options)  # validates the options eagerly
    return _jitted_update(key, state, scenario, xy, y, valid, tuple(sorted(options.items())))


@partial(jax.jit, static_argnames=("options",))
def _jitted_run(key, state, scenario, xy, y, options):
    kernel = build_kernel(**dict(options))

    def body(state, inputs):
        k, xy_t, y_t = inputs
        return kernel(k, state, scenario, xy_t, y_t)

    keys = jax.random.split(key, y.shape[0])
    return jax.lax.scan(body, state, (keys, xy, y))


def run(key: PRNGKey, state: FilterState, scenario: Scenario, xy: ArrayLike, y: ArrayLike,
        **options) -> tuple[FilterState, UpdateInfo]:
    """Assimilate a sequence of measurements ``y[T]`` at ``xy[T, 2]`` in one jitted ``scan``.

    Equivalent to ``T`` calls of :func:`update` with keys ``jax.random.split(key, T)``.

    Returns:
        ``(final_state, infos)`` where each field of ``infos`` has a leading axis ``T``.
    """
    if is_concrete(xy, y):
        xy, y = scenario.check_inputs(xy, y)
        if jnp.ndim(xy) != 2:
            raise ValueError(f"`xy` must have shape (T, 2), got {jnp.shape(xy)}")
    build_kernel(**options)
    return _jitted_run(key, state, scenario, xy, y, tuple(sorted(options.items())))

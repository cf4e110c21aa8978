"""Resample-move particle filter for static source parameters.

Each measurement reweights the particles by its likelihood. When the effective sample size
falls below ``ess_threshold * N`` the particles are resampled and then *moved* by a few MCMC
steps that leave the posterior given the whole measurement log invariant (Gilks & Berzuini
2001), so static parameters do not collapse onto a few values. Moves run in an unconstrained
space (logit of the position within the prior box, ``log_rate`` as is) with a random-walk
Metropolis proposal scaled by the particle covariance (default; one batched step for all
particles) or blackjax's HMC.

The structure follows blackjax: :func:`init`; :func:`build_kernel` taking one frozen
:class:`FilterOptions` and returning the pure kernels ``FilterKernel(step, team_step)``
(``step(key, state, scenario, xy, y) -> (state, info)``, and the same for a team of filters);
:func:`bind`, the ``(init, step)`` pair bound to a scenario like the fusion schemes of
:mod:`~infomarl.inference.decentralized`; and the conveniences :func:`update` and :func:`run`,
which check their inputs eagerly and run a cached jitted program.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import blackjax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from blackjax.smc.ess import log_ess
from blackjax.smc.solver import dichotomy
from jax.scipy.special import logsumexp

from infomarl._validation import check_positive_int, is_concrete
from infomarl.inference.belief import MeasurementLog, ParticleBelief
from infomarl.inference.resampling import get_resampler
from infomarl.plumes.source import Scenario, SourceParams, SourcePrior
from infomarl.tree import take
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = [
    "FilterState",
    "UpdateInfo",
    "FilterOptions",
    "FilterKernel",
    "BoundFilter",
    "as_options",
    "init",
    "build_kernel",
    "build_team_kernel",
    "bind",
    "update",
    "run",
    "to_unconstrained",
    "prefix_buckets",
    "FINE_BUCKETS_FROM",
    "move_chunk_size",
    "MOVE_CHUNK",
    "from_unconstrained",
    "MOVE_METHODS",
    "GAIN_ESTIMATORS",
]

MOVE_METHODS = ("rwmh", "hmc")
#: Estimators of ``UpdateInfo.information_gain`` (``FilterOptions.gain_estimator``).
GAIN_ESTIMATORS = ("stages", "posterior")


class FilterState(NamedTuple):
    """State of one particle filter.

    Attributes:
        belief: the current ``ParticleBelief`` (normalized log-weights).
        log: the ``MeasurementLog`` that rejuvenation moves condition on.
        log_evidence: running estimate of ``log p(y_1:t)`` (nats).
        log_step_scale: log of the adapted multiplier on the MCMC step size.
        num_updates: number of ``update`` calls made (int).
        log_target: ``[N]`` each particle's log target in unconstrained space, the density
            resample-moves sample: ``log prior + log |jacobian| + sum`` of the log's
            log-likelihood terms (plus the fused factor at the last update's ``new``
            coefficients, with ``factor_fn``). The kernel keeps it through every reweighting,
            move and log overflow, so a move starts its chains from it instead of evaluating
            the whole log once more (one pass of the log per move, about 1/(K + 1) of its
            cost). ``None`` (a state built by hand from a belief and a log): moves evaluate
            the target at the resampled particles, and the kernel returns ``None`` again.
    """

    belief: ParticleBelief
    log: MeasurementLog
    log_evidence: Array
    log_step_scale: Array
    num_updates: Array
    log_target: Array | None = None


class UpdateInfo(NamedTuple):
    """What one update did.

    Attributes:
        ess: effective sample size after reweighting, before any resampling.
        acceptance_rate: mean MCMC acceptance over particles and steps (NaN if no move).
        resampled: whether the step resampled and moved.
        log_evidence_increment: ``log p(y_t | y_1:t-1)`` estimate (nats; 0 for an outlier).
        information_gain: estimate of ``D_KL(posterior || prior)`` of this update (nats;
            ``[]`` per filter, ``[A]`` from ``team_step``; 0 for an outlier). How it is
            estimated is ``FilterOptions.gain_estimator``:

            * ``"stages"`` (default): ``sum_k KL(w^k || w^(k-1))`` over the update's tempering
              stages ``k``, ``KL(w^k || w^(k-1)) = sum_i w^k_i (log w^k_i - log w^(k-1)_i)``
              between the stage's new weights and the previous weights of the same particles,
              taken before any move. A stage that starts from equal weights (after a move, or
              from a freshly resampled or initial belief) contributes ``log N - H(w^k) <=
              log N``, so such an update gives at most ``num_stages * log N`` (in general a
              stage gives at most ``-log min_i w^(k-1)_i``). With one stage and no move (the
              common case) it is exactly the KL between the two weightings, bit for bit what
              ``"posterior"`` gives.

              With tempering it estimates a *lower bound* of the KL. For the exact tempered
              posteriors ``pi_k ~ prior * p(y_t | theta)^lam_k`` and ``l = log p(y_t | theta)``,
              ``sum_k KL(pi_k || pi_(k-1)) = sum_k (lam_k - lam_(k-1)) E_pi_k[l] - log Z``
              while ``KL(pi_1 || pi_0) = E_pi_1[l] - log Z``; since ``E_pi_lam[l]`` does not
              decrease in ``lam`` (its derivative is ``Var_pi_lam[l]``), the sum falls short by
              ``sum_k (lam_k - lam_(k-1)) (E_pi_1[l] - E_pi_k[l]) >= 0``, zero for one stage.
              The particle estimate is not a bound sample by sample. Measured on one
              linear-Gaussian reading (exact KL 4.43 nats, three stages, path bound 3.73
              nats): bias -0.87 / -0.69 / -0.70 nats at N = 32 / 256 / 4096, max 6.8 nats at
              N = 32 (50 seeds); on a first plume detection (7.7 nats): bias -2.8 / -0.2 /
              -0.6, max 23 / 27 / 8 nats.
            * ``"posterior"``: ``E_posterior[log p(y_t | theta)] - log p(y_t | y_1:t-1)``
              over the moved particles, with the SMC evidence increment. Consistent (bias
              0.005 nats at N = 4096 on the linear-Gaussian reading) but heavy-tailed at
              small N, where ``log p(y_t | y_1:t-1)`` is biased low after tempering while the
              moved particles sit at high likelihood: on the plume detection bias +231 /
              +135 / +0.14 nats, max 2048 / 1995 / 9 nats at N = 32 / 256 / 4096.
        outlier: every particle gave the measurement zero likelihood (or NaN); the
            measurement was rejected and the state left as it was.
        log_overflow: the log was full, so the oldest measurement was dropped from the
            rejuvenation target (see ``MeasurementLog``).
        num_stages: tempering stages used (1 for an ordinary reweighting, 0 for an outlier).
        num_moves: resample-move rounds performed.
        num_mcmc_steps: MCMC steps per particle performed, summed over the moves (between
            the bounds of ``FilterOptions.mcmc_step_range`` per move).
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
    num_mcmc_steps: Array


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
    """Static prefix lengths the MCMC target may sum the log over: ``C/16, C/8, C/4, C/2, C``,
    and for logs of ``FINE_BUCKETS_FROM`` slots or more also ``3C/8, 5C/8, 3C/4, 7C/8``
    (rounded up to multiples of 8).

    Measurements fill a log from slot 0, so until it wraps only a prefix is in use; the
    rejuvenation target sums the smallest bucket that covers it (a ``lax.switch``), so a
    move costs what the log holds, not its capacity. Each bucket is one more branch to
    compile (about 0.3 s per kernel here), so small logs keep the five powers of two, whose
    waste is at most 2x; the eighths cap the waste above ``C/4`` at 1.5x (1.1-1.2x on the
    moves of a 300-measurement run, against 1.1-1.8x with powers of two only).
    """
    fractions = ((1, 16), (1, 8), (1, 4), (1, 2))
    if capacity >= FINE_BUCKETS_FROM:
        fractions += ((3, 8), (5, 8), (3, 4), (7, 8))
    sizes = {min(capacity, max(8, -(-capacity * m // d // 8) * 8)) for m, d in fractions}
    return tuple(sorted(sizes | {capacity}))


#: Log capacity from which :func:`prefix_buckets` adds the eighths above ``C/4``.
FINE_BUCKETS_FROM = 256


def move_chunk_size(num_filters: int) -> int:
    """Filters per resample-move batch in a team of ``num_filters``: ``min(MOVE_CHUNK, A)``.

    The team kernel gathers the filters that need a move and moves them ``chunk`` at a time,
    as many chunks as they fill, so a team of many filters (a batch of envs folded into one
    team) pays for the filters that move, rounded up to a chunk.
    """
    return min(MOVE_CHUNK, num_filters)


#: The largest number of filters moved together by the team kernel (:func:`move_chunk_size`).
MOVE_CHUNK = 8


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
    params, lp = _prior_term(z, scenario.prior)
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


# -- options ----------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FilterOptions:
    """The structural options of the filter kernel: frozen, hashable, validated on construction.

    One ``FilterOptions`` is the way options travel: :func:`build_kernel`, :func:`bind`,
    :func:`update`, :func:`run` and the fusion factories of
    :mod:`infomarl.inference.decentralized` all take ``options=FilterOptions(...)`` (they
    also accept the same fields as keyword arguments). Being hashable, it can be a static
    argument of ``jax.jit``.

    Attributes:
        ess_threshold: resample-move when ``ESS < ess_threshold * N`` (fraction in (0, 1]).
        num_mcmc_steps: ``K``, the (minimum) number of MCMC steps per particle after each
            resampling (>= 0; 0: resample without moving).
        max_mcmc_steps: the number of steps adapts to the diversity reached (as
            ``particles``' IBIS does): after ``num_mcmc_steps`` steps, moves continue while the
            mean squared jump of the particles from their resampled positions (whitened by the
            cloud's covariance) still grows by more than ``jump_tolerance`` (relative) per
            step, up to ``max_mcmc_steps`` (default 30). ``None``, or a value
            ``<= num_mcmc_steps``: exactly ``num_mcmc_steps``. A fixed 5 steps left the
            posterior of a sharp-edged release 20-50 % too narrow (measured against an exact
            grid); the adaptive default spends the steps where the cloud still spreads.
        jump_tolerance: the relative growth of the mean squared jump below which adaptive
            moves stop (> 0).
        move: ``"rwmh"`` (random-walk Metropolis with covariance ``s^2 * Sigma`` where
            ``Sigma`` is the particle covariance in unconstrained space) or ``"hmc"``
            (inverse mass matrix ``Sigma``).
        resampling: ``"systematic"``, ``"stratified"``, ``"multinomial"`` or ``"residual"``.
        step_scale: initial ``s`` (RWMH default ``2.38 / sqrt(3)``; HMC step size, default
            ``0.5``), multiplied by ``exp(state.log_step_scale)``.
        num_integration_steps: leapfrog steps per HMC move.
        target_acceptance: acceptance the step scale adapts towards (default RWMH 0.3,
            HMC 0.7).
        adapt_step: adapt ``log_step_scale`` by ``0.5 * (acceptance - target)`` per move.
        max_tempering_stages: at most this many stages per measurement (>= 1); the last one
            takes whatever of the likelihood is left. ``1`` disables tempering.
        gain_estimator: how ``UpdateInfo.information_gain`` is estimated, one of
            ``GAIN_ESTIMATORS`` (both cost no extra likelihood evaluations and agree bit for
            bit on an update of one stage without a move). ``"stages"`` (default): the sum
            over the update's tempering stages of the KL between each stage's new weights and
            the previous weights of the same particles, at most ``log N`` per stage that
            starts from equal weights; bounded, but with tempering it estimates a lower bound
            of the update's KL (0.7 nats short of 4.4 on a three-stage reading, at any N).
            ``"posterior"``: ``E_post[log p(y_t | theta)] - log p(y_t | y_1:t-1)`` over the
            moved particles; consistent, the better choice at N in the thousands, but with
            spikes of hundreds to thousands of nats on one update at N = 32-256. See
            ``UpdateInfo.information_gain`` for the measurements.

    Example:
        >>> opts = FilterOptions(num_mcmc_steps=3, max_mcmc_steps=12)
        >>> opts.mcmc_step_range
        (3, 12)
        >>> opts.replace(move="hmc").move
        'hmc'
    """

    ess_threshold: float = 0.5
    num_mcmc_steps: int = 5
    max_mcmc_steps: int | None = 30
    jump_tolerance: float = 0.1
    move: str = "rwmh"
    resampling: str | Callable = "systematic"
    step_scale: float | None = None
    num_integration_steps: int = 5
    target_acceptance: float | None = None
    adapt_step: bool = True
    max_tempering_stages: int = 16
    gain_estimator: str = "stages"

    def __post_init__(self):
        def is_int(v):
            return isinstance(v, int | np.integer) and not isinstance(v, bool)

        if not isinstance(self.ess_threshold, int | float | np.floating) or not (
                0.0 < float(self.ess_threshold) <= 1.0):
            raise ValueError(f"`ess_threshold` must be in (0, 1], got {self.ess_threshold!r}")
        if not is_int(self.num_mcmc_steps) or self.num_mcmc_steps < 0:
            raise ValueError(
                f"`num_mcmc_steps` must be an integer >= 0, got {self.num_mcmc_steps!r}")
        if self.max_mcmc_steps is not None and (
                not is_int(self.max_mcmc_steps) or self.max_mcmc_steps < 0):
            raise ValueError(f"`max_mcmc_steps` must be None or an integer >= 0, got "
                             f"{self.max_mcmc_steps!r}")
        if not float(self.jump_tolerance) > 0:
            raise ValueError(f"`jump_tolerance` must be > 0, got {self.jump_tolerance!r}")
        if self.move not in MOVE_METHODS:
            raise ValueError(f"unknown `move` {self.move!r}; choose from {MOVE_METHODS}")
        if self.gain_estimator not in GAIN_ESTIMATORS:
            raise ValueError(f"unknown `gain_estimator` {self.gain_estimator!r}; choose from "
                             f"{GAIN_ESTIMATORS}")
        get_resampler(self.resampling)
        check_positive_int("num_integration_steps", self.num_integration_steps)
        check_positive_int("max_tempering_stages", self.max_tempering_stages)
        if self.step_scale is not None and not float(self.step_scale) > 0:
            raise ValueError(f"`step_scale` must be > 0, got {self.step_scale!r}")
        if self.target_acceptance is not None and not 0.0 < float(self.target_acceptance) < 1.0:
            raise ValueError(
                f"`target_acceptance` must be in (0, 1), got {self.target_acceptance!r}")
        if not isinstance(self.adapt_step, bool | np.bool_):
            raise TypeError(f"`adapt_step` must be a bool, got {type(self.adapt_step).__name__}")

    def replace(self, **changes) -> FilterOptions:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    @property
    def mcmc_step_range(self) -> tuple[int, int]:
        """``(minimum, maximum)`` MCMC steps per move."""
        k = self.num_mcmc_steps
        if self.max_mcmc_steps is None or k == 0:
            return k, k
        return k, max(k, self.max_mcmc_steps)


def as_options(options: FilterOptions | None = None, **kwargs) -> FilterOptions:
    """``options``, or a ``FilterOptions`` built from the keyword form ``**kwargs``.

    Raises:
        TypeError: ``options`` is not a ``FilterOptions``, both forms are given, or a keyword
            is not a field of ``FilterOptions``.
        ValueError: an option is out of range.
    """
    if options is not None:
        if not isinstance(options, FilterOptions):
            raise TypeError(f"`options` must be a FilterOptions, got {type(options).__name__}")
        if kwargs:
            raise TypeError(f"pass either `options` or keyword options, not both (got "
                            f"{sorted(kwargs)})")
        return options
    fields = {f.name for f in dataclasses.fields(FilterOptions)}
    unknown = sorted(set(kwargs) - fields)
    if unknown:
        raise TypeError(f"unknown filter option(s) {unknown}; FilterOptions has {sorted(fields)}")
    return FilterOptions(**kwargs)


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
                       jnp.zeros((), dtype), jnp.zeros((), jnp.int32),
                       _prior_target(belief.particles, scenario.prior).astype(dtype))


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


class _ChainsState(NamedTuple):
    """Every chain of a batched random walk: positions ``[n, d]`` and log densities ``[n]``."""

    position: Array
    logdensity: Array


def _random_walk_chains(logdensity: Callable, scale_tril: Array):
    """Random-walk Metropolis over all chains at once: ``(init, step)`` on ``_ChainsState``.

    The same transition as blackjax's additive random walk with a ``N(0, L L^T)`` proposal
    (``L = scale_tril``), but batched: one normal draw ``[n, d]`` and one uniform draw ``[n]``
    per step for every chain, where ``vmap`` over blackjax's kernel splits a key and draws
    twice per chain. On 10^4 chains over a 150-measurement log that is 1.17x the likelihood
    passes it needs per step against 1.4x (measured here). ``step`` returns the new state
    and each chain's acceptance probability ``min(1, p(z') / p(z))`` (0 where non-finite).
    """
    batched = jax.vmap(logdensity)

    def init(z):
        return _ChainsState(z, batched(z))

    def step(key, state):
        key_noise, key_accept = jax.random.split(key)
        z, lp = state
        proposal = z + jax.random.normal(key_noise, z.shape, z.dtype) @ scale_tril.T
        lp_new = batched(proposal)
        log_ratio = lp_new - lp  # NaN only where both are -inf: never accepted
        log_ratio = jnp.where(jnp.isnan(log_ratio), -jnp.inf, log_ratio)
        log_u = jnp.log(jax.random.uniform(key_accept, lp.shape, lp.dtype))
        accept = log_u < log_ratio
        state = _ChainsState(jnp.where(accept[:, None], proposal, z),
                             jnp.where(accept, lp_new, lp))
        return state, jnp.exp(jnp.minimum(log_ratio, 0.0))

    return init, step


def _blackjax_chains(init_one: Callable, step_one: Callable):
    """``(init, step)`` over all chains from a blackjax kernel, ``vmap``-ed (a key per chain)."""

    def step(key, states):
        states, info = jax.vmap(step_one)(jax.random.split(key, states.position.shape[0]),
                                          states)
        return states, info.acceptance_rate

    return jax.vmap(init_one), step


def _run_chains(key, states, step_fn, steps: tuple[int, int], whiten, tolerance):
    """MCMC transitions from each chain of ``states`` (all chains in one batched step).

    ``states`` holds every chain at once (``states.position`` ``[n, d]``, ``states.logdensity``
    ``[n]``) and ``step_fn(key, states) -> (states, acceptance[n])`` advances them all. Runs
    ``steps[0]`` transitions, then (if ``steps[1] > steps[0]``) more while the mean squared
    whitened jump ``mean_i |whiten @ (z_i - z0_i)|^2`` grows by more than ``tolerance`` per
    step, up to ``steps[1]``. Returns ``(final states, mean acceptance, number of steps)``.
    """
    lo, hi = steps
    z = states.position
    dtype = z.dtype

    def body(carry):
        key, states, count, acc_sum, msd, _ = carry
        key, key_step = jax.random.split(key)
        states, acc = step_fn(key_step, states)
        acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
        new_msd = msd
        if hi > lo:
            jump = (states.position - z) @ whiten.T
            new_msd = jnp.mean(jnp.sum(jump**2, -1))
        return key, states, count + 1, acc_sum + jnp.mean(acc), new_msd, msd

    def cond(carry):
        _, _, count, _, msd, prev = carry
        more = count < lo
        if hi > lo:
            more = more | ((count < hi) & (msd > (1.0 + tolerance) * prev))
        return more

    zero = jnp.zeros((), dtype)
    _, states, count, acc_sum, _, _ = jax.lax.while_loop(
        cond, body, (key, states, jnp.zeros((), jnp.int32), zero, zero, zero))
    return states, acc_sum / jnp.maximum(count, 1), count


def _fold_vmapped_teams(team_step: Callable) -> Callable:
    """``team_step`` whose ``jax.vmap`` folds the mapped axis into the team axis.

    Under a plain ``vmap`` (a batch of envs, each with its own team; the seeds of a training
    run) every ``lax.cond`` / ``lax.switch`` of the kernel becomes a select: every team pays
    for the tempering loop and the resample-move of any of them. The batching rule here
    instead runs the ``B`` teams of ``A`` filters as one team of ``B * A`` filters, whose
    branches are decided once for all (and whose moves are compacted to the filters that
    need them, :func:`move_chunk_size`). It recurses, so nested ``vmap`` s fold into one team
    as well. The scenario must be shared by the mapped teams; where it is mapped too (each
    team with its own scenario), the kernel is batched the ordinary way.
    """

    def folded(keys, states, scenario, xy, y, valid, factor=None):
        args = (keys, states, scenario, xy, y, valid, factor)
        dynamic, static = eqx.partition(args, eqx.is_array)

        @jax.custom_batching.custom_vmap
        def call(dyn):
            return team_step(*eqx.combine(dyn, static))

        @call.def_vmap
        def rule(axis_size, in_batched, dyn):
            (batched,) = in_batched
            if any(jax.tree.leaves(batched[2])):  # a scenario per team: ordinary batching
                dyn = jax.tree.map(
                    lambda v, b: v if b else jnp.broadcast_to(v, (axis_size, *v.shape)),
                    dyn, batched)
                out = jax.vmap(lambda d: team_step(*eqx.combine(d, static)))(dyn)
            else:
                def fold(v, b):
                    v = v if b else jnp.broadcast_to(v, (axis_size, *v.shape))
                    return v.reshape((axis_size * v.shape[1], *v.shape[2:]))

                flat = list(dyn)
                for i in (0, 1, 3, 4, 5, 6):  # everything with a team axis
                    flat[i] = jax.tree.map(fold, dyn[i], batched[i])
                out = call(tuple(flat))  # through the rule again under an outer vmap
                out = jax.tree.map(lambda v: v.reshape((axis_size, -1, *v.shape[1:])), out)
            return out, jax.tree.map(lambda _: True, out)

        return call(dynamic)

    return folded


class FilterKernel:
    """The pure kernels :func:`build_kernel` returns: ``FilterKernel(step, team_step)``.

    Attributes:
        step: ``step(key, state, scenario, xy, y, valid=None, factor=None) -> (state, info)``
            for one filter.
        team_step: ``team_step(keys[A], states[A], scenario, xy[A, B, 2], y[A, B],
            valid[A, B], factor=None) -> (states, infos)`` for a team of ``A`` filters, every
            output with a leading axis ``A``. The tempering loop and the resample-move
            branch are decided for the whole team: a move runs only when some filter needs
            one, and only for the filters that need it, a chunk at a time (see
            :func:`move_chunk_size`). ``jax.vmap`` of either kernel (over envs, seeds) folds
            the mapped axis into the team axis, so a batch of teams runs as one team instead
            of every team computing the branches of all.

    Calling the kernel is calling ``step``; it unpacks as ``step, team_step = kernel``.
    """

    __slots__ = ("step", "team_step", "__weakref__")

    def __init__(self, step: Callable, team_step: Callable):
        object.__setattr__(self, "step", step)
        object.__setattr__(self, "team_step", team_step)

    def __setattr__(self, name, value):
        raise AttributeError("FilterKernel is immutable")

    def __call__(self, *args, **kwargs):
        return self.step(*args, **kwargs)

    def __iter__(self):
        return iter((self.step, self.team_step))

    @property
    def team(self) -> Callable:
        """Alias of :attr:`team_step` (the former ``kernel.team`` attribute)."""
        return self.team_step


def build_kernel(options: FilterOptions | None = None, *, factor_fn: Callable | None = None,
                 **kwargs) -> FilterKernel:
    """Build the pure filter kernels ``FilterKernel(step, team_step)``.

    ``step(key, state, scenario, xy, y, valid=None, factor=None) -> (state, UpdateInfo)``
    assimilates one measurement (``xy[2]``, scalar ``y``) or a batch taken together
    (``xy[B, 2]``, ``y[B]``).

    One measurement is assimilated by adaptive tempering: its likelihood enters as
    ``p(y | theta)^delta`` in stages, each ``delta`` the largest that keeps the ESS at
    ``ess_threshold * N`` (blackjax's ``dichotomy`` on ``log_ess``), with resample-move between
    stages. A measurement that keeps the ESS above the threshold takes one stage and no move —
    the plain bootstrap reweighting, which the kernel computes without entering the tempering
    loop; a very informative one (the first detection of a plume) takes several, which keeps
    the particle cloud and the evidence estimate healthy.

    Args:
        options: a :class:`FilterOptions` (default ``FilterOptions()``).
        factor_fn: optional ``factor_fn(params, coeffs[R]) -> log-factor`` (``params`` of any
            batch shape), *linear* in ``coeffs``: an extra log-likelihood term beyond the
            measurement log, e.g. teammates' likelihood fused by consensus
            (:mod:`infomarl.inference.decentralized`). The kernels then take
            ``factor=(previous[R], new[R])`` (team: ``[A, R]``): the target moves from
            ``previous`` to ``new`` coefficients (tempered with the batch), and MCMC moves
            target the log plus the factor.
        **kwargs: the fields of :class:`FilterOptions` as keywords instead of ``options``.

    The kernels' other arguments: ``valid`` (optional boolean ``[B]``, team ``[A, B]``)
    marks the batch entries to assimilate — ``False`` entries (a message that did not
    arrive, padding) are ignored and not appended to the log; ``factor`` as above, required
    exactly when ``factor_fn`` is given.

    The kernels are pure and jittable with static shapes and do not jit themselves; ``jax.jit``
    them at the outermost caller. ``jax.vmap`` of ``step`` over a leading axis of states is
    ``team_step`` over that axis, and ``jax.vmap`` of ``team_step`` (a batch of envs, the
    seeds of a training run) runs the teams as one: the mapped axes fold into the team axis,
    so the kernels' branches stay branches instead of selects that compute both sides.

    Raises:
        ValueError/TypeError: bad options, or a ``factor_fn`` that is not callable.
    """
    opts = as_options(options, **kwargs)
    if factor_fn is not None and not callable(factor_fn):
        raise TypeError(f"`factor_fn` must be callable, got {type(factor_fn).__name__}")
    ess_threshold = float(opts.ess_threshold)
    resampler = get_resampler(opts.resampling)
    move = opts.move
    steps = opts.mcmc_step_range
    num_integration_steps = opts.num_integration_steps
    max_tempering_stages = opts.max_tempering_stages
    step_scale = opts.step_scale
    if step_scale is None:
        step_scale = 2.38 / 3**0.5 if move == "rwmh" else 0.5
    target_acceptance = opts.target_acceptance
    if target_acceptance is None:
        target_acceptance = 0.3 if move == "rwmh" else 0.7
    adapt_step = opts.adapt_step
    gain_estimator = opts.gain_estimator

    def resample_move(key, params, log_w, log, temper, bucket, scenario, log_step_scale,
                      coeffs=None, target=None):
        """Resample, then MCMC. ``target``: ``[n]`` the particles' current log target (the
        chains start from it), or ``None`` (evaluated at the resampled particles). Returns
        the moved particles, mean acceptance, step scale, steps, and the log target ``[n]``
        at the moved particles."""
        key_resample, key_move = jax.random.split(key)
        n = log_w.shape[0]
        idx = resampler(key_resample, jax.nn.softmax(log_w), n)
        z = z0 = to_unconstrained(params, scenario.prior)[idx]
        dtype = z.dtype
        logdensity = partial(_log_target, scenario=scenario, log=log, log_temper=temper,
                             bucket=bucket, factor_fn=factor_fn, factor_coeffs=coeffs)
        if steps[1] == 0:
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
        s = step_scale * jnp.exp(log_step_scale)
        if move == "rwmh":
            init_fn, step_fn = _random_walk_chains(logdensity, s * chol)
            # The kept log target saves the chains' initial pass over the log.
            states = init_fn(z) if target is None else _ChainsState(z, target[idx])
        else:  # HMC needs the gradient at the start: blackjax's init evaluates it
            kernel = blackjax.mcmc.hmc.build_kernel()
            init_fn, step_fn = _blackjax_chains(
                lambda p: blackjax.mcmc.hmc.init(p, logdensity),
                lambda k, st: kernel(k, st, logdensity, s, cov, num_integration_steps))
            states = init_fn(z)
        lp0 = states.logdensity
        states, acc, count = _run_chains(key_move, states, step_fn, steps, whiten,
                                         opts.jump_tolerance)
        # A non-finite proposal geometry (overflowing covariance) must not leak NaN particles:
        # such chains stay where resampling put them.
        finite = jnp.all(jnp.isfinite(states.position), -1)
        z = jnp.where(finite[:, None], states.position, z0)
        lp = jnp.where(finite, states.logdensity, lp0)
        acc = jnp.where(jnp.isfinite(acc), acc, 0.0)
        if adapt_step:
            log_step_scale = jnp.clip(log_step_scale + 0.5 * (acc - target_acceptance), -5, 3)
        moved, _ = from_unconstrained(z, scenario.prior)
        return moved, acc, log_step_scale, count, lp

    def batch_ll(params, scenario, xy, y, valid, increment):
        ll = _batch_ll(params, scenario, xy, y, valid)
        if factor_fn is not None:
            extra = factor_fn(params, increment)
            ll = ll + jnp.where(jnp.isnan(extra), -jnp.inf, extra)
        return ll

    def prepare(state: FilterState, scenario: Scenario, xy, y, valid, increment):
        """Per filter: the plain reweighting, outlier check, and the log with the batch."""
        belief = state.belief
        dtype = belief.log_weights.dtype
        batch = y.shape[0]
        ll0 = batch_ll(belief.particles, scenario, xy, y, valid, increment)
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

    def solve_delta(lw, ll, remaining, threshold):
        """Largest delta in (0, remaining] keeping ESS >= threshold, floored at 1/stages."""
        target = jnp.log(threshold)
        root = dichotomy(lambda d: log_ess(_tempered(lw, ll, d)) - target,
                         jnp.zeros((), lw.dtype), remaining)
        root = jnp.where(jnp.isnan(root), 0.0, root)
        # A floor on delta bounds the number of stages when few particles survive at all.
        return jnp.maximum(root, jnp.minimum(remaining, 1.0 / max_tempering_stages))

    class Carry(NamedTuple):
        key: Array
        params: SourceParams
        log_w: Array
        ll: Array
        lam: Array
        increment: Array
        stage_kl: Array
        stage: Array
        moves: Array
        acc_sum: Array
        log_step_scale: Array
        mcmc_steps: Array
        target: Array | None  # [A, N] log target without the batch (lam = 0), if kept

    def team_step(keys: PRNGKey, states: FilterState, scenario: Scenario, xy: ArrayLike,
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
        (log_w0, ll0, log_w_plain, inc_plain, plain_ess, outlier, accepted, logs, slots,
         base_temper, log_overflow, gone) = jax.vmap(prepare, in_axes=(0, None, 0, 0, 0, 0))(
            states, scenario, xy, y, valid, incr_c)
        zeros = jnp.zeros((num_filters,), dtype)
        izeros = jnp.zeros((num_filters,), jnp.int32)
        keys = jnp.asarray(keys)
        # The kept log target (FilterState.log_target) before this batch: the slots the batch
        # overwrites leave it. It stays exact only while every accepted entry of a batch stays
        # in the log (a batch no larger than the log); otherwise it is evaluated afresh below.
        keep_target = states.log_target is not None
        exact_target = keep_target and y.shape[1] <= logs.capacity
        t0 = None
        if exact_target:
            t0 = states.log_target.astype(dtype)

            def drop(_):
                gone_xy, gone_y, gone_mask = gone
                d = jax.vmap(lambda ps, gx, gy, gm: jax.vmap(
                    lambda p: scenario.log_likelihood(p, gx, gy, mask=gm))(ps))(
                    states.belief.particles, gone_xy, gone_y, gone_mask)
                # A term that was not finite made the particle's target -inf: it stays so.
                d = jnp.where(jnp.isfinite(d), d, jnp.inf)
                return jnp.where(jnp.isfinite(t0), t0 - d, t0)

            t0 = jax.lax.cond(jnp.any(gone[2]), drop, lambda _: t0, None)

        def plain(_):
            """Every filter keeps its ESS: one stage, no move, no tempering loop."""
            log_w = jnp.where(outlier[:, None], log_w0, log_w_plain)
            increment = jnp.where(outlier, 0.0, inc_plain)
            kl = _reweighting_kl(log_w, ll0, jnp.ones((num_filters, 1), dtype), increment)
            return Carry(keys, states.belief.particles, log_w, ll0, jnp.ones_like(zeros),
                         increment, jnp.where(outlier, 0.0, kl), (~outlier).astype(jnp.int32),
                         izeros, zeros, states.log_step_scale, izeros, t0)

        def cond(c: Carry):
            return jnp.any((c.lam < 1.0) & ~outlier)

        def body(c: Carry) -> Carry:
            split = jax.vmap(jax.random.split)(c.key)
            key, key_move = split[:, 0], split[:, 1]
            active = (c.lam < 1.0) & ~outlier
            remaining = 1.0 - c.lam
            last = c.stage + 1 >= max_tempering_stages
            full = _tempered(c.log_w, c.ll, remaining[:, None])
            need = active & ~last & (_ess_of(full) < threshold)
            # Bisection only when some filter needs it (decided for the team, so it stays a
            # branch rather than a select).
            delta = jax.lax.cond(
                jnp.any(need),
                lambda _: jax.vmap(solve_delta, in_axes=(0, 0, 0, None))(
                    c.log_w, c.ll, remaining, threshold),
                lambda _: remaining, None)
            delta = jnp.where(need, delta, remaining)
            unnorm = _tempered(c.log_w, c.ll, delta[:, None])
            inc = logsumexp(unnorm, axis=-1)
            log_w = jnp.where(active[:, None], unnorm - inc[:, None], c.log_w)
            # This stage's KL between the new and the previous weights of the same particles,
            # taken before any move: at most log N when the stage starts from equal weights.
            stage_kl = jnp.where(active, _reweighting_kl(log_w, c.ll, delta[:, None], inc), 0.0)
            partial_stage = delta < remaining
            lam = jnp.where(active, jnp.where(partial_stage, c.lam + delta, 1.0), c.lam)
            # A partial stage always ends at the threshold: it is followed by a move.
            do_move = active & (partial_stage | (_ess_of(log_w) < threshold * (1.0 + 1e-4)))
            inc = jnp.where(active, inc, 0.0)
            temper = jax.vmap(lambda b, s, a, lm: b.at[s].set(jnp.where(a, lm, b[s])))(
                base_temper, slots, accepted, lam)

            def moved(_):
                # One prefix bucket for the whole team: unbatched, so the switch stays a switch.
                bucket = _bucket_index(prefix_buckets(logs.capacity), jnp.max(logs.size))

                def one(k, params, lw, log, tmp, lss, coeffs, target):
                    return resample_move(k, params, lw, log, tmp, bucket, scenario, lss, coeffs,
                                         target)

                # The factor is tempered with the batch: previous + lam * increment.
                coeffs = prev_c + lam[:, None] * incr_c
                # The move's target: the kept one plus lam of the batch (and factor increment).
                target = None if c.target is None else c.target + lam[:, None] * c.ll

                # Compaction: the filters that need a move come first, and they move in
                # chunks of `chunk` filters, as many chunks as they fill (a loop with a traced
                # trip count), so the cost follows the number of filters that move, not the
                # team's size.
                chunk = move_chunk_size(num_filters)
                order = jnp.argsort(~do_move, stable=True)
                count = jnp.sum(do_move.astype(jnp.int32))

                def run_chunk(i, out):
                    # The last chunk is shifted to stay in range; a filter it repeats is
                    # moved again from the same inputs and key, so with the same result.
                    first = jnp.minimum(i * chunk, num_filters - chunk)
                    idx = jax.lax.dynamic_slice(order, (first,), (chunk,))
                    take = lambda v: v[idx]
                    params, acc, lss, steps_, lp = jax.vmap(one)(
                        key_move[idx], jax.tree.map(take, c.params), log_w[idx],
                        jax.tree.map(take, logs), temper[idx], c.log_step_scale[idx],
                        coeffs[idx], None if target is None else target[idx])
                    ll = jax.vmap(batch_ll, in_axes=(0, None, 0, 0, 0, 0))(
                        params, scenario, xy[idx], y[idx], valid[idx], incr_c[idx])
                    put = lambda full, part: full.at[idx].set(part)
                    o_params, o_ll, o_acc, o_lss, o_steps, o_target = out
                    if c.target is not None:
                        # Back to lam = 0: the move's target less lam of the batch.
                        base = jnp.where(jnp.isfinite(lp), lp - lam[idx, None] * ll, -jnp.inf)
                        o_target = put(o_target, base)
                    return (jax.tree.map(put, o_params, params), put(o_ll, ll), put(o_acc, acc),
                            put(o_lss, lss), put(o_steps, steps_), o_target)

                num_chunks = (count + chunk - 1) // chunk
                return jax.lax.fori_loop(
                    0, num_chunks, run_chunk,
                    (c.params, c.ll, zeros, c.log_step_scale, izeros, c.target))

            def skipped(_):
                return c.params, c.ll, zeros, c.log_step_scale, izeros, c.target

            m_params, m_ll, m_acc, m_lss, m_steps, m_target = jax.lax.cond(
                jnp.any(do_move), moved, skipped, None)
            pick = lambda a, b: jnp.where(do_move.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
            params = jax.tree.map(pick, m_params, c.params)
            equal = jnp.full_like(log_w, -jnp.log(n))
            return Carry(key, params, pick(equal, log_w), pick(m_ll, c.ll), lam,
                         c.increment + inc, c.stage_kl + stage_kl,
                         c.stage + active.astype(jnp.int32),
                         c.moves + do_move.astype(jnp.int32),
                         c.acc_sum + jnp.where(do_move, m_acc, 0.0),
                         pick(m_lss, c.log_step_scale),
                         c.mcmc_steps + jnp.where(do_move, m_steps, 0),
                         None if c.target is None else pick(m_target, c.target))

        def tempered(_):
            init_carry = Carry(keys, states.belief.particles, log_w0, ll0, zeros, zeros, zeros,
                               izeros, izeros, zeros, states.log_step_scale, izeros, t0)
            return jax.lax.while_loop(cond, body, init_carry)

        easy = outlier | (plain_ess >= threshold * (1.0 + 1e-4))
        c = jax.lax.cond(jnp.all(easy), plain, tempered, None)
        if gain_estimator == "stages":
            info_gain = c.stage_kl
        else:
            # D_KL(post || prior) = E_post[log p(y | theta)] - log p(y | past), after moves.
            w = jnp.exp(c.log_w)
            expected_ll = jnp.sum(jnp.where(w > 0, w * c.ll, 0.0), axis=-1)
            info_gain = jnp.maximum(expected_ll - c.increment, 0.0)
        info_gain = jnp.where(outlier, 0.0, info_gain)
        new_belief = ParticleBelief(c.params, c.log_w)
        ess = jnp.where(outlier, jax.vmap(ParticleBelief.ess)(states.belief), plain_ess)
        acc = jnp.where(c.moves > 0, c.acc_sum / jnp.maximum(c.moves, 1), jnp.nan)
        log_target = None
        if exact_target:  # the whole batch joins the kept target (an outlier's stays)
            log_target = jnp.where(outlier[:, None], c.target, c.target + c.ll)
        elif keep_target:  # a batch larger than the log: evaluated afresh over the log
            log_target = jax.vmap(lambda p, lg, cf: jax.vmap(partial(
                _log_target, scenario=scenario, log=lg, log_temper=lg.mask.astype(dtype),
                factor_fn=factor_fn, factor_coeffs=cf))(to_unconstrained(p, scenario.prior)))(
                c.params, logs, new_c)
            log_target = jnp.where(outlier[:, None], states.log_target, log_target)
        new_states = FilterState(new_belief, logs, states.log_evidence + c.increment,
                                 c.log_step_scale, states.num_updates + 1, log_target)
        info = UpdateInfo(ess, acc, c.moves > 0, c.increment, info_gain, outlier, log_overflow,
                          c.stage, c.moves, c.mcmc_steps)
        return new_states, info

    def step(key: PRNGKey, state: FilterState, scenario: Scenario, xy: ArrayLike,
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
        new, info = folded_team_step(add(key), jax.tree.map(add, state), scenario, add(xy),
                                     add(y), add(valid), factor)
        return take(new, 0), take(info, 0)

    folded_team_step = _fold_vmapped_teams(team_step)
    return FilterKernel(step, folded_team_step)


def build_team_kernel(options: FilterOptions | None = None, **kwargs) -> Callable:
    """``build_kernel(options, **kwargs).team_step``: the kernel for a team of filters.

    ``team_step(keys[A], states[A], scenario, xy[A, B, 2], y[A, B], valid[A, B]) ->
    (states, infos)``; see :class:`FilterKernel`.
    """
    return build_kernel(options, **kwargs).team_step


class BoundFilter(NamedTuple):
    """A filter bound to its scenario and options, shaped like the fusion schemes.

    Attributes:
        init: ``init(key, num_particles, capacity) -> FilterState``.
        step: ``step(key, state, xy, y, valid=None) -> (FilterState, UpdateInfo)``, the pure
            kernel (not jitted; ``jax.jit`` it).
    """

    init: Callable
    step: Callable


def bind(scenario: Scenario, options: FilterOptions | None = None, **kwargs) -> BoundFilter:
    """The filter as a ``BoundFilter(init, step)`` pair bound to ``scenario`` and the options.

    Mirrors :func:`infomarl.inference.decentralized.measurement_sharing`'s
    ``FusionScheme(init, step)``.

    Args:
        scenario: the ``Scenario``.
        options: a :class:`FilterOptions`, or its fields as ``**kwargs``.

    Example:
        >>> import jax
        >>> from infomarl.experiments.demo import default_scenario
        >>> pf = bind(default_scenario(), num_mcmc_steps=3)
        >>> state = pf.init(jax.random.key(0), 256, 8)
        >>> state, info = jax.jit(pf.step)(jax.random.key(1), state, [40.0, 50.0], 0.01)
        >>> int(state.log.count)
        1
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    kernel = build_kernel(options, **kwargs)

    def init_fn(key: PRNGKey, num_particles: int, capacity: int) -> FilterState:
        return init(key, scenario, num_particles, capacity)

    def step_fn(key: PRNGKey, state: FilterState, xy: ArrayLike, y: ArrayLike,
                valid: ArrayLike | None = None) -> tuple[FilterState, UpdateInfo]:
        return kernel.step(key, state, scenario, xy, y, valid)

    return BoundFilter(init_fn, step_fn)


@partial(jax.jit, static_argnames=("options",))
def _jitted_update(key, state, scenario, xy, y, valid, options):
    return build_kernel(options).step(key, state, scenario, xy, y, valid)


def update(key: PRNGKey, state: FilterState, scenario: Scenario, xy: ArrayLike, y: ArrayLike,
           valid: ArrayLike | None = None, *, options: FilterOptions | None = None,
           **kwargs) -> tuple[FilterState, UpdateInfo]:
    """Assimilate one measurement ``y`` taken at ``xy[2]`` (m): one jitted call.

    A convenience over ``build_kernel(options).step`` that validates its inputs eagerly and
    runs a cached, jitted kernel (compiled once per ``FilterOptions`` and input shapes).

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
        options: a :class:`FilterOptions`; or its fields as ``**kwargs`` (``ess_threshold``,
            ``num_mcmc_steps``, ``move``, ``resampling``, ...).

    Returns:
        ``(new_state, UpdateInfo)``.

    Raises:
        ValueError/TypeError: on NaN/inf or misshapen ``xy``/``y``, measurements the sensor
            cannot produce, or bad options.
    """
    opts = as_options(options, **kwargs)
    if is_concrete(xy, y):
        xy, y = scenario.check_inputs(xy, y)
        if jnp.ndim(xy) not in (1, 2):
            raise ValueError(f"`xy` must have shape (2,) or (B, 2), got {jnp.shape(xy)}")
    if valid is not None and jnp.shape(valid) != jnp.shape(y):
        raise ValueError(f"`valid` must have the shape of `y` {jnp.shape(y)}, got "
                         f"{jnp.shape(valid)}")
    return _jitted_update(key, state, scenario, xy, y, valid, opts)


@partial(jax.jit, static_argnames=("options",))
def _jitted_run(key, state, scenario, xy, y, options):
    kernel = build_kernel(options).step

    def body(state, inputs):
        k, xy_t, y_t = inputs
        return kernel(k, state, scenario, xy_t, y_t)

    keys = jax.random.split(key, y.shape[0])
    return jax.lax.scan(body, state, (keys, xy, y))


def run(key: PRNGKey, state: FilterState, scenario: Scenario, xy: ArrayLike, y: ArrayLike, *,
        options: FilterOptions | None = None, **kwargs) -> tuple[FilterState, UpdateInfo]:
    """Assimilate a sequence of measurements ``y[T]`` at ``xy[T, 2]`` in one jitted ``scan``.

    Equivalent to ``T`` calls of :func:`update` with keys ``jax.random.split(key, T)``; like
    :func:`update` it validates eagerly and runs a cached jitted program (per options and
    shapes). ``options``/``**kwargs`` as for :func:`update`.

    Returns:
        ``(final_state, infos)`` where each field of ``infos`` has a leading axis ``T``.
    """
    opts = as_options(options, **kwargs)
    if is_concrete(xy, y):
        xy, y = scenario.check_inputs(xy, y)
        if jnp.ndim(xy) != 2:
            raise ValueError(f"`xy` must have shape (T, 2), got {jnp.shape(xy)}")
    return _jitted_run(key, state, scenario, xy, y, opts)

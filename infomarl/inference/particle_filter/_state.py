"""The filter's state, its per-update report, its options, and the unconstrained space."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from infomarl._validation import check_positive_int
from infomarl.inference.belief import MeasurementLog, ParticleBelief
from infomarl.inference.resampling import get_resampler
from infomarl.plumes.source import Scenario, SourceParams, SourcePrior
from infomarl.types import Array, ArrayLike

#: The MCMC rejuvenation moves (``FilterOptions.move``).
MOVE_METHODS = ("rwmh", "independent", "hmc")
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
            the whole log once more. ``None`` (a state built by hand from a belief and a log):
            moves evaluate the target at the resampled particles, and the kernel returns
            ``None`` again.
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
              The particle estimate is not a bound sample by sample, but it stays bounded at
              small N (``docs/benchmarks.md`` has its bias on two readings).
            * ``"posterior"``: ``E_posterior[log p(y_t | theta)] - log p(y_t | y_1:t-1)``
              over the moved particles, with the SMC evidence increment. Consistent, but
              heavy-tailed at small N, where ``log p(y_t | y_1:t-1)`` is biased low after
              tempering while the moved particles sit at high likelihood: one update can then
              report far more than ``num_stages * log N``.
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
            ``<= num_mcmc_steps``: exactly ``num_mcmc_steps``. A fixed small number of steps
            can leave the posterior of a sharp-edged release too narrow; the adaptive
            default spends the steps where the cloud still spreads.
        jump_tolerance: the relative growth of the mean squared jump below which adaptive
            moves stop (> 0).
        move: ``"rwmh"`` (random-walk Metropolis with covariance ``s^2 * Sigma`` where
            ``Sigma`` is the particle covariance in unconstrained space), ``"independent"``
            (independent Metropolis-Hastings: every proposal drawn from one multivariate t
            with 5 degrees of freedom, location the cloud's mean and scale ``s^2 * Sigma``,
            whatever the chain's position; on a posterior close to the cloud's shape nearly
            every step is a fresh draw) or ``"hmc"`` (inverse mass matrix ``Sigma``).
        resampling: ``"systematic"``, ``"stratified"``, ``"multinomial"`` or ``"residual"``.
        step_scale: initial ``s`` (RWMH default ``2.38 / sqrt(3)``; independent default
            ``1``; HMC step size, default ``0.5``), multiplied by
            ``exp(state.log_step_scale)``.
        num_integration_steps: leapfrog steps per HMC move.
        target_acceptance: acceptance the step scale adapts towards (default RWMH 0.3,
            HMC 0.7; the independent proposal does not adapt its scale).
        adapt_step: adapt ``log_step_scale`` by ``0.5 * (acceptance - target)`` per move.
        max_tempering_stages: at most this many stages per measurement (>= 1); the last one
            takes whatever of the likelihood is left. ``1`` disables tempering.
        gain_estimator: how ``UpdateInfo.information_gain`` is estimated, one of
            ``GAIN_ESTIMATORS`` (both cost no extra likelihood evaluations and agree bit for
            bit on an update of one stage without a move). ``"stages"`` (default): the sum
            over the update's tempering stages of the KL between each stage's new weights and
            the previous weights of the same particles, at most ``log N`` per stage that
            starts from equal weights; bounded, but with tempering it estimates a lower bound
            of the update's KL. ``"posterior"``: ``E_post[log p(y_t | theta)] - log p(y_t |
            y_1:t-1)`` over the moved particles; consistent, the better choice at N in the
            thousands, but with spikes far above the KL on single updates at small N. See
            ``UpdateInfo.information_gain``.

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


def _as_options(options: FilterOptions | None = None, **kwargs) -> FilterOptions:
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


class _Config(NamedTuple):
    """What the kernel's stages read of the options, resolved once by :func:`build_kernel`
    (defaults filled in, the resampler looked up), with the optional fused ``factor_fn``."""

    ess_threshold: float
    resampler: Callable
    move: str
    steps: tuple[int, int]
    jump_tolerance: float
    num_integration_steps: int
    step_scale: float
    target_acceptance: float
    adapt_step: bool
    max_tempering_stages: int
    gain_estimator: str
    factor_fn: Callable | None


def _config(opts: FilterOptions, factor_fn: Callable | None) -> _Config:
    """Resolve ``opts`` (validated) into the :class:`_Config` the stages take."""
    step_scale = opts.step_scale
    if step_scale is None:
        step_scale = {"rwmh": 2.38 / 3**0.5, "independent": 1.0}.get(opts.move, 0.5)
    target_acceptance = opts.target_acceptance
    if target_acceptance is None:
        target_acceptance = 0.3 if opts.move == "rwmh" else 0.7
    # the independent proposal is the cloud's own shape: its scale does not adapt
    adapt_step = opts.adapt_step and opts.move != "independent"
    return _Config(float(opts.ess_threshold), get_resampler(opts.resampling), opts.move,
                   opts.mcmc_step_range, opts.jump_tolerance, opts.num_integration_steps,
                   step_scale, target_acceptance, adapt_step, opts.max_tempering_stages,
                   opts.gain_estimator, factor_fn)


class _Batch(NamedTuple):
    """A team's inputs to one update, prepared for the stages (leading axis ``A``).

    Attributes:
        scenario: the ``Scenario`` shared by the team.
        xy, y, valid: the batch ``[A, B, 2]``, ``[A, B]``, ``[A, B]``.
        logs: each filter's ``MeasurementLog`` with the accepted entries appended.
        slots: ``[A, B]`` the log slots the entries went to.
        accepted: ``[A, B]`` the entries appended (valid, not an outlier).
        base_temper: ``[A, C]`` the log's slot weights (1 where held) before tempering.
        outlier: ``[A]`` filters whose batch every particle rejected.
        prev_coeffs, incr_coeffs: ``[A, R]`` the fused factor's previous coefficients and
            this update's increment (``R = 0`` without ``factor_fn``).
    """

    scenario: Scenario
    xy: Array
    y: Array
    valid: Array
    logs: MeasurementLog
    slots: Array
    accepted: Array
    base_temper: Array
    outlier: Array
    prev_coeffs: Array
    incr_coeffs: Array


class _Carry(NamedTuple):
    """The team's tempering loop state (leading axis ``A``; ``N`` particles each)."""

    key: Array
    params: SourceParams
    log_w: Array
    ll: Array  # [A, N] the batch's log-likelihood (and factor increment) at the particles
    lam: Array  # [A] tempering exponent reached
    increment: Array  # [A] log-evidence increment so far
    stage_kl: Array  # [A] summed stage KLs ("stages" gain)
    stage: Array
    moves: Array
    acc_sum: Array
    log_step_scale: Array
    mcmc_steps: Array
    target: Array | None  # [A, N] log target without the batch (lam = 0), if kept


# -- unconstrained parameterization -----------------------------------------------------------
def to_unconstrained(params: SourceParams, prior: SourcePrior) -> Array:
    """Map sources into ``R^3``: logit of the position within the prior box, ``log_rate``.

    Args:
        params: sources of any batch shape (positions in m, ``log_rate`` as the prior's).
        prior: the ``SourcePrior`` whose box the positions live in.

    Returns:
        ``[..., 3]``, where the moves run (the box's edges are at infinity there).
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

    Args:
        z: ``[..., 3]`` points of the unconstrained space.
        prior: the ``SourcePrior`` of the box.

    Returns:
        ``(params, log_jac)`` with ``log_jac = log |d theta / d z|`` of shape
        ``z.shape[:-1]`` (the density correction of the change of variables).
    """
    z = jnp.asarray(z)
    span = prior.hi - prior.lo
    pos = prior.lo + span * jax.nn.sigmoid(z[..., :2])
    log_jac = jnp.sum(jnp.log(span) + jax.nn.log_sigmoid(z[..., :2])
                      + jax.nn.log_sigmoid(-z[..., :2]), -1)
    return SourceParams(pos[..., 0], pos[..., 1], z[..., 2]), log_jac

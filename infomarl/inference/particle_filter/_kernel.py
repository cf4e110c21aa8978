"""The filter kernel: :func:`init`, and :func:`build_kernel` returning ``FilterKernel``."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp

from infomarl._validation import check_positive_int
from infomarl.inference.belief import MeasurementLog, ParticleBelief
from infomarl.inference.particle_filter._state import (
    FilterOptions,
    FilterState,
    UpdateInfo,
    _as_options,
    _Batch,
    _Carry,
    _Config,
    _config,
)
from infomarl.inference.particle_filter._target import (
    _fresh_log_targets,
    _prior_target,
    _without_overwritten,
)
from infomarl.inference.particle_filter._tempering import _plain, _prepare, _temper
from infomarl.plumes.source import Scenario
from infomarl.tree import take
from infomarl.types import Array, ArrayLike, PRNGKey


def init(key: PRNGKey, scenario: Scenario, num_particles: int, capacity: int) -> FilterState:
    """A filter holding ``num_particles`` prior draws and an empty log of ``capacity`` slots.

    Args:
        key: PRNG key for the prior draws.
        scenario: the ``Scenario`` (its prior is sampled).
        num_particles: ``N`` > 0.
        capacity: measurement-log capacity ``C`` > 0 (see ``MeasurementLog`` for overflow).

    Returns:
        The ``FilterState``: equal weights, an empty log, zero log-evidence.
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


def _team_step(cfg: _Config, keys: PRNGKey, states: FilterState, scenario: Scenario,
               xy: ArrayLike, y: ArrayLike, valid: ArrayLike,
               factor: tuple[Array, Array] | None = None) -> tuple[FilterState, UpdateInfo]:
    """The team kernel (see :class:`FilterKernel`): reweight, temper, move, keep the target."""
    n = states.belief.log_weights.shape[-1]
    dtype = states.belief.log_weights.dtype
    threshold = cfg.ess_threshold * n
    xy = jnp.asarray(xy, dtype)
    y = jnp.asarray(y, dtype)
    valid = jnp.asarray(valid, bool)
    num_filters = y.shape[0]
    if (factor is None) != (cfg.factor_fn is None):
        raise ValueError("pass `factor=(previous, new)` exactly when the kernel was built "
                         "with `factor_fn`")
    if factor is None:
        prev_c = new_c = jnp.zeros((num_filters, 0), dtype)
    else:
        prev_c, new_c = (jnp.asarray(f, dtype) for f in factor)
    incr_c = new_c - prev_c
    (log_w0, ll0, log_w_plain, inc_plain, plain_ess, outlier, accepted, logs, slots,
     base_temper, log_overflow, gone) = jax.vmap(
        partial(_prepare, cfg.factor_fn), in_axes=(0, None, 0, 0, 0, 0))(
        states, scenario, xy, y, valid, incr_c)
    batch = _Batch(scenario, xy, y, valid, logs, slots, accepted, base_temper, outlier, prev_c,
                   incr_c)
    zeros = jnp.zeros((num_filters,), dtype)
    izeros = jnp.zeros((num_filters,), jnp.int32)
    # The kept log target (FilterState.log_target) before this batch: the slots the batch
    # overwrites leave it. It stays exact only while every accepted entry of a batch stays
    # in the log (a batch no larger than the log); otherwise it is evaluated afresh below.
    keep_target = states.log_target is not None
    exact_target = keep_target and y.shape[1] <= logs.capacity
    t0 = None
    if exact_target:
        t0 = states.log_target.astype(dtype)
        t0 = jax.lax.cond(
            jnp.any(gone[2]),
            lambda _: _without_overwritten(t0, states.belief.particles, scenario, gone),
            lambda _: t0, None)
    start = _Carry(jnp.asarray(keys), states.belief.particles, log_w0, ll0, zeros, zeros, zeros,
                   izeros, izeros, zeros, states.log_step_scale, izeros, t0)
    easy = outlier | (plain_ess >= threshold * (1.0 + 1e-4))
    c = jax.lax.cond(jnp.all(easy), lambda _: _plain(batch, start, log_w_plain, inc_plain),
                     lambda _: _temper(cfg, batch, threshold, start), None)
    if cfg.gain_estimator == "stages":
        info_gain = c.stage_kl
    else:
        # D_KL(post || prior) = E_post[log p(y | theta)] - log p(y | past), after moves.
        w = jnp.exp(c.log_w)
        expected_ll = jnp.sum(jnp.where(w > 0, w * c.ll, 0.0), axis=-1)
        info_gain = jnp.maximum(expected_ll - c.increment, 0.0)
    info_gain = jnp.where(outlier, 0.0, info_gain)
    ess = jnp.where(outlier, jax.vmap(ParticleBelief.ess)(states.belief), plain_ess)
    acc = jnp.where(c.moves > 0, c.acc_sum / jnp.maximum(c.moves, 1), jnp.nan)
    log_target = None
    if exact_target:  # the whole batch joins the kept target (an outlier's stays)
        log_target = jnp.where(outlier[:, None], c.target, c.target + c.ll)
    elif keep_target:  # a batch larger than the log: evaluated afresh over the log
        log_target = _fresh_log_targets(c.params, scenario, logs, cfg.factor_fn, new_c, dtype)
        log_target = jnp.where(outlier[:, None], states.log_target, log_target)
    new_states = FilterState(ParticleBelief(c.params, c.log_w), logs,
                             states.log_evidence + c.increment, c.log_step_scale,
                             states.num_updates + 1, log_target)
    info = UpdateInfo(ess, acc, c.moves > 0, c.increment, info_gain, outlier, log_overflow,
                      c.stage, c.moves, c.mcmc_steps)
    return new_states, info


def _folded_team_step(team_step: Callable, keys, states, scenario, xy, y, valid, factor=None):
    """``team_step`` whose ``jax.vmap`` folds the mapped axis into the team axis.

    Under a plain ``vmap`` (a batch of envs, each with its own team; the seeds of a training
    run) every ``lax.cond`` / ``lax.switch`` of the kernel becomes a select: every team pays
    for the tempering loop and the resample-move of any of them. The batching rule here
    instead runs the ``B`` teams of ``A`` filters as one team of ``B * A`` filters, whose
    branches are decided once for all (and whose moves are compacted to the filters that
    need them). It recurses, so nested ``vmap`` s fold into one team as well. The scenario
    must be shared by the mapped teams; where it is mapped too (each team with its own
    scenario), the kernel is batched the ordinary way.
    """
    dynamic, static = eqx.partition((keys, states, scenario, xy, y, valid, factor),
                                    eqx.is_array)
    call = jax.custom_batching.custom_vmap(partial(_combined_call, team_step, static))
    call.def_vmap(partial(_fold_rule, team_step, static, call))
    return call(dynamic)


def _combined_call(team_step: Callable, static, dynamic):
    """``team_step`` on the arguments split by ``eqx.partition`` into ``dynamic, static``."""
    return team_step(*eqx.combine(dynamic, static))


def _fold_rule(team_step: Callable, static, call, axis_size: int, in_batched, dynamic):
    """The ``custom_vmap`` rule of :func:`_folded_team_step`: fold the mapped axis of every
    argument with a team axis into it (broadcasting unmapped ones), or batch the ordinary way
    when the scenario is mapped."""
    (batched,) = in_batched
    if any(jax.tree.leaves(batched[2])):  # a scenario per team: ordinary batching
        dynamic = jax.tree.map(
            lambda v, b: v if b else jnp.broadcast_to(v, (axis_size, *v.shape)),
            dynamic, batched)
        out = jax.vmap(partial(_combined_call, team_step, static))(dynamic)
    else:
        fold = partial(_fold_axis, axis_size)
        flat = list(dynamic)
        for i in (0, 1, 3, 4, 5, 6):  # everything with a team axis
            flat[i] = jax.tree.map(fold, dynamic[i], batched[i])
        out = call(tuple(flat))  # through the rule again under an outer vmap
        out = jax.tree.map(lambda v: v.reshape((axis_size, -1, *v.shape[1:])), out)
    return out, jax.tree.map(lambda _: True, out)


def _fold_axis(axis_size: int, v: Array, batched: bool) -> Array:
    """``v[B, A, ...]`` (broadcast to ``B`` first where not mapped) as ``[B * A, ...]``."""
    v = v if batched else jnp.broadcast_to(v, (axis_size, *v.shape))
    return v.reshape((axis_size * v.shape[1], *v.shape[2:]))


def _step(team_step: Callable, key: PRNGKey, state: FilterState, scenario: Scenario,
          xy: ArrayLike, y: ArrayLike, valid: ArrayLike | None = None,
          factor: tuple[Array, Array] | None = None) -> tuple[FilterState, UpdateInfo]:
    """The single-filter kernel: a team of one through ``team_step`` (see
    :class:`FilterKernel`)."""
    dtype = state.belief.log_weights.dtype
    # One measurement (xy[2], y[]) or a batch taken together (xy[B, 2], y[B], valid[B]).
    xy = jnp.asarray(xy, dtype).reshape(-1, 2)
    y = jnp.asarray(y, dtype).reshape(-1)
    valid = (jnp.ones(y.shape, bool) if valid is None
             else jnp.broadcast_to(jnp.asarray(valid, bool), y.shape))
    add = lambda v: jnp.asarray(v)[None]  # noqa: E731
    if factor is not None:
        factor = tuple(add(f) for f in factor)
    new, info = team_step(add(key), jax.tree.map(add, state), scenario, add(xy), add(y),
                          add(valid), factor)
    return take(new, 0), take(info, 0)


def _deprecated(old: str, new: str) -> None:
    warnings.warn(f"{old} is deprecated and will be removed in the next release; use {new}",
                  DeprecationWarning, stacklevel=3)


class FilterKernel:
    """The filter as :func:`build_kernel` returns it: ``init``, ``step`` and ``team_step``.

    Attributes:
        init: ``init(key, scenario, num_particles, capacity) -> FilterState``, the module's
            :func:`init`.
        step: ``step(key, state, scenario, xy, y, valid=None, factor=None) -> (state, info)``
            for one filter.
        team_step: ``team_step(keys[A], states[A], scenario, xy[A, B, 2], y[A, B],
            valid[A, B], factor=None) -> (states, infos)`` for a team of ``A`` filters, every
            output with a leading axis ``A``. The tempering loop and the resample-move
            branch are decided for the whole team: a move runs only when some filter needs
            one, and only for the filters that need it, a chunk at a time. Batch filters
            through ``team_step``, not ``jax.vmap`` of ``step``, to keep those branches;
            ``jax.vmap`` of either kernel (over envs, seeds) folds the mapped axis into the
            team axis, so a batch of teams runs as one team instead of every team computing
            the branches of all.
    """

    __slots__ = ("init", "step", "team_step", "__weakref__")

    def __init__(self, init: Callable, step: Callable, team_step: Callable):
        object.__setattr__(self, "init", init)
        object.__setattr__(self, "step", step)
        object.__setattr__(self, "team_step", team_step)

    def __setattr__(self, name, value):
        raise AttributeError("FilterKernel is immutable")

    def __call__(self, *args, **kwargs):
        """Deprecated: call :attr:`step`."""
        _deprecated("calling a FilterKernel", "`kernel.step(...)`")
        return self.step(*args, **kwargs)

    def __iter__(self):
        """Deprecated: unpacking as ``step, team_step = kernel``; use the attributes."""
        _deprecated("unpacking a FilterKernel as `step, team_step = kernel`",
                    "`kernel.step` and `kernel.team_step`")
        return iter((self.step, self.team_step))

    @property
    def team(self) -> Callable:
        """Deprecated alias of :attr:`team_step`."""
        _deprecated("`FilterKernel.team`", "`FilterKernel.team_step`")
        return self.team_step


def build_kernel(options: FilterOptions | None = None, *, factor_fn: Callable | None = None,
                 **kwargs) -> FilterKernel:
    """Build the filter: ``FilterKernel(init, step, team_step)``, pure functions.

    ``step(key, state, scenario, xy, y, valid=None, factor=None) -> (state, UpdateInfo)``
    assimilates one measurement (``xy[2]``, scalar ``y``) or a batch taken together
    (``xy[B, 2]``, ``y[B]``); ``team_step`` does the same for a team of filters.

    One measurement is assimilated by adaptive tempering: its likelihood enters as
    ``p(y | theta)^delta`` in stages, each ``delta`` the largest that keeps the ESS at
    ``ess_threshold * N``, with resample-move between stages. A measurement that keeps the
    ESS above the threshold takes one stage and no move (the plain bootstrap reweighting,
    computed without entering the tempering loop); a very informative one (the first
    detection of a plume) takes several, which keeps the particle cloud and the evidence
    estimate healthy.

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

    Returns:
        The :class:`FilterKernel`. Its kernels' other arguments: ``valid`` (optional boolean
        ``[B]``, team ``[A, B]``) marks the batch entries to assimilate (``False`` entries,
        a message that did not arrive or padding, are ignored and not appended to the log);
        ``factor`` as above, required exactly when ``factor_fn`` is given. The kernels are
        pure and jittable with static shapes and do not jit themselves: ``jax.jit`` them at
        the outermost caller.

    Raises:
        ValueError/TypeError: bad options, or a ``factor_fn`` that is not callable.

    Example:
        >>> import jax
        >>> from infomarl.plumes.scenarios import default_scenario
        >>> kernel = build_kernel(num_mcmc_steps=3)
        >>> state = kernel.init(jax.random.key(0), default_scenario(), 256, 8)
        >>> step = jax.jit(kernel.step)
        >>> state, info = step(jax.random.key(1), state, default_scenario(), [40.0, 50.0], 0.01)
        >>> int(state.num_updates)
        1
    """
    opts = _as_options(options, **kwargs)
    if factor_fn is not None and not callable(factor_fn):
        raise TypeError(f"`factor_fn` must be callable, got {type(factor_fn).__name__}")
    team_step = partial(_folded_team_step, partial(_team_step, _config(opts, factor_fn)))
    return FilterKernel(init, partial(_step, team_step), team_step)


def build_team_kernel(options: FilterOptions | None = None, **kwargs) -> Callable:
    """Deprecated: ``build_kernel(options, **kwargs).team_step``."""
    _deprecated("`build_team_kernel(...)`", "`build_kernel(...).team_step`")
    return build_kernel(options, **kwargs).team_step

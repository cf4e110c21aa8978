"""The conveniences over :func:`build_kernel`: :func:`bind`, :func:`update` and :func:`run`."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from infomarl._validation import is_concrete
from infomarl.inference.particle_filter._kernel import build_kernel
from infomarl.inference.particle_filter._state import (
    FilterOptions,
    FilterState,
    UpdateInfo,
    _as_options,
)
from infomarl.plumes.source import Scenario
from infomarl.types import ArrayLike, PRNGKey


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
        >>> from infomarl.plumes.scenarios import default_scenario
        >>> pf = bind(default_scenario(), num_mcmc_steps=3)
        >>> state = pf.init(jax.random.key(0), 256, 8)
        >>> state, info = jax.jit(pf.step)(jax.random.key(1), state, [40.0, 50.0], 0.01)
        >>> int(state.log.count)
        1
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    kernel = build_kernel(options, **kwargs)
    return BoundFilter(partial(_bound_init, kernel.init, scenario),
                       partial(_bound_step, kernel.step, scenario))


def _bound_init(init_fn: Callable, scenario: Scenario, key: PRNGKey, num_particles: int,
                capacity: int) -> FilterState:
    return init_fn(key, scenario, num_particles, capacity)


def _bound_step(step: Callable, scenario: Scenario, key: PRNGKey, state: FilterState,
                xy: ArrayLike, y: ArrayLike,
                valid: ArrayLike | None = None) -> tuple[FilterState, UpdateInfo]:
    return step(key, state, scenario, xy, y, valid)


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
    opts = _as_options(options, **kwargs)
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

    keys = jax.random.split(key, y.shape[0])
    return jax.lax.scan(partial(_scan_step, kernel, scenario), state, (keys, xy, y))


def _scan_step(step: Callable, scenario: Scenario, state: FilterState, inputs):
    """One update of :func:`run`'s ``scan``: ``inputs = (key, xy[2], y)``."""
    key, xy, y = inputs
    return step(key, state, scenario, xy, y)


def run(key: PRNGKey, state: FilterState, scenario: Scenario, xy: ArrayLike, y: ArrayLike, *,
        options: FilterOptions | None = None, **kwargs) -> tuple[FilterState, UpdateInfo]:
    """Assimilate a sequence of measurements ``y[T]`` at ``xy[T, 2]`` in one jitted ``scan``.

    Equivalent to ``T`` calls of :func:`update` with keys ``jax.random.split(key, T)``; like
    :func:`update` it validates eagerly and runs a cached jitted program (per options and
    shapes). ``options``/``**kwargs`` as for :func:`update`.

    Returns:
        ``(final_state, infos)`` where each field of ``infos`` has a leading axis ``T``.
    """
    opts = _as_options(options, **kwargs)
    if is_concrete(xy, y):
        xy, y = scenario.check_inputs(xy, y)
        if jnp.ndim(xy) != 2:
            raise ValueError(f"`xy` must have shape (T, 2), got {jnp.shape(xy)}")
    return _jitted_run(key, state, scenario, xy, y, opts)

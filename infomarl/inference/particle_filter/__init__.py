"""Resample-move particle filter for static source parameters.

Each measurement reweights the particles by its likelihood. When the effective sample size
falls below ``ess_threshold * N`` the particles are resampled and then *moved* by a few MCMC
steps that leave the posterior given the whole measurement log invariant (Gilks & Berzuini
2001), so static parameters do not collapse onto a few values. A very informative
measurement enters in tempering stages, with a resample-move after each. Moves run in an
unconstrained space (logit of the position within the prior box, ``log_rate`` as is) with a
random-walk Metropolis proposal scaled by the particle covariance (default; one batched step
for all particles) or blackjax's HMC.

The structure follows blackjax. One way to build the algorithm, :func:`build_kernel`, takes
one frozen :class:`FilterOptions` and returns the pure ``FilterKernel(init, step, team_step)``
(``step(key, state, scenario, xy, y) -> (state, info)``, and the same for a team of filters);
the conveniences over it are :func:`init`, :func:`bind` (the ``(init, step)`` pair bound to a
scenario, like the fusion schemes of :mod:`~infomarl.inference.decentralized`), and
:func:`update` and :func:`run`, which check their inputs eagerly and run a cached jitted
program.

Example:
    >>> import jax
    >>> from infomarl.plumes.scenarios import default_scenario
    >>> from infomarl.inference import particle_filter as pf
    >>> scenario = default_scenario()
    >>> state = pf.init(jax.random.key(0), scenario, 256, capacity=8)
    >>> state, info = pf.update(jax.random.key(1), state, scenario, [40.0, 50.0], 0.01)
    >>> int(state.log.count)
    1
"""

from __future__ import annotations

import warnings

from infomarl.inference.particle_filter import _moves, _state, _target
from infomarl.inference.particle_filter._api import BoundFilter, bind, run, update
from infomarl.inference.particle_filter._kernel import (
    FilterKernel,
    build_kernel,
    build_team_kernel,  # noqa: F401  (deprecated, kept for one release)
    init,
)
from infomarl.inference.particle_filter._state import (
    GAIN_ESTIMATORS,
    MOVE_METHODS,
    FilterOptions,
    FilterState,
    UpdateInfo,
    from_unconstrained,
    to_unconstrained,
)

__all__ = [
    "FilterState",
    "UpdateInfo",
    "FilterOptions",
    "FilterKernel",
    "BoundFilter",
    "init",
    "build_kernel",
    "bind",
    "update",
    "run",
    "to_unconstrained",
    "from_unconstrained",
    "MOVE_METHODS",
    "GAIN_ESTIMATORS",
]

#: Names this module exported before it became a package, now internal: ``name -> (the
#: internal object's module and name, what to use instead)``. They keep working, with a
#: ``DeprecationWarning``, for one release.
_DEPRECATED = {
    "as_options": (_state, "_as_options",
                   "pass `options=FilterOptions(...)` or build `FilterOptions(**kwargs)`"),
    "prefix_buckets": (_target, "_prefix_buckets", "nothing: it is an internal of the kernel"),
    "FINE_BUCKETS_FROM": (_target, "_FINE_BUCKETS_FROM",
                          "nothing: it is an internal of the kernel"),
    "move_chunk_size": (_moves, "_move_chunk_size", "nothing: it is an internal of the kernel"),
    "MOVE_CHUNK": (_moves, "_MOVE_CHUNK", "nothing: it is an internal of the kernel"),
}


def __getattr__(name: str):
    if name in _DEPRECATED:
        module, private, instead = _DEPRECATED[name]
        warnings.warn(f"`infomarl.inference.particle_filter.{name}` is deprecated and will be "
                      f"removed in the next release; use {instead}", DeprecationWarning,
                      stacklevel=2)
        return getattr(module, private)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

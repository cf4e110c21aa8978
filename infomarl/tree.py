"""Pytree helpers shared across infomarl.

Batched objects in infomarl — a team of filters, a batch of environments, the seeds of a
training run, one agent's slice of :class:`~infomarl.envs.AgentView` — are pytrees whose
every leaf carries the same leading axis. :func:`take` is the one way to select along it.
"""

from typing import Any, TypeVar

import jax

__all__ = ["take"]

T = TypeVar("T")


def take(tree: T, index: Any) -> T:
    """Select ``index`` along the leading axis of every leaf of ``tree``.

    Args:
        tree: a pytree whose array leaves share a leading axis (e.g. stacked
            :class:`~infomarl.inference.FilterState` ``[A, ...]``, a batch of env states, a
            policy stacked over seeds).
        index: anything NumPy indexing accepts on that axis: an ``int`` (drops the axis:
            ``take(team, 0)`` is agent 0's filter), a ``slice`` (``take(team, slice(0, 2))``),
            an integer or boolean index array (``take(belief.particles, idx)`` resamples), or
            ``None`` (adds a leading axis of 1, the inverse of ``take(tree, 0)``).

    Returns:
        A pytree of the same structure, each leaf ``leaf[index]``. Traceable (works under
        ``jit``/``vmap`` with traced integer indices).
    """
    return jax.tree.map(lambda leaf: leaf[index], tree)

"""Communication graphs: who can hear whom, and which links deliver on a given step."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from infomarl._validation import check_positive_int, is_concrete
from infomarl.types import Array, ArrayLike, PRNGKey

__all__ = ["CommGraph", "comm_graph", "complete_graph", "ring_graph", "range_graph",
           "sample_links"]


class CommGraph(NamedTuple):
    """Who can hear whom this step (a pytree; build it with :func:`comm_graph`).

    Attributes:
        adjacency: ``[A, A]`` bool, ``adjacency[i, j]``: agent ``i`` can receive from ``j``
            (the diagonal is always ``True``: an agent has its own data).
        message_loss: scalar probability that any one message is lost.
        alive: ``[A]`` bool; a failed agent neither senses, sends, receives nor updates.
    """

    adjacency: Array
    message_loss: Array
    alive: Array

    @property
    def num_agents(self) -> int:
        return self.adjacency.shape[-1]


def comm_graph(adjacency: ArrayLike, message_loss: ArrayLike = 0.0,
               alive: ArrayLike | None = None) -> CommGraph:
    """A validated :class:`CommGraph`.

    Args:
        adjacency: square boolean ``[A, A]``; ``adjacency[i, j]`` means ``i`` hears ``j``.
        message_loss: probability in ``[0, 1]`` that a message is dropped.
        alive: optional boolean ``[A]`` (default all ``True``).

    Raises:
        TypeError: ``adjacency`` or ``alive`` is not boolean.
        ValueError: ``adjacency`` is not square, ``alive`` has the wrong size, or
            ``message_loss`` is outside ``[0, 1]``.
    """
    if is_concrete(adjacency):
        adj = np.asarray(adjacency)
        if adj.dtype != np.bool_:
            raise TypeError(f"`adjacency` must be boolean, got dtype {adj.dtype}")
        if adj.ndim != 2 or adj.shape[0] != adj.shape[1] or adj.shape[0] == 0:
            raise ValueError(f"`adjacency` must be a square [A, A] matrix, got shape {adj.shape}")
    adjacency = jnp.asarray(adjacency, bool)
    a = adjacency.shape[-1]
    adjacency = adjacency | jnp.eye(a, dtype=bool)
    if is_concrete(message_loss):
        loss = np.asarray(message_loss, dtype=float)
        if loss.shape != () or not (0.0 <= float(loss) <= 1.0):
            raise ValueError(f"`message_loss` must be a probability in [0, 1], got "
                             f"{message_loss!r}")
    message_loss = jnp.asarray(message_loss, jnp.result_type(float))
    if alive is None:
        alive = jnp.ones((a,), bool)
    else:
        if is_concrete(alive):
            arr = np.asarray(alive)
            if arr.dtype != np.bool_:
                raise TypeError(f"`alive` must be boolean, got dtype {arr.dtype}")
            if arr.shape != (a,):
                raise ValueError(f"`alive` must have shape ({a},) to match `adjacency`, got "
                                 f"{arr.shape}")
        alive = jnp.asarray(alive, bool)
    return CommGraph(adjacency, message_loss, alive)


def complete_graph(num_agents: int, message_loss: ArrayLike = 0.0,
                   alive: ArrayLike | None = None) -> CommGraph:
    """Everyone hears everyone (subject to ``message_loss``)."""
    a = check_positive_int("num_agents", num_agents)
    return comm_graph(np.ones((a, a), bool), message_loss, alive)


def ring_graph(num_agents: int, message_loss: ArrayLike = 0.0, alive: ArrayLike | None = None,
               *, neighbours: int = 1) -> CommGraph:
    """A ring: agent ``i`` hears ``i +- 1, ..., i +- neighbours`` (mod ``A``)."""
    a = check_positive_int("num_agents", num_agents)
    k = check_positive_int("neighbours", neighbours)
    idx = np.arange(a)
    gap = np.abs(idx[:, None] - idx[None])
    gap = np.minimum(gap, a - gap)
    return comm_graph(gap <= k, message_loss, alive)


def range_graph(positions: ArrayLike, comm_range: ArrayLike, message_loss: ArrayLike = 0.0,
                alive: ArrayLike | None = None) -> CommGraph:
    """Links between agents within ``comm_range`` (m) of each other; ``positions[A, 2]`` (m)."""
    if is_concrete(positions, comm_range):
        pos = np.asarray(positions, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != 2 or not np.all(np.isfinite(pos)):
            raise ValueError(f"`positions` must be finite [A, 2], got shape {pos.shape}")
        if not (np.isfinite(comm_range) and float(comm_range) >= 0):
            raise ValueError(f"`comm_range` must be finite and >= 0, got {comm_range!r}")
    positions = jnp.asarray(positions)
    d = jnp.linalg.norm(positions[:, None] - positions[None], axis=-1)
    return comm_graph(d <= comm_range, message_loss, alive)


def sample_links(key: PRNGKey, graph: CommGraph, *, symmetric: bool = False) -> Array:
    """One realisation ``[A, A]`` bool of the links that deliver this time.

    ``links[i, j]``: a message from ``j`` reaches ``i`` (link present, not lost, both alive).
    The diagonal is ``alive``. ``symmetric=True`` loses both directions of an edge together
    (an exchange either completes or not, as gossip averaging needs to preserve the mean).
    """
    a = graph.num_agents
    u = jax.random.uniform(key, (a, a))
    if symmetric:
        u = jnp.triu(u, 1) + jnp.triu(u, 1).T
    kept = u >= graph.message_loss
    both = graph.alive[:, None] & graph.alive[None, :]
    eye = jnp.eye(a, dtype=bool)
    return (eye & both) | (graph.adjacency & kept & both & ~eye)


def _out_degree(graph: CommGraph) -> Array:
    """``[A]`` links each alive agent transmits on (to alive neighbours; lost or not)."""
    a = graph.num_agents
    links = graph.adjacency & ~jnp.eye(a, dtype=bool) & graph.alive[:, None]
    return jnp.sum(links, axis=0).astype(jnp.int32) * graph.alive


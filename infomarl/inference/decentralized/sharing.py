"""Measurement sharing: agents forward raw measurements, relayed and de-duplicated.

Agents forward ``(position, value)`` pairs to their neighbours, optionally relayed over
several hops; a measurement is identified by ``(origin, time)`` and assimilated once per agent
however many paths bring it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from infomarl._validation import check_positive_int
from infomarl.inference import particle_filter
from infomarl.inference.decentralized.graphs import _out_degree, sample_links
from infomarl.inference.decentralized.team import (
    FusionScheme,
    Team,
    TeamInfo,
    _check_step_inputs,
    _freeze_failed,
    _team_keys,
    init_team,
)
from infomarl.plumes.source import Scenario
from infomarl.types import Array

__all__ = ["SharingState", "measurement_sharing", "FLOATS_PER_MEASUREMENT"]

FLOATS_PER_MEASUREMENT = 3
"""Payload floats of one forwarded measurement: x, y (m) and the value. Its id (origin, time)
rides in the message header and is not counted (``TeamInfo.floats``)."""


class SharingState(NamedTuple):
    """Relay and de-duplication bookkeeping of :func:`measurement_sharing` (static shapes).

    A measurement is identified by its origin agent and the step it was taken; the last ``W``
    steps' measurements are kept in a ring of slots.

    Attributes:
        xy: ``[W, A, 2]`` positions of the measurements in each slot (m).
        y: ``[W, A]`` their values.
        time: ``[W]`` step at which each slot was written (-1: empty).
        known: ``[A, W, A]`` agent ``i`` holds measurement ``(slot, origin)``.
        fresh: ``[A, W, A]`` agent ``i`` learned it in the last hop (it forwards it next).
        done: ``[A, W, A]`` agent ``i`` has assimilated it (so a second copy is ignored).
    """

    xy: Array
    y: Array
    time: Array
    known: Array
    fresh: Array
    done: Array


def _init_sharing(num_agents: int, window: int, dtype) -> SharingState:
    a, w = num_agents, window
    flags = jnp.zeros((a, w, a), bool)
    return SharingState(jnp.zeros((w, a, 2), dtype), jnp.zeros((w, a), dtype),
                        jnp.full((w,), -1, jnp.int32), flags, flags, flags)


def measurement_sharing(scenario: Scenario, *, max_hops: int = 1, window: int | None = None,
                        max_batch: int | None = None,
                        options: particle_filter.FilterOptions | None = None,
                        **filter_options) -> FusionScheme:
    """Fusion by forwarding raw measurements, with multi-hop relay and de-duplication.

    Each step every alive agent takes one measurement and transmits it, together with what it
    learned in the previous step's hop, to each neighbour in the graph; each transmission is
    lost with ``graph.message_loss``. A measurement travels at most ``max_hops`` hops (one per
    step, forwarded once by each agent that learns it: flooding with a time-to-live), so it
    can reach agents several links away a few steps later. Each agent assimilates the
    measurements it newly holds — each ``(origin, time)`` once, however many paths delivered
    it — jointly, with one batched call of the team kernel.

    With a complete graph, no loss and ``max_hops=1`` every agent assimilates every
    measurement of the step in origin order: exactly the centralized filter.

    Args:
        scenario: the ``Scenario``.
        max_hops: hops a measurement may travel (1: neighbours only, no relay).
        window: steps a measurement is remembered for de-duplication and queued for
            assimilation (default ``max_hops``, the most a relayed copy can lag).
        max_batch: measurements an agent assimilates per step (default ``A * window``: all
            it holds; lower it to bound the cost — the rest wait, oldest first, until they
            leave the window, counted as ``TeamInfo.dropped``).
        options: the agents' :class:`~infomarl.inference.particle_filter.FilterOptions`.
        **filter_options: the same as keywords (the fields of ``FilterOptions``), instead of
            ``options``.

    Returns:
        ``FusionScheme(init, step)`` with ``init(key, num_agents, num_particles, capacity,
        shared_seed=False) -> Team`` and ``step(key, team, graph, xy[A, 2], y[A]) -> (Team,
        TeamInfo)``. ``step`` is pure and jittable; it validates concrete inputs eagerly.
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    max_hops = check_positive_int("max_hops", max_hops)
    window = max_hops if window is None else check_positive_int("window", window)
    if window < max_hops:
        raise ValueError(f"`window` ({window}) must be >= `max_hops` ({max_hops}): a relayed "
                         "copy can arrive max_hops - 1 steps late")
    if max_batch is not None:
        max_batch = check_positive_int("max_batch", max_batch)
    team_kernel = particle_filter.build_kernel(options, **filter_options).team_step

    def init(key, num_agents, num_particles, capacity, *, shared_seed=False) -> Team:
        filters = init_team(key, scenario, num_agents, num_particles, capacity,
                            shared_seed=shared_seed)
        dtype = filters.belief.log_weights.dtype
        return Team(filters, _init_sharing(num_agents, window, dtype), jnp.zeros((), jnp.int32))

    def step(key, team, graph, xy, y):
        _check_step_inputs(team, graph, scenario, xy, y)
        return _step(key, team, graph, jnp.asarray(xy), jnp.asarray(y))

    def _step(key, team, graph, xy, y):
        a, w = team.num_agents, window
        batch = a * w if max_batch is None else min(max_batch, a * w)
        sh, t = team.shared, team.step
        dtype = sh.y.dtype
        key_comm, keys = _team_keys(key, a)
        alive = graph.alive
        slot = t % w
        # Recycle the oldest slot: what an agent held there but never assimilated is dropped.
        dropped = jnp.sum(sh.known[:, slot] & ~sh.done[:, slot], -1).astype(jnp.int32)
        own = jnp.eye(a, dtype=bool) & alive[:, None]
        known = sh.known.at[:, slot].set(own)
        fresh = sh.fresh.at[:, slot].set(own)
        done = sh.done.at[:, slot].set(False)
        buf_xy = sh.xy.at[slot].set(xy.astype(dtype))
        buf_y = sh.y.at[slot].set(y.astype(dtype))
        time = sh.time.at[slot].set(t)
        age = t - time  # [W]; an empty slot has age > t >= 0 and holds nothing
        # One hop: each agent transmits what is fresh and young enough to each neighbour.
        sendable = fresh & (age < max_hops)[None, :, None] & alive[:, None, None]
        links = sample_links(key_comm, graph) & ~jnp.eye(a, dtype=bool)
        flat = sendable.reshape(a, w * a)
        received = (links.astype(jnp.float32) @ flat.astype(jnp.float32)) > 0
        received = received.reshape(a, w, a) & alive[:, None, None]
        newly = received & ~known
        known = known | newly
        num_send = jnp.sum(flat, -1).astype(jnp.int32)
        messages = num_send * _out_degree(graph)
        # Assimilate: pending = held and not yet assimilated, oldest first, origin order.
        pending = (known & ~done).reshape(a, w * a)
        slot_age = jnp.repeat(age, a)  # [W * A]
        origin = jnp.tile(jnp.arange(a), w)
        rank = (w - 1 - jnp.clip(slot_age, 0, w - 1)) * a + origin
        order = jnp.argsort(jnp.where(pending, rank, w * a + rank), axis=-1)[:, :batch]
        valid = jnp.take_along_axis(pending, order, -1)
        sel_xy = buf_xy.reshape(w * a, 2)[order]
        sel_y = buf_y.reshape(w * a)[order]
        done_flat = done.reshape(a, w * a)
        rows = jnp.arange(a)[:, None]
        done_flat = done_flat.at[rows, order].set(done_flat[rows, order] | valid)
        filters, infos = team_kernel(keys, team.filters, scenario, sel_xy, sel_y, valid)
        filters = _freeze_failed(alive, filters, team.filters)
        shared = SharingState(buf_xy, buf_y, time, known, newly, done_flat.reshape(a, w, a))
        info = TeamInfo(infos, messages, messages * FLOATS_PER_MEASUREMENT,
                        jnp.sum(newly, (1, 2)).astype(jnp.int32),
                        jnp.sum(valid, -1).astype(jnp.int32), dropped, jnp.zeros((a,), dtype))
        return Team(filters, shared, t + 1), info

    return FusionScheme(init, step)

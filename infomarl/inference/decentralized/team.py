"""The team: stacked per-agent filters, what one team step reports, and the scheme shape.

A *team belief* is a stacked :class:`~infomarl.inference.particle_filter.FilterState`
(leading axis = agent) carried in a :class:`Team` together with the fusion scheme's
bookkeeping. A fusion scheme is a :class:`FusionScheme` ``(init, step)`` of two pure functions;
:func:`init_team` builds the stacked filters a scheme's ``init`` starts from (also for a
user's own scheme).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from infomarl._validation import check_positive_int, is_concrete
from infomarl.inference import particle_filter
from infomarl.inference.decentralized.graphs import CommGraph
from infomarl.inference.particle_filter import FilterState, UpdateInfo
from infomarl.plumes.source import Scenario
from infomarl.types import Array, PRNGKey

__all__ = ["Team", "TeamInfo", "FusionScheme", "init_team"]


class Team(NamedTuple):
    """A team belief.

    Attributes:
        filters: ``FilterState`` stacked on a leading agent axis ``A``.
        shared: the fusion scheme's bookkeeping (:class:`SharingState`,
            :class:`ConsensusState`).
        step: team steps taken (int32).
    """

    filters: FilterState
    shared: Any
    step: Array

    @property
    def num_agents(self) -> int:
        return self.filters.belief.log_weights.shape[0]


class TeamInfo(NamedTuple):
    """What one team step did (every field ``[A]``).

    Attributes:
        filters: the agents' ``UpdateInfo``.
        messages: messages each agent transmitted (one per link per payload, lost or not).
        floats: payload floats each agent transmitted.
        received: new items each agent received (measurements, or consensus exchanges).
        assimilated: measurements each agent assimilated this step.
        dropped: measurements that left an agent's relay window before it assimilated them
            (sharing), 0 otherwise.
        consensus_error: relative error of each agent's consensus estimate of the team's
            summed coefficients (likelihood consensus), 0 for sharing.
    """

    filters: UpdateInfo
    messages: Array
    floats: Array
    received: Array
    assimilated: Array
    dropped: Array
    consensus_error: Array


class FusionScheme(NamedTuple):
    """``init(key, num_agents, num_particles, capacity) -> Team`` and
    ``step(key, team, graph, xy[A, 2], y[A]) -> (Team, TeamInfo)``, both pure."""

    init: Callable
    step: Callable


def init_team(key: PRNGKey, scenario: Scenario, num_agents: int, num_particles: int,
              capacity: int, *, shared_seed: bool = False) -> FilterState:
    """``A`` fresh filters stacked on a leading axis.

    Args:
        key: PRNG key.
        scenario: the ``Scenario``.
        num_agents: ``A``.
        num_particles: ``N`` per agent.
        capacity: measurement-log capacity per agent.
        shared_seed: every agent draws the *same* prior particles (a seed agreed beforehand);
            otherwise each agent its own.
    """
    a = check_positive_int("num_agents", num_agents)
    particle_filter.init(key, scenario, num_particles, capacity)  # validates eagerly
    keys = (jnp.broadcast_to(key, (a,) + jnp.shape(key)) if shared_seed
            else jax.random.split(key, a))
    return jax.vmap(lambda k: particle_filter.init(k, scenario, num_particles, capacity))(keys)


def _check_step_inputs(team: Team, graph: CommGraph, scenario: Scenario, xy, y):
    if not isinstance(team, Team):
        raise TypeError(f"`team` must be a Team, got {type(team).__name__}")
    if not isinstance(graph, CommGraph):
        raise TypeError(f"`graph` must be a CommGraph (see comm_graph), got "
                        f"{type(graph).__name__}")
    a = team.num_agents
    if graph.num_agents != a:
        raise ValueError(f"`graph` has {graph.num_agents} agents but the team has {a}")
    if jnp.shape(xy) != (a, 2) or jnp.shape(y) != (a,):
        raise ValueError(f"`xy` must be [{a}, 2] and `y` [{a}] (one measurement per agent), "
                         f"got {jnp.shape(xy)} and {jnp.shape(y)}")
    if is_concrete(xy, y):
        scenario.check_inputs(xy, y)
    if is_concrete(team.filters.belief.particles):
        lp = scenario.prior.log_prob(team.filters.belief.particles)
        held = np.asarray(team.filters.belief.log_weights) > -np.inf
        if not np.all(np.isfinite(np.asarray(lp))[held]):
            raise ValueError("the team's particles lie outside `scenario`'s prior support: "
                             "was the team built for another scenario?")


def _freeze_failed(alive: Array, new: FilterState, old: FilterState) -> FilterState:
    """Keep the old filter of every failed agent (``alive[A]`` False)."""
    return jax.tree.map(lambda n_, o: jnp.where(alive.reshape((-1,) + (1,) * (n_.ndim - 1)),
                                                n_, o), new, old)


def _team_keys(key: PRNGKey, num_agents: int):
    """``(key_comm, keys[A])``: communication randomness and one filter key per agent."""
    key_comm, key_filters = jax.random.split(key)
    return key_comm, jax.random.split(key_filters, num_agents)


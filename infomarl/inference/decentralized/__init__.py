"""Decentralized inference: every agent holds its own posterior and fuses what it hears.

A *team belief* is a stacked :class:`~infomarl.inference.particle_filter.FilterState` (leading
axis = agent), carried in a :class:`Team` together with the fusion scheme's bookkeeping. Each
step, agents sense, talk over a lossy :class:`CommGraph`, and update their own filters with
one batched call of the team kernel. Fusion schemes follow the blackjax/optax shape: a
factory binds the options and returns ``FusionScheme(init, step)`` of two pure functions.
One module each:

* :mod:`~infomarl.inference.decentralized.graphs`: communication graphs
  (:func:`comm_graph`, :func:`complete_graph`, :func:`ring_graph`, :func:`range_graph`) and
  the links that deliver on one step (:func:`sample_links`);
* :mod:`~infomarl.inference.decentralized.team`: :class:`Team`, :class:`TeamInfo`,
  :class:`FusionScheme` and :func:`init_team` (the stacked filters a scheme starts from);
* :mod:`~infomarl.inference.decentralized.sharing`: :func:`measurement_sharing` — agents
  forward ``(position, value)`` pairs to neighbours, optionally relayed over several hops; a
  measurement is identified by ``(origin, time)`` and assimilated once per agent however many
  paths bring it (de-duplication);
* :mod:`~infomarl.inference.decentralized.consensus`: :func:`likelihood_consensus` — Hlinka
  et al. (2012): each agent fits a quadratic approximation of its own measurement's
  log-likelihood over its particles; a few rounds of average-consensus gossip on the
  coefficients give every agent the team's joint log-likelihood as a function, which enters
  its reweighting *and* its MCMC moves. No raw data travels; messages are 10 floats. And
  :func:`agreement`, how far each agent's belief is from a reference (the centralized
  posterior) and from its teammates;
* :mod:`~infomarl.inference.decentralized.consensus_mc`: :func:`consensus_monte_carlo`
  (Scott et al. 2016, through numpyro) for the batch case;
* :mod:`~infomarl.inference.decentralized.sharding`: :func:`agent_mesh` / :func:`shard_team`
  place the agent axis (and the particle axis) on devices; the same jitted step then runs
  sharded, on one host or several (``jax.distributed``).

Every public name is importable from this package.
"""

from __future__ import annotations

import importlib
import warnings

from infomarl.inference.decentralized import (
    consensus,
    consensus_mc,
    graphs,
    sharding,
    sharing,
    team,
)
from infomarl.inference.decentralized.consensus import (
    Agreement,
    ConsensusState,
    agreement,
    likelihood_consensus,
)
from infomarl.inference.decentralized.consensus_mc import (
    ConsensusResult,
    combine_subposteriors,
    consensus_monte_carlo,
    subposterior_model,
)
from infomarl.inference.decentralized.graphs import (
    CommGraph,
    comm_graph,
    complete_graph,
    range_graph,
    ring_graph,
    sample_links,
)
from infomarl.inference.decentralized.sharding import agent_mesh, shard_team
from infomarl.inference.decentralized.sharing import (
    FLOATS_PER_MEASUREMENT,
    SharingState,
    measurement_sharing,
)
from infomarl.inference.decentralized.team import FusionScheme, Team, TeamInfo, init_team

__all__ = [
    "CommGraph",
    "comm_graph",
    "complete_graph",
    "ring_graph",
    "range_graph",
    "sample_links",
    "Team",
    "TeamInfo",
    "FusionScheme",
    "init_team",
    "SharingState",
    "measurement_sharing",
    "FLOATS_PER_MEASUREMENT",
    "ConsensusState",
    "likelihood_consensus",
    "Agreement",
    "agreement",
    "ConsensusResult",
    "consensus_monte_carlo",
    "combine_subposteriors",
    "subposterior_model",
    "agent_mesh",
    "shard_team",
    "graphs",
    "team",
    "sharing",
    "consensus",
    "consensus_mc",
    "sharding",
]

# Stages of likelihood consensus that were public before the split into modules: still
# importable from here for one release, with a DeprecationWarning naming where they went.
_DEPRECATED = {
    "gossip": ("infomarl.inference.decentralized.consensus", "_gossip"),
    "metropolis_weights": ("infomarl.inference.decentralized.consensus", "_metropolis_weights"),
    "quadratic_features": ("infomarl.inference.decentralized.consensus", "_quadratic_features"),
    "fit_log_likelihood": ("infomarl.inference.decentralized.consensus", "_fit_log_likelihood"),
    "NUM_COEFFS": ("infomarl.inference.decentralized.consensus", "_NUM_COEFFS"),
}


def __getattr__(name: str):
    if name in _DEPRECATED:
        module, private = _DEPRECATED[name]
        warnings.warn(
            f"`infomarl.inference.decentralized.{name}` is an internal stage of "
            f"likelihood_consensus and will be removed from the public API in the next "
            f"release; it now lives at `{module}.{private}` (private).",
            DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(module), private)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

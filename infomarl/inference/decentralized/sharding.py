"""Scale-out: a device mesh over agents and particles, and a team placed on it.

:func:`agent_mesh` builds a mesh with axes ``("agents", "particles")``; :func:`shard_team`
places a team's arrays on it. The same jitted fusion step then runs on the shards, with
likelihood consensus's gossip rounds under ``jax.shard_map`` when the scheme is given the mesh.

Multi-host runs: start one process per host with the same script and call
``jax.distributed.initialize(coordinator_address="host0:1234", num_processes=P,
process_id=p)`` before anything else touches JAX (on managed clusters — SLURM, TPU pods,
Kubernetes with the right environment — ``jax.distributed.initialize()`` without arguments
reads them). ``jax.devices()`` then lists every host's devices; build the mesh with
:func:`agent_mesh` over all of them, create the team with the *same* key in every process
(the values are identical, so :func:`shard_team`'s ``device_put`` is consistent) and call the
jitted step: XLA runs each host's shard of agents and the collectives cross hosts. Only
replicated or addressable results can be read on a host (``jax.experimental.multihost_utils.
process_allgather`` collects sharded ones).
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from infomarl._validation import check_positive_int
from infomarl.inference.decentralized.sharing import SharingState
from infomarl.inference.decentralized.team import Team

__all__ = ["agent_mesh", "shard_team"]


def agent_mesh(devices=None, *, particle_devices: int = 1) -> Mesh:
    """A device mesh with axes ``("agents", "particles")``.

    Args:
        devices: devices to use (default ``jax.devices()``: all local devices, or after
            ``jax.distributed.initialize`` every host's).
        particle_devices: how many devices split each agent's particle axis (the rest split
            the agents); must divide the device count.
    """
    devices = list(jax.devices() if devices is None else devices)
    particle_devices = check_positive_int("particle_devices", particle_devices)
    if len(devices) % particle_devices:
        raise ValueError(f"`particle_devices` ({particle_devices}) must divide the number of "
                         f"devices ({len(devices)})")
    grid = np.asarray(devices, dtype=object).reshape(-1, particle_devices)
    return Mesh(grid, ("agents", "particles"))


def shard_team(team: Team, mesh: Mesh) -> Team:
    """Place a team on ``mesh``: the agent axis over ``"agents"``, particles over ``"particles"``.

    Per-agent arrays (leading axis ``A``) are split over the ``"agents"`` axis, particle arrays
    ``[A, N]`` also over ``"particles"``; everything else is replicated. ``A`` must be
    divisible by the ``"agents"`` size (and ``N`` by the ``"particles"`` size). Jitted steps
    then run on the shards and keep the layout.
    """
    if not isinstance(team, Team):
        raise TypeError(f"`team` must be a Team, got {type(team).__name__}")
    a = team.num_agents
    n = team.filters.belief.log_weights.shape[-1]
    na, npart = mesh.shape["agents"], mesh.shape["particles"]
    if a % na:
        raise ValueError(f"the team's {a} agents do not split over {na} devices")
    if n % npart:
        raise ValueError(f"{n} particles per agent do not split over {npart} devices")
    agents = NamedSharding(mesh, P("agents"))
    parts = NamedSharding(mesh, P("agents", "particles"))
    replicated = NamedSharding(mesh, P())

    def place(x, sharding):
        return jax.device_put(x, sharding)

    belief = team.filters.belief
    belief = type(belief)(jax.tree.map(lambda v: place(v, parts), belief.particles),
                          place(belief.log_weights, parts))
    rest = team.filters._replace(belief=belief)
    if rest.log_target is not None:  # per particle, like the weights
        rest = rest._replace(log_target=place(rest.log_target, parts))
    rest = rest._replace(**{f: jax.tree.map(lambda v: place(v, agents), getattr(rest, f))
                            for f in ("log", "log_evidence", "log_step_scale", "num_updates")})
    if isinstance(team.shared, SharingState):
        sh = team.shared
        shared = SharingState(place(sh.xy, replicated), place(sh.y, replicated),
                              place(sh.time, replicated), place(sh.known, agents),
                              place(sh.fresh, agents), place(sh.done, agents))
    else:  # ConsensusState and user schemes: per-agent leading axis
        shared = jax.tree.map(lambda v: place(v, agents), team.shared)
    return Team(rest, shared, place(team.step, replicated))


"""Decentralized inference: every agent holds its own posterior and fuses what it hears.

A *team belief* is a stacked :class:`~infomarl.inference.particle_filter.FilterState` (leading
axis = agent), carried in a :class:`Team` together with the fusion scheme's bookkeeping. Each
step, agents sense, talk over a lossy :class:`CommGraph`, and update their own filters with
one batched call of the team kernel. Fusion schemes follow the blackjax/optax shape: a
factory binds the options and returns ``FusionScheme(init, step)`` of two pure functions,

* :func:`measurement_sharing` — agents forward ``(position, value)`` pairs to neighbours,
  optionally relayed over several hops; a measurement is identified by ``(origin, time)`` and
  assimilated once per agent however many paths bring it (de-duplication).
* :func:`likelihood_consensus` — Hlinka et al. (2012): each agent fits a quadratic
  approximation of its own measurement's log-likelihood over its particles; a few rounds of
  average-consensus gossip on the coefficients give every agent the team's joint
  log-likelihood as a function, which enters its reweighting *and* its MCMC moves. No raw
  data travels; messages are ``R = 10`` floats.

and :func:`consensus_monte_carlo` (Scott et al. 2016, through numpyro) for the batch case.
:func:`agreement` measures how far each agent's belief is from a reference (the centralized
posterior) and from its teammates. :func:`agent_mesh` / :func:`shard_team` place the agent
axis (and the particle axis) on devices; the same jitted step then runs sharded, with the
consensus rounds in :func:`gossip` under ``jax.shard_map``.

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

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from infomarl._validation import check_positive_int, is_concrete
from infomarl.inference import particle_filter
from infomarl.inference._consensus_mc import (
    ConsensusResult,
    combine_subposteriors,
    consensus_monte_carlo,
    subposterior_model,
)
from infomarl.inference.belief import ParticleBelief
from infomarl.inference.information import kl_divergence
from infomarl.inference.particle_filter import FilterState, UpdateInfo
from infomarl.plumes.source import Scenario, SourceParams, SourcePrior
from infomarl.tree import take
from infomarl.types import Array, ArrayLike, PRNGKey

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
    "SharingState",
    "ConsensusState",
    "init_team",
    "measurement_sharing",
    "likelihood_consensus",
    "gossip",
    "metropolis_weights",
    "quadratic_features",
    "fit_log_likelihood",
    "NUM_COEFFS",
    "consensus_monte_carlo",
    "combine_subposteriors",
    "subposterior_model",
    "ConsensusResult",
    "Agreement",
    "agreement",
    "agent_mesh",
    "shard_team",
    "FLOATS_PER_MEASUREMENT",
]

#: A forwarded measurement carries x, y (m) and the value; its id (origin, time) rides in the
#: message header and is not counted as payload.
FLOATS_PER_MEASUREMENT = 3
#: Coefficients of the quadratic log-likelihood basis in 3 parameters: 1 + 3 + 6.
NUM_COEFFS = 10


# -- communication graphs ---------------------------------------------------------------------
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


# -- the team ---------------------------------------------------------------------------------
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


# -- measurement sharing ----------------------------------------------------------------------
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


# -- likelihood consensus ---------------------------------------------------------------------
class ConsensusState(NamedTuple):
    """Bookkeeping of :func:`likelihood_consensus`.

    Attributes:
        coeffs: ``[A, R]`` accumulated quadratic coefficients of the *teammates'*
            log-likelihood each agent has fused so far (its own data is in its filter's log).
    """

    coeffs: Array


def _standardize(params: SourceParams, prior: SourcePrior) -> Array:
    centre = jnp.concatenate([(prior.lo + prior.hi) / 2, jnp.atleast_1d(prior.log_rate_mean)])
    scale = jnp.concatenate([(prior.hi - prior.lo) / 2, jnp.atleast_1d(prior.log_rate_std)])
    theta = jnp.stack([jnp.asarray(params.x), jnp.asarray(params.y),
                       jnp.asarray(params.log_rate)], -1)
    return (theta - centre.astype(theta.dtype)) / scale.astype(theta.dtype)


_IU = np.triu_indices(3)


def quadratic_features(params: SourceParams, prior: SourcePrior) -> Array:
    """The basis ``phi(theta)`` ``[..., 10]`` of likelihood consensus.

    ``1, u_k, u_k u_l (k <= l)`` of the standardized parameters ``u = (theta - c) / s``
    (``c, s``: the prior box's centre and half-width; the log-rate prior's mean and sd).
    A Gaussian-linear measurement's log-likelihood is exactly quadratic in ``theta``.
    """
    u = _standardize(params, prior)
    quad = u[..., _IU[0]] * u[..., _IU[1]]
    return jnp.concatenate([jnp.ones(u.shape[:-1] + (1,), u.dtype), u, quad], -1)


def _project_concave(coeffs: Array) -> Array:
    """Clamp the quadratic part's Hessian to negative semidefinite (a proper fused factor)."""
    q = coeffs[4:]
    h = jnp.zeros((3, 3), coeffs.dtype).at[_IU].set(q)
    h = h + h.T  # diagonal doubled: d^2/du_k^2 of c u_k^2 is 2c; off-diagonal c u_k u_l -> c
    vals, vecs = jnp.linalg.eigh(h)
    h = (vecs * jnp.minimum(vals, 0.0)) @ vecs.T
    q = jnp.where(_IU[0] == _IU[1], 0.5 * h[_IU], h[_IU])
    return jnp.concatenate([coeffs[:4], q])


def fit_log_likelihood(params: SourceParams, log_weights: Array, ll: Array,
                       prior: SourcePrior, *, clip: float = 200.0,
                       ridge: float = 1e-6) -> Array:
    """Weighted least-squares fit ``ll ~ phi(theta) . alpha`` over one agent's particles.

    Args:
        params: particles (fields ``[N]``).
        log_weights: ``[N]`` the particles' (normalized) log-weights; the fit weights each
            particle by ``(w_n + 1/N) / 2`` so it is accurate where the belief is and still
            sees the rest of the cloud.
        ll: ``[N]`` the log-likelihood of the measurement at each particle (nats).
        prior: sets the standardization of :func:`quadratic_features`.
        clip: values more than ``clip`` nats below the maximum are raised to it (a
            likelihood of zero, or a cliff, would otherwise dominate the squares).
        ridge: relative Tikhonov term on the normal equations.

    Returns:
        ``alpha[10]`` with the quadratic part projected to a concave function (so the fused
        factor ``exp(phi . sum alpha)`` is integrable under the prior).
    """
    phi = quadratic_features(params, prior)
    finite = jnp.isfinite(ll)
    top = jnp.max(jnp.where(finite, ll, -jnp.inf))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    target = jnp.maximum(jnp.where(finite, ll, top - clip), top - clip) - top
    n = ll.shape[0]
    omega = 0.5 * (jnp.exp(log_weights - jax.scipy.special.logsumexp(log_weights)) + 1.0 / n)
    gram = (phi * omega[:, None]).T @ phi
    gram = gram + ridge * jnp.trace(gram) / NUM_COEFFS * jnp.eye(NUM_COEFFS, dtype=gram.dtype)
    rhs = (phi * omega[:, None]).T @ target
    alpha = jnp.linalg.solve(gram, rhs)
    alpha = alpha.at[0].add(top)
    return _project_concave(alpha)


def metropolis_weights(links: Array) -> Array:
    """Metropolis-Hastings consensus weights ``[A, A]`` of a symmetric link pattern.

    ``W_ij = 1 / (1 + max(d_i, d_j))`` on links, ``W_ii = 1 - sum_j W_ij``: doubly
    stochastic, so repeated averaging preserves the mean and converges to it on a connected
    graph (Xiao & Boyd 2004). An isolated agent keeps its value.
    """
    a = links.shape[-1]
    off = links & ~jnp.eye(a, dtype=bool)
    deg = jnp.sum(off, -1)
    w = jnp.where(off, 1.0 / (1.0 + jnp.maximum(deg[:, None], deg[None, :])), 0.0)
    return w + jnp.diag(1.0 - jnp.sum(w, -1))


def gossip(values: ArrayLike, weights: ArrayLike, *, mesh: Mesh | None = None,
           axis: str = "agents") -> Array:
    """Rounds of average consensus ``x <- W_r x`` for ``r = 1..K``.

    Args:
        values: ``[A, R]`` each agent's vector.
        weights: ``[K, A, A]`` one (row-stochastic) mixing matrix per round.
        mesh: optional mesh with an ``axis`` dimension: the agent axis is split over devices
            with ``jax.shard_map``; every round each device gathers its neighbours' vectors
            (``all_gather``) and mixes its own rows. Same result as without a mesh.
        axis: the mesh axis that holds agents.

    Returns:
        ``[A, R]`` after ``K`` rounds.
    """
    values = jnp.asarray(values)
    weights = jnp.asarray(weights, values.dtype)

    def rounds(x, w_rows):
        def body(x, w_r):
            full = x if mesh is None else jax.lax.all_gather(x, axis, tiled=True)
            return w_r @ full, None

        return jax.lax.scan(body, x, w_rows)[0]

    if mesh is None:
        return rounds(values, weights)
    return jax.shard_map(rounds, mesh=mesh, in_specs=(P(axis), P(None, axis)),
                         out_specs=P(axis))(values, weights)


def likelihood_consensus(scenario: Scenario, *, num_rounds: int = 10, clip: float = 200.0,
                         mesh: Mesh | None = None,
                         options: particle_filter.FilterOptions | None = None,
                         **filter_options) -> FusionScheme:
    """Likelihood consensus (Hlinka, Hlawatsch & Djuric 2012) over a lossy graph.

    Each step every alive agent ``j`` takes one measurement ``y_j`` and fits
    ``log p(y_j | theta) ~ phi(theta) . alpha_j`` over its own particles
    (:func:`fit_log_likelihood`, a concave quadratic in the standardized parameters). Then
    ``num_rounds`` rounds of gossip on ``alpha`` (:func:`gossip` with Metropolis weights on
    each round's realized links; a lost exchange is skipped in both directions) give each
    agent ``i`` an estimate ``A_alive * mean_j alpha_j`` of the team's summed coefficients.
    Agent ``i`` reweights with its own measurement exactly plus the teammates' part
    ``phi . (sum - alpha_i)``, and its MCMC moves target the prior, its own log and the
    accumulated teammates' factor. As rounds grow the consensus error vanishes and the
    agents' posteriors approach the centralized one up to the fit error of the quadratic
    (zero for Gaussian-linear models; a local approximation for plumes, whose likelihood is
    far from quadratic where the prior is wide). The number of alive agents is assumed known
    (a roster kept by heartbeats); agents of a disconnected component over-count their
    component's data.

    Args:
        scenario: the ``Scenario``.
        num_rounds: gossip rounds per step (>= 1).
        clip: see :func:`fit_log_likelihood`.
        mesh: optional device mesh (axis ``"agents"``) for the gossip under ``shard_map``.
        options: the agents' :class:`~infomarl.inference.particle_filter.FilterOptions`.
        **filter_options: the same as keywords, instead of ``options``.

    Returns:
        ``FusionScheme(init, step)`` as for :func:`measurement_sharing`; ``Team.shared`` is a
        :class:`ConsensusState`.
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
    num_rounds = check_positive_int("num_rounds", num_rounds)
    prior = scenario.prior

    def factor_fn(params, coeffs):
        return quadratic_features(params, prior) @ coeffs

    team_kernel = particle_filter.build_kernel(options, factor_fn=factor_fn,
                                               **filter_options).team_step

    def init(key, num_agents, num_particles, capacity, *, shared_seed=False) -> Team:
        filters = init_team(key, scenario, num_agents, num_particles, capacity,
                            shared_seed=shared_seed)
        dtype = filters.belief.log_weights.dtype
        return Team(filters, ConsensusState(jnp.zeros((num_agents, NUM_COEFFS), dtype)),
                    jnp.zeros((), jnp.int32))

    def step(key, team, graph, xy, y):
        _check_step_inputs(team, graph, scenario, xy, y)
        return _step(key, team, graph, jnp.asarray(xy), jnp.asarray(y))

    def _step(key, team, graph, xy, y):
        a = team.num_agents
        key_comm, keys = _team_keys(key, a)
        beliefs = team.filters.belief
        dtype = beliefs.log_weights.dtype
        xy, y = xy.astype(dtype), y.astype(dtype)
        alive = graph.alive

        def own_fit(particles, log_w, xy_j, y_j):
            ll = jax.vmap(lambda p: scenario.log_likelihood(p, xy_j[None], y_j[None]))(
                particles)
            return fit_log_likelihood(particles, log_w, ll, prior, clip=clip)

        alpha = jax.vmap(own_fit)(beliefs.particles, beliefs.log_weights, xy, y)
        # A failed fit (a degenerate cloud) contributes nothing rather than a NaN that the
        # gossip would spread to everyone.
        fitted = alive & jnp.all(jnp.isfinite(alpha), -1)
        alpha = jnp.where(fitted[:, None], alpha, 0.0)
        round_keys = jax.random.split(key_comm, num_rounds)
        links = jax.vmap(lambda k: sample_links(k, graph, symmetric=True))(round_keys)
        mixed = gossip(alpha, jax.vmap(metropolis_weights)(links), mesh=mesh)
        n_alive = jnp.sum(alive).astype(dtype)
        total = n_alive * mixed
        true_total = jnp.sum(alpha, 0)
        err = jnp.linalg.norm(total - true_total, axis=-1) / jnp.maximum(
            jnp.linalg.norm(true_total), jnp.finfo(dtype).tiny)
        others = jnp.where(alive[:, None], total - alpha, 0.0)
        prev = team.shared.coeffs
        new = prev + others
        new = jnp.where(jnp.all(jnp.isfinite(new), -1, keepdims=True), new, prev)
        filters, infos = team_kernel(keys, team.filters, scenario, xy[:, None], y[:, None],
                                     alive[:, None], factor=(prev, new))
        filters = _freeze_failed(alive, filters, team.filters)
        # links[r, i, j]: i heard j in round r; what each agent received over the rounds.
        exchanges = jnp.sum(links & ~jnp.eye(a, dtype=bool)[None], (0, 2)).astype(jnp.int32)
        messages = num_rounds * _out_degree(graph)
        info = TeamInfo(infos, messages, messages * NUM_COEFFS, exchanges,
                        alive.astype(jnp.int32), jnp.zeros((a,), jnp.int32),
                        jnp.where(alive, err, 0.0))
        return Team(filters, ConsensusState(new), team.step + 1), info

    return FusionScheme(init, step)


# -- agreement --------------------------------------------------------------------------------
class Agreement(NamedTuple):
    """How far the agents' beliefs are from a reference and from each other.

    Attributes:
        kl: ``[A]`` kNN estimate of ``D_KL(agent_i || reference)`` (nats; NaN without a
            reference).
        error: ``[A]`` distance between each agent's mean position and the reference's (m;
            NaN without a reference).
        mahalanobis: ``[A]`` the same distance for all three parameters in the reference's
            posterior sd units (NaN without a reference).
        disagreement: scalar, mean distance of the agents' mean positions from the team's
            average mean position (m).
    """

    kl: Array
    error: Array
    mahalanobis: Array
    disagreement: Array


def _as_beliefs(team) -> ParticleBelief:
    if isinstance(team, Team):
        return team.filters.belief
    if isinstance(team, FilterState):
        return team.belief
    if isinstance(team, ParticleBelief):
        return team
    raise TypeError(f"expected a Team, stacked FilterState or ParticleBelief, got "
                    f"{type(team).__name__}")


def agreement(team, reference: ParticleBelief | None = None, *, k: int = 3,
              alive: ArrayLike | None = None) -> Agreement:
    """Agreement of a team's beliefs with a reference posterior and among themselves.

    Args:
        team: a :class:`Team`, a stacked ``FilterState`` or a stacked ``ParticleBelief``
            (leading axis ``A``).
        reference: e.g. the centralized filter's belief, or NUTS on all the data.
        k: neighbours of the kNN KL estimator (:func:`information.kl_divergence`).
        alive: optional ``[A]`` mask; failed agents are left out of ``disagreement``.

    Returns:
        :class:`Agreement`.
    """
    beliefs = _as_beliefs(team)
    a = beliefs.log_weights.shape[0]
    means = jax.vmap(ParticleBelief.mean)(beliefs)
    alive = jnp.ones((a,), bool) if alive is None else jnp.asarray(alive, bool)
    if alive.shape != (a,):
        raise ValueError(f"`alive` must have shape ({a},), got {alive.shape}")
    wts = alive.astype(means.dtype) / jnp.maximum(jnp.sum(alive), 1)
    centre = jnp.sum(wts[:, None] * means[:, :2], 0)
    disagreement = jnp.sum(wts * jnp.linalg.norm(means[:, :2] - centre, axis=-1))
    nan = jnp.full((a,), jnp.nan, means.dtype)
    if reference is None:
        return Agreement(nan, nan, nan, disagreement)
    if not isinstance(reference, ParticleBelief):
        raise TypeError(f"`reference` must be a ParticleBelief, got {type(reference).__name__}")
    ref_mean = reference.mean()
    error = jnp.linalg.norm(means[:, :2] - ref_mean[:2], axis=-1)
    cov = reference.cov() + 1e-9 * jnp.eye(3, dtype=means.dtype)
    diff = means - ref_mean
    maha = jnp.sqrt(jnp.einsum("ai,ij,aj->a", diff, jnp.linalg.inv(cov), diff))
    kl = jnp.stack([kl_divergence(take(beliefs, i), reference,
                                  method="knn", k=k) for i in range(a)])
    return Agreement(kl, error, maha, disagreement)


# -- scale-out --------------------------------------------------------------------------------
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


"""Likelihood consensus (Hlinka et al. 2012), and how far agents agree.

:func:`likelihood_consensus`: each agent fits a quadratic approximation of its own
measurement's log-likelihood over its particles; a few rounds of average-consensus gossip on
the coefficients give every agent the team's joint log-likelihood as a function, which enters
its reweighting *and* its MCMC moves. No raw data travels; a message is the 10 coefficients.

:func:`agreement` measures how far each agent's belief is from a reference (the centralized
posterior) and from its teammates, whatever the fusion scheme.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from infomarl._validation import check_positive_int
from infomarl.inference import particle_filter
from infomarl.inference.belief import ParticleBelief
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
from infomarl.inference.information import kl_divergence
from infomarl.inference.particle_filter import FilterState
from infomarl.plumes.source import Scenario, SourceParams, SourcePrior
from infomarl.tree import take
from infomarl.types import Array, ArrayLike

__all__ = ["ConsensusState", "likelihood_consensus", "Agreement", "agreement"]

#: Coefficients of the quadratic log-likelihood basis in 3 parameters: 1 + 3 + 6.
_NUM_COEFFS = 10


class ConsensusState(NamedTuple):
    """Bookkeeping of :func:`likelihood_consensus`.

    Attributes:
        coeffs: ``[A, 10]`` accumulated quadratic coefficients of the *teammates'*
            log-likelihood each agent has fused so far (its own data is in its filter's log),
            on the basis ``1, u_x, u_y, u_r, u_x^2, u_x u_y, u_x u_r, u_y^2, u_y u_r, u_r^2`` of
            the standardized parameters ``u = (theta - c) / s`` (``c, s``: the prior box's
            centre and half-width for ``x, y``; the log-rate prior's mean and sd for
            ``log_rate``). The quadratic part is kept concave, so the fused factor
            ``exp(phi(u) . coeffs)`` is integrable under the prior.
    """

    coeffs: Array


def _standardize(params: SourceParams, prior: SourcePrior) -> Array:
    centre = jnp.concatenate([(prior.lo + prior.hi) / 2, jnp.atleast_1d(prior.log_rate_mean)])
    scale = jnp.concatenate([(prior.hi - prior.lo) / 2, jnp.atleast_1d(prior.log_rate_std)])
    theta = jnp.stack([jnp.asarray(params.x), jnp.asarray(params.y),
                       jnp.asarray(params.log_rate)], -1)
    return (theta - centre.astype(theta.dtype)) / scale.astype(theta.dtype)


_IU = np.triu_indices(3)


def _quadratic_features(params: SourceParams, prior: SourcePrior) -> Array:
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


def _fit_log_likelihood(params: SourceParams, log_weights: Array, ll: Array,
                       prior: SourcePrior, *, clip: float = 200.0,
                       ridge: float = 1e-6) -> Array:
    """Weighted least-squares fit ``ll ~ phi(theta) . alpha`` over one agent's particles.

    Args:
        params: particles (fields ``[N]``).
        log_weights: ``[N]`` the particles' (normalized) log-weights; the fit weights each
            particle by ``(w_n + 1/N) / 2`` so it is accurate where the belief is and still
            sees the rest of the cloud.
        ll: ``[N]`` the log-likelihood of the measurement at each particle (nats).
        prior: sets the standardization of :func:`_quadratic_features`.
        clip: values more than ``clip`` nats below the maximum are raised to it (a
            likelihood of zero, or a cliff, would otherwise dominate the squares).
        ridge: relative Tikhonov term on the normal equations.

    Returns:
        ``alpha[10]`` with the quadratic part projected to a concave function (so the fused
        factor ``exp(phi . sum alpha)`` is integrable under the prior).
    """
    phi = _quadratic_features(params, prior)
    finite = jnp.isfinite(ll)
    top = jnp.max(jnp.where(finite, ll, -jnp.inf))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    target = jnp.maximum(jnp.where(finite, ll, top - clip), top - clip) - top
    n = ll.shape[0]
    omega = 0.5 * (jnp.exp(log_weights - jax.scipy.special.logsumexp(log_weights)) + 1.0 / n)
    gram = (phi * omega[:, None]).T @ phi
    gram = gram + ridge * jnp.trace(gram) / _NUM_COEFFS * jnp.eye(_NUM_COEFFS, dtype=gram.dtype)
    rhs = (phi * omega[:, None]).T @ target
    alpha = jnp.linalg.solve(gram, rhs)
    alpha = alpha.at[0].add(top)
    return _project_concave(alpha)


def _metropolis_weights(links: Array) -> Array:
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


def _gossip(values: ArrayLike, weights: ArrayLike, *, mesh: Mesh | None = None,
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
    ``log p(y_j | theta) ~ phi(theta) . alpha_j`` over its own particles: a weighted
    least-squares fit on the quadratic basis of :class:`ConsensusState`, each particle weighted
    by ``(w_n + 1/N) / 2`` (accurate where the belief is, still seeing the rest of the cloud),
    with the quadratic part projected to a concave one. Then ``num_rounds`` rounds of
    average-consensus gossip on ``alpha`` (Metropolis-Hastings weights
    ``W_ij = 1 / (1 + max(d_i, d_j))`` on each round's realized links, doubly stochastic so the
    mean is preserved (Xiao & Boyd 2004); a lost exchange is skipped in both directions) give
    each agent ``i`` an estimate ``A_alive * mean_j alpha_j`` of the team's summed
    coefficients. Agent ``i`` reweights with its own measurement exactly plus the teammates' part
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
        clip: in the fit, log-likelihood values more than ``clip`` nats below the maximum
            over the particles are raised to it (a likelihood of zero, or a cliff, would
            otherwise dominate the squares).
        mesh: optional device mesh (axis ``"agents"``): the agent axis of the gossip is
            split over devices with ``jax.shard_map``, each device gathering its neighbours'
            coefficients every round; the same result as without a mesh.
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
        return _quadratic_features(params, prior) @ coeffs

    team_kernel = particle_filter.build_kernel(options, factor_fn=factor_fn,
                                               **filter_options).team_step

    def init(key, num_agents, num_particles, capacity, *, shared_seed=False) -> Team:
        filters = init_team(key, scenario, num_agents, num_particles, capacity,
                            shared_seed=shared_seed)
        dtype = filters.belief.log_weights.dtype
        return Team(filters, ConsensusState(jnp.zeros((num_agents, _NUM_COEFFS), dtype)),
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
            return _fit_log_likelihood(particles, log_w, ll, prior, clip=clip)

        alpha = jax.vmap(own_fit)(beliefs.particles, beliefs.log_weights, xy, y)
        # A failed fit (a degenerate cloud) contributes nothing rather than a NaN that the
        # gossip would spread to everyone.
        fitted = alive & jnp.all(jnp.isfinite(alpha), -1)
        alpha = jnp.where(fitted[:, None], alpha, 0.0)
        round_keys = jax.random.split(key_comm, num_rounds)
        links = jax.vmap(lambda k: sample_links(k, graph, symmetric=True))(round_keys)
        mixed = _gossip(alpha, jax.vmap(_metropolis_weights)(links), mesh=mesh)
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
        info = TeamInfo(infos, messages, messages * _NUM_COEFFS, exchanges,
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


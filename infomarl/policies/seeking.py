"""Source-seeking heuristics on grid beliefs: infotaxis, space-aware infotaxis, greedy, random.

Each heuristic is a :class:`SeekingHeuristic`, the library's one planner shape:
``plan(key, views) -> Plan`` (``act(key, views)`` the moves alone, indices into
:func:`infomarl.envs.source_seeking.grid_moves`), pure and jittable, reading only the agents'
views (:meth:`SourceSeeking.agent_views`, which carry the hit model). Teams decide
sequentially: agent
``i`` scores its moves *jointly* with the cells its neighbours ``j < i`` (on the communication
graph) announced this step, so two agents do not chase the same information; each
announcement is one message (:func:`announcement_messages`). With one agent every heuristic
is OTTO's (Loisy & Eloy 2022), including its tie-break (the first best action).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import xlogy

from infomarl._validation import is_concrete
from infomarl.envs.base import Plan
from infomarl.envs.source_seeking import SeekingView, SourceSeeking, grid_moves
from infomarl.inference.grid import GridBelief
from infomarl.plumes.otto import HitModel
from infomarl.tree import take
from infomarl.types import Array, PRNGKey

__all__ = ["SeekingHeuristic", "infotaxis", "space_aware_infotaxis", "greedy",
           "mean_distance", "random_walk", "SEEKING_POLICIES", "make_seeking_policy",
           "announcement_messages"]

# Relative tolerance of the tie-break: scores within it of the best count as equal and the
# first such action is taken (OTTO uses 1e-10 in float64; float32 rounding is ~1e-7).
_TIE_RTOL = 1e-5


class SeekingHeuristic(NamedTuple):
    """A team policy for :class:`SourceSeeking`.

    Attributes:
        name: short label.
        plan: ``plan(key, views) -> Plan``: ``actions`` ``[A]`` int32 move indices, and
            ``targets`` ``[A, d]`` int32 the cells the agents announce.
    """

    name: str
    plan: Callable[[PRNGKey, SeekingView], Plan]

    def act(self, key: PRNGKey, *args) -> Array:
        """``[A]`` int32 moves: ``act(key, views)``.

        The earlier ``act(key, env, views)`` still works for one release (with a
        ``DeprecationWarning``): the views now carry the model the env was needed for.
        """
        if len(args) == 2:
            env, views = args
            warnings.warn("SeekingHeuristic.act(key, env, views) is deprecated: call "
                          "act(key, views) (the views carry the model); the old form goes in "
                          "the next release", DeprecationWarning, stacklevel=2)
            if not isinstance(env, SourceSeeking):
                raise TypeError(f"seeking heuristics drive a SourceSeeking env, got "
                                f"{type(env).__name__}")
            views = views if views.model is not None else views._replace(model=env.model)
        elif len(args) == 1:
            (views,) = args
        else:
            raise TypeError(f"act(key, views) takes 2 arguments, got {1 + len(args)}")
        return self.plan(key, views).actions


def _check_views(views) -> HitModel:
    """The model of a planner's views, raising unless they are :class:`SeekingView`."""
    if not isinstance(views, SeekingView):
        raise TypeError(f"seeking heuristics plan from SourceSeeking's views (SeekingView), "
                        f"got {type(views).__name__}")
    if views.model is None:
        raise ValueError("these SeekingView lack the model: build them with "
                         "SourceSeeking.agent_views")
    return views.model


def _first_best(score: Array, valid: Array) -> Array:
    """Index of the first valid maximum of ``score`` up to :data:`_TIE_RTOL`."""
    s = jnp.where(valid, score, -jnp.inf)
    best = jnp.max(s)
    tol = _TIE_RTOL * jnp.maximum(jnp.abs(best), 1.0)
    return jnp.argmax(valid & (s >= best - tol)).astype(jnp.int32)


def _candidates(model: HitModel, cell: Array) -> tuple[Array, Array]:
    nxt = cell + jnp.asarray(grid_moves(model.dims))
    valid = jnp.all((nxt >= 0) & (nxt < model.grid_size), -1)
    return jnp.clip(nxt, 0, model.grid_size - 1), valid


def _joint_outcomes(belief: GridBelief, model: HitModel, cells: Array, mask: Array) -> Array:
    """``q[o_1..o_K, *shape] = p(s) prod_k P(o_k | s, cell_k)``; outcome ``H`` = found.

    A masked-out agent (``mask[k]`` False) contributes no information (outcome 0, surely).
    """
    q = belief.probs()
    h = model.num_hits
    for k in range(cells.shape[0]):
        lik = model.hit_likelihood(cells[k])
        found = jnp.zeros(model.shape, q.dtype).at[tuple(cells[k])].set(1.0)
        lik = jnp.concatenate([lik, found[None]], 0)  # [H + 1, *shape]
        blank = jnp.zeros((h + 1,) + model.shape, q.dtype).at[0].set(1.0)
        lik = jnp.where(mask[k], lik, blank)
        q = q[..., None, *([slice(None)] * model.dims)] * lik
    return q


def _joint_eig(belief: GridBelief, model: HitModel, cells: Array, mask: Array) -> Array:
    """Mutual information (nats) between the source and the masked agents' outcomes."""
    q = _joint_outcomes(belief, model, cells, mask)
    po = jnp.sum(q, tuple(range(q.ndim - model.dims, q.ndim)))
    p = belief.probs()
    h_cond = sum(jnp.where(mask[k], jnp.sum(p * model.conditional_entropy(cells[k])), 0.0)
                 for k in range(cells.shape[0]))
    return -jnp.sum(xlogy(po, po)) - h_cond


def _manhattan(model: HitModel, cell: Array) -> Array:
    axes = jnp.meshgrid(*([jnp.arange(model.grid_size)] * model.dims), indexing="ij")
    return sum(jnp.abs(axes[i] - cell[i]) for i in range(model.dims))


def _space_aware_value(belief: GridBelief, model: HitModel, cells: Array,
                       mask: Array) -> Array:
    """``E_o[log2(D_o + 2^(H_o - 1) - 1/2)]`` over outcomes where no agent found the source.

    ``D_o`` is the expected Manhattan distance from the nearest (unmasked) agent to the source
    under the posterior after outcome ``o``, ``H_o`` that posterior's entropy (bits); outcomes
    that find the source contribute 0 (OTTO's space-aware infotaxis for one agent).
    """
    q = _joint_outcomes(belief, model, cells, mask)
    k = cells.shape[0]
    h = model.num_hits
    dist = jnp.full(model.shape, jnp.inf)
    for j in range(k):
        dist = jnp.minimum(dist, jnp.where(mask[j], _manhattan(model, cells[j]), jnp.inf))
    axes = tuple(range(k, k + model.dims))
    po = jnp.sum(q, axes)
    safe = jnp.where(po > 0, po, 1.0)
    d_o = jnp.sum(q * dist.astype(q.dtype), axes) / safe
    h_o = (jnp.log(safe) - jnp.sum(xlogy(q, q), axes) / safe) / math.log(2.0)
    value = d_o + 2.0 ** (h_o - 1.0) - 0.5
    value = jnp.where(value > 0, jnp.log2(jnp.where(value > 0, value, 1.0)), value)
    grids = jnp.meshgrid(*([jnp.arange(h + 1)] * k), indexing="ij")
    none_found = sum(g == h for g in grids) == 0
    return jnp.sum(jnp.where(none_found & (po > 0), po * value, 0.0))


# -- one agent alone: all 2d moves from one window of the tables (no per-move gathers) --------
def _move_cells(model: HitModel, cell: Array) -> Array:
    return jnp.clip(cell + jnp.asarray(grid_moves(model.dims)), 0, model.grid_size - 1)


# Largest static matrix (entries) the lone-agent fast path may build; beyond it (large 3-D
# grids) agents score their moves with the general joint scores.
_MAX_STATIC = 1 << 23


def _lone_matrices(model: HitModel) -> dict[str, np.ndarray]:
    """Static matrices of the lone-agent scores, one column per (move, hit).

    Offsets ``o`` from the agent range over ``[-(N-1), N-1]^d``; the agent moving by
    ``delta`` sees a source at offset ``o`` at offset ``o - delta``, i.e. padded table index
    ``o - delta + N``. Columns: ``P_h(o - delta)`` (``[(2N-1)^d, 2d*H]``), the same times the
    Manhattan distance ``|o - delta|_1`` and times ``log P_h``, and the conditional entropy
    ``[(2N-1)^d, 2d]``.
    """
    n, d = model.grid_size, model.dims
    prob = np.asarray(model.prob_table, np.float64)
    log_p = np.asarray(model.log_table, np.float64)
    cond = np.asarray(model.cond_entropy, np.float64)
    ax = np.arange(-(n - 1), n)
    offsets = np.stack(np.meshgrid(*([ax] * d), indexing="ij"), -1)  # [2N-1, ..., d]
    cols = {"p": [], "pd": [], "plogp": [], "h": []}
    for m in grid_moves(d):
        sl = tuple(slice(1 - m[a], 1 - m[a] + 2 * n - 1) for a in range(d))
        pm, lm = prob[(slice(None),) + sl], log_p[(slice(None),) + sl]
        dist = np.abs(offsets - m).sum(-1)
        cols["p"].append(pm.reshape(model.num_hits, -1).T)
        cols["pd"].append((pm * dist).reshape(model.num_hits, -1).T)
        cols["plogp"].append(np.where(pm > 0, pm * np.where(pm > 0, lm, 0.0), 0.0)
                             .reshape(model.num_hits, -1).T)
        cols["h"].append(cond[sl].reshape(-1, 1))
    dt = jnp.result_type(float)
    return {k: jnp.asarray(np.concatenate(v, 1), dt) for k, v in cols.items()}


def _lone_ok(model: HitModel) -> bool:
    """Whether the fast path applies: a concrete model (closed over, not traced) whose static
    matrices are not too large."""
    size = (2 * model.grid_size - 1) ** model.dims * 2 * model.dims * model.num_hits
    return is_concrete(model.prob_table) and size <= _MAX_STATIC


def _around(model: HitModel, x: Array, cell: Array) -> Array:
    """``x`` (a grid array) at offsets ``[-(N-1), N-1]^d`` from ``cell``, 0 off the grid,
    flattened: ``[(2N-1)^d]``."""
    n = model.grid_size
    padded = jnp.pad(x, n - 1)
    return jax.lax.dynamic_slice(padded, tuple(cell), (2 * n - 1,) * model.dims).reshape(-1)


def _eig_alone(belief: GridBelief, model: HitModel, cell: Array) -> Array:
    """Exact EIG (nats) of each of the ``2d`` moves of a lone agent: ``[2d]``.

    The belief, seen from the agent, is contracted with static tables (one matrix product
    for all moves and hits: no per-move gathers of the likelihood).
    """
    mats = _lone_matrices(model)
    p = belief.probs()
    w = _around(model, p, cell)
    ph = (w @ mats["p"]).reshape(2 * model.dims, model.num_hits)
    hc = w @ mats["h"]
    pf = p[tuple(_move_cells(model, cell).T)]
    return -xlogy(pf, pf) - jnp.sum(xlogy(ph, ph), -1) - hc


def _space_aware_alone(belief: GridBelief, model: HitModel, cell: Array) -> Array:
    """Space-aware infotaxis' value (lower is better) of each move of a lone agent: ``[2d]``.

    Per move and hit ``h``: ``p(h) = sum_s p P_h``, ``D_h = sum_s p P_h dist / p(h)`` and
    ``sum_s q log q = sum_s p log p P_h + sum_s p P_h log P_h`` (``q = p P_h``), each a matrix
    product of the belief (or ``p log p``) seen from the agent with static tables.
    """
    mats = _lone_matrices(model)
    p = belief.probs()
    w = _around(model, p, cell)
    wlw = _around(model, xlogy(p, p), cell)
    shape = (2 * model.dims, model.num_hits)
    po = (w @ mats["p"]).reshape(shape)
    safe = jnp.where(po > 0, po, 1.0)
    d_o = (w @ mats["pd"]).reshape(shape) / safe
    s_o = (wlw @ mats["p"] + w @ mats["plogp"]).reshape(shape)
    h_o = (jnp.log(safe) - s_o / safe) / math.log(2.0)
    value = d_o + 2.0 ** (h_o - 1.0) - 0.5
    value = jnp.where(value > 0, jnp.log2(jnp.where(value > 0, value, 1.0)), value)
    return jnp.sum(jnp.where(po > 0, po * value, 0.0), -1)


def _sequential(score_fn, higher_is_better: bool = True, alone_fn=None):
    """A team ``plan`` that picks agents' moves in order, each jointly with the announced.

    Agent 0 never has announcements to account for: with ``alone_fn`` it scores its moves
    with that single-agent fast path (the same values, computed from one table window).
    """

    def plan(key, views: SeekingView) -> Plan:
        model = _check_views(views)
        a = views.num_agents
        chosen = jnp.zeros((a, model.dims), jnp.int32)
        actions = []
        for i in range(a):
            belief = take(views.belief, i)
            cand, valid = _candidates(model, views.position[i])
            mask = (jnp.arange(a) < i) & views.adjacency[i]
            mask = mask.at[i].set(True)

            def one(c, belief=belief, mask=mask, i=i, chosen=chosen):
                return score_fn(belief, model, chosen.at[i].set(c), mask)

            if i == 0 and alone_fn is not None and _lone_ok(model):
                score = alone_fn(belief, model, views.position[i])
            else:
                score = jax.vmap(one)(cand)
            best = _first_best(score if higher_is_better else -score, valid)
            actions.append(best)
            chosen = chosen.at[i].set(cand[best])
        return Plan(jnp.stack(actions), chosen)

    return plan


def infotaxis() -> SeekingHeuristic:
    """Infotaxis (Vergassola, Villermaux & Shraiman 2007): minimize the expected entropy.

    Each move is scored by the expected entropy of the belief after it, the probability of
    finding the source on that move counted (a found source leaves entropy 0):
    ``E[H'] = H - EIG``, with the exact EIG of :meth:`GridBelief.expected_information_gain`
    (outcomes: hits and "found"). A team maximizes the joint EIG sequentially.
    """
    return SeekingHeuristic("infotaxis", _sequential(_joint_eig, alone_fn=_eig_alone))


def space_aware_infotaxis() -> SeekingHeuristic:
    """Space-aware infotaxis (Loisy & Eloy 2022): minimize ``E[log2(D + 2^(H-1) - 1/2)]``.

    ``D`` is the expected Manhattan distance to the source and ``H`` the entropy (bits) of the
    belief after the move and its outcome; outcomes that find the source score 0. A team uses
    the distance from the nearest teammate's announced cell.
    """
    return SeekingHeuristic("space_aware_infotaxis",
                            _sequential(_space_aware_value, higher_is_better=False,
                                        alone_fn=_space_aware_alone))


def _found_probability(belief, model, cells, mask):
    taken = jnp.zeros(model.shape, bool)
    for k in range(cells.shape[0]):
        taken = taken.at[tuple(cells[k])].set(taken[tuple(cells[k])] | mask[k])
    return jnp.sum(jnp.where(taken, belief.probs(), 0.0))


def greedy() -> SeekingHeuristic:
    """Move to the cell most likely to hold the source (jointly with teammates' cells)."""
    return SeekingHeuristic("greedy", _sequential(_found_probability))


def _expected_distance(belief, model, cells, mask):
    dist = jnp.full(model.shape, jnp.inf)
    for j in range(cells.shape[0]):
        dist = jnp.minimum(dist, jnp.where(mask[j], _manhattan(model, cells[j]), jnp.inf))
    return jnp.sum(belief.probs() * dist)


def mean_distance() -> SeekingHeuristic:
    """Minimize the expected Manhattan distance to the source after the move (OTTO's "mean
    distance"; for a team, from the nearest teammate)."""
    return SeekingHeuristic("mean_distance",
                            _sequential(_expected_distance, higher_is_better=False))


def random_walk() -> SeekingHeuristic:
    """A uniformly random allowed move per agent."""

    def plan(key, views: SeekingView) -> Plan:
        model = _check_views(views)
        keys = jax.random.split(key, views.num_agents)

        def one(k, cell):
            _, valid = _candidates(model, cell)
            return jax.random.categorical(k, jnp.where(valid, 0.0, -jnp.inf)).astype(jnp.int32)

        return Plan(jax.vmap(one)(keys, views.position))  # announces nothing

    return SeekingHeuristic("random", plan)


#: Policy names accepted by :func:`make_seeking_policy` (and ``infomarl seek --policy``).
SEEKING_POLICIES = ("infotaxis", "space_aware_infotaxis", "greedy", "mean_distance", "random")


def make_seeking_policy(name: str) -> SeekingHeuristic:
    """A heuristic by name (:data:`SEEKING_POLICIES`)."""
    table = {"infotaxis": infotaxis, "space_aware_infotaxis": space_aware_infotaxis,
             "greedy": greedy, "mean_distance": mean_distance, "random": random_walk}
    if name not in table:
        raise ValueError(f"unknown `policy` {name!r}; choose from {SEEKING_POLICIES}")
    return table[name]()


def announcement_messages(adjacency) -> int:
    """Messages per step of the sequential choice: agent ``j`` announces its cell to every
    later agent ``i > j`` that hears it (``adjacency[i, j]``)."""
    adj = np.asarray(adjacency, bool)
    return int(np.sum(np.tril(adj, -1)))

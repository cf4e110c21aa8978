"""SourceSeeking: agents on a grid must step onto a hidden source (the infotaxis task)."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infomarl._validation import check_positive_int
from infomarl.envs.base import Box, Discrete, MultiAgentEnv, stack_actions
from infomarl.inference.grid import GridBelief
from infomarl.plumes.otto import HitModel
from infomarl.types import Array, PRNGKey

__all__ = ["SourceSeeking", "SeekingState", "SeekingView", "grid_moves", "COMMUNICATION"]

COMMUNICATION = ("full", "none")


def grid_moves(dims: int) -> np.ndarray:
    """The ``2 d`` moves, OTTO's order: action ``a`` moves along axis ``a // 2`` by
    ``2 (a % 2) - 1`` cells (``-x, +x, -y, +y, -z, +z``). int32 ``[2d, d]``."""
    moves = np.zeros((2 * dims, dims), np.int32)
    for a in range(2 * dims):
        moves[a, a // 2] = 2 * (a % 2) - 1
    return moves


class SeekingState(NamedTuple):
    """State of a SourceSeeking episode (a pytree).

    Attributes:
        source: the hidden source cell, int32 ``[d]``.
        positions: agents' cells, int32 ``[A, d]``.
        beliefs: each agent's ``GridBelief`` (``log_probs`` ``[A, N, ..., N]``).
        last_hits: ``[A]`` each agent's latest hit (the initial hit after a reset).
        step: moves made so far (int32).
        messages: ``[A]`` hits each agent has received from teammates so far.
        initial_hit: the hit that started the search (int32).
    """

    source: Array
    positions: Array
    beliefs: GridBelief
    last_hits: Array
    step: Array
    messages: Array
    initial_hit: Array


class SeekingView(NamedTuple):
    """What a planner may see (leading agent axis ``A``), built by
    :meth:`SourceSeeking.agent_views`.

    Nothing in it derives from the hidden source: each agent's own belief, cell and time, the
    communication graph, and the hit model, the team's common knowledge (the physics and the
    grid, as in OTTO: the planner computes with the model it searches under).

    Attributes:
        belief: each agent's own ``GridBelief``.
        position: each agent's cell, int32 ``[A, d]``.
        adjacency: ``[A, A]`` bool, who hears whom (announced targets travel on it too).
        step: ``[A]`` moves made so far.
        model: the :class:`HitModel` (no agent axis). Built inside a jitted function from an
            env that is closed over, its tables are constants, which lets a lone agent's
            scores use precomputed matrices; passed as a traced argument, the planners use the
            general scores (the same values).
    """

    belief: GridBelief
    position: Array
    adjacency: Array
    step: Array
    model: HitModel | None = None

    @property
    def num_agents(self) -> int:
        """``A``."""
        return self.position.shape[0]

    @staticmethod
    def in_axes() -> SeekingView:
        """``vmap`` axes of a view: 0 for every per-agent field, ``None`` for the graph and
        the model."""
        return SeekingView(0, 0, None, 0, None)


class SourceSeeking(MultiAgentEnv):
    """Agents on a grid of ``N^d`` cells search for a source they must step onto.

    The grid POMDP of OTTO (Loisy & Eloy, Proc. R. Soc. A 2022) for a :class:`HitModel`
    built by :meth:`HitModel.otto`: agents start in the centre cell; an initial hit
    ``h0 >= 1`` is drawn from the model's ``initial_hit_probs``, the belief starts uniform over
    the grid minus the centre cell and is updated with ``h0``, and the source is drawn from that
    belief. Each step every agent moves ``+-1`` cell along one axis (:func:`grid_moves`; a move
    off the grid leaves it in place); then either some agent is on the source (the episode ends)
    or every agent receives a hit ``h ~ P(h | source - cell)``, and each agent's belief zeroes
    the cells of, and multiplies in the hits of, itself and the teammates it hears
    (``communication="full"``: everyone, the team shares one belief; ``"none"``: only itself;
    or an explicit ``[A, A]`` bool adjacency). With one agent this is exactly OTTO's model, so
    arrival times compare. Any other :class:`HitModel` (e.g. :meth:`HitModel.from_scenario`)
    gives the same task for the library's own plume model.

    Args:
        model: the :class:`HitModel`.
        num_agents: ``A`` >= 1.
        max_steps: step cap; an episode that reaches it ends unfound.
        communication: ``"full"``, ``"none"`` or a bool ``[A, A]`` adjacency
            (``adjacency[i, j]``: ``i`` hears ``j``; the diagonal is forced on).

    Observations (per agent, float32 ``[d + 1 + N^d]``): own cell / (N - 1), last hit, and the
    agent's belief (probabilities, flattened). Rewards: ``-1`` per step for every agent (the
    return is minus the arrival time). Infos: ``found`` (bool), ``arrival`` (moves made when
    the episode ended, int32), ``messages`` ``[A]``.

    Example:
        >>> import jax
        >>> env = SourceSeeking(HitModel.otto(2, lambda_over_dx=1.0, r_dt=2.0))
        >>> obs, state = env.reset(jax.random.key(0))
        >>> state.positions.tolist(), obs["agent_0"].shape
        ([[9, 9]], (365,))
    """

    model: HitModel
    adjacency: Array
    initial_log_beliefs: Array
    initial_cdf: Array
    _num_agents: int = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)

    def __init__(self, model: HitModel, num_agents: int = 1, max_steps: int = 1000, *,
                 communication="full"):
        if not isinstance(model, HitModel):
            raise TypeError(f"`model` must be a HitModel, got {type(model).__name__}")
        self.model = model
        self._num_agents = check_positive_int("num_agents", num_agents)
        self.max_steps = check_positive_int("max_steps", max_steps)
        a = self.num_agents
        if isinstance(communication, str):
            if communication not in COMMUNICATION:
                raise ValueError(f"`communication` must be one of {COMMUNICATION} or an "
                                 f"[A, A] bool array, got {communication!r}")
            adj = np.ones((a, a), bool) if communication == "full" else np.eye(a, dtype=bool)
        else:
            adj = np.asarray(communication)
            if adj.dtype != bool or adj.shape != (a, a):
                raise ValueError(f"`communication` as an array must be bool [{a}, {a}], got "
                                 f"{adj.dtype} {adj.shape}")
            adj = adj | np.eye(a, dtype=bool)
        self.adjacency = jnp.asarray(adj)
        self.initial_log_beliefs = model.initial_log_belief()
        h = model.num_hits
        self.initial_cdf = jnp.cumsum(jnp.exp(self.initial_log_beliefs).reshape(h, -1), -1)

    # -- API ---------------------------------------------------------------------------------
    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(f"agent_{i}" for i in range(self._num_agents))

    @property
    def num_agents(self) -> int:
        """``A``, the number of agents."""
        return self._num_agents

    @property
    def dims(self) -> int:
        """``d``."""
        return self.model.dims

    @property
    def num_actions(self) -> int:
        """``2 d``."""
        return 2 * self.model.dims

    def observation_space(self, agent: str) -> Box:
        return Box(-np.inf, np.inf, (self.dims + 1 + self.model.grid_size ** self.dims,))

    def action_space(self, agent: str) -> Discrete:
        return Discrete(self.num_actions)

    def _belief(self, log_probs: Array) -> GridBelief:
        return GridBelief(log_probs, (0.0,) * self.dims, (1.0,) * self.dims)

    def reset(self, key: PRNGKey) -> tuple[dict[str, Array], SeekingState]:
        key_hit, key_src = jax.random.split(key)
        h0 = jax.random.categorical(key_hit, jnp.log(self.model.initial_hit_probs))
        h0 = h0.astype(jnp.int32)
        lp = self.initial_log_beliefs[h0]
        cdf = self.initial_cdf[h0]
        u = jax.random.uniform(key_src, (), cdf.dtype) * cdf[-1]
        flat = jnp.minimum(jnp.sum(cdf <= u), cdf.shape[0] - 1)  # inverse CDF, one uniform
        source = jnp.stack(jnp.unravel_index(flat, self.model.shape)).astype(jnp.int32)
        a = self.num_agents
        state = SeekingState(
            source=source,
            positions=jnp.broadcast_to(jnp.asarray(self.model.centre, jnp.int32),
                                       (a, self.dims)),
            beliefs=self._belief(jnp.broadcast_to(lp, (a,) + lp.shape)),
            last_hits=jnp.full((a,), h0, jnp.int32),
            step=jnp.zeros((), jnp.int32),
            messages=jnp.zeros((a,), jnp.int32),
            initial_hit=h0,
        )
        return self._obs(state), state

    def step_env(self, key: PRNGKey, state: SeekingState, actions: dict[str, Array]):
        acts = stack_actions(self, actions).astype(jnp.int32)
        positions = self.move(state.positions, acts)
        found = jnp.any(jnp.all(positions == state.source, -1))
        keys = jax.random.split(key, self.num_agents)
        hits = jax.vmap(self.model.sample_hit, in_axes=(0, None, 0))(keys, state.source,
                                                                      positions)

        def assimilate(log_probs, heard):
            b = self._belief(log_probs).update(self.model, positions, hits, mask=heard)
            return b.log_probs

        lp = jax.vmap(assimilate)(state.beliefs.log_probs, self.adjacency)
        lp = jnp.where(found, state.beliefs.log_probs, lp)
        received = jnp.sum(self.adjacency, -1) - 1
        step = state.step + 1
        new = SeekingState(state.source, positions, self._belief(lp),
                           jnp.where(found, -1, hits), step,
                           state.messages + jnp.where(found, 0, received).astype(jnp.int32),
                           state.initial_hit)
        done = found | (step >= self.max_steps)
        rewards = {a: jnp.asarray(-1.0) for a in self.agents}
        dones = {a: done for a in self.agents}
        dones["__all__"] = done
        infos = {"found": found, "arrival": step, "messages": new.messages}
        return self._obs(new), new, rewards, dones, infos

    # -- helpers -----------------------------------------------------------------------------
    def move(self, positions: Array, actions: Array) -> Array:
        """Cells after ``actions[A]`` (moves off the grid leave an agent in place)."""
        nxt = positions + jnp.asarray(grid_moves(self.dims))[actions]
        inside = jnp.all((nxt >= 0) & (nxt < self.model.grid_size), -1, keepdims=True)
        return jnp.where(inside, nxt, positions)

    def agent_views(self, state: SeekingState) -> SeekingView:
        """What the planners see: own beliefs, cells, the graph, the time and the model."""
        return SeekingView(state.beliefs, state.positions, self.adjacency,
                           jnp.broadcast_to(state.step, (self.num_agents,)), self.model)

    def _obs(self, state: SeekingState) -> dict[str, Array]:
        scale = 1.0 / max(self.model.grid_size - 1, 1)
        probs = jnp.exp(state.beliefs.log_probs).reshape(self.num_agents, -1)
        obs = jnp.concatenate([state.positions * scale,
                               state.last_hits[:, None].astype(probs.dtype), probs], -1)
        obs = obs.astype(jnp.float32)
        return {a: obs[i] for i, a in enumerate(self.agents)}

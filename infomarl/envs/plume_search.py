"""PlumeSearch: a team of mobile sensors localizing a release, each with its own filter."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infomarl._validation import check_positive_int, is_concrete
from infomarl.envs.base import Box, Discrete, MultiAgentEnv, stack_actions
from infomarl.inference import decentralized, particle_filter
from infomarl.inference.decentralized import SharingState
from infomarl.inference.particle_filter import FilterState
from infomarl.plumes.source import Scenario, SourceParams
from infomarl.types import Array, PRNGKey

__all__ = ["PlumeSearch", "PlumeSearchState", "MOVES", "COMMUNICATION_MODES", "ACTION_MODES"]

COMMUNICATION_MODES = ("full", "range", "none")
ACTION_MODES = ("discrete", "continuous")

#: Discrete moves: stay, then E, NE, N, NW, W, SW, S, SE (unit vectors; diagonals normalized).
MOVES = np.concatenate([
    np.zeros((1, 2)),
    np.stack([np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)], -1),
]).astype(np.float32)


class PlumeSearchState(NamedTuple):
    """State of a PlumeSearch episode (a pytree).

    Attributes:
        source: the hidden true source (scalar fields).
        positions: ``[A, 2]`` agent positions (m).
        filters: the agents' ``FilterState``s stacked on a leading axis ``A``.
        last_measurement: ``[A]`` each agent's latest own measurement.
        distance: ``[A]`` distance travelled (m).
        messages: ``[A]`` messages sent so far (one per measurement transmitted per link,
            lost or not).
        step: steps taken (int32).
        sharing: relay / de-duplication bookkeeping of the measurement sharing
            (:class:`~infomarl.inference.decentralized.SharingState`).
    """

    source: SourceParams
    positions: Array
    filters: FilterState
    last_measurement: Array
    distance: Array
    messages: Array
    step: Array
    sharing: SharingState


class PlumeSearch(MultiAgentEnv):
    """Multi-agent plume localization with decentralized beliefs.

    Every step each agent moves, takes one noisy measurement at its new position from the
    scenario's sensor, receives the measurements its neighbours forward, and assimilates them
    into its *own* particle filter. What reaches whom is the ``communication`` setting:
    ``"full"`` (everyone hears everyone), ``"range"`` (neighbours within ``comm_range`` m),
    ``"none"`` (own measurements only); each forwarded message is lost with probability
    ``message_loss``. The fusion is
    :func:`infomarl.inference.decentralized.measurement_sharing`: with ``max_hops > 1``
    agents relay what they heard (one hop per step) and each measurement is assimilated once
    per agent.

    Args:
        scenario: the ``Scenario``; its prior box is the domain and the source's prior.
        num_agents: ``A`` >= 1.
        max_steps: episode length (steps).
        num_particles: particles per agent's filter.
        communication: ``"full"``, ``"range"`` or ``"none"``.
        comm_range: radius of ``"range"`` communication (m).
        message_loss: probability a forwarded measurement is dropped.
        max_hops: hops a measurement travels (1: direct neighbours only; more relays it
            through teammates, a step per hop).
        max_speed: distance moved per step at full speed (m).
        action_mode: ``"discrete"`` (:data:`MOVES`: stay + 8 directions) or ``"continuous"``
            (a velocity in ``[-1, 1]^2`` times ``max_speed``).
        belief_updates: run the filters (``False``: a bare world, for throughput).
        start: ``"downwind"`` (agents on a line near the downwind edge, the default),
            ``"random"`` (uniform in the domain) or an array ``[A, 2]`` (m).
        filter_options: keyword options of ``particle_filter.build_kernel`` as a tuple of
            pairs (hashable, static).

    Observations (per agent, float32 ``[14 + 2 (A - 1)]``): own position (2), last own
    measurement (1), belief mean (3), belief covariance upper triangle (6), ESS / N (1),
    Gaussian entropy of the belief (1), teammates' positions relative to the agent (2 each).
    Rewards: the agent's information gain of the step (nats, ``D_KL`` of its update).
    Infos (arrays ``[A]``): ``information_gain``, ``estimate_error`` (m, belief mean to the
    true source), ``distance`` (m, cumulative), ``messages`` (cumulative).
    """

    scenario: Scenario
    n_agents: int = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    num_particles: int = eqx.field(static=True)
    communication: str = eqx.field(static=True)
    action_mode: str = eqx.field(static=True)
    belief_updates: bool = eqx.field(static=True)
    filter_options: tuple = eqx.field(static=True)
    comm_range: float
    message_loss: float
    max_hops: int = eqx.field(static=True)
    max_speed: float
    start: str | Array = eqx.field(static=True)
    start_positions: Array | None

    def __init__(self, scenario: Scenario, num_agents: int = 5, max_steps: int = 300, *,
                 num_particles: int = 1024, communication: str = "full",
                 comm_range: float = 30.0, message_loss: float = 0.0, max_hops: int = 1,
                 max_speed: float = 2.0,
                 action_mode: str = "discrete", belief_updates: bool = True,
                 start="downwind", filter_options: tuple = ()):
        if not isinstance(scenario, Scenario):
            raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
        self.scenario = scenario
        self.n_agents = check_positive_int("num_agents", num_agents)
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.num_particles = check_positive_int("num_particles", num_particles)
        if communication not in COMMUNICATION_MODES:
            raise ValueError(f"unknown `communication` {communication!r}; choose from "
                             f"{COMMUNICATION_MODES}")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"unknown `action_mode` {action_mode!r}; choose from {ACTION_MODES}")
        if not (np.isfinite(comm_range) and comm_range >= 0):
            raise ValueError(f"`comm_range` must be finite and >= 0, got {comm_range!r}")
        if not 0.0 <= message_loss <= 1.0:
            raise ValueError(f"`message_loss` must be a probability, got {message_loss!r}")
        if not (np.isfinite(max_speed) and max_speed > 0):
            raise ValueError(f"`max_speed` must be finite and > 0, got {max_speed!r}")
        self.communication, self.action_mode = communication, action_mode
        self.comm_range, self.message_loss = float(comm_range), float(message_loss)
        self.max_speed, self.belief_updates = float(max_speed), bool(belief_updates)
        self.max_hops = check_positive_int("max_hops", max_hops)
        particle_filter.build_kernel(**dict(filter_options))  # validate eagerly
        self.filter_options = tuple(sorted(dict(filter_options).items()))
        if isinstance(start, str):
            if start not in ("downwind", "random"):
                raise ValueError(f"unknown `start` {start!r}; 'downwind', 'random' or [A, 2]")
            self.start, self.start_positions = start, None
        else:
            pos = jnp.asarray(start, jnp.result_type(float))
            if pos.shape != (self.n_agents, 2) or not bool(jnp.all(jnp.isfinite(pos))):
                raise ValueError(f"`start` must be finite positions [{self.n_agents}, 2], got "
                                 f"shape {pos.shape}")
            self.start, self.start_positions = "fixed", pos

    # -- API ---------------------------------------------------------------------------------
    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(f"agent_{i}" for i in range(self.n_agents))

    @property
    def obs_size(self) -> int:
        """Length of one agent's observation vector."""
        return 14 + 2 * (self.n_agents - 1)

    @property
    def capacity(self) -> int:
        """Measurement-log capacity of each filter: every measurement of an episode fits."""
        per_step = 1 if self.communication == "none" else self.n_agents
        return self.max_steps * per_step

    def observation_space(self, agent: str) -> Box:
        self._check_agent(agent)
        return Box(-np.inf, np.inf, (self.obs_size,))

    def action_space(self, agent: str) -> Discrete | Box:
        self._check_agent(agent)
        return Discrete(len(MOVES)) if self.action_mode == "discrete" else Box(-1.0, 1.0, (2,))

    def _check_agent(self, agent):
        if agent not in self.agents:
            raise ValueError(f"unknown `agent` {agent!r}; agents are {self.agents}")

    @property
    def bounds(self) -> Array:
        """Domain ``[[x_lo, x_hi], [y_lo, y_hi]]`` (m): the prior's box."""
        return self.scenario.prior.bounds

    def initial_positions(self, key: PRNGKey) -> Array:
        """Start positions ``[A, 2]`` (m) according to ``start``."""
        lo, hi = self.scenario.prior.lo, self.scenario.prior.hi
        if self.start == "fixed":
            return self.start_positions
        if self.start == "random":
            return jax.random.uniform(key, (self.n_agents, 2), minval=lo, maxval=hi)
        # Downwind: a crosswind line 5 % of the domain in from the downwind edge.
        direction = getattr(self.scenario.plume, "wind_direction", 0.0)
        wind = jnp.array([jnp.cos(direction), jnp.sin(direction)])
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        edge = centre + 0.9 * half * wind
        cross = jnp.array([-wind[1], wind[0]])
        offsets = jnp.linspace(-0.4, 0.4, self.n_agents) if self.n_agents > 1 else jnp.zeros(1)
        return jnp.clip(edge + offsets[:, None] * (hi - lo) * cross, lo, hi)

    def reset(self, key: PRNGKey, source: SourceParams | None = None):
        """Start an episode: a source from the prior (or ``source``) and fresh filters.

        Returns:
            ``(obs, state)``.
        """
        key_src, key_pos, key_filters = jax.random.split(key, 3)
        if source is None:
            source = SourceParams(*(v[0] for v in self.scenario.prior.sample(key_src, 1)))
        else:
            source = SourceParams(*(jnp.asarray(v, jnp.result_type(float)) for v in source))
        dtype = jnp.result_type(float)  # float32, or float64 under JAX_ENABLE_X64
        positions = self.initial_positions(key_pos).astype(dtype)
        filters = jax.vmap(lambda k: particle_filter.init(
            k, self.scenario, self.num_particles, self.capacity))(
            jax.random.split(key_filters, self.n_agents))
        a = self.n_agents
        team = self.fusion.init(key_filters, a, 1, 1)  # only its sharing state is used
        state = PlumeSearchState(source, positions, filters, jnp.zeros(a, dtype),
                                 jnp.zeros(a, dtype), jnp.zeros(a, jnp.int32),
                                 jnp.zeros((), jnp.int32), team.shared)
        return self.get_obs(state), state

    @property
    def fusion(self) -> decentralized.FusionScheme:
        """The measurement-sharing scheme the agents' filters are updated with."""
        return decentralized.measurement_sharing(
            self.scenario, max_hops=self.max_hops,
            max_batch=1 if self.communication == "none" else None, **dict(self.filter_options))

    def graph(self, positions: Array) -> decentralized.CommGraph:
        """The communication graph at ``positions[A, 2]`` (before message loss)."""
        a = self.n_agents
        if self.communication == "none":
            links = jnp.eye(a, dtype=bool)
        elif self.communication == "full":
            links = jnp.ones((a, a), bool)
        else:
            d = jnp.linalg.norm(positions[:, None] - positions[None], axis=-1)
            links = d <= self.comm_range
        return decentralized.comm_graph(links, self.message_loss)

    def adjacency(self, key: PRNGKey, positions: Array) -> Array:
        """``[A, A]`` boolean: ``adj[i, j]`` = agent ``i`` receives agent ``j``'s measurement
        directly this step (one draw of the message loss)."""
        return decentralized.sample_links(key, self.graph(positions))

    def actions_to_velocity(self, actions: Array) -> Array:
        """``[A]`` move indices or ``[A, 2]`` unit velocities -> displacements ``[A, 2]`` (m).

        Under ``jit`` an index outside ``0..8`` or a non-finite velocity raises at run time
        (``equinox.error_if``); continuous velocities are clipped to ``[-1, 1]``.
        """
        if self.action_mode == "discrete":
            actions = jnp.asarray(actions)
            actions = eqx.error_if(actions, (actions < 0) | (actions >= len(MOVES)),
                                   "PlumeSearch: a discrete action is outside 0..8")
            return jnp.asarray(MOVES)[actions] * self.max_speed
        actions = eqx.error_if(actions, ~jnp.isfinite(actions),
                               "PlumeSearch: a continuous action is not finite")
        return jnp.clip(actions, -1.0, 1.0) * self.max_speed

    def check_actions(self, actions: dict) -> Array:
        """Stack and (when concrete) validate an actions dict; returns ``[A]`` or ``[A, 2]``."""
        arr = stack_actions(self, actions)
        if is_concrete(arr):
            space = self.action_space(self.agents[0])
            for agent, act in zip(self.agents, np.asarray(arr), strict=True):
                if not space.contains(act):
                    raise ValueError(f"action {act!r} of {agent!r} is outside its action space "
                                     f"{space}")
        return arr

    def step_env(self, key: PRNGKey, state: PlumeSearchState, actions: dict):
        actions = self.check_actions(actions)
        key_noise, key_fusion = jax.random.split(key)
        lo, hi = self.scenario.prior.lo, self.scenario.prior.hi
        dtype = state.positions.dtype
        new_pos = jnp.clip(state.positions + self.actions_to_velocity(actions), lo, hi)
        new_pos = new_pos.astype(dtype)
        moved = jnp.linalg.norm(new_pos - state.positions, axis=-1)
        y = self.scenario.simulate(key_noise, state.source, new_pos).astype(dtype)
        graph = self.graph(new_pos)
        if self.belief_updates:
            team = decentralized.Team(state.filters, state.sharing, state.step)
            team, team_info = self.fusion.step(key_fusion, team, graph, new_pos, y)
            filters, sharing = team.filters, team.shared
            gain, sent = team_info.filters.information_gain, team_info.messages
        else:  # a bare world: every agent transmits its measurement on each of its links
            filters, sharing = state.filters, state.sharing
            gain = jnp.zeros(self.n_agents, dtype)
            off = graph.adjacency & ~jnp.eye(self.n_agents, dtype=bool)
            sent = jnp.sum(off, axis=0).astype(jnp.int32)

        new_state = PlumeSearchState(state.source, new_pos, filters, y,
                                     (state.distance + moved).astype(dtype),
                                     state.messages + sent, state.step + 1, sharing)
        obs = self.get_obs(new_state)
        done = new_state.step >= self.max_steps
        rewards = {a: gain[i] for i, a in enumerate(self.agents)}
        dones = {a: done for a in self.agents} | {"__all__": done}
        infos = {"information_gain": gain, "estimate_error": self.estimate_error(new_state),
                 "distance": new_state.distance, "messages": new_state.messages}
        return obs, new_state, rewards, dones, infos

    def estimate_error(self, state: PlumeSearchState) -> Array:
        """``[A]`` distance (m) between each agent's belief mean and the true source."""
        means = jax.vmap(lambda f: f.belief.mean())(state.filters)
        truth = jnp.stack([state.source.x, state.source.y])
        return jnp.linalg.norm(means[:, :2] - truth, axis=-1)

    def get_obs(self, state: PlumeSearchState) -> dict[str, Array]:
        """Per-agent observation vectors (see the class docstring)."""
        beliefs = state.filters.belief
        means = jax.vmap(lambda b: b.mean())(beliefs)
        covs = jax.vmap(lambda b: b.cov())(beliefs)
        iu = jnp.triu_indices(3)
        tri = covs[:, iu[0], iu[1]]
        ess = jax.vmap(lambda b: b.ess())(beliefs) / self.num_particles
        jitter = 1e-9 * jnp.eye(3)
        entropy = 0.5 * jnp.linalg.slogdet(2 * jnp.pi * jnp.e * (covs + jitter))[1]
        out = {}
        for i, agent in enumerate(self.agents):
            others = jnp.delete(state.positions, i, axis=0, assume_unique_indices=True)
            rel = (others - state.positions[i]).reshape(-1)
            out[agent] = jnp.concatenate([
                state.positions[i], state.last_measurement[i:i + 1], means[i], tri[i],
                ess[i:i + 1], entropy[i:i + 1], rel]).astype(jnp.float32)
        return out

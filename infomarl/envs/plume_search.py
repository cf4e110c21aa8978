"""PlumeSearch: a team of mobile sensors localizing a release, each with its own filter."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infomarl._validation import check_positive_int, is_concrete
from infomarl.envs.base import Box, Discrete, MultiAgentEnv, Plan, stack_actions
from infomarl.inference import decentralized, particle_filter
from infomarl.inference.belief import ParticleBelief
from infomarl.inference.decentralized import FLOATS_PER_MEASUREMENT, SharingState
from infomarl.inference.particle_filter import FilterState
from infomarl.plumes.base import AbstractSensor
from infomarl.plumes.puff import PuffPlume, PuffState
from infomarl.plumes.scenarios import START_MODES
from infomarl.plumes.sensors import IntermittentSensor
from infomarl.plumes.source import Scenario, SourceParams
from infomarl.tree import take
from infomarl.types import Array, PRNGKey

__all__ = ["PlumeSearch", "PlumeSearchState", "AgentView", "check_plan", "MOVES",
           "COMMUNICATION_MODES", "ACTION_MODES", "START_MODES", "FLOATS_PER_ANNOUNCEMENT",
           "posterior_entropy"]

COMMUNICATION_MODES = ("full", "range", "none")
ACTION_MODES = ("discrete", "continuous")
#: An announcement carries the sender's position and its target (x, y each, m).
FLOATS_PER_ANNOUNCEMENT = 4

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
        messages: ``[A]`` messages sent so far (one per measurement or announcement
            transmitted per link, lost or not).
        step: steps taken (int32).
        sharing: relay / de-duplication bookkeeping of the measurement sharing
            (:class:`~infomarl.inference.decentralized.SharingState`).
        links: ``[A, A]`` bool, this step's realized announcement links: ``links[i, j]``,
            agent ``i`` hears what ``j`` announces this step (drawn at the end of the previous
            step from the graph at the agents' positions then; the diagonal is ``True``).
        heard_position: ``[A, A, 2]`` where agent ``i`` last heard that ``j`` was (m).
        heard_target: ``[A, A, 2]`` the target ``j`` last announced to ``i`` (m; ``j``'s start
            position until it announces one).
        heard_time: ``[A, A]`` int32, the step at which ``i`` last heard from ``j`` (0: the
            deployment, when every agent knows the team's start positions).
        floats: ``[A]`` payload floats sent so far.
        sensed: ``[A]`` int32, measurements each agent has taken.
        world: the puff world's :class:`~infomarl.plumes.PuffState` when the env has a
            ``world`` (hidden, like ``source``); ``None`` when readings come from the
            scenario's own model.
    """

    source: SourceParams
    positions: Array
    filters: FilterState
    last_measurement: Array
    distance: Array
    messages: Array
    step: Array
    sharing: SharingState
    links: Array
    heard_position: Array
    heard_target: Array
    heard_time: Array
    floats: Array
    sensed: Array
    world: PuffState | None = None


class AgentView(NamedTuple):
    """All a planner may see: what each agent knows, on a leading agent axis ``A``.

    Built by :meth:`PlumeSearch.agent_views`. Nothing in it derives from the hidden source:
    an agent knows its own filter (its belief and the measurements it assimilated), its
    position and the time, and of its teammates only what reached it over the communication
    graph. The scenario (the physics, the sensor model and the domain: the prior's box) and
    the speed are the team's common knowledge.

    Attributes:
        filters: each agent's own ``FilterState`` (leading axis ``A``).
        position: ``[A, 2]`` own position (m).
        time: ``[A]`` int32, steps taken this episode.
        last_measurement: ``[A]`` own latest measurement (0 before the first).
        teammate_position: ``[A, A, 2]`` where ``i`` last heard ``j`` was (m); row ``i`` is
            agent ``i``'s knowledge, ``[i, i]`` its own position.
        teammate_target: ``[A, A, 2]`` the target ``j`` last announced to ``i`` (m).
        teammate_age: ``[A, A]`` int32, steps since ``i`` last heard from ``j`` (0 on the
            diagonal).
        links: ``[A, A]`` bool, ``links[i, j]``: ``i`` hears ``j``'s announcement this step
            (row ``i``: which teammates agent ``i`` hears now).
        scenario: the ``Scenario`` every agent plans with (no agent axis).
        max_speed: distance per step (m, no agent axis).
    """

    filters: FilterState
    position: Array
    time: Array
    last_measurement: Array
    teammate_position: Array
    teammate_target: Array
    teammate_age: Array
    links: Array
    scenario: Scenario
    max_speed: float

    @property
    def num_agents(self) -> int:
        """``A``."""
        return self.position.shape[0]

    @property
    def belief(self) -> ParticleBelief:
        """Each agent's own ``ParticleBelief`` (leading axis ``A``)."""
        return self.filters.belief

    def agent(self, i: int) -> AgentView:
        """The view of agent ``i`` alone (every per-agent field indexed by ``i``)."""
        shared = {"scenario", "max_speed"}
        return AgentView(**{k: (v if k in shared else take(v, i))
                            for k, v in self._asdict().items()})

    @staticmethod
    def in_axes() -> AgentView:
        """``vmap`` axes of a view: 0 for every per-agent field, ``None`` for the rest, so a
        per-agent planner ``act(key, view_i)`` runs for the team as
        ``jax.vmap(act, in_axes=(0, AgentView.in_axes()))(keys, views)``."""
        return AgentView(0, 0, 0, 0, 0, 0, 0, 0, None, None)


def check_plan(plan, num_agents: int, name: str = "planner") -> Plan:
    """Check a planner's output (shapes and dtypes are static, so this works under ``jit``).

    Raises:
        TypeError: not a :class:`Plan`/array, or actions that are not integers.
        ValueError: actions not ``[A]`` or targets not ``[A, 2]``.
    """
    if not isinstance(plan, Plan):
        if not hasattr(plan, "shape"):
            raise TypeError(f"{name} must return a Plan or an [A] int array, got "
                            f"{type(plan).__name__}")
        plan = Plan(plan)
    actions = jnp.asarray(plan.actions)
    if not jnp.issubdtype(actions.dtype, jnp.integer):
        raise TypeError(f"{name} returned actions of dtype {actions.dtype}; moves are integer "
                        "indices into MOVES")
    if actions.shape != (num_agents,):
        raise ValueError(f"{name} returned actions of shape {actions.shape}; expected "
                         f"({num_agents},), one move per agent")
    targets = plan.targets
    if targets is not None and jnp.shape(targets) != (num_agents, 2):
        raise ValueError(f"{name} returned targets of shape {jnp.shape(targets)}; expected "
                         f"({num_agents}, 2)")
    return Plan(actions.astype(jnp.int32), targets)


def posterior_entropy(cov: Array) -> Array:
    """The Gaussian entropy (nats) of belief covariances ``cov[..., 3, 3]`` (m, m, log
    rate), ``0.5 log det(2 pi e (cov + 1e-9 I))``: the agents' confidence as the envs observe
    it. Unlike :func:`~infomarl.inference.information.gaussian_entropy` (validated, by
    Cholesky) it stays finite for a collapsed or rank-deficient particle cloud, which an
    observation must survive; traceable."""
    return 0.5 * jnp.linalg.slogdet(2 * jnp.pi * jnp.e * (cov + 1e-9 * jnp.eye(3)))[1]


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

    Planners see the world only through :meth:`agent_views`. Coordination is messages too: a
    planner may *announce* a target per agent (``step_env(..., targets=...)``); an
    announcement travels over the same graph (same range, loss and failures as the
    measurements) on this step's realized links ``state.links``, which the views expose row
    by row, and costs one message per link (:data:`FLOATS_PER_ANNOUNCEMENT` floats).

    Args:
        scenario: the ``Scenario``; its prior box is the domain and the source's prior.
        num_agents: ``A`` >= 1.
        max_steps: episode length (steps).
        num_particles: particles per agent's filter.
        communication: ``"full"``, ``"range"`` or ``"none"``.
        comm_range: radius of ``"range"`` communication (m).
        message_loss: probability a forwarded measurement or announcement is dropped.
        max_hops: hops a measurement travels (1: direct neighbours only; more relays it
            through teammates, a step per hop).
        max_speed: distance moved per step at full speed (m).
        action_mode: ``"discrete"`` (:data:`MOVES`: stay + 8 directions) or ``"continuous"``
            (a velocity in ``[-1, 1]^2`` times ``max_speed``).
        belief_updates: run the filters (``False``: a bare world, for throughput).
        start: ``"downwind"`` (agents on a crosswind line near the downwind edge, the
            default), ``"upwind"`` (the same near the upwind edge), ``"crosswind"`` (a
            downwind line near one crosswind edge), ``"random"`` (uniform in the domain) or an
            array ``[A, 2]`` (m).
        filter_options: keyword options of ``particle_filter.build_kernel`` as a tuple of
            pairs (hashable, static).
        world: where the readings come from. ``None`` (default): the scenario's own model
            (its plume's mean read by its sensor). A :class:`~infomarl.plumes.PuffPlume`: an
            intermittent, meandering puff world the agents' filters do *not* model; it is
            spun up for ``world_spin_up_s`` s at reset and advanced ``step_seconds`` s per
            step, and the agents read its instantaneous concentration with
            ``world_sensor``.
        world_sensor: the sensor that reads the puff world (its noise is the hardware's);
            default the scenario's sensor, or its ``base`` when that is an
            :class:`~infomarl.plumes.IntermittentSensor` (the robust model is the agents'
            belief, not the instrument).
        step_seconds: seconds of world time per step (a multiple of the world's ``dt``).
        world_spin_up_s: seconds the puff world develops before the first step.

    Observations (per agent, float32 ``[14 + 3 (A - 1)]``), all from the agent's view: own
    position (2), last own measurement (1), belief mean (3), belief covariance upper triangle
    (6), ESS / N (1), Gaussian entropy of the belief (1), and per teammate its last heard
    position relative to the agent (2) and the age of that news in episodes (1, steps /
    ``max_steps``).
    Rewards: the agent's information gain of the step (nats, ``D_KL`` of its update).
    Infos (arrays ``[A]``): ``information_gain``, ``estimate_error`` (m, belief mean to the
    true source: a metric, never an input of a planner), ``distance`` (m, cumulative),
    ``messages`` (cumulative, measurements + announcements), ``announcements`` and
    ``measurement_messages`` (this step), ``floats`` (cumulative), ``sensed`` (cumulative
    measurements taken), ``above_background`` (this step's reading exceeded 3 noise s.d.
    of a zero signal).
    """

    scenario: Scenario
    _num_agents: int = eqx.field(static=True)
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
    fusion: decentralized.FusionScheme = eqx.field(static=True)
    world: PuffPlume | None
    world_sensor: AbstractSensor | None
    world_substeps: int = eqx.field(static=True)
    world_spin_up: int = eqx.field(static=True)

    def __init__(self, scenario: Scenario, num_agents: int = 5, max_steps: int = 300, *,
                 num_particles: int = 1024, communication: str = "full",
                 comm_range: float = 30.0, message_loss: float = 0.0, max_hops: int = 1,
                 max_speed: float = 2.0,
                 action_mode: str = "discrete", belief_updates: bool = True,
                 start="downwind", filter_options: tuple = (), world: PuffPlume | None = None,
                 world_sensor: AbstractSensor | None = None, step_seconds: float = 1.0,
                 world_spin_up_s: float = 60.0):
        if not isinstance(scenario, Scenario):
            raise TypeError(f"`scenario` must be a Scenario, got {type(scenario).__name__}")
        self.scenario = scenario
        self._num_agents = check_positive_int("num_agents", num_agents)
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
            if start not in START_MODES:
                raise ValueError(f"unknown `start` {start!r}; one of {START_MODES} or [A, 2]")
            self.start, self.start_positions = start, None
        else:
            pos = jnp.asarray(start, jnp.result_type(float))
            if pos.shape != (self.num_agents, 2) or not bool(jnp.all(jnp.isfinite(pos))):
                raise ValueError(f"`start` must be finite positions [{self.num_agents}, 2], got "
                                 f"shape {pos.shape}")
            self.start, self.start_positions = "fixed", pos
        if world is not None and not isinstance(world, PuffPlume):
            raise TypeError(f"`world` must be a PuffPlume or None, got {type(world).__name__}")
        if world_sensor is not None and not isinstance(world_sensor, AbstractSensor):
            raise TypeError(f"`world_sensor` must be an AbstractSensor, got "
                            f"{type(world_sensor).__name__}")
        if world is not None and world_sensor is None:
            world_sensor = (scenario.sensor.base if isinstance(scenario.sensor, IntermittentSensor)
                            else scenario.sensor)
        self.world, self.world_sensor = world, world_sensor
        if world is None:
            self.world_substeps = self.world_spin_up = 0
        else:
            self.world_substeps = world.steps_for(step_seconds, name="step_seconds")
            self.world_spin_up = world.steps_for(world_spin_up_s, name="world_spin_up_s",
                                                 allow_zero=True)
        # Built once: the measurement-sharing scheme the agents' filters are updated with.
        self.fusion = decentralized.measurement_sharing(
            self.scenario, max_hops=self.max_hops,
            max_batch=1 if self.communication == "none" else None, **dict(self.filter_options))

    # -- API ---------------------------------------------------------------------------------
    @property
    def agents(self) -> tuple[str, ...]:
        return tuple(f"agent_{i}" for i in range(self._num_agents))

    @property
    def num_agents(self) -> int:
        """``A``, the number of agents."""
        return self._num_agents

    @property
    def obs_size(self) -> int:
        """Length of one agent's observation vector."""
        return 14 + 3 * (self.num_agents - 1)

    @property
    def capacity(self) -> int:
        """Measurement-log capacity of each filter: every measurement of an episode fits."""
        per_step = 1 if self.communication == "none" else self.num_agents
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

    def initial_positions(self, key: PRNGKey) -> Array:
        """Start positions ``[A, 2]`` (m) according to ``start``."""
        lo, hi = self.scenario.prior.lo, self.scenario.prior.hi
        if self.start == "fixed":
            return self.start_positions
        if self.start == "random":
            return jax.random.uniform(key, (self.num_agents, 2), minval=lo, maxval=hi)
        # A line 5 % of the domain in from an edge: downwind / upwind edges run crosswind,
        # the crosswind edge runs downwind.
        direction = getattr(self.scenario.plume, "wind_direction", 0.0)
        wind = jnp.array([jnp.cos(direction), jnp.sin(direction)])
        cross = jnp.array([-wind[1], wind[0]])
        normal, along = {"downwind": (wind, cross), "upwind": (-wind, cross),
                         "crosswind": (-cross, wind)}[self.start]
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        edge = centre + 0.9 * half * normal
        offsets = jnp.linspace(-0.4, 0.4, self.num_agents) if self.num_agents > 1 else jnp.zeros(1)
        return jnp.clip(edge + offsets[:, None] * (hi - lo) * along, lo, hi)

    def reset(self, key: PRNGKey, source: SourceParams | None = None):
        """Start an episode: a source from the prior (or ``source``) and fresh filters.

        Returns:
            ``(obs, state)``.
        """
        key_src, key_pos, key_filters, key_links = jax.random.split(key, 4)
        if source is None:
            source = SourceParams(*(v[0] for v in self.scenario.prior.sample(key_src, 1)))
        else:
            source = SourceParams(*(jnp.asarray(v, jnp.result_type(float)) for v in source))
        dtype = jnp.result_type(float)  # float32, or float64 under JAX_ENABLE_X64
        positions = self.initial_positions(key_pos).astype(dtype)
        a = self.num_agents
        team = self.fusion.init(key_filters, a, self.num_particles, self.capacity)
        deployed = jnp.broadcast_to(positions[None], (a, a, 2))
        zeros_f, zeros_i = jnp.zeros(a, dtype), jnp.zeros(a, jnp.int32)
        world = None
        if self.world is not None:  # its own stream: the model world's draws stay as they were
            key_init, key_spin = jax.random.split(jax.random.fold_in(key, 1))
            world = self.world.advance(key_spin, self.world.init(key_init, source),
                                       self.world_spin_up)
        state = PlumeSearchState(
            source, positions, team.filters, zeros_f, zeros_f, zeros_i,
            jnp.zeros((), jnp.int32), team.shared, self.adjacency(key_links, positions),
            deployed, deployed, jnp.zeros((a, a), jnp.int32), zeros_i, zeros_i, world)
        return self.get_obs(state), state

    def graph(self, positions: Array, alive: Array | None = None) -> decentralized.CommGraph:
        """The communication graph at ``positions[A, 2]`` (before message loss)."""
        a = self.num_agents
        if self.communication == "none":
            links = jnp.eye(a, dtype=bool)
        elif self.communication == "full":
            links = jnp.ones((a, a), bool)
        else:
            d = jnp.linalg.norm(positions[:, None] - positions[None], axis=-1)
            links = d <= self.comm_range
        return decentralized.comm_graph(links, self.message_loss, alive)

    def adjacency(self, key: PRNGKey, positions: Array) -> Array:
        """``[A, A]`` boolean: ``adj[i, j]`` = agent ``i`` receives agent ``j``'s message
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

    def _check_mask(self, name: str, mask):
        a = self.num_agents
        if mask is None:
            return jnp.ones((a,), bool)
        mask = jnp.asarray(mask)
        if mask.shape != (a,) or mask.dtype != jnp.bool_:
            raise ValueError(f"`{name}` must be a boolean [{a}] array, got {mask.dtype} "
                             f"{mask.shape}")
        return mask

    def step_env(self, key: PRNGKey, state: PlumeSearchState, actions: dict, *,
                 targets: Array | None = None, transmit: Array | None = None,
                 active: Array | None = None):
        """One step (no automatic reset).

        Args:
            key: PRNG key.
            state: the current state.
            actions: dict of moves (see ``action_space``).
            targets: optional ``[A, 2]`` targets (m) the agents announce this step (a
                planner's coordination messages, e.g. a :class:`Plan`'s); ``None``: nobody
                announces.
            transmit: optional ``[A]`` bool, which agents transmit this step (measurements
                and announcements); default all. A non-transmitting agent still senses and
                receives.
            active: optional ``[A]`` bool; an inactive agent neither moves, senses,
                transmits nor receives this step (its filter is unchanged). Default all.

        Returns:
            ``(obs, state, rewards, dones, infos)``.
        """
        actions = self.check_actions(actions)
        transmit = self._check_mask("transmit", transmit)
        active = self._check_mask("active", active)
        a = self.num_agents
        eye = jnp.eye(a, dtype=bool)
        key_noise, key_fusion, key_links = jax.random.split(key, 3)
        lo, hi = self.scenario.prior.lo, self.scenario.prior.hi
        dtype = state.positions.dtype
        velocity = jnp.where(active[:, None], self.actions_to_velocity(actions), 0.0)
        new_pos = jnp.clip(state.positions + velocity, lo, hi).astype(dtype)
        moved = jnp.linalg.norm(new_pos - state.positions, axis=-1)
        world = state.world
        if self.world is None:
            y = self.scenario.simulate(key_noise, state.source, new_pos).astype(dtype)
        else:  # the step's world time passes, then every agent reads it at once
            world = self.world.advance(jax.random.fold_in(key_noise, 1), world,
                                       self.world_substeps)
            conc = self.world.concentration(world, new_pos)
            y = self.world_sensor.sample(key_noise, conc).astype(dtype)
        sends = transmit & active

        # Announcements: on this step's realized links, drawn from the graph at the
        # positions the step started from; one message per link tried (lost or not).
        if targets is None:
            announced = jnp.zeros((a,), bool)
            targets = state.positions
        else:
            targets = jnp.asarray(targets, dtype)
            if targets.shape != (a, 2):
                raise ValueError(f"`targets` must be [{a}, 2] (m), got {targets.shape}")
            announced = sends
        tried = self.graph(state.positions, active).adjacency & ~eye & active[:, None]
        ann_msgs = jnp.sum(tried, axis=0).astype(jnp.int32) * announced
        heard = state.links & ~eye & announced[None, :] & active[:, None]
        t_new = state.step + 1
        heard_position = jnp.where(heard[..., None], state.positions[None], state.heard_position)
        heard_target = jnp.where(heard[..., None], targets[None], state.heard_target)
        heard_time = jnp.where(heard, t_new, state.heard_time)
        own = eye[..., None]
        heard_position = jnp.where(own, new_pos[:, None], heard_position)
        heard_time = jnp.where(eye, t_new, heard_time)

        # Measurements: i hears j only if j transmits; an inactive agent is down this step.
        base = self.graph(new_pos, active)
        graph = base._replace(adjacency=base.adjacency & (sends[None, :] | eye))
        if self.belief_updates:
            team = decentralized.Team(state.filters, state.sharing, state.step)
            team, team_info = self.fusion.step(key_fusion, team, graph, new_pos, y)
            filters, sharing = team.filters, team.shared
            gain, sent = team_info.filters.information_gain, team_info.messages
            gain = jnp.where(active, gain, 0.0)
        else:  # a bare world: every agent transmits its measurement on each of its links
            filters, sharing = state.filters, state.sharing
            gain = jnp.zeros(a, dtype)
            off = graph.adjacency & ~eye & active[:, None]
            sent = jnp.sum(off, axis=0).astype(jnp.int32) * sends
        floats = sent * FLOATS_PER_MEASUREMENT + ann_msgs * FLOATS_PER_ANNOUNCEMENT

        new_state = PlumeSearchState(
            state.source, new_pos, filters, jnp.where(active, y, state.last_measurement),
            (state.distance + moved).astype(dtype), state.messages + sent + ann_msgs, t_new,
            sharing, self.adjacency(key_links, new_pos), heard_position, heard_target,
            heard_time, state.floats + floats, state.sensed + active.astype(jnp.int32), world)
        obs = self.get_obs(new_state)
        done = new_state.step >= self.max_steps
        rewards = {ag: gain[i] for i, ag in enumerate(self.agents)}
        dones = {ag: done for ag in self.agents} | {"__all__": done}
        noise0 = self.scenario.sensor.noise_std(jnp.zeros((), dtype))
        infos = {"information_gain": gain, "estimate_error": self.estimate_error(new_state),
                 "distance": new_state.distance, "messages": new_state.messages,
                 "measurement_messages": sent, "announcements": ann_msgs,
                 "floats": new_state.floats, "sensed": new_state.sensed,
                 "above_background": (y > 3 * noise0) & active}
        return obs, new_state, rewards, dones, infos

    def estimate_error(self, state: PlumeSearchState) -> Array:
        """``[A]`` distance (m) between each agent's belief mean and the true source (a
        metric of the environment's; planners never see it)."""
        means = jax.vmap(lambda f: f.belief.mean())(state.filters)
        truth = jnp.stack([state.source.x, state.source.y])
        return jnp.linalg.norm(means[:, :2] - truth, axis=-1)

    def agent_views(self, state: PlumeSearchState) -> AgentView:
        """What each agent knows (leading agent axis): the only input of a planner.

        Raises:
            TypeError: ``state`` is not a ``PlumeSearchState``.
            ValueError: ``state`` belongs to an env with another number of agents.
        """
        if not isinstance(state, PlumeSearchState):
            raise TypeError(f"`state` must be a PlumeSearchState, got {type(state).__name__}")
        a = self.num_agents
        got = state.filters.belief.log_weights.shape[-2]
        if state.positions.shape[-2:] != (a, 2) or got != a or state.links.shape[-1] != a:
            raise ValueError(f"`state` is not a state of this env ({a} agents): positions "
                             f"{state.positions.shape}, {got} beliefs")
        age = state.step - state.heard_time
        return AgentView(state.filters, state.positions,
                         jnp.broadcast_to(state.step, (a,)).astype(jnp.int32),
                         state.last_measurement, state.heard_position, state.heard_target,
                         age.astype(jnp.int32), state.links, self.scenario, self.max_speed)

    def get_obs(self, state: PlumeSearchState) -> dict[str, Array]:
        """Per-agent observation vectors (see the class docstring), built from the views."""
        view = self.agent_views(state)
        beliefs = view.belief
        means = jax.vmap(lambda b: b.mean())(beliefs)
        covs = jax.vmap(lambda b: b.cov())(beliefs)
        iu = jnp.triu_indices(3)
        tri = covs[:, iu[0], iu[1]]
        ess = jax.vmap(lambda b: b.ess())(beliefs) / self.num_particles
        entropy = posterior_entropy(covs)
        out = {}
        for i, agent in enumerate(self.agents):
            others = jnp.delete(view.teammate_position[i], i, axis=0,
                                assume_unique_indices=True)
            rel = (others - view.position[i]).reshape(-1)
            age = jnp.delete(view.teammate_age[i], i, assume_unique_indices=True)
            out[agent] = jnp.concatenate([
                view.position[i], view.last_measurement[i:i + 1], means[i], tri[i],
                ess[i:i + 1], entropy[i:i + 1], rel, age / self.max_steps]).astype(jnp.float32)
        return out

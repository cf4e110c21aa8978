"""Hybrid information-driven MARL: a learner picks high-level decisions, a heuristic moves.

The position paper's second half (§IV-A, Conclusion): "RL for high-level decision-making and
information-based heuristics for determining agent motion", cooperation "facilitated solely
through communication triggered by specific actions". :class:`HybridPlumeSearch` wraps a
:class:`~infomarl.envs.PlumeSearch` as a :class:`~infomarl.envs.MultiAgentEnv` whose
per-agent action is a discrete *decision* that lasts ``macro_steps`` low-level steps:

====================  =======  =======  ==========================================
decision              moves    senses   transmits (measurements + announced target)
====================  =======  =======  ==========================================
``FOLLOW`` (0)        yes [1]  yes      no
``HOLD`` (1)          no       yes      no
``COMMUNICATE`` (2)   yes [1]  yes      yes, over the links in range
``QUIET`` (3)         no       no       no (nor receives: the agent is powered down)
====================  =======  =======  ==========================================

[1] by the information heuristic, from the agent's own view (``agent_views``); the
heuristic's sequential coordination uses only targets announced by teammates that
``COMMUNICATE``. The base env's measurement sharing is driven by these decisions: without any
``COMMUNICATE``, no agent's filter ever receives a teammate's measurement.

The reward (:class:`HybridRewardConfig`) is computed by the environment, which knows the true
source; the agents never observe it: information gain, minus the source-estimate error, minus
energy (motion, sensing, transmission) and exposure (transmission and motion, the "low
profile" term), with a schedule that weights information while the posterior is wide and the
costs as it concentrates, so that a confident agent learns to stop moving and talking.

Train it with the existing learner: ``vm3ac.make_train(config, HybridPlumeSearch(...))``
(the filters and the heuristic run inside the learner's jitted scan), or
``infomarl train hybrid --algo vm3ac|masac``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infomarl._validation import is_concrete
from infomarl.envs.base import Box, Discrete, MultiAgentEnv, stack_actions
from infomarl.envs.plume_search import PlumeSearch, PlumeSearchState
from infomarl.policies.heuristics import Heuristic, check_plan, info_gain_motion
from infomarl.types import Array, PRNGKey

__all__ = ["FOLLOW", "HOLD", "COMMUNICATE", "QUIET", "DECISIONS", "SCHEDULES", "GAIN_MEASURES",
           "HybridRewardConfig", "HybridState", "HybridPlumeSearch", "decision_masks",
           "normalized_entropy"]

FOLLOW, HOLD, COMMUNICATE, QUIET = 0, 1, 2, 3
#: Decision names, indexed by action.
DECISIONS = ("follow", "hold", "communicate", "quiet")
SCHEDULES = ("entropy", "constant")
#: What the reward's information term counts (``HybridRewardConfig.gain``).
GAIN_MEASURES = ("entropy", "filter")
OBS_SIZE = 8 + len(DECISIONS)


@dataclass(frozen=True)
class HybridRewardConfig:
    """The hybrid reward of one agent over one macro step; every weight is >= 0.

    ``r = s_info * information * gain - error * e - s_cost * (energy * E + exposure * X)``

    with, over the macro step: ``gain`` the agent's own information gain (nats) as
    ``gain`` says; ``e`` the distance (m) from the agent's estimate (belief mean)
    to the true source at the macro step's end; ``E = move_energy * distance (m) +
    sense_energy * measurements + transmit_energy * messages`` (energy units); ``X =
    move_exposure * distance (m) + transmit_exposure * messages`` (exposure units). The
    schedule ``"entropy"`` sets ``s_info = h`` and ``s_cost = 1 - h`` with ``h`` the agent's
    normalized posterior entropy at the macro step's start (:func:`normalized_entropy`: 1 at
    the prior, 0 at ``confident_sd``), so information dominates early and costs once the
    agent is confident; ``"constant"`` sets both to 1.

    ``gain="filter"`` (default) counts the sum of the filter's per-update
    ``information_gain`` (``UpdateInfo``, the KL of each update), the direct reading of the
    position paper. ``gain="entropy"`` counts the drop of the agent's posterior entropy over
    the macro step: the Gaussian entropy of its belief covariance (nats), clipped to the range
    between the prior and ``confident_sd`` that the schedule uses, so an episode's total is
    at most that range (9.7 nats in the default scenario). Both are in nats. Under ``FOLLOW``
    in the default task (48 releases) they average alike, 7.3 (filter) and 6.8 (entropy)
    nats per agent and episode, but the filter's estimate from 128 particles has rare spikes
    of tens of nats on one update (99 nats measured, where the whole posterior holds under
    10 above the floor): per episode its sd is 8.7 nats against 4.0 and its largest total 103
    nats against 9.7. The spread of episode returns drops less, 4.9 to 4.1: the releases
    differ.

    Attributes:
        information: reward per nat of information gain.
        error: reward per m of estimate error (subtracted).
        energy: reward per energy unit (subtracted).
        exposure: reward per exposure unit (subtracted).
        move_energy: energy per m moved.
        sense_energy: energy per measurement taken.
        transmit_energy: energy per message sent (one per link, lost or not).
        move_exposure: exposure per m moved.
        transmit_exposure: exposure per message sent.
        schedule: ``"entropy"`` or ``"constant"``.
        confident_sd: position s.d. (m) at which the normalized entropy reaches 0.
        gain: ``"entropy"`` or ``"filter"`` (``GAIN_MEASURES``), see above.
    """

    information: float = 1.0
    error: float = 0.02
    energy: float = 1.0
    exposure: float = 1.0
    move_energy: float = 0.01
    sense_energy: float = 0.01
    transmit_energy: float = 0.02
    move_exposure: float = 0.005
    transmit_exposure: float = 0.03
    schedule: str = "entropy"
    confident_sd: float = 1.0
    gain: str = "filter"

    def __post_init__(self):
        for name, value in asdict(self).items():
            if name in ("schedule", "gain"):
                continue
            if (isinstance(value, bool) or not isinstance(value, int | float)
                    or not math.isfinite(value) or value < 0):
                raise ValueError(f"`{name}` must be a finite number >= 0, got {value!r}")
        if self.confident_sd <= 0:
            raise ValueError(f"`confident_sd` must be > 0, got {self.confident_sd!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"unknown `schedule` {self.schedule!r}; choose from {SCHEDULES}")
        if self.gain not in GAIN_MEASURES:
            raise ValueError(f"unknown `gain` {self.gain!r}; choose from {GAIN_MEASURES}")


class HybridState(NamedTuple):
    """State of a hybrid episode (a pytree).

    Attributes:
        base: the low-level ``PlumeSearchState`` (holds the hidden source).
        decision: ``[A]`` int32, each agent's last decision (``-1`` before the first).
        gain: ``[A]`` information gain of the last macro step (nats, the reward's measure).
        energy: ``[A]`` energy spent this episode.
        exposure: ``[A]`` exposure this episode.
        macro_step: macro steps taken (int32).
    """

    base: PlumeSearchState
    decision: Array
    gain: Array
    energy: Array
    exposure: Array
    macro_step: Array


def decision_masks(decisions: Array) -> tuple[Array, Array, Array]:
    """``(moves, transmit, active)``, each ``[A]`` bool, of decisions ``[A]``."""
    decisions = jnp.asarray(decisions)
    moves = (decisions == FOLLOW) | (decisions == COMMUNICATE)
    return moves, decisions == COMMUNICATE, decisions != QUIET


def _gaussian_entropy(cov: Array) -> Array:
    return 0.5 * jnp.linalg.slogdet(2 * jnp.pi * jnp.e * (cov + 1e-9 * jnp.eye(3)))[1]


def normalized_entropy(cov: Array, prior_entropy: Array, floor_entropy: Array) -> Array:
    """``clip((H(cov) - H_floor) / (H_prior - H_floor), 0, 1)`` with ``H`` the Gaussian entropy
    (nats) of a ``[..., 3, 3]`` belief covariance: 1 at the prior, 0 at the floor."""
    h = _gaussian_entropy(cov)
    return jnp.clip((h - floor_entropy) / (prior_entropy - floor_entropy), 0.0, 1.0)


class HybridPlumeSearch(MultiAgentEnv):
    """The high-level decision layer over :class:`~infomarl.envs.PlumeSearch`.

    Args:
        base: the low-level env (discrete moves, ``belief_updates=True``). Its communication
            mode and message loss are the radio's reach; only ``COMMUNICATE`` transmits.
        heuristic: the motion heuristic of ``FOLLOW`` and ``COMMUNICATE`` (default
            :func:`~infomarl.policies.heuristics.info_gain_motion`).
        macro_steps: low-level steps per decision (>= 1).
        reward: the :class:`HybridRewardConfig`.

    Observations (per agent, float32 ``[12]``), from the agent's view only: normalized
    posterior entropy ``h``, ``log10`` of the position-covariance trace (m^2), ESS / N, last
    macro step's information gain (nats, as the reward's ``gain`` counts it), energy and
    exposure spent this episode (the units of :class:`HybridRewardConfig`), fraction of
    teammates in range now, time left (fraction of the episode), and the previous decision
    one-hot (4).
    Rewards: :class:`HybridRewardConfig` per agent. Infos (arrays ``[A]``): per macro step
    ``information_gain`` (nats, the filter's sum whatever the reward counts),
    ``estimate_error`` (m, end of the macro step), and cumulative over the episode
    ``energy``, ``exposure``, ``messages``, ``distance`` (m),
    ``sensed``; ``steps`` (low-level steps taken).
    """

    base: PlumeSearch
    heuristic: Heuristic = eqx.field(static=True)
    macro_steps: int = eqx.field(static=True)
    reward: HybridRewardConfig = eqx.field(static=True)

    def __init__(self, base: PlumeSearch, heuristic: Heuristic | None = None,
                 macro_steps: int = 5, reward: HybridRewardConfig | None = None):
        if not isinstance(base, PlumeSearch):
            raise TypeError(f"`base` must be a PlumeSearch, got {type(base).__name__}")
        if not base.belief_updates:
            raise ValueError("`base` must keep beliefs (belief_updates=True): decisions and "
                             "rewards read each agent's posterior")
        if base.action_mode != "discrete":
            raise ValueError("`base` must have action_mode='discrete' (the heuristic's moves)")
        if isinstance(macro_steps, bool) or not isinstance(macro_steps, int | np.integer) \
                or macro_steps < 1:
            raise ValueError(f"`macro_steps` must be an integer >= 1, got {macro_steps!r}")
        if base.max_steps % macro_steps:
            raise ValueError(f"`base.max_steps` ({base.max_steps}) must be a multiple of "
                             f"`macro_steps` ({macro_steps})")
        heuristic = info_gain_motion() if heuristic is None else heuristic
        if not isinstance(heuristic, Heuristic):
            raise TypeError(f"`heuristic` must be a Heuristic, got {type(heuristic).__name__}")
        reward = HybridRewardConfig() if reward is None else reward
        if not isinstance(reward, HybridRewardConfig):
            raise TypeError(f"`reward` must be a HybridRewardConfig, got "
                            f"{type(reward).__name__}")
        self.base, self.heuristic = base, heuristic
        self.macro_steps, self.reward = int(macro_steps), reward

    # -- API ---------------------------------------------------------------------------------
    @property
    def agents(self) -> tuple[str, ...]:
        return self.base.agents

    @property
    def num_macro_steps(self) -> int:
        """Decisions per episode: ``base.max_steps // macro_steps``."""
        return self.base.max_steps // self.macro_steps

    @property
    def obs_size(self) -> int:
        return OBS_SIZE

    def observation_space(self, agent: str) -> Box:
        self.base._check_agent(agent)
        return Box(-np.inf, np.inf, (OBS_SIZE,))

    def action_space(self, agent: str) -> Discrete:
        self.base._check_agent(agent)
        return Discrete(len(DECISIONS))

    def _entropy_bounds(self) -> tuple[Array, Array]:
        prior = self.base.scenario.prior
        lo, hi = np.asarray(prior.lo, float), np.asarray(prior.hi, float)
        var = np.concatenate([(hi - lo) ** 2 / 12.0, [float(prior.log_rate_std) ** 2]])
        sd = self.reward.confident_sd
        floor = np.array([sd ** 2, sd ** 2, (0.05 * float(prior.log_rate_std)) ** 2])
        h = lambda v: 0.5 * float(np.sum(np.log(2 * np.pi * np.e * v)))  # noqa: E731
        return jnp.asarray(h(var)), jnp.asarray(h(floor))

    def _entropy(self, base_state: PlumeSearchState) -> Array:
        covs = jax.vmap(lambda b: b.cov())(base_state.filters.belief)
        return normalized_entropy(covs, *self._entropy_bounds())

    def reset(self, key: PRNGKey, source=None):
        """Start an episode of the base env; returns ``(obs, state)``."""
        _, base = self.base.reset(key, source)
        a = self.base.num_agents
        dtype = base.positions.dtype
        zeros = jnp.zeros(a, dtype)
        state = HybridState(base, jnp.full(a, -1, jnp.int32), zeros, zeros, zeros,
                            jnp.zeros((), jnp.int32))
        return self.get_obs(state), state

    def check_decisions(self, actions: dict) -> Array:
        """Stack an actions dict into ``[A]`` int32 decisions (checked when concrete)."""
        arr = stack_actions(self, actions)
        if not jnp.issubdtype(arr.dtype, jnp.integer):
            raise TypeError(f"decisions must be integers 0..{len(DECISIONS) - 1}, got dtype "
                            f"{arr.dtype}")
        if is_concrete(arr):
            bad = np.asarray(arr)
            if np.any((bad < 0) | (bad >= len(DECISIONS))):
                raise ValueError(f"decisions must lie in 0..{len(DECISIONS) - 1} "
                                 f"{DECISIONS}, got {bad.tolist()}")
        arr = eqx.error_if(arr, (arr < 0) | (arr >= len(DECISIONS)),
                           "HybridPlumeSearch: a decision is outside 0..3")
        return arr.astype(jnp.int32)

    def low_level_step(self, key: PRNGKey, base: PlumeSearchState, decisions: Array):
        """One low-level step under fixed decisions ``[A]``: the heuristic plans from the
        agents' views (announcements heard only from teammates that ``COMMUNICATE``), then
        the base env steps with the decisions' motion, transmission and activity masks.

        Returns:
            ``(base_state, infos)`` of ``PlumeSearch.step_env``.
        """
        moves, transmit, active = decision_masks(decisions)
        key_plan, key_step = jax.random.split(key)
        a = self.base.num_agents
        eye = jnp.eye(a, dtype=bool)
        # What an agent can hear this step: a teammate that transmits, while both are up.
        heard = base.links & ((transmit & active)[None, :] | eye) & active[:, None]
        views = self.base.agent_views(base._replace(links=heard | eye))
        plan = check_plan(self.heuristic.plan(key_plan, views), a,
                          f"heuristic {self.heuristic.name!r}")
        acts = jnp.where(moves, plan.actions, 0)
        _, base, _, _, infos = self.base.step_env(
            key_step, base, dict(zip(self.agents, acts, strict=True)), targets=plan.targets,
            transmit=transmit, active=active)
        return base, infos

    def macro_step(self, key: PRNGKey, state: HybridState, decisions: Array):
        """One decision held for ``macro_steps`` low-level steps.

        Args:
            key: PRNG key.
            state: the current state.
            decisions: ``[A]`` int32 decisions.

        Returns:
            ``(state, reward[A], infos, trace)``: the new state, each agent's reward, the
            infos of :meth:`step_env`, and ``trace``, a dict of per-low-level-step ``[K, A]``
            arrays (``estimate_error`` m, ``information_gain`` nats) for metrics.
        """
        cfg = self.reward
        h = self._entropy(state.base)
        before = state.base

        def body(base, k):
            base, infos = self.low_level_step(k, base, decisions)
            return base, (infos["information_gain"], infos["estimate_error"])

        base, (gains, errors) = jax.lax.scan(body, state.base,
                                             jax.random.split(key, self.macro_steps))
        gain = filter_gain = jnp.sum(gains, axis=0)
        if cfg.gain == "entropy":
            h_prior, h_floor = self._entropy_bounds()
            gain = (h - self._entropy(base)) * (h_prior - h_floor)
        distance = base.distance - before.distance
        sensed = (base.sensed - before.sensed).astype(gain.dtype)
        messages = (base.messages - before.messages).astype(gain.dtype)
        energy = (cfg.move_energy * distance + cfg.sense_energy * sensed
                  + cfg.transmit_energy * messages)
        exposure = cfg.move_exposure * distance + cfg.transmit_exposure * messages
        error = errors[-1]
        if cfg.schedule == "entropy":
            s_info, s_cost = h, 1.0 - h
        else:
            s_info, s_cost = jnp.ones_like(h), jnp.ones_like(h)
        reward = (s_info * cfg.information * gain - cfg.error * error
                  - s_cost * (cfg.energy * energy + cfg.exposure * exposure))
        new = HybridState(base, decisions, gain, state.energy + energy,
                          state.exposure + exposure, state.macro_step + 1)
        infos = {"information_gain": filter_gain, "estimate_error": error, "energy": new.energy,
                 "exposure": new.exposure, "messages": base.messages.astype(gain.dtype),
                 "distance": base.distance, "sensed": base.sensed,
                 "steps": jnp.broadcast_to(base.step, gain.shape)}
        return new, reward, infos, {"estimate_error": errors, "information_gain": gains}

    def step_env(self, key: PRNGKey, state: HybridState, actions: dict):
        """One decision: ``macro_steps`` low-level steps, the reward, the next observation."""
        decisions = self.check_decisions(actions)
        new, reward, infos, _ = self.macro_step(key, state, decisions)
        done = new.base.step >= self.base.max_steps
        rewards = {ag: reward[i] for i, ag in enumerate(self.agents)}
        dones = {ag: done for ag in self.agents} | {"__all__": done}
        return self.get_obs(new), new, rewards, dones, infos

    def get_obs(self, state: HybridState) -> dict[str, Array]:
        """Per-agent observations (see the class docstring), from the agents' views only."""
        views = self.base.agent_views(state.base)
        covs = jax.vmap(lambda b: b.cov())(views.belief)
        h = normalized_entropy(covs, *self._entropy_bounds())
        trace = jnp.log10(covs[:, 0, 0] + covs[:, 1, 1] + 1e-9)
        ess = jax.vmap(lambda b: b.ess())(views.belief) / self.base.num_particles
        a = self.base.num_agents
        links = jnp.sum(views.links & ~jnp.eye(a, dtype=bool), axis=1) / max(a - 1, 1)
        left = 1.0 - views.time / self.base.max_steps
        prev = jax.nn.one_hot(state.decision, len(DECISIONS))  # -1 -> all zeros
        feats = jnp.concatenate([
            jnp.stack([h, trace, ess, state.gain, state.energy, state.exposure, links, left],
                      axis=-1), prev], axis=-1).astype(jnp.float32)
        return {ag: feats[i] for i, ag in enumerate(self.agents)}

"""Hybrid information-driven MARL: a learner picks high-level decisions, a heuristic moves.

The position paper's second half (§IV-A, Conclusion): "RL for high-level decision-making and
information-based heuristics for determining agent motion", cooperation "facilitated solely
through communication triggered by specific actions", and a confident agent that conserves
energy and keeps a low profile. :class:`HybridPlumeSearch` wraps a
:class:`~infomarl.envs.PlumeSearch` as a :class:`~infomarl.envs.MultiAgentEnv` whose
per-agent action is a discrete *decision* that lasts ``macro_steps`` low-level steps:

====================  =======  =======  ==========================================
decision              moves    senses   transmits (measurements + announcement)
====================  =======  =======  ==========================================
``FOLLOW`` (0)        yes [1]  yes      no
``HOLD`` (1)          no       yes      no
``COMMUNICATE`` (2)   yes [1]  yes      yes, over the links in range
``QUIET`` (3)         no       no       no (nor receives: the agent is powered down)
====================  =======  =======  ==========================================

[1] by the information heuristic, from the agent's own view (``agent_views``); the
heuristic's sequential coordination uses only targets announced by teammates that
``COMMUNICATE``. The base env's measurement sharing is driven by these decisions: without any
``COMMUNICATE``, no agent's filter ever receives a teammate's measurement. An announcement
also carries the sender's estimate (belief mean and position s.d.), which the receivers keep
(their ``teammate`` observations).

**Detection.** With ``detection_rate > 0`` every unit of exposure (metres moved, messages
sent) can reveal the agent: each low-level step an agent is revealed with probability
``1 - exp(-detection_rate * exposure of the step)``. A revealed agent is *lost*: from then on
it does nothing (its decisions act as ``QUIET``), its estimate stays where it was, and the
reward charges the ``loss`` price once.

The reward (:class:`HybridRewardConfig`) is computed by the environment, which knows the true
source; the agents never observe it. The default prices energy, exposure and losses at fixed
rates and counts the source-estimate error as a telescoped (potential-based) term, so that an
episode's return is, up to a constant of the release and a bounded information bonus, minus
the evaluation's objective (:meth:`HybridRewardConfig.objective`). The paper's reading —
information weighted by the posterior's normalized entropy ``h`` and costs by ``1 - h``, the
error charged at every decision — is :meth:`HybridRewardConfig.paper`.

Decision rules to compare a learner with (:mod:`infomarl.policies.hybrid`:
:class:`~infomarl.policies.hybrid.ConstantRule`, ``RandomRule``, ``ThresholdRule``) act on
the agents' observations only; the named tasks and their evaluations are in
:mod:`infomarl.experiments.hybrid`.

Train it with the existing learner: ``vm3ac.make_train(config, HybridPlumeSearch(...))``
(the filters and the heuristic run inside the learner's jitted scan; a batch of envs runs
its filters as one team, see :func:`~infomarl.inference.particle_filter.build_kernel`), or
``infomarl train hybrid --algo vm3ac|masac --task NAME``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infomarl._validation import is_concrete
from infomarl.envs.base import Box, Discrete, MultiAgentEnv, stack_actions
from infomarl.envs.plume_search import (
    PlumeSearch,
    PlumeSearchState,
    check_plan,
    posterior_entropy,
)
from infomarl.types import Array, PRNGKey

__all__ = ["FOLLOW", "HOLD", "COMMUNICATE", "QUIET", "DECISIONS", "SCHEDULES", "GAIN_MEASURES",
           "ERROR_TERMS", "OBS_FEATURES", "OBS_SIZE", "HybridRewardConfig", "HybridState",
           "HybridPlumeSearch", "decision_masks", "normalized_entropy"]

FOLLOW, HOLD, COMMUNICATE, QUIET = 0, 1, 2, 3
#: Decision names, indexed by action.
DECISIONS = ("follow", "hold", "communicate", "quiet")
#: How the reward weighs its terms over an episode (:class:`HybridRewardConfig`).
#: ``"paper"`` and ``"entropy"`` are one schedule (the latter its former name).
SCHEDULES = ("fixed", "paper", "entropy", "constant")
#: What the reward's information term counts (``HybridRewardConfig.gain``).
GAIN_MEASURES = ("entropy", "filter")
#: How the reward charges the estimate error (``HybridRewardConfig.error_term``).
ERROR_TERMS = ("telescoped", "terminal", "level")
#: The per-agent observation, in order (see :class:`HybridPlumeSearch`), then the previous
#: decision one-hot.
OBS_FEATURES = ("entropy", "log_sd", "ess", "gain", "energy", "exposure", "in_range",
                "time_left", "detections", "heard_age", "team_log_sd", "disagreement",
                "alive")
OBS_SIZE = len(OBS_FEATURES) + len(DECISIONS)
_FEATURE = {name: i for i, name in enumerate(OBS_FEATURES)}


@dataclass(frozen=True)
class HybridRewardConfig:
    """The hybrid reward of one agent over one macro step; every weight is >= 0.

    ``r = s_info * information * gain - error * err - s_cost * (energy * E + exposure * X
    + loss * L)``

    over the macro step, with ``gain`` the agent's information gain (nats, as ``gain`` says);
    ``E = move_energy * distance (m) + sense_energy * measurements + transmit_energy *
    messages`` (energy units); ``X = move_exposure * distance (m) + transmit_exposure *
    messages`` (exposure units); ``L`` 1 if the agent was lost (detected) in the macro step;
    and ``err`` the estimate error term (m; the distance from the agent's belief mean to the
    true source) as ``error_term`` says: ``"telescoped"`` its increase over the macro step
    (an episode's sum is the final error less the initial one, a potential-based term),
    ``"terminal"`` the final error, charged once at the last decision, ``"level"`` the error
    at the macro step's end, charged at every decision.

    ``schedule="fixed"`` (default) sets ``s_info = s_cost = 1``: fixed prices, so that the
    return ranks policies as :meth:`objective` does. ``schedule="paper"`` (also its former
    name ``"entropy"``) is the position paper's reading: ``s_info = h`` and ``s_cost = 1 -
    h`` with ``h`` the agent's normalized posterior entropy at the macro step's start
    (:func:`normalized_entropy`: 1 at the prior, 0 at ``confident_sd``), so information
    dominates early and costs once the agent is confident; costs charged while ``h`` is high
    are almost free, which is why it can rank a policy first that the evaluation finds
    dominated. ``"constant"``: both weights 1 with whatever ``error_term`` says (the former
    ``"constant"`` schedule with ``error_term="level"``). :meth:`paper` gives the whole
    faithful configuration.

    ``gain="entropy"`` (default) counts the drop of the agent's posterior entropy over the
    macro step: the Gaussian entropy of its belief covariance (nats), clipped to the range
    between the prior and ``confident_sd``, so an episode's total is at most that range
    (9.7 nats in the default scenario): a bounded information term. ``gain="filter"`` counts
    the sum of the filter's per-update ``information_gain`` (the KL of each update), the
    direct reading of the paper; from a small particle cloud it has rare spikes of tens of
    nats on one update.

    Attributes:
        information: reward per nat of information gain.
        error: reward per m of the error term (subtracted).
        energy: reward per energy unit (subtracted).
        exposure: reward per exposure unit (subtracted).
        loss: reward per agent lost to detection (subtracted once).
        move_energy: energy per m moved.
        sense_energy: energy per measurement taken.
        transmit_energy: energy per message sent (one per link, lost or not).
        move_exposure: exposure per m moved.
        transmit_exposure: exposure per message sent.
        schedule: one of :data:`SCHEDULES`.
        error_term: one of :data:`ERROR_TERMS`.
        confident_sd: position s.d. (m) at which the normalized entropy reaches 0.
        gain: one of :data:`GAIN_MEASURES`.
    """

    information: float = 0.1
    error: float = 1.0
    energy: float = 1.0
    exposure: float = 1.0
    loss: float = 5.0
    move_energy: float = 0.01
    sense_energy: float = 0.01
    transmit_energy: float = 0.02
    move_exposure: float = 0.005
    transmit_exposure: float = 0.03
    schedule: str = "fixed"
    error_term: str = "telescoped"
    confident_sd: float = 1.0
    gain: str = "entropy"

    def __post_init__(self):
        for name, value in asdict(self).items():
            if name in ("schedule", "gain", "error_term"):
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
        if self.error_term not in ERROR_TERMS:
            raise ValueError(f"unknown `error_term` {self.error_term!r}; choose from "
                             f"{ERROR_TERMS}")

    @classmethod
    def paper(cls, **changes) -> HybridRewardConfig:
        """The position paper's reward, as the library first implemented it: information
        (the filter's KLs, 1 per nat) weighted by ``h``, the error at every decision
        (0.02 per m), energy and exposure weighted by ``1 - h``, no loss price."""
        cfg = cls(information=1.0, error=0.02, loss=0.0, schedule="paper",
                  error_term="level", gain="filter")
        return replace(cfg, **changes)

    @property
    def entropy_schedule(self) -> bool:
        """Whether the terms are weighted by ``h`` and ``1 - h`` (the paper's schedule)."""
        return self.schedule in ("paper", "entropy")

    def objective(self, final_error, energy, exposure, lost) -> Array:
        """The evaluation's scalarized objective of one agent (lower is better):
        ``error * final_error + energy * E + exposure * X + loss * lost`` at this config's
        prices, with the episode's totals; averaged over the agents it is the team's. Under
        ``schedule="fixed"`` with a telescoped or terminal error term an episode's return
        is ``-objective`` plus the initial error term (the same for every policy on a
        release) plus the information bonus."""
        return (self.error * jnp.asarray(final_error) + self.energy * jnp.asarray(energy)
                + self.exposure * jnp.asarray(exposure) + self.loss * jnp.asarray(lost))

    def costs(self, before, after):
        """Energy and exposure (``[A]``, their units) each agent spent between two
        ``PlumeSearch`` states of one episode: motion (m), measurements and messages at this
        config's prices."""
        moved = after.distance - before.distance
        sensed = (after.sensed - before.sensed).astype(moved.dtype)
        messages = (after.messages - before.messages).astype(moved.dtype)
        energy = (self.move_energy * moved + self.sense_energy * sensed
                  + self.transmit_energy * messages)
        return energy, self.move_exposure * moved + self.transmit_exposure * messages


class HybridState(NamedTuple):
    """State of a hybrid episode (a pytree).

    Attributes:
        base: the low-level ``PlumeSearchState`` (holds the hidden source).
        decision: ``[A]`` int32, each agent's last decision (``-1`` before the first).
        gain: ``[A]`` information gain of the last macro step (nats, the reward's measure).
        energy: ``[A]`` energy spent this episode.
        exposure: ``[A]`` exposure this episode.
        macro_step: macro steps taken (int32).
        alive: ``[A]`` bool, the agent can still act (not lost to detection, not out of
            energy).
        lost: ``[A]`` bool, the agent was lost to detection.
        heard_estimate: ``[A, A, 3]``: the estimate (x m, y m, log10 position s.d. m) agent
            ``i`` last heard ``j`` announce (the prior's before any; ``[i, i]`` its own).
        detections: ``[A]`` fraction of the agent's readings of the last macro step above
            background (3 noise s.d. of a zero signal).
    """

    base: PlumeSearchState
    decision: Array
    gain: Array
    energy: Array
    exposure: Array
    macro_step: Array
    alive: Array
    lost: Array
    heard_estimate: Array
    detections: Array


def decision_masks(decisions: Array) -> tuple[Array, Array, Array]:
    """``(moves, transmit, active)``, each ``[A]`` bool, of decisions ``[A]``."""
    decisions = jnp.asarray(decisions)
    moves = (decisions == FOLLOW) | (decisions == COMMUNICATE)
    return moves, decisions == COMMUNICATE, decisions != QUIET


def normalized_entropy(cov: Array, prior_entropy: Array, floor_entropy: Array) -> Array:
    """``clip((H(cov) - H_floor) / (H_prior - H_floor), 0, 1)`` with ``H`` the Gaussian entropy
    (nats) of a ``[..., 3, 3]`` belief covariance: 1 at the prior, 0 at the floor."""
    h = posterior_entropy(cov)
    return jnp.clip((h - floor_entropy) / (prior_entropy - floor_entropy), 0.0, 1.0)


def _estimates(filters) -> Array:
    """``[A, 3]``: each belief's mean (x, y, m) and log10 position s.d. (m)."""
    means = jax.vmap(lambda b: b.mean())(filters.belief)
    covs = jax.vmap(lambda b: b.cov())(filters.belief)
    sd = jnp.sqrt(jnp.maximum((covs[:, 0, 0] + covs[:, 1, 1]) / 2, 1e-12))
    return jnp.concatenate([means[:, :2], jnp.log10(sd)[:, None]], axis=-1)


class HybridPlumeSearch(MultiAgentEnv):
    """The high-level decision layer over :class:`~infomarl.envs.PlumeSearch`.

    Args:
        base: the low-level env (discrete moves, ``belief_updates=True``). Its communication
            mode and message loss are the radio's reach; only ``COMMUNICATE`` transmits.
        heuristic: the motion planner of ``FOLLOW`` and ``COMMUNICATE``: an object with
            ``name`` and ``plan(key, views) -> Plan`` (e.g.
            :func:`~infomarl.policies.heuristics.info_gain_motion`, the paper's information
            heuristic, which :func:`~infomarl.experiments.hybrid.make_hybrid_env` uses).
        macro_steps: low-level steps per decision (>= 1).
        reward: the :class:`HybridRewardConfig`.
        detection_rate: probability rate (per exposure unit) at which exposure reveals an
            agent, which is then lost (>= 0; 0: nobody is ever lost).
        energy_budget: energy (units of :class:`HybridRewardConfig`) each agent carries; an
            agent whose spending reaches it is down for the rest of the episode (it acts as
            ``QUIET``; its estimate stays). ``None``: unlimited.

    Observations (per agent, float32 ``[17]``, :data:`OBS_FEATURES` then the previous
    decision one-hot), from the agent's own view: normalized posterior entropy ``h``
    (clipped to [0, 1]); ``log10`` of the position s.d. (m, unclipped: the confidence signal
    that keeps resolving below ``confident_sd``); ESS / N; last macro step's information gain
    (nats, as the reward's ``gain`` counts it); energy and exposure spent this episode (the
    units of :class:`HybridRewardConfig`); fraction of teammates in range now; time left
    (fraction of the episode); fraction of its readings above background in the last macro
    step; steps since it last heard any teammate (fraction of the episode); the mean of the
    teammates' last announced ``log10`` s.d.; their disagreement with its estimate (the mean
    over teammates of ``log10(1 + |m_i - m_j| / sqrt(sd_i^2 + sd_j^2))`` with the last
    announced means and s.d.s); whether it is alive (1) or lost (0).
    Rewards: :class:`HybridRewardConfig` per agent. Infos (arrays ``[A]``): per macro step
    ``information_gain`` (nats, the filter's sum whatever the reward counts),
    ``estimate_error`` (m, end of the macro step), and cumulative over the episode
    ``energy``, ``exposure``, ``messages``, ``distance`` (m), ``sensed``, ``lost`` (0/1,
    to detection), ``alive`` (0/1); ``steps`` (low-level steps taken).
    """

    base: PlumeSearch
    heuristic: object = eqx.field(static=True)
    macro_steps: int = eqx.field(static=True)
    reward: HybridRewardConfig = eqx.field(static=True)
    detection_rate: float = eqx.field(static=True)
    energy_budget: float | None = eqx.field(static=True)

    def __init__(self, base: PlumeSearch, heuristic,
                 macro_steps: int = 5, reward: HybridRewardConfig | None = None,
                 detection_rate: float = 0.0, energy_budget: float | None = None):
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
        if not callable(getattr(heuristic, "plan", None)) or not isinstance(
                getattr(heuristic, "name", None), str):
            raise TypeError(f"`heuristic` must be a planner with `name` and `plan(key, views)` "
                            f"(e.g. infomarl.policies.info_gain_motion()), got "
                            f"{type(heuristic).__name__}")
        reward = HybridRewardConfig() if reward is None else reward
        if not isinstance(reward, HybridRewardConfig):
            raise TypeError(f"`reward` must be a HybridRewardConfig, got "
                            f"{type(reward).__name__}")
        if (isinstance(detection_rate, bool) or not isinstance(detection_rate, int | float)
                or not math.isfinite(detection_rate) or detection_rate < 0):
            raise ValueError(f"`detection_rate` must be a finite number >= 0, got "
                             f"{detection_rate!r}")
        self.base, self.heuristic = base, heuristic
        self.macro_steps, self.reward = int(macro_steps), reward
        self.detection_rate = float(detection_rate)
        if energy_budget is not None and (
                isinstance(energy_budget, bool) or not isinstance(energy_budget, int | float)
                or not math.isfinite(energy_budget) or energy_budget <= 0):
            raise ValueError(f"`energy_budget` must be a finite number > 0 or None, got "
                             f"{energy_budget!r}")
        self.energy_budget = None if energy_budget is None else float(energy_budget)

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

    def _prior_estimate(self) -> Array:
        """``[3]``: the prior's mean position and log10 position s.d. (m)."""
        prior = self.base.scenario.prior
        lo, hi = jnp.asarray(prior.lo), jnp.asarray(prior.hi)
        sd = jnp.sqrt(jnp.mean((hi - lo) ** 2 / 12.0))
        return jnp.concatenate([(lo + hi) / 2, jnp.log10(sd)[None]])

    def reset(self, key: PRNGKey, source=None):
        """Start an episode of the base env; returns ``(obs, state)``."""
        _, base = self.base.reset(key, source)
        a = self.base.num_agents
        dtype = base.positions.dtype
        zeros = jnp.zeros(a, dtype)
        heard = jnp.broadcast_to(self._prior_estimate().astype(dtype), (a, a, 3))
        state = HybridState(base, jnp.full(a, -1, jnp.int32), zeros, zeros, zeros,
                            jnp.zeros((), jnp.int32), jnp.ones(a, bool), jnp.zeros(a, bool),
                            heard, zeros)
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

    def low_level_step(self, key: PRNGKey, base: PlumeSearchState, decisions: Array,
                       heard_estimate: Array | None = None, alive: Array | None = None,
                       spent: Array | None = None):
        """One low-level step under fixed decisions ``[A]``: the heuristic plans from the
        agents' views (announcements heard only from teammates that ``COMMUNICATE``), then
        the base env steps with the decisions' motion, transmission and activity masks, and
        exposure may reveal agents (``detection_rate``).

        Args:
            key: PRNG key.
            base: the low-level state.
            decisions: ``[A]`` int32.
            heard_estimate: ``[A, A, 3]`` the teammates' announced estimates (see
                :class:`HybridState`), updated where an announcement is heard; ``None``:
                not tracked.
            alive: ``[A]`` bool (default all); an agent that is not acts as ``QUIET``.
            spent: ``[A]`` energy spent before the step (default 0), against
                ``energy_budget``.

        Returns:
            ``(base_state, infos)`` of ``PlumeSearch.step_env``, with ``infos`` also holding
            ``heard_estimate`` (if tracked), ``alive`` and ``revealed`` (``[A]`` bool, lost
            to detection at this step) after the step, and the step's ``step_energy`` and
            ``step_exposure`` (``[A]``).
        """
        a = self.base.num_agents
        alive = jnp.ones(a, bool) if alive is None else alive
        moves, transmit, active = decision_masks(jnp.where(alive, decisions, QUIET))
        key_plan, key_step, key_detect = jax.random.split(key, 3)
        eye = jnp.eye(a, dtype=bool)
        # What an agent can hear this step: a teammate that transmits, while both are up.
        heard = base.links & ((transmit & active)[None, :] | eye) & active[:, None]
        views = self.base.agent_views(base._replace(links=heard | eye))
        plan = check_plan(self.heuristic.plan(key_plan, views), a,
                          f"heuristic {self.heuristic.name!r}")
        acts = jnp.where(moves, plan.actions, 0)
        before = _estimates(base.filters) if heard_estimate is not None else None
        _, new, _, _, infos = self.base.step_env(
            key_step, base, dict(zip(self.agents, acts, strict=True)), targets=plan.targets,
            transmit=transmit, active=active)
        infos = dict(infos)
        if heard_estimate is not None:
            # An announcement carries the sender's estimate at the step's start; the
            # diagonal is the agent's own estimate now.
            off = heard & ~eye
            heard_estimate = jnp.where(off[..., None], before[None], heard_estimate)
            own = _estimates(new.filters)
            heard_estimate = jnp.where(eye[..., None], own[:, None], heard_estimate)
            infos["heard_estimate"] = heard_estimate
        cfg = self.reward
        energy, exposure = cfg.costs(base, new)
        revealed = jnp.zeros(a, bool)
        if self.detection_rate > 0:
            revealed = alive & (jax.random.uniform(key_detect, (a,)) < -jnp.expm1(
                -self.detection_rate * exposure))
        alive = alive & ~revealed
        if self.energy_budget is not None:
            spent = jnp.zeros_like(energy) if spent is None else spent
            alive = alive & (spent + energy < self.energy_budget)
        infos.update(alive=alive, revealed=revealed, step_energy=energy,
                     step_exposure=exposure)
        return new, infos

    def macro_step(self, key: PRNGKey, state: HybridState, decisions: Array):
        """One decision held for ``macro_steps`` low-level steps.

        Args:
            key: PRNG key.
            state: the current state.
            decisions: ``[A]`` int32 decisions (a lost agent's acts as ``QUIET``).

        Returns:
            ``(state, reward[A], infos, trace)``: the new state, each agent's reward, the
            infos of :meth:`step_env`, and ``trace``, a dict of per-low-level-step ``[K, A]``
            arrays (``estimate_error`` m, ``information_gain`` nats, ``alive``) for metrics.
        """
        cfg = self.reward
        h = self._entropy(state.base)
        before = state.base
        error_before = self.base.estimate_error(before)

        def body(carry, k):
            base, heard, alive, lost, spent = carry
            base, infos = self.low_level_step(k, base, decisions, heard, alive, spent)
            carry = (base, infos["heard_estimate"], infos["alive"], lost | infos["revealed"],
                     spent + infos["step_energy"])
            return carry, (infos["information_gain"], infos["estimate_error"],
                           infos["above_background"], infos["alive"])

        (base, heard, alive, lost, _), (gains, errors, above, alives) = jax.lax.scan(
            body, (state.base, state.heard_estimate, state.alive, state.lost, state.energy),
            jax.random.split(key, self.macro_steps))
        gain = filter_gain = jnp.sum(gains, axis=0)
        if cfg.gain == "entropy":
            h_prior, h_floor = self._entropy_bounds()
            gain = (h - self._entropy(base)) * (h_prior - h_floor)
        energy, exposure = cfg.costs(before, base)
        lost_now = (lost & ~state.lost).astype(gain.dtype)
        error = errors[-1]
        last = state.macro_step + 1 >= self.num_macro_steps
        if cfg.error_term == "telescoped":
            error_cost = error - error_before
        elif cfg.error_term == "terminal":
            error_cost = jnp.where(last, error, 0.0)
        else:
            error_cost = error
        if cfg.entropy_schedule:
            s_info, s_cost = h, 1.0 - h
        else:
            s_info, s_cost = jnp.ones_like(h), jnp.ones_like(h)
        reward = (s_info * cfg.information * gain - cfg.error * error_cost
                  - s_cost * (cfg.energy * energy + cfg.exposure * exposure
                              + cfg.loss * lost_now))
        detections = jnp.mean(above, axis=0).astype(gain.dtype)
        new = HybridState(base, jnp.where(state.alive, decisions, QUIET), gain,
                          state.energy + energy, state.exposure + exposure,
                          state.macro_step + 1, alive, lost, heard, detections)
        infos = {"information_gain": filter_gain, "estimate_error": error, "energy": new.energy,
                 "exposure": new.exposure, "messages": base.messages.astype(gain.dtype),
                 "distance": base.distance, "sensed": base.sensed,
                 "lost": lost.astype(gain.dtype), "alive": alive.astype(gain.dtype),
                 "steps": jnp.broadcast_to(base.step, gain.shape)}
        return new, reward, infos, {"estimate_error": errors, "information_gain": gains,
                                    "alive": alives}

    def step_env(self, key: PRNGKey, state: HybridState, actions: dict):
        """One decision: ``macro_steps`` low-level steps, the reward, the next observation."""
        decisions = self.check_decisions(actions)
        new, reward, infos, _ = self.macro_step(key, state, decisions)
        done = new.base.step >= self.base.max_steps
        rewards = {ag: reward[i] for i, ag in enumerate(self.agents)}
        dones = {ag: done for ag in self.agents} | {"__all__": done}
        return self.get_obs(new), new, rewards, dones, infos

    def observations(self, state: HybridState) -> Array:
        """``[A, 17]`` float32: every agent's observation (see the class docstring), from
        the agents' views only."""
        views = self.base.agent_views(state.base)
        covs = jax.vmap(lambda b: b.cov())(views.belief)
        h = normalized_entropy(covs, *self._entropy_bounds())
        own = _estimates(views.filters)
        log_sd = own[:, 2]
        ess = jax.vmap(lambda b: b.ess())(views.belief) / self.base.num_particles
        a = self.base.num_agents
        others = ~jnp.eye(a, dtype=bool)
        denom = max(a - 1, 1)
        links = jnp.sum(views.links & others, axis=1) / denom
        left = 1.0 - views.time / self.base.max_steps
        age = jnp.where(others, views.teammate_age, jnp.iinfo(jnp.int32).max)
        heard_age = (jnp.min(age, axis=1) if a > 1 else views.time) / self.base.max_steps
        mates = state.heard_estimate
        team_log_sd = jnp.sum(jnp.where(others, mates[..., 2], 0.0), axis=1) / denom
        var = (10.0 ** (2 * log_sd))[:, None] + 10.0 ** (2 * mates[..., 2])
        gap = jnp.linalg.norm(own[:, None, :2] - mates[..., :2], axis=-1) / jnp.sqrt(var)
        disagreement = jnp.sum(jnp.where(others, jnp.log10(1.0 + gap), 0.0), axis=1) / denom
        prev = jax.nn.one_hot(state.decision, len(DECISIONS))  # -1 -> all zeros
        feats = jnp.stack([h, log_sd, ess, state.gain, state.energy, state.exposure, links,
                           left, state.detections, heard_age, team_log_sd, disagreement,
                           state.alive.astype(h.dtype)], axis=-1)
        return jnp.concatenate([feats, prev], axis=-1).astype(jnp.float32)

    def get_obs(self, state: HybridState) -> dict[str, Array]:
        """Per-agent observations (see the class docstring), from the agents' views only."""
        feats = self.observations(state)
        return {ag: feats[i] for i, ag in enumerate(self.agents)}

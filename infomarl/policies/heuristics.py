"""Motion heuristics for a team in ``PlumeSearch``: information-driven, cost-only, random.

A planner sees the world only through :class:`~infomarl.envs.plume_search.AgentView` (what
each agent knows) and returns a :class:`Plan`: one move per agent (indices into
:data:`infomarl.envs.MOVES`) and, optionally, the targets the agents announce to their
teammates. A :class:`Heuristic` is ``(name, plan)``; ``heuristic.act(key, views)`` gives the
moves alone. Everything is pure and jittable. The source-seeking heuristics
(:mod:`infomarl.policies.seeking`) have the same shape on ``SourceSeeking``'s views.

The information heuristic coordinates by messages: agents choose one after another, and agent
``i`` takes into account the look-ahead targets of the agents before it *that reached it* over
this step's realized links (``views.links[i]``); with no communication or every message lost,
each agent plans alone. The env counts each announcement as a message (pass
``plan.targets`` to ``PlumeSearch.step_env``).

Your own planner plugs in the same way::

    def act(key, views):                      # views: AgentView, leading agent axis
        ...                                   # e.g. expected_information_gain(...)
        return actions                        # int32 [A]

    mine = planner("mine", act)               # a Heuristic; or per agent: per_agent(...)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from infomarl.envs.base import Plan
from infomarl.envs.plume_search import MOVES, AgentView, check_plan
from infomarl.inference.information import expected_information_gain
from infomarl.tree import take
from infomarl.types import Array, PRNGKey

__all__ = ["Plan", "Heuristic", "planner", "per_agent", "check_plan", "info_gain_motion",
           "cost_weight_motion", "random_motion", "team_actions_dict", "null_position"]

# The source-seeking heuristics live in ``infomarl.policies.seeking``; importing them from
# here still works for one release, with a DeprecationWarning.
_MOVED_TO_SEEKING = ("SeekingHeuristic", "infotaxis", "space_aware_infotaxis", "greedy",
                     "mean_distance", "random_walk")


def __getattr__(name: str):
    if name in _MOVED_TO_SEEKING:
        import warnings

        from infomarl.policies import seeking

        warnings.warn(f"infomarl.policies.heuristics.{name} moved to "
                      f"infomarl.policies.seeking.{name}; the old path goes in the next release",
                      DeprecationWarning, stacklevel=2)
        return getattr(seeking, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class Heuristic(NamedTuple):
    """A team motion policy.

    Attributes:
        name: short label (``"info"``, ``"cost"``, ``"random"``, or yours).
        plan: ``plan(key, views) -> Plan`` from the agents' views only.
    """

    name: str
    plan: Callable[[PRNGKey, AgentView], Plan]

    def act(self, key: PRNGKey, views: AgentView) -> Array:
        """``[A]`` int32 moves (the plan without its announcements)."""
        return self.plan(key, views).actions


def planner(name: str, act: Callable[[PRNGKey, AgentView], Array]) -> Heuristic:
    """A :class:`Heuristic` from a team planner ``act(key, views) -> actions[A]`` that
    announces nothing."""
    if not callable(act):
        raise TypeError(f"`act` must be callable, got {type(act).__name__}")
    return Heuristic(str(name), lambda key, views: Plan(act(key, views)))


def per_agent(name: str, act_one: Callable[[PRNGKey, AgentView], Array]) -> Heuristic:
    """A :class:`Heuristic` from a per-agent planner ``act_one(key, view_i) -> action``
    (scalar int), run for every agent with ``jax.vmap`` over the agent axis of the views."""
    if not callable(act_one):
        raise TypeError(f"`act_one` must be callable, got {type(act_one).__name__}")

    def act(key, views):
        keys = jax.random.split(key, views.num_agents)
        return jax.vmap(act_one, in_axes=(0, AgentView.in_axes()))(keys, views)

    return planner(name, act)


def _move_lengths(views: AgentView) -> Array:
    return jnp.linalg.norm(jnp.asarray(MOVES), axis=-1) * views.max_speed


def null_position(scenario) -> Array:
    """A measurement position (m) that carries no information for any source in the prior:
    far upwind of the domain (10^3 domain sizes), where the plume's mean signal is zero (the
    Gaussian plume) or underflows to zero (the isotropic one). The information heuristic puts
    a teammate it did not hear from there, so its slot in the joint set is inert."""
    lo, hi = scenario.prior.lo, scenario.prior.hi
    direction = getattr(scenario.plume, "wind_direction", 0.0)
    wind = jnp.array([jnp.cos(direction), jnp.sin(direction)])
    return (lo + hi) / 2 - 1e3 * jnp.max(hi - lo) * wind


def info_gain_motion(cost_weight: float = 0.0, *, horizon: float = 5.0,
                     num_outcomes: int = 32) -> Heuristic:
    """Move where the expected information gain, minus a movement cost, is largest.

    Agent ``i`` scores each of the 9 moves by the EIG (nats) under its own belief of a
    measurement at the look-ahead point ``position + horizon * move`` (``horizon`` in steps,
    so the look-ahead is ``horizon * max_speed`` m), *jointly* with the look-ahead points
    that agents ``0 .. i-1`` chose this step and announced to it over this step's links
    (sequential greedy maximisation of the joint EIG, so two agents do not chase the same
    information), minus ``cost_weight`` (nats per m) times the length of the move (m). It
    then takes one step of that move and announces its look-ahead point. A teammate whose
    announcement did not reach agent ``i`` is absent from its joint set (its slot holds
    :func:`null_position`), so without communication each agent plans alone.

    Args:
        cost_weight: nats per metre of movement (>= 0).
        horizon: look-ahead in steps (> 0).
        num_outcomes: Monte Carlo outcomes per candidate for continuous sensors.
    """
    if not (np.isfinite(cost_weight) and cost_weight >= 0):
        raise ValueError(f"`cost_weight` must be finite and >= 0, got {cost_weight!r}")
    if not (np.isfinite(horizon) and horizon > 0):
        raise ValueError(f"`horizon` must be finite and > 0, got {horizon!r}")

    def plan(key, views: AgentView) -> Plan:
        scenario = views.scenario
        lo, hi = scenario.prior.lo, scenario.prior.hi
        cost = cost_weight * _move_lengths(views)
        moves = jnp.asarray(MOVES)
        null = null_position(scenario).astype(views.position.dtype)
        num = views.num_agents
        chosen, actions = [], []
        keys = jax.random.split(key, num)
        for i in range(num):
            belief = take(views.belief, i)
            targets = jnp.clip(views.position[i] + horizon * views.max_speed * moves, lo, hi)
            if chosen:
                heard = views.links[i, :i]
                claimed = jnp.where(heard[:, None], jnp.stack(chosen), null)
                claimed = jnp.broadcast_to(claimed, (len(MOVES), i, 2))
                sets = jnp.concatenate([claimed, targets[:, None]], axis=1)
            else:
                sets = targets[:, None]
            eig = expected_information_gain(keys[i], belief, scenario, sets,
                                            num_outcomes, joint=True).eig
            best = jnp.argmax(eig - cost).astype(jnp.int32)
            actions.append(best)
            chosen.append(targets[best])
        return Plan(jnp.stack(actions), jnp.stack(chosen))

    return Heuristic("info", plan)


def cost_weight_motion(cost_weight: float = 0.1) -> Heuristic:
    """The cost-only baseline: head for the own current source estimate.

    Each agent picks the move minimising ``distance(next position, belief mean) +
    cost_weight * move length`` (m): it follows the estimate, but no information measure
    enters the decision (the cost-weight heuristic of the position paper's figure 3). It
    announces nothing.

    Args:
        cost_weight: weight of the move length against the distance to the estimate (>= 0).
    """
    if not (np.isfinite(cost_weight) and cost_weight >= 0):
        raise ValueError(f"`cost_weight` must be finite and >= 0, got {cost_weight!r}")

    def act(key, views: AgentView) -> Array:
        lo, hi = views.scenario.prior.lo, views.scenario.prior.hi
        means = jax.vmap(lambda b: b.mean()[:2])(views.belief)
        nxt = jnp.clip(views.position[:, None] + views.max_speed * jnp.asarray(MOVES)[None],
                       lo, hi)
        score = (jnp.linalg.norm(nxt - means[:, None], axis=-1)
                 + cost_weight * _move_lengths(views)[None])
        return jnp.argmin(score, axis=-1).astype(jnp.int32)

    return planner("cost", act)


def random_motion() -> Heuristic:
    """Uniformly random moves (stay or one of 8 directions), independently per agent."""

    def act(key, views: AgentView) -> Array:
        return jax.random.randint(key, (views.num_agents,), 0, len(MOVES)).astype(jnp.int32)

    return planner("random", act)


def team_actions_dict(env, actions: Array) -> dict[str, Array]:
    """``[A]`` actions -> the env's actions dict."""
    return {agent: actions[i] for i, agent in enumerate(env.agents)}

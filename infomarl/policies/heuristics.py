"""Motion heuristics for a team in ``PlumeSearch``: information-driven, cost-only, random.

Each heuristic is a :class:`Heuristic` whose ``act(key, env, state) -> actions[A]`` (discrete
move indices into :data:`infomarl.envs.MOVES`) is pure and jittable. Each agent decides from
its *own* belief and position; the information heuristic also uses the targets its teammates
have already announced this step (sequential greedy selection), which is the only
coordination it needs.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from infomarl.envs.plume_search import MOVES, PlumeSearch, PlumeSearchState
from infomarl.inference.information import expected_information_gain
from infomarl.types import Array, PRNGKey

__all__ = ["Heuristic", "info_gain_motion", "cost_weight_motion", "random_motion",
           "team_actions_dict"]


class Heuristic(NamedTuple):
    """A team motion policy.

    Attributes:
        name: short label (``"info"``, ``"cost"``, ``"random"``).
        act: ``act(key, env, state) -> [A]`` int32 move indices.
    """

    name: str
    act: Callable[[PRNGKey, PlumeSearch, PlumeSearchState], Array]


def _check_env(env) -> None:
    if not isinstance(env, PlumeSearch) or env.action_mode != "discrete":
        raise TypeError("heuristics drive a PlumeSearch with action_mode='discrete'")


def _move_lengths(env: PlumeSearch) -> Array:
    return jnp.linalg.norm(jnp.asarray(MOVES), axis=-1) * env.max_speed


def info_gain_motion(cost_weight: float = 0.0, *, horizon: float = 5.0,
                     num_outcomes: int = 32) -> Heuristic:
    """Move where the expected information gain, minus a movement cost, is largest.

    Agent ``i`` scores each of the 9 moves by the EIG (nats) under its own belief of a
    measurement at the look-ahead point ``position + horizon * move`` (``horizon`` in steps,
    so the look-ahead is ``horizon * max_speed`` m), *jointly* with the look-ahead points
    agents ``0 .. i-1`` already chose this step (sequential greedy maximisation of the joint
    EIG, so two agents do not chase the same information), minus ``cost_weight`` (nats per m)
    times the length of the move (m). It then takes one step of that move.

    Args:
        cost_weight: nats per metre of movement (>= 0).
        horizon: look-ahead in steps (> 0).
        num_outcomes: Monte Carlo outcomes per candidate for continuous sensors.
    """
    if not (np.isfinite(cost_weight) and cost_weight >= 0):
        raise ValueError(f"`cost_weight` must be finite and >= 0, got {cost_weight!r}")
    if not (np.isfinite(horizon) and horizon > 0):
        raise ValueError(f"`horizon` must be finite and > 0, got {horizon!r}")

    def act(key, env: PlumeSearch, state: PlumeSearchState) -> Array:
        _check_env(env)
        lo, hi = env.scenario.prior.lo, env.scenario.prior.hi
        cost = cost_weight * _move_lengths(env)
        moves = jnp.asarray(MOVES)
        chosen_targets, actions = [], []
        keys = jax.random.split(key, env.n_agents)
        for i in range(env.n_agents):
            belief = jax.tree.map(lambda v, i=i: v[i], state.filters.belief)
            targets = jnp.clip(state.positions[i] + horizon * env.max_speed * moves, lo, hi)
            if chosen_targets:
                claimed = jnp.broadcast_to(jnp.stack(chosen_targets), (len(MOVES),
                                                                        len(chosen_targets), 2))
                sets = jnp.concatenate([claimed, targets[:, None]], axis=1)
            else:
                sets = targets[:, None]
            eig = expected_information_gain(keys[i], belief, env.scenario, sets,
                                            num_outcomes, joint=True).eig
            best = jnp.argmax(eig - cost).astype(jnp.int32)
            actions.append(best)
            chosen_targets.append(targets[best])
        return jnp.stack(actions)

    return Heuristic("info", act)


def cost_weight_motion(cost_weight: float = 0.1) -> Heuristic:
    """The cost-only baseline: head for the own current source estimate.

    Each agent picks the move minimising ``distance(next position, belief mean) +
    cost_weight * move length`` (m): it follows the estimate, but no information measure
    enters the decision (the cost-weight heuristic of the position paper's figure 3).

    Args:
        cost_weight: weight of the move length against the distance to the estimate (>= 0).
    """
    if not (np.isfinite(cost_weight) and cost_weight >= 0):
        raise ValueError(f"`cost_weight` must be finite and >= 0, got {cost_weight!r}")

    def act(key, env: PlumeSearch, state: PlumeSearchState) -> Array:
        _check_env(env)
        lo, hi = env.scenario.prior.lo, env.scenario.prior.hi
        means = jax.vmap(lambda b: b.mean()[:2])(state.filters.belief)
        nxt = jnp.clip(state.positions[:, None] + env.max_speed * jnp.asarray(MOVES)[None],
                       lo, hi)
        score = (jnp.linalg.norm(nxt - means[:, None], axis=-1)
                 + cost_weight * _move_lengths(env)[None])
        return jnp.argmin(score, axis=-1).astype(jnp.int32)

    return Heuristic("cost", act)


def random_motion() -> Heuristic:
    """Uniformly random moves (stay or one of 8 directions), independently per agent."""

    def act(key, env: PlumeSearch, state: PlumeSearchState) -> Array:
        _check_env(env)
        return jax.random.randint(key, (env.n_agents,), 0, len(MOVES)).astype(jnp.int32)

    return Heuristic("random", act)


def team_actions_dict(env: PlumeSearch, actions: Array) -> dict[str, Array]:
    """``[A]`` actions -> the env's actions dict."""
    return {agent: actions[i] for i, agent in enumerate(env.agents)}

"""What the scripted runs share: one team decision and env step, and summary statistics."""

from __future__ import annotations

import math

import jax
import numpy as np

from infomarl.policies.heuristics import Plan, check_plan, team_actions_dict
from infomarl.types import PRNGKey

__all__ = ["plan_and_step", "mean_and_se", "binomial_se", "bootstrap_se", "wilson_interval"]


def plan_and_step(env, policy, key: PRNGKey, state, *, announce: bool):
    """One step of a team: ``policy.plan`` decides from ``env.agent_views(state)`` alone, then
    ``env.step_env`` moves the agents.

    Args:
        env: the env (``PlumeSearch`` or ``SourceSeeking``).
        policy: a planner with ``plan(key, views) -> Plan``.
        key: PRNG key of this step (split into the planner's and the env's).
        state: the env state.
        announce: hand the plan's announced targets to the env, which delivers them over the
            graph and counts them as messages (``PlumeSearch``); ``False`` for an env that
            counts announcements itself (``SourceSeeking``).

    Returns:
        ``env.step_env``'s ``(obs, state, rewards, dones, infos)``.
    """
    key_plan, key_step = jax.random.split(key)
    plan = policy.plan(key_plan, env.agent_views(state))
    name = f"policy {policy.name!r}"
    if announce:
        plan = check_plan(plan, env.num_agents, name)
        return env.step_env(key_step, state, team_actions_dict(env, plan.actions),
                            targets=plan.targets)
    actions = check_plan(plan.actions if isinstance(plan, Plan) else plan, env.num_agents,
                         name).actions
    return env.step_env(key_step, state, team_actions_dict(env, actions))


def mean_and_se(x) -> tuple[float, float]:
    """Sample mean of ``x`` and its standard error ``std(ddof=1) / sqrt(n)`` (``nan`` for
    fewer than two values)."""
    x = np.asarray(x, np.float64).ravel()
    se = float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else math.nan
    return float(x.mean()), se


def binomial_se(p: float, n: int) -> float:
    """Standard error ``sqrt(p (1 - p) / n)`` of a proportion ``p`` of ``n`` trials."""
    return math.sqrt(p * (1.0 - p) / n)


def wilson_interval(p: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a proportion ``p`` of ``n`` trials (95 % at ``z = 1.96``):
    unlike the normal interval it stays inside ``[0, 1]`` and is not empty at ``p = 0, 1``."""
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    spread = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - spread, centre + spread


def bootstrap_se(x, stat, num: int = 400, seed: int = 0) -> float:
    """Bootstrap standard error of ``stat(x)`` from ``num`` resamples with replacement (a
    fixed ``seed``: the same data give the same figure)."""
    x = np.asarray(x)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, (num, x.size))
    return float(np.std([stat(x[i]) for i in idx], ddof=1))

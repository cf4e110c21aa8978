"""Decision rules of the hybrid layer: the fixed and threshold policies a learner is compared
with.

The hybrid env itself (:class:`~infomarl.envs.hybrid.HybridPlumeSearch`: a learner or a rule
picks each agent's high-level decision, the information heuristic moves) lives in
:mod:`infomarl.envs.hybrid`; a rule sees exactly what a learner sees, the agents'
observations (:data:`~infomarl.envs.hybrid.OBS_FEATURES`), and returns one decision per
agent (``FOLLOW``, ``HOLD``, ``COMMUNICATE``, ``QUIET``)::

    from infomarl.policies.hybrid import COMMUNICATE, QUIET, ThresholdRule
    talk_then_rest = ThresholdRule([("log_sd", "<", 0.0, QUIET),      # s.d. < 1 m: rest
                                    ("detections", ">", 0.8, COMMUNICATE)])

The named tasks, rule families, tuning and the comparisons with the learners are in
:mod:`infomarl.experiments.hybrid`.
"""

from __future__ import annotations

import abc
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from infomarl.envs import hybrid as _env
from infomarl.envs.hybrid import COMMUNICATE, DECISIONS, FOLLOW, HOLD, OBS_FEATURES, QUIET
from infomarl.policies.heuristics import info_gain_motion
from infomarl.types import Array, PRNGKey

__all__ = ["FOLLOW", "HOLD", "COMMUNICATE", "QUIET", "DECISIONS", "OBS_FEATURES",
           "DecisionRule", "ConstantRule", "RandomRule", "ThresholdRule", "stack_rules"]

_ALIVE = OBS_FEATURES.index("alive")


class DecisionRule(eqx.Module):
    """A high-level policy of the hybrid layer: ``rule(key, obs[A, 17]) -> decisions[A]``
    int32, from the agents' observations only (:data:`OBS_FEATURES`), each agent deciding
    on its own row. Rules are pytrees: their thresholds are arrays, so one compiled rollout
    evaluates a stack of rules of one kind (:func:`stack_rules`) under ``jax.vmap``."""

    @abc.abstractmethod
    def __call__(self, key: PRNGKey, obs: Array) -> Array:
        """``decisions[A]`` int32 for observations ``obs[A, 17]``."""


class ConstantRule(DecisionRule):
    """Every agent always takes ``decision`` (e.g. always ``FOLLOW``: the heuristic alone)."""

    decision: Array

    def __init__(self, decision: int):
        if isinstance(decision, bool) or int(decision) not in range(len(DECISIONS)):
            raise ValueError(f"`decision` must be one of 0..{len(DECISIONS) - 1} {DECISIONS}, "
                             f"got {decision!r}")
        self.decision = jnp.asarray(decision, jnp.int32)

    def __call__(self, key, obs):
        return jnp.broadcast_to(self.decision, obs.shape[:1]).astype(jnp.int32)


class RandomRule(DecisionRule):
    """Each agent draws its decision from ``probs[4]`` anew at every decision."""

    logits: Array

    def __init__(self, probs=(0.25, 0.25, 0.25, 0.25)):
        probs = np.asarray(probs, float)
        if probs.shape != (len(DECISIONS),) or np.any(probs < 0) or not probs.sum() > 0:
            raise ValueError(f"`probs` must be {len(DECISIONS)} non-negative weights, got "
                             f"{probs.tolist()}")
        self.logits = jnp.log(jnp.asarray(probs / probs.sum(), jnp.float32))

    def __call__(self, key, obs):
        return jax.random.categorical(key, self.logits, shape=obs.shape[:1]).astype(jnp.int32)


class ThresholdRule(DecisionRule):
    """A priority list of threshold tests on the agent's observation: the first condition
    that holds gives the decision, else ``default``.

    A condition is one test ``(feature, ">" | "<", threshold, decision)`` or a conjunction
    ``([(feature, op, threshold), ...], decision)`` that holds when all its tests do; a test
    ``(f, ">", t)`` holds when ``obs[f] > t``. The feature ``"random"`` is a fresh uniform
    draw in [0, 1) per agent and decision (talking at a rate). Many hand rules are such
    lists; e.g. "``COMMUNICATE`` while the position s.d. is above 3 m, ``FOLLOW`` while it is
    above 0.3 m, then ``HOLD``"::

        ThresholdRule([("log_sd", "<", np.log10(0.3), HOLD),
                       ("log_sd", ">", np.log10(3.0), COMMUNICATE)], default=FOLLOW)

    and "answer a teammate who announced that it is lost, once confident"::

        ThresholdRule([([("log_sd", "<", np.log10(0.5)), ("team_log_sd", ">", 1.0)],
                        COMMUNICATE)])

    A lost or exhausted agent (``alive`` 0) acts as ``QUIET`` whatever the rule says.

    Args:
        conditions: conditions in priority order, as above; ``feature`` one of
            :data:`OBS_FEATURES` or ``"random"``. Rules to be stacked (:func:`stack_rules`)
            need as many conditions with as many tests each.
        default: the decision when no condition holds.
    """

    features: Array
    above: Array
    thresholds: Array
    decisions: Array
    default: Array

    def __init__(self, conditions, default: int = FOLLOW):
        names = (*OBS_FEATURES, "random")
        parsed = []
        for cond in conditions:
            if len(cond) == 4:
                tests, decision = [tuple(cond[:3])], cond[3]
            elif len(cond) == 2 and isinstance(cond[0], list | tuple):
                tests, decision = [tuple(t) for t in cond[0]], cond[1]
            else:
                raise ValueError(f"a condition is (feature, '>' or '<', threshold, decision) "
                                 f"or ([(feature, op, threshold), ...], decision), got {cond!r}")
            if not tests:
                raise ValueError("a condition needs at least one test")
            for test in tests:
                if len(test) != 3:
                    raise ValueError(f"a test is (feature, '>' or '<', threshold), got {test!r}")
                feature, op, threshold = test
                if feature not in names:
                    raise ValueError(f"unknown feature {feature!r}; choose from {names}")
                if op not in (">", "<"):
                    raise ValueError(f"a test's comparison must be '>' or '<', got {op!r}")
                if not math.isfinite(float(threshold)):
                    raise ValueError(f"a threshold must be finite, got {threshold!r}")
            if isinstance(decision, bool) or int(decision) not in range(len(DECISIONS)):
                raise ValueError(f"a decision must be one of 0..{len(DECISIONS) - 1}, got "
                                 f"{decision!r}")
            parsed.append((tests, int(decision)))
        if isinstance(default, bool) or int(default) not in range(len(DECISIONS)):
            raise ValueError(f"`default` must be one of 0..{len(DECISIONS) - 1}, got "
                             f"{default!r}")
        width = max((len(t) for t, _ in parsed), default=1)
        # Conjunctions padded with a test that always holds (random < 2).
        pad = ("random", "<", 2.0)
        rows = [tests + [pad] * (width - len(tests)) for tests, _ in parsed]
        shape = (len(parsed), width)
        self.features = jnp.asarray([[names.index(f) for f, _, _ in r] for r in rows],
                                    jnp.int32).reshape(shape)
        self.above = jnp.asarray([[op == ">" for _, op, _ in r] for r in rows],
                                 bool).reshape(shape)
        self.thresholds = jnp.asarray([[float(t) for _, _, t in r] for r in rows],
                                      jnp.float32).reshape(shape)
        self.decisions = jnp.asarray([d for _, d in parsed], jnp.int32).reshape(-1)
        self.default = jnp.asarray(default, jnp.int32)

    def __call__(self, key, obs):
        obs = jnp.asarray(obs, jnp.float32)
        chosen = jnp.broadcast_to(self.default, obs.shape[:1])
        if self.features.shape[0]:
            u = jax.random.uniform(key, obs.shape[:1] + (1,))
            table = jnp.concatenate([obs[:, :len(OBS_FEATURES)], u], axis=-1)
            values = table[:, self.features]  # [A, K, M]
            tests = jnp.where(self.above, values > self.thresholds, values < self.thresholds)
            holds = jnp.all(tests, axis=-1)  # [A, K]
            first = jnp.argmax(holds, axis=-1)
            chosen = jnp.where(jnp.any(holds, axis=-1), self.decisions[first], chosen)
        alive = obs[:, _ALIVE] > 0.5
        return jnp.where(alive, chosen, QUIET).astype(jnp.int32)


def stack_rules(rules) -> DecisionRule:
    """Stack rules of one kind and shape (e.g. one :class:`ThresholdRule` family over a grid
    of thresholds) on a leading axis, for ``jax.vmap``.

    Raises:
        ValueError: no rules, or rules of different kinds or shapes.
    """
    rules = list(rules)
    if not rules:
        raise ValueError("`rules` is empty")
    parts = [eqx.partition(r, eqx.is_array) for r in rules]
    structure = {jax.tree.structure(d) for d, _ in parts}
    shapes = {tuple(np.shape(v) for v in jax.tree.leaves(d)) for d, _ in parts}
    statics = {(jax.tree.structure(s), tuple(jax.tree.leaves(s))) for _, s in parts}
    if len(structure) != 1 or len(shapes) != 1 or len(statics) != 1:
        raise ValueError("rules to stack must be of one kind with as many conditions")
    stacked = jax.tree.map(lambda *v: jnp.stack(v), *[d for d, _ in parts])
    return eqx.combine(stacked, parts[0][1])


# -- the env's names, moved to infomarl.envs.hybrid -------------------------------------------
_MOVED = ("SCHEDULES", "GAIN_MEASURES", "ERROR_TERMS", "OBS_SIZE", "HybridRewardConfig",
          "HybridState", "decision_masks", "normalized_entropy")


class _LegacyHybridPlumeSearch(_env.HybridPlumeSearch):
    """``infomarl.policies.hybrid.HybridPlumeSearch`` as it was: the heuristic defaults to
    :func:`~infomarl.policies.heuristics.info_gain_motion`."""

    def __init__(self, base, heuristic=None, macro_steps: int = 5, reward=None,
                 detection_rate: float = 0.0, energy_budget: float | None = None):
        super().__init__(base, info_gain_motion() if heuristic is None else heuristic,
                         macro_steps=macro_steps, reward=reward,
                         detection_rate=detection_rate, energy_budget=energy_budget)


def __getattr__(name: str):
    if name == "HybridPlumeSearch" or name in _MOVED:
        warnings.warn(f"infomarl.policies.hybrid.{name} moved to infomarl.envs.hybrid.{name}; "
                      "the old name goes in the next release"
                      + (" (and `heuristic` becomes a required argument there)"
                         if name == "HybridPlumeSearch" else ""),
                      DeprecationWarning, stacklevel=2)
        return _LegacyHybridPlumeSearch if name == "HybridPlumeSearch" else getattr(_env, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

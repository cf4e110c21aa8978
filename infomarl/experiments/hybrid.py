"""Hybrid information-driven MARL end to end: named tasks, decision rules tuned on training
releases, batched evaluation on held-out releases (paired intervals, the Pareto frontier of
final error against cost, a hindsight bound), training of the learned layer with learning
curves, and the figures.

``infomarl train hybrid --task NAME --algo vm3ac|masac`` and ``infomarl evaluate hybrid
CHECKPOINT`` call :func:`run_train_hybrid` and :func:`run_evaluate_hybrid`; the headroom
benchmark (``benchmarks/hybrid.py``) calls :func:`headroom`.

Every evaluation runs its episodes batched (``jax.vmap`` over rules and releases: the agents'
filters of all episodes step as one team) and charges the objective of the task's reward
prices (:meth:`~infomarl.envs.hybrid.HybridRewardConfig.objective`): the team mean of
``error * final error + energy * E + exposure * X + loss * lost`` per agent.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from types import MappingProxyType

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from infomarl._validation import check_positive_int
from infomarl.envs.hybrid import (
    COMMUNICATE,
    DECISIONS,
    FOLLOW,
    HOLD,
    QUIET,
    HybridPlumeSearch,
    HybridRewardConfig,
)
from infomarl.experiments.localize import make_env as make_plume_env
from infomarl.experiments.localize import sample_release
from infomarl.plumes.scenarios import SCENARIOS, get_scenario
from infomarl.policies.heuristics import info_gain_motion
from infomarl.policies.hybrid import (
    ConstantRule,
    DecisionRule,
    RandomRule,
    ThresholdRule,
    stack_rules,
)
from infomarl.tree import take

__all__ = ["HybridTask", "TASKS", "get_task", "ALGOS", "FIXED_POLICIES", "STAGED_THRESHOLDS",
           "RuleFamily", "RULE_FAMILIES", "make_hybrid_env", "hybrid_learner_config",
           "fixed_policy", "learned_policy", "LearnedPolicy", "rollout", "run_episodes",
           "episode_metrics", "summarize", "pareto_front", "compare", "tune_rules",
           "headroom", "evaluate_policies", "run_train_hybrid", "run_evaluate_hybrid",
           "markdown_table", "plot_hybrid_eval", "plot_pareto", "plot_timeline",
           "plot_hybrid_curves", "release_sources"]

ALGOS = ("vm3ac", "masac")
LOCALIZED_M = 5.0


# -- tasks ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HybridTask:
    """A hybrid task: a named scenario, the team, the decision grain, the radio, the risks
    and the reward.

    Attributes:
        scenario: named scenario (``"default"`` or ``"sparse"``).
        num_agents: agents.
        num_particles: particles per agent's filter.
        max_steps: low-level steps per episode (a multiple of ``macro_steps``).
        macro_steps: low-level steps per decision.
        communication: the radio's reach (``"range"``: the scenario's ``comm_range``;
            ``"full"``: every teammate); only ``COMMUNICATE`` transmits.
        detection_rate: probability rate per exposure unit at which an agent is revealed and
            lost (see :class:`~infomarl.envs.hybrid.HybridPlumeSearch`).
        energy_budget: energy each agent carries (``None``: unlimited).
        reward: :class:`~infomarl.envs.hybrid.HybridRewardConfig` fields.
        name: the registry name (informational).
    """

    scenario: str = "default"
    num_agents: int = 3
    num_particles: int = 128
    max_steps: int = 60
    macro_steps: int = 5
    communication: str = "range"
    detection_rate: float = 0.0
    energy_budget: float | None = None
    reward: dict = field(default_factory=dict)
    name: str = ""

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; choose from "
                             f"{tuple(SCENARIOS)}")
        for name in ("num_agents", "num_particles", "max_steps", "macro_steps"):
            check_positive_int(name, getattr(self, name))
        if self.max_steps % self.macro_steps:
            raise ValueError(f"`max_steps` ({self.max_steps}) must be a multiple of "
                             f"`macro_steps` ({self.macro_steps})")
        if self.communication not in ("full", "range", "none"):
            raise ValueError(f"unknown `communication` {self.communication!r}; choose from "
                             "('full', 'range', 'none')")
        if not isinstance(self.reward, dict):
            raise TypeError(f"`reward` must be a dict of HybridRewardConfig fields, got "
                            f"{type(self.reward).__name__}")
        HybridRewardConfig(**self.reward)  # validates the prices
        # The env validates these; fail here, naming the task's fields.
        if (isinstance(self.detection_rate, bool)
                or not isinstance(self.detection_rate, int | float)
                or not math.isfinite(self.detection_rate) or self.detection_rate < 0):
            raise ValueError(f"`detection_rate` must be a finite number >= 0, got "
                             f"{self.detection_rate!r}")
        if self.energy_budget is not None and (
                isinstance(self.energy_budget, bool)
                or not isinstance(self.energy_budget, int | float)
                or not math.isfinite(self.energy_budget) or self.energy_budget <= 0):
            raise ValueError(f"`energy_budget` must be a finite number > 0 or None, got "
                             f"{self.energy_budget!r}")

    @property
    def num_decisions(self) -> int:
        """Decisions per episode."""
        return self.max_steps // self.macro_steps

    @property
    def reward_config(self) -> HybridRewardConfig:
        """The task's :class:`~infomarl.envs.hybrid.HybridRewardConfig`."""
        return HybridRewardConfig(**self.reward)

    def replace(self, **changes) -> HybridTask:
        """A copy with ``changes`` (validated)."""
        return HybridTask(**{**asdict(self), **changes})

    @classmethod
    def from_dict(cls, d: dict) -> HybridTask:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown HybridTask fields {unknown}")
        return cls(**d)


#: The named hybrid tasks (``--task NAME``).
#:
#: - ``"paper"``: the position paper's setting as the library first built it (3 agents x 128
#:   particles, 12 decisions of 5 steps, a 30 m radio; the paper's entropy-scheduled reward).
#:   Its decisions have no measurable value: every rule only trades error for cost.
#: - ``"battery"``: the task with headroom. 3 agents x 64 particles on the default scenario,
#:   20 decisions of 8 steps (160 steps), a radio that reaches the whole 100 m domain, and an
#:   energy budget of 3.2 units per agent (always ``FOLLOW`` spends it by about step 107;
#:   talking costs 0.02 per message and link). Some agents never find the plume on their
#:   own; a confident teammate that talks to them fixes it, and talking to teammates who are
#:   confident already is wasted energy. Fixed prices (the default reward).
TASKS = MappingProxyType({
    "paper": HybridTask(name="paper", reward=asdict(HybridRewardConfig.paper())),
    "battery": HybridTask(name="battery", num_particles=64, max_steps=160, macro_steps=8,
                          communication="full", energy_budget=3.2,
                          reward=asdict(HybridRewardConfig())),
})


def get_task(name: str | HybridTask) -> HybridTask:
    """The named task of :data:`TASKS` (a :class:`HybridTask` passes through).

    Raises:
        ValueError: an unknown name.
    """
    if isinstance(name, HybridTask):
        return name
    if name not in TASKS:
        raise ValueError(f"unknown hybrid task {name!r}; choose from {tuple(TASKS)}")
    return TASKS[name]


def make_hybrid_env(task: HybridTask | str = "paper", scenario: str | None = None
                    ) -> HybridPlumeSearch:
    """The :class:`HybridPlumeSearch` of ``task`` (optionally on another named scenario)."""
    task = get_task(task)
    named = get_scenario(scenario or task.scenario)
    base = make_plume_env(named, task.num_agents, task.max_steps,
                          num_particles=task.num_particles, communication=task.communication)
    return HybridPlumeSearch(base, info_gain_motion(), macro_steps=task.macro_steps,
                             reward=task.reward_config, detection_rate=task.detection_rate,
                             energy_budget=task.energy_budget)


def hybrid_learner_config(algo: str, env: HybridPlumeSearch, total_steps: int,
                          overrides: dict | None = None):
    """The learner preset for the hybrid layer: 16 envs in parallel (their filters step as
    one team), a chunk per episode, ``gamma`` 0.97 over the decisions (``{"gamma": 1.0}``
    makes the return exactly the evaluation's undiscounted objective; at equal budgets it
    learned no better, see the benchmarks page), a buffer of 10^5
    decisions, the critic faster than the actor; then ``overrides`` (``VM3ACConfig`` fields).
    Only ``total_steps`` depends on the run's length, so a run can resume longer.

    Raises:
        ValueError: an unknown ``algo`` or a bad learner option.
    """
    from infomarl.policies import vm3ac

    if algo not in ALGOS:
        raise ValueError(f"unknown --algo {algo!r}; choose from {ALGOS}")
    num_envs = 16
    cfg = {"total_steps": int(total_steps), "num_envs": num_envs,
           "steps_per_chunk": env.num_macro_steps, "buffer_size": 100_000,
           "batch_size": 128, "learning_starts": 1024,
           "gamma": 0.97, "actor_lr": 3e-4, "critic_lr": 1e-3, "hidden": (64, 64),
           "updates_per_step": 4}
    cfg.update(overrides or {})
    if "hidden" in cfg:
        cfg["hidden"] = tuple(cfg["hidden"])
    try:
        return vm3ac.masac_config(**cfg) if algo == "masac" else vm3ac.VM3ACConfig(**cfg)
    except TypeError as err:
        raise ValueError(f"bad learner option: {err}") from err


# -- decision rules ---------------------------------------------------------------------------
#: The fixed high-level policies of the earlier evaluations.
FIXED_POLICIES = ("heuristic+communicate", "heuristic alone", "staged heuristic", "hold",
                  "random")
#: The ``"staged heuristic"``'s normalized-entropy thresholds: ``COMMUNICATE`` while
#: ``h > talk``, then ``FOLLOW``, then ``QUIET`` once ``h < quiet``.
STAGED_THRESHOLDS = MappingProxyType({"talk": 0.9, "quiet": 0.1})  # read-only


def fixed_policy(name: str) -> DecisionRule:
    """The fixed policy ``name`` of :data:`FIXED_POLICIES` as a decision rule:
    ``"heuristic+communicate"`` (always ``COMMUNICATE``: the pure heuristic with sharing),
    ``"heuristic alone"`` (always ``FOLLOW``), ``"staged heuristic"`` (``COMMUNICATE`` while
    ``h > 0.9``, ``FOLLOW``, then ``QUIET`` once ``h < 0.1``, :data:`STAGED_THRESHOLDS`),
    ``"hold"`` or ``"random"`` (uniform) decisions.

    Raises:
        ValueError: an unknown name.
    """
    if name not in FIXED_POLICIES:
        raise ValueError(f"unknown fixed policy {name!r}; choose from {FIXED_POLICIES}")
    if name == "random":
        return RandomRule()
    if name == "staged heuristic":
        return ThresholdRule([("entropy", "<", STAGED_THRESHOLDS["quiet"], QUIET),
                              ("entropy", ">", STAGED_THRESHOLDS["talk"], COMMUNICATE)])
    return ConstantRule({"heuristic+communicate": COMMUNICATE, "heuristic alone": FOLLOW,
                         "hold": HOLD}[name])


@dataclass(frozen=True)
class RuleFamily:
    """A family of threshold rules: ``build(**params) -> ThresholdRule`` over a grid.

    Attributes:
        build: the rule of one parameter setting.
        grid: parameter name -> the values tried when tuning.
        description: one line for humans.
    """

    build: Callable[..., DecisionRule]
    grid: dict
    description: str

    def settings(self) -> list[dict]:
        """Every parameter setting of the grid."""
        names = list(self.grid)
        values = np.meshgrid(*[np.asarray(self.grid[n], float) for n in names], indexing="ij")
        return [{n: float(v.ravel()[i]) for n, v in zip(names, values, strict=True)}
                for i in range(values[0].size)] if names else [{}]


_L = np.log10
_SD = (3.0, 1.0, 0.3, 0.1)  # position s.d. thresholds (m)


def _answer(sd, need):
    """Talk when confident while a teammate's last announced s.d. says it is lost."""
    return ([("log_sd", "<", _L(sd)), ("team_log_sd", ">", _L(need))], COMMUNICATE)


def _ask(lost, left):
    """Talk when still lost late in the episode (the announcement says so)."""
    return ([("log_sd", ">", _L(lost)), ("time_left", "<", left)], COMMUNICATE)


def _first(k, n):
    """The first ``k`` decisions of ``n`` (``time_left`` > 1 - k / n)."""
    return ("time_left", ">", 1.0 - k / n - 1e-3, COMMUNICATE)


def _families(num_decisions: int) -> dict[str, RuleFamily]:
    n = num_decisions
    R = ThresholdRule
    fam = {
        "follow, quiet when confident": RuleFamily(
            lambda sd: R([("log_sd", "<", _L(sd), QUIET)]), {"sd": _SD},
            "FOLLOW until the position s.d. < sd, then QUIET"),
        "follow, hold when confident": RuleFamily(
            lambda sd: R([("log_sd", "<", _L(sd), HOLD)]), {"sd": _SD},
            "FOLLOW until the position s.d. < sd, then HOLD"),
        "talk, quiet when confident": RuleFamily(
            lambda sd: R([("log_sd", "<", _L(sd), QUIET)], COMMUNICATE), {"sd": _SD},
            "COMMUNICATE until the position s.d. < sd, then QUIET"),
        "talk, hold when confident": RuleFamily(
            lambda sd: R([("log_sd", "<", _L(sd), HOLD)], COMMUNICATE), {"sd": _SD},
            "COMMUNICATE until the position s.d. < sd, then HOLD"),
        "talk while uncertain, follow, quiet": RuleFamily(
            lambda talk, sd: R([("log_sd", "<", _L(sd), QUIET),
                                ("log_sd", ">", _L(talk), COMMUNICATE)]),
            {"talk": (10.0, 3.0), "sd": (1.0, 0.3, 0.1)},
            "COMMUNICATE while s.d. > talk, FOLLOW, QUIET once s.d. < sd"),
        "talk while uncertain, follow, hold": RuleFamily(
            lambda talk, sd: R([("log_sd", "<", _L(sd), HOLD),
                                ("log_sd", ">", _L(talk), COMMUNICATE)]),
            {"talk": (10.0, 3.0), "sd": (1.0, 0.3, 0.1)},
            "COMMUNICATE while s.d. > talk, FOLLOW, HOLD once s.d. < sd"),
        "staged on entropy": RuleFamily(
            lambda talk, quiet: R([("entropy", "<", quiet, QUIET),
                                   ("entropy", ">", talk, COMMUNICATE)]),
            {"talk": (0.95, 0.9, 0.7), "quiet": (0.2, 0.1, 0.02)},
            "the paper's staged rule on h: COMMUNICATE while h > talk, QUIET once h < quiet"),
        "talk first decisions": RuleFamily(
            lambda k: R([_first(k, n)]), {"k": (1, 2, 4)},
            "COMMUNICATE for the first k decisions, then FOLLOW"),
        "talk first decisions, quiet when confident": RuleFamily(
            lambda k, sd: R([_first(k, n), ("log_sd", "<", _L(sd), QUIET)]),
            {"k": (1, 2, 4), "sd": (1.0, 0.3)},
            "COMMUNICATE for the first k decisions, FOLLOW, QUIET once s.d. < sd"),
        "quiet after a time": RuleFamily(
            lambda t: R([("time_left", "<", 1.0 - t, QUIET)]), {"t": (0.4, 0.6, 0.8)},
            "FOLLOW for a fraction t of the episode, then QUIET"),
        "random talk": RuleFamily(
            lambda p: R([("random", "<", p, COMMUNICATE)]), {"p": (0.05, 0.1, 0.25, 0.5)},
            "COMMUNICATE with probability p at each decision, else FOLLOW"),
        "random talk, quiet when confident": RuleFamily(
            lambda p, sd: R([("log_sd", "<", _L(sd), QUIET), ("random", "<", p, COMMUNICATE)]),
            {"p": (0.1, 0.25), "sd": (1.0, 0.3)},
            "random talk at rate p, QUIET once s.d. < sd"),
        "talk on detections": RuleFamily(
            lambda d: R([("detections", ">", d, COMMUNICATE)]), {"d": (0.2, 0.5, 0.8)},
            "COMMUNICATE when more than a fraction d of the last readings were detections"),
        "talk on detections, hold when confident": RuleFamily(
            lambda d, sd: R([("log_sd", "<", _L(sd), HOLD), ("detections", ">", d, COMMUNICATE)]),
            {"d": (0.5, 0.8), "sd": (1.0, 0.3)},
            "talk on detections, HOLD once s.d. < sd"),
        "talk when not heard": RuleFamily(
            lambda age: R([("heard_age", ">", age / n, COMMUNICATE)]), {"age": (2, 5, 10)},
            "COMMUNICATE when no teammate was heard for the last `age` decisions"),
        "talk on disagreement": RuleFamily(
            lambda g, p: R([("disagreement", ">", g, COMMUNICATE),
                            ("random", "<", p, COMMUNICATE)]),
            {"g": (0.3, 0.6), "p": (0.05, 0.1)},
            "COMMUNICATE when the teammates' announced estimates disagree (> g), and at "
            "rate p as a beacon"),
        "talk on disagreement, quiet when confident": RuleFamily(
            lambda g, sd: R([("disagreement", ">", g, COMMUNICATE),
                             ("log_sd", "<", _L(sd), QUIET), ("random", "<", 0.1, COMMUNICATE)]),
            {"g": (0.3, 0.6), "sd": (1.0, 0.3)},
            "talk on disagreement (beacon rate 0.1), QUIET once s.d. < sd"),
        "answer the lost": RuleFamily(
            lambda sd, need: R([_answer(sd, need)]), {"sd": (1.0, 0.3), "need": (3.0, 10.0)},
            "COMMUNICATE when confident (s.d. < sd) while a teammate announced s.d. > need"),
        "answer the lost, hold": RuleFamily(
            lambda sd, need: R([_answer(sd, need), ("log_sd", "<", _L(sd), HOLD)]),
            {"sd": (1.0, 0.3), "need": (3.0, 10.0)},
            "answer the lost, else HOLD once s.d. < sd"),
        "ask and answer, quiet": RuleFamily(
            lambda sd, need, left: R([_ask(3.0, left), _answer(sd, need),
                                      ("log_sd", "<", _L(sd), QUIET)]),
            {"sd": (1.0, 0.3), "need": (3.0, 10.0), "left": (0.5, 0.7)},
            "a lost agent asks late (s.d. > 3 m with less than `left` of the episode left), "
            "a confident one answers, else QUIET once s.d. < sd"),
        "ask and answer, hold": RuleFamily(
            lambda sd, need, left: R([_ask(3.0, left), _answer(sd, need),
                                      ("log_sd", "<", _L(sd), HOLD)]),
            {"sd": (1.0, 0.3), "need": (3.0, 10.0), "left": (0.5, 0.7)},
            "ask and answer, else HOLD once s.d. < sd"),
        "save energy": RuleFamily(
            lambda e: R([("energy", ">", e, QUIET)]), {"e": (1.0, 2.0, 3.0)},
            "FOLLOW until `e` energy units are spent, then QUIET"),
        "answer the lost, quiet when spent": RuleFamily(
            lambda sd, e: R([("energy", ">", e, QUIET), _answer(sd, 3.0),
                             ("log_sd", "<", _L(sd), HOLD)]),
            {"sd": (1.0, 0.3), "e": (2.0, 2.8)},
            "answer the lost (need 3 m), HOLD once confident, QUIET after `e` energy units"),
    }
    return fam


#: The tuned rule families of the headroom analysis, for a 20-decision task (the families
#: of another task: :func:`rule_families`).
RULE_FAMILIES = MappingProxyType(_families(20))


def rule_families(task: HybridTask | str) -> dict[str, RuleFamily]:
    """The tuned rule families for ``task`` (their time thresholds count its decisions)."""
    return _families(get_task(task).num_decisions)


class LearnedPolicy(DecisionRule):
    """``decide(key, obs[A, D]) -> decisions[A]`` of a trained actor: deterministic (argmax),
    with execution latent ``z`` (see ``vm3ac.act``). A pytree (the actor's weights are its
    leaves), so an evaluation passes it to one compiled rollout as an argument instead of
    compiling the weights in, and stacks the seeds' policies to run them batched."""

    policy: object
    z: object = eqx.field(static=True)

    def __call__(self, key, obs):
        from infomarl.policies import vm3ac

        return vm3ac.act(None, self.policy, obs, self.z).astype(jnp.int32)


def learned_policy(policy, z="zero") -> LearnedPolicy:
    """The trained actor ``policy`` (a ``vm3ac.Policy``) as a decision rule, deterministic
    (argmax), with execution latent ``z``: ``"zero"``, ``"best"`` or an int (categorical
    latents; see ``vm3ac.act``).

    Raises:
        TypeError: ``policy`` is not a ``vm3ac.Policy``.
        ValueError: an unknown ``z``, or ``"best"`` on a policy without a chosen ``z*``.
    """
    from infomarl.policies import vm3ac

    if not isinstance(policy, vm3ac.Policy):
        raise TypeError(f"`policy` must be a vm3ac.Policy, got {type(policy).__name__}")
    if not isinstance(z, (str, int)):
        raise TypeError(f"`z` must be 'zero', 'best' or an int, got {type(z).__name__}")
    decide = LearnedPolicy(policy, z)
    # Validate eagerly (the same call raises a clear error here that jit could not).
    decide(None, jnp.zeros((policy.num_agents, policy.obs_dim), jnp.float32))
    return decide


# -- episodes ---------------------------------------------------------------------------------
def release_sources(key, episodes: int, scenario: str = "default"):
    """``episodes`` seeded releases of a named scenario (``SourceParams`` of ``[R]`` arrays)
    and their episode keys; the same ``key`` gives the same releases for every policy."""
    named = get_scenario(scenario)
    key_src, key_eps = jax.random.split(key)
    sources = jax.vmap(lambda k: sample_release(k, named))(jax.random.split(key_src, episodes))
    return sources, jax.random.split(key_eps, episodes)


def rollout(key, env: HybridPlumeSearch, decide, source) -> dict:
    """One episode from ``env.reset(key, source)`` under ``decide(key, obs[A, D])``; jittable
    and ``vmap``-able (over releases, and over a stack of rules).

    Returns:
        dict: ``error [T, A]`` (m, every low-level step), ``decisions [M, A]``, ``entropy
        [M, A]`` (each agent's ``h`` at its decision), ``reward [M, A]`` (the env's
        per-agent rewards), ``messages_per_decision [M, A]``, ``error_at_decision [M, A]``,
        and the final ``energy``, ``exposure``, ``messages``, ``distance``, ``lost``,
        ``alive``, ``final_error`` ``[A]``.
    """
    key_reset, key_run = jax.random.split(key)
    _, state = env.reset(key_reset, source)

    def body(state, k):
        k_dec, k_step = jax.random.split(k)
        obs = env.observations(state)
        decisions = decide(k_dec, obs)
        msgs = state.base.messages
        state, reward, infos, trace = env.macro_step(k_step, state, decisions)
        return state, (trace["estimate_error"], state.decision, obs[:, 0], reward,
                       state.base.messages - msgs, infos["estimate_error"])

    state, (errors, decisions, h, rewards, msgs, err_dec) = jax.lax.scan(
        body, state, jax.random.split(key_run, env.num_macro_steps))
    return {"error": errors.reshape(-1, env.base.num_agents), "decisions": decisions,
            "entropy": h, "reward": rewards, "messages_per_decision": msgs,
            "error_at_decision": err_dec, "energy": state.energy, "exposure": state.exposure,
            "messages": state.base.messages, "distance": state.base.distance,
            "lost": state.lost, "alive": state.alive,
            "final_error": env.base.estimate_error(state.base)}


def episode_metrics(out: dict, reward: HybridRewardConfig) -> dict:
    """Team figures of rollouts (any leading batch axes): ``final_error`` (m, team mean at
    the end), ``steps_to_localize`` (first low-level step with team-mean error < 5 m, NaN if
    never), ``energy``, ``exposure``, ``messages``, ``lost`` (team sums), ``cost`` (energy +
    exposure + the loss price times the agents lost, team sum), ``objective`` (team mean of
    :meth:`~infomarl.envs.hybrid.HybridRewardConfig.objective`: lower is better),
    ``return`` (the learner's objective: the team reward, the mean over agents, summed over
    the decisions, undiscounted), and the share of each decision."""
    err = np.asarray(out["error"]).mean(axis=-1)  # [..., T]
    below = err < LOCALIZED_M
    first = np.where(below.any(-1), np.argmax(below, -1) + 1.0, np.nan)
    energy, exposure = np.asarray(out["energy"]), np.asarray(out["exposure"])
    lost = np.asarray(out["lost"], float)
    final = np.asarray(out["final_error"])
    objective = np.asarray(reward.objective(final, energy, exposure, lost)).mean(-1)
    dec = np.asarray(out["decisions"])
    metrics = {"final_error": final.mean(-1), "steps_to_localize": first,
               "energy": energy.sum(-1), "exposure": exposure.sum(-1),
               "messages": np.asarray(out["messages"], float).sum(-1), "lost": lost.sum(-1),
               "cost": (reward.energy * energy + reward.exposure * exposure
                        + reward.loss * lost).sum(-1),
               "objective": objective,
               "return": np.asarray(out["reward"]).mean(-1).sum(-1)}
    for i, d in enumerate(DECISIONS):
        metrics[f"share_{d}"] = (dec == i).mean((-2, -1))
    return metrics


def _structure(rule) -> tuple:
    """What rules must share to run stacked: kind, array shapes and the static parts."""
    dynamic, static = eqx.partition(rule, eqx.is_array)
    return (jax.tree.structure(dynamic), tuple((v.shape, str(v.dtype))
                                               for v in jax.tree.leaves(dynamic)),
            tuple(jax.tree.leaves(static)), jax.tree.structure(static))


def _compiled_episodes(env: HybridPlumeSearch):
    @eqx.filter_jit
    def run(keys, sources, rules):
        one = lambda k, s, r: rollout(k, env, r, s)  # noqa: E731
        return eqx.filter_vmap(one)(keys, sources, rules)

    return run


def run_episodes(env: HybridPlumeSearch, rules: dict, sources, keys, *, batch: int = 192,
                 progress: bool = True, traces: bool = False) -> dict:
    """Every rule on every release, batched: ``rules x releases`` episodes run ``batch`` at a
    time (each batch one vmapped program whose filters step as one team; one compilation per
    kind of rule).

    Args:
        env: the hybrid env.
        rules: name -> :class:`~infomarl.policies.hybrid.DecisionRule` (a threshold rule,
            :func:`fixed_policy`, :func:`learned_policy` ...) or a name of
            :data:`FIXED_POLICIES`.
        sources: ``SourceParams`` of ``[R]`` releases; ``keys``: ``[R]`` episode keys
            (:func:`release_sources`): every rule meets the same releases with the same keys.
        batch: episodes per vmapped program.
        traces: keep the per-decision traces (decisions, ``h``, error, messages) too.

    Returns:
        name -> :func:`episode_metrics` arrays ``[R]`` (plus ``"trace"`` with the per-decision
        arrays ``[R, M, A]`` when ``traces``), and ``"seconds"``.
    """
    resolved = {}
    for name, rule in rules.items():
        rule = fixed_policy(rule) if isinstance(rule, str) else rule
        if not isinstance(rule, DecisionRule):
            raise TypeError(f"rule {name!r} must be a DecisionRule or a fixed policy name, got "
                            f"{type(rule).__name__}")
        resolved[name] = rule
    groups: dict = {}
    for name, rule in resolved.items():
        groups.setdefault(_structure(rule), []).append(name)
    num = int(np.shape(keys)[0])
    run = _compiled_episodes(env)
    results, cfg = {}, env.reward
    total = num * len(resolved)
    bar = tqdm(total=total, desc="episodes", unit="ep", disable=not progress)
    start = time.perf_counter()
    for names in groups.values():
        stacked = stack_rules([resolved[n] for n in names])
        pairs = [(r, e) for r in range(len(names)) for e in range(num)]
        outs = []
        for lo in range(0, len(pairs), batch):
            chunk = pairs[lo:lo + batch]
            pad = chunk + [chunk[-1]] * (batch - len(chunk))  # one shape: one compilation
            ridx = np.array([p[0] for p in pad])
            eidx = np.array([p[1] for p in pad])
            out = jax.device_get(run(keys[eidx], take(sources, eidx), take(stacked, ridx)))
            outs.append(take(jax.tree.map(np.asarray, out), slice(0, len(chunk))))
            bar.update(len(chunk))
        out = jax.tree.map(lambda *v: np.concatenate(v), *outs)
        for i, name in enumerate(names):
            sel = take(out, slice(i * num, (i + 1) * num))
            res = episode_metrics(sel, cfg)
            if traces:
                res["trace"] = {k: sel[k] for k in ("decisions", "entropy", "error_at_decision",
                                                    "messages_per_decision")}
            results[name] = res
    bar.close()
    results = {n: results[n] for n in resolved}
    results["seconds"] = time.perf_counter() - start
    return results


# -- statistics -------------------------------------------------------------------------------
def _interval(x) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "ci95": [None, None], "n": 0}
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size) if x.size > 1 else 0.0
    return {"mean": float(x.mean()), "ci95": [float(x.mean() - half), float(x.mean() + half)],
            "n": int(x.size)}


SUMMARY_METRICS = ("final_error", "steps_to_localize", "energy", "exposure", "messages", "lost",
                   "cost", "objective", "return")


def summarize(episodes: dict) -> dict:
    """Per rule: each metric of :func:`episode_metrics` as ``{"mean", "ci95", "n"}`` (95 %
    normal intervals over the releases; ``steps_to_localize`` over the localized ones),
    ``localized_fraction`` and ``decision_frequency``."""
    out = {}
    for name, ep in episodes.items():
        if name == "seconds":
            continue
        res = {m: _interval(ep[m]) for m in SUMMARY_METRICS}
        res["localized_fraction"] = float(np.mean(np.isfinite(ep["steps_to_localize"])))
        res["decision_frequency"] = {d: float(np.mean(ep[f"share_{d}"])) for d in DECISIONS}
        out[name] = res
    return out


def compare(episodes: dict, a: str, b: str, axes=("final_error", "cost")) -> dict:
    """Paired comparison of rule ``a`` against ``b`` on the same releases: for each axis the
    mean difference ``a - b`` with its 95 % interval, and the verdict ``"better"`` (the
    interval lies below 0: lower is better on every axis), ``"worse"`` (above 0) or
    ``"tie"``; ``dominates``: better on at least one axis and worse on none."""
    out = {}
    verdicts = []
    for axis in axes:
        d = np.asarray(episodes[a][axis], float) - np.asarray(episodes[b][axis], float)
        iv = _interval(d)
        lo, hi = iv["ci95"]
        verdict = "better" if hi < 0 else "worse" if lo > 0 else "tie"
        verdicts.append(verdict)
        out[axis] = {**iv, "verdict": verdict}
    out["dominates"] = "better" in verdicts and "worse" not in verdicts
    return out


def pareto_front(summary: dict, axes=("cost", "final_error")) -> list[str]:
    """The rules no other rule beats on both mean ``axes`` (lower is better), by cost."""
    pts = {n: tuple(summary[n][a]["mean"] for a in axes) for n in summary}
    front = [n for n, p in pts.items()
             if not any(all(q[i] <= p[i] for i in range(len(axes))) and q != p
                        for m, q in pts.items() if m != n)]
    return sorted(front, key=lambda n: pts[n])


def tune_rules(env: HybridPlumeSearch, families: dict, sources, keys, *,
               progress: bool = True, batch: int = 192) -> dict:
    """Tune each family's parameters on the given (training) releases: every grid setting
    is run, and the setting with the lowest mean objective kept.

    Returns:
        family -> ``{"params", "objective" (mean over the releases), "grid": [(params,
        mean objective), ...]}``.
    """
    rules, index = {}, []
    for fam_name, fam in families.items():
        for i, params in enumerate(fam.settings()):
            rules[f"{fam_name}#{i}"] = fam.build(**params)
            index.append((fam_name, i, params))
    episodes = run_episodes(env, rules, sources, keys, batch=batch, progress=progress)
    out = {}
    for fam_name, i, params in index:
        score = float(np.mean(episodes[f"{fam_name}#{i}"]["objective"]))
        entry = out.setdefault(fam_name, {"grid": []})
        entry["grid"].append((params, score))
        if "objective" not in entry or score < entry["objective"]:
            entry.update(params=params, objective=score)
    return out


def headroom(task: HybridTask | str = "battery", *, train_episodes: int = 64,
             test_episodes: int = 128, seed: int = 0, extra: dict | None = None,
             families: dict | None = None, progress: bool = True, batch: int = 192) -> dict:
    """Whether a task's decisions have value, shown with rules before any learning.

    Every family of :func:`rule_families` is tuned on ``train_episodes`` training releases
    (the lowest mean objective over its grid); the tuned rules, the fixed policies and
    ``extra`` rules (e.g. learned layers) then run on ``test_episodes`` held-out releases
    (other keys). Reported: every rule's summary, the paired comparison of each against
    always-``FOLLOW`` and always-``COMMUNICATE`` (:func:`compare`), the Pareto frontier of
    final error against cost, the best state-dependent rule by the objective and whether it
    dominates both constants (the task has headroom), and the hindsight bound (per release
    the best of the evaluated rules, chosen knowing the outcome).

    Returns:
        a JSON-ready dict (``episodes`` holds the per-release arrays as lists).
    """
    task = get_task(task)
    env = make_hybrid_env(task)
    families = rule_families(task) if families is None else families
    key = jax.random.key(seed)
    train = release_sources(jax.random.fold_in(key, 0), train_episodes, task.scenario)
    test = release_sources(jax.random.fold_in(key, 1), test_episodes, task.scenario)
    t0 = time.perf_counter()
    tuned = tune_rules(env, families, *train, progress=progress, batch=batch)
    tune_seconds = time.perf_counter() - t0
    rules = {p: p for p in FIXED_POLICIES}
    rules |= {f"tuned: {f}": families[f].build(**tuned[f]["params"]) for f in families}
    rules |= dict(extra or {})
    episodes = run_episodes(env, rules, *test, progress=progress, batch=batch, traces=True)
    summary = summarize(episodes)
    follow, talk = "heuristic alone", "heuristic+communicate"
    comparisons = {n: {"vs_follow": compare(episodes, n, follow),
                       "vs_communicate": compare(episodes, n, talk)}
                   for n in summary if n not in (follow, talk)}
    constants = {follow, talk, "hold"}
    state_dependent = [n for n in summary if n.startswith("tuned: ")]
    best = min(state_dependent, key=lambda n: summary[n]["objective"]["mean"])
    names = [n for n in summary if n in rules]
    objectives = np.stack([episodes[n]["objective"] for n in names])  # [rules, R]
    hindsight = objectives.min(axis=0)
    dominating = [n for n in state_dependent if comparisons[n]["vs_follow"]["dominates"]
                  and comparisons[n]["vs_communicate"]["dominates"]]
    result = {
        "task": asdict(task), "train_episodes": train_episodes, "test_episodes": test_episodes,
        "seed": seed, "tuned": tuned, "summary": summary, "comparisons": comparisons,
        "pareto_front": pareto_front(summary),
        "best_state_dependent": best,
        "best_dominates_constants": best in dominating,
        "dominating_rules": dominating,
        "hindsight": {"objective": _interval(hindsight),
                      "gap_to_best": _interval(episodes[best]["objective"] - hindsight)},
        "constants": sorted(constants & set(summary)),
        "seconds": {"tune": tune_seconds, "evaluate": episodes["seconds"]},
        "episodes": {n: {m: np.asarray(v).tolist() for m, v in episodes[n].items()
                         if m != "trace"} for n in names},
        "traces": {n: {k: np.asarray(v[:4]).tolist() for k, v in episodes[n]["trace"].items()}
                   for n in names},
    }
    return result


def evaluate_policies(key, env: HybridPlumeSearch, policies: dict, episodes: int, *,
                      scenario: str = "default", progress: bool = True) -> dict:
    """Every policy on the same ``episodes`` seeded releases of ``env``'s scenario, batched
    (:func:`run_episodes`).

    Args:
        key: PRNG key (releases and episode keys; the same for every policy).
        env: the hybrid env.
        policies: name -> a :class:`~infomarl.policies.hybrid.DecisionRule` (e.g.
            :func:`learned_policy`) or the name of one of :data:`FIXED_POLICIES`.
        episodes: releases.
        scenario: the named scenario ``env`` was built on (its release box).

    Returns:
        name -> :func:`summarize`'s figures.

    Raises:
        ValueError: a policy name that is not one of :data:`FIXED_POLICIES`.
    """
    unknown = [d for d in policies.values() if isinstance(d, str) and d not in FIXED_POLICIES]
    if unknown:
        raise ValueError(f"unknown fixed policies {unknown}; choose from {FIXED_POLICIES}")
    eps = run_episodes(env, policies, *release_sources(key, episodes, scenario),
                       progress=progress)
    summary = summarize(eps)
    for name in summary:
        summary[name]["seconds"] = eps["seconds"] / max(len(summary), 1)
    return summary


def markdown_table(results: dict) -> str:
    """An evaluation as a Markdown table (means with 95 % intervals), one section per
    scenario or task: ``{section: {rule: summary}}``."""
    def cell(m):
        if m["mean"] is None:
            return "—"
        return f"{m['mean']:.3g} [{m['ci95'][0]:.3g}, {m['ci95'][1]:.3g}]"

    lines = []
    for section, res in results.items():
        lines += [f"### {section}", "",
                  "| policy | final error (m) | cost | objective | energy | exposure | "
                  "messages | lost | localized | return |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, r in res.items():
            lines.append(f"| {name} | {cell(r['final_error'])} | {cell(r['cost'])} | "
                         f"{cell(r['objective'])} | {cell(r['energy'])} | "
                         f"{cell(r['exposure'])} | {cell(r['messages'])} | {cell(r['lost'])} "
                         f"| {r['localized_fraction']:.0%} | {cell(r['return'])} |")
        lines.append("")
    return "\n".join(lines)


# -- figures ----------------------------------------------------------------------------------
def _errbar(ax, res, name, color, marker="o", size=5, label=None):
    c, e = res[name]["cost"], res[name]["final_error"]
    ax.errorbar(c["mean"], e["mean"],
                xerr=[[c["mean"] - c["ci95"][0]], [c["ci95"][1] - c["mean"]]],
                yerr=[[e["mean"] - e["ci95"][0]], [e["ci95"][1] - e["mean"]]],
                fmt=marker, color=color, ms=size, capsize=2, lw=0.8,
                label=label if label is not None else name)


def plot_pareto(path: Path, summary: dict, *, learned: tuple[str, ...] = (),
                title: str = "") -> Path:
    """Final error against cost (team means with 95 % intervals, both axes logarithmic):
    the rules' Pareto frontier as a line with its rules labelled, always-``FOLLOW`` and
    always-``COMMUNICATE`` labelled, the other rules in grey, the learned layers as
    coloured stars."""
    from infomarl.plotting import new_figure

    fig, ax = new_figure(figsize=(9, 6), constrained_layout=True)
    rules = {n: summary[n] for n in summary if n not in learned}
    front = pareto_front(rules)
    ax.plot([rules[n]["cost"]["mean"] for n in front],
            [rules[n]["final_error"]["mean"] for n in front], "-", color="0.6", lw=1.5,
            label="rules' Pareto frontier", zorder=0)
    shown = [*front, *(n for n in ("heuristic alone", "heuristic+communicate")
                       if n in rules and n not in front)]
    others = [n for n in rules if n not in shown]
    for i, n in enumerate(others):
        _errbar(ax, summary, n, "0.7", "o", 4, label="other rules" if i == 0 else "_nolegend_")
    for i, n in enumerate(shown):
        _errbar(ax, summary, n, f"C{i % 10}", "s" if n in front else "D", 6)
    for i, n in enumerate(learned):
        _errbar(ax, summary, n, f"C{(len(shown) + i) % 10}", "*", 13)
    ax.set(xlabel="cost: energy + exposure + loss price x agents lost (team, per episode)",
           ylabel="final error (m, team mean)", title=title or "error vs cost: lower left "
           "is better (squares: the frontier)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper right")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def plot_hybrid_eval(path: Path, results: dict) -> Path:
    """Bars (final error, cost; 95 % intervals) and the Pareto plot of error against cost,
    one row per section of ``results`` (``{section: {rule: summary}}``)."""
    from infomarl.plotting import new_figure

    scen = list(results)
    fig, axes = new_figure(len(scen), 3, figsize=(16, 4.6 * len(scen)), squeeze=False,
                           constrained_layout=True)
    for row, section in enumerate(scen):
        res = results[section]
        names = list(res)
        for col, metric in enumerate(("final_error", "cost")):
            ax = axes[row, col]
            means = [res[n][metric]["mean"] or 0.0 for n in names]
            lo = [m - (res[n][metric]["ci95"][0] or m) for n, m in zip(names, means,
                                                                         strict=True)]
            hi = [(res[n][metric]["ci95"][1] or m) - m for n, m in zip(names, means,
                                                                         strict=True)]
            ax.bar(range(len(names)), means, yerr=[lo, hi], capsize=3,
                   color=[f"C{i % 10}" for i in range(len(names))])
            ax.set_xticks(range(len(names)), names, rotation=35, ha="right", fontsize=6)
            ax.set_title(f"{section}: {metric.replace('_', ' ')} (95 % CI)", fontsize=10)
        ax = axes[row, 2]
        for i, n in enumerate(names):
            _errbar(ax, res, n, f"C{i % 10}")
        ax.set(xlabel="cost (team, per episode)", ylabel="final error (m)",
               title=f"{section}: error vs cost (lower left is better)")
        ax.legend(fontsize=5)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def plot_timeline(path: Path, traces: dict, *, releases: int = 3) -> Path:
    """Decision timelines: for a few releases and each policy, every agent's decision per
    macro step (colour), its ``h`` (line) and error (m, dotted, right axis), and the
    messages it sent (dots). ``traces``: name -> the ``"trace"`` of :func:`run_episodes`."""
    from matplotlib.colors import ListedColormap

    from infomarl.plotting import new_figure

    names = list(traces)
    fig, axes = new_figure(releases, len(names), figsize=(4.2 * len(names), 2.6 * releases),
                           squeeze=False, constrained_layout=True)
    cmap = ListedColormap(["#4c72b0", "#dd8452", "#c44e52", "#8c8c8c"])
    for col, name in enumerate(names):
        tr = traces[name]
        for row in range(releases):
            ax = axes[row, col]
            dec = np.asarray(tr["decisions"])[row]  # [M, A]
            m, a = dec.shape
            ax.imshow(dec.T, aspect="auto", cmap=cmap, vmin=-0.5, vmax=3.5,
                      extent=(-0.5, m - 0.5, a - 0.5, -0.5), alpha=0.55)
            h = np.asarray(tr["entropy"])[row]
            err = np.asarray(tr["error_at_decision"])[row]
            msgs = np.asarray(tr["messages_per_decision"])[row]
            for i in range(a):
                ax.plot(np.arange(m), i + 0.4 - 0.8 * h[:, i], "k-", lw=0.8)
                talk = msgs[:, i] > 0
                ax.plot(np.arange(m)[talk], np.full(talk.sum(), i - 0.3), "w.", ms=3)
            ax2 = ax.twinx()
            ax2.plot(np.arange(m), err.mean(-1), "k:", lw=1)
            ax2.set_yscale("log")
            if col == len(names) - 1:
                ax2.set_ylabel("team error (m)", fontsize=7)
            ax.set_yticks(range(a), [f"agent {i}" for i in range(a)], fontsize=7)
            ax.set_title(f"{name} — release {row}", fontsize=8)
            if row == releases - 1:
                ax.set_xlabel("decision (colours: follow / hold / communicate / quiet; "
                              "line: h; dots: messages)", fontsize=6)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def plot_hybrid_curves(path: Path, history: dict, *, title: str = "") -> Path:
    """Learning curves of the hybrid layer per seed: the training return, and the
    deterministic policy's final error, cost and objective on the validation releases,
    against training decisions. ``history``: ``{"decisions": [T], "return": [S, T],
    "final_error": [S, T], "cost": [S, T], "objective": [S, T]}``."""
    from infomarl.plotting import new_figure

    panels = [("return", "training return (team mean, per episode)"),
              ("final_error", "validation final error (m)"),
              ("cost", "validation cost"), ("objective", "validation objective (lower better)")]
    fig, axes = new_figure(1, len(panels), figsize=(4.4 * len(panels), 3.8), squeeze=False,
                           constrained_layout=True)
    steps = np.asarray(history["decisions"], float)
    for ax, (key, label) in zip(axes[0], panels, strict=True):
        vals = np.asarray(history[key], float)
        for s, row in enumerate(vals):
            ok = np.isfinite(row)
            ax.plot(steps[ok], row[ok], "-o", ms=3, label=f"seed {s}")
        for ref, style in (("follow", "--"), ("communicate", ":"), ("best_rule", "-.")):
            if key in history.get("references", {}).get(ref, {}):
                ax.axhline(history["references"][ref][key], color="0.4", ls=style, lw=1,
                           label=ref.replace("_", " "))
        ax.set(xlabel="training decisions (per seed)", title=label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


# -- training ---------------------------------------------------------------------------------
def _stack_seeds(policy, seeds: int):
    return stack_rules([LearnedPolicy(take(policy, s), "zero") for s in range(seeds)])


def run_train_hybrid(algo: str, *, out, steps: int = 4000, seeds: int = 1, seed: int = 0,
                     task: HybridTask | str = "battery", learner: dict | None = None,
                     resume: bool = False, eval_every: int = 10, eval_episodes: int = 32,
                     progress: bool = True) -> dict:
    """Train the decision layer with ``algo`` (``"vm3ac"`` or ``"masac"``) on ``task``.

    The seeds train vmapped (their envs' filters step as one team). Every ``eval_every``
    chunks the deterministic policy of every seed runs on ``eval_episodes`` validation
    releases (keys apart from the held-out ones of :func:`headroom`), and the run is
    checkpointed (atomically; ``resume`` continues a killed run from its last checkpoint,
    the same ``task``, ``algo``, ``seeds``, ``seed`` and learner options, ``steps`` may grow).

    Writes under ``out``: ``checkpoint.{eqx,json}``, ``policy.{eqx,json}`` (every seed's
    actor; ``load_policy`` reads it), ``hybrid_task.json``, ``train.json`` (the summary and
    the learning curves) and ``learning_curve.png`` (:func:`plot_hybrid_curves`).

    Returns:
        the summary written to ``train.json``.

    Raises:
        ValueError: bad arguments; CheckpointError: a checkpoint of another run.
    """
    from infomarl import __version__
    from infomarl.checkpoint import CheckpointError, load_checkpoint, read_header, save_checkpoint
    from infomarl.policies import vm3ac

    if algo not in ALGOS:
        raise ValueError(f"unknown --algo {algo!r}; choose from {ALGOS}")
    task = get_task(task)
    for name, v in (("steps", steps), ("seeds", seeds), ("eval_every", eval_every),
                    ("eval_episodes", eval_episodes)):
        check_positive_int(name, v)
    env = make_hybrid_env(task)
    config = hybrid_learner_config(algo, env, steps, learner)
    trainer = vm3ac.make_trainer(config, env)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt, pol = out / "checkpoint", out / "policy"
    ident = {"algorithm": algo, "env": "hybrid", "env_kwargs": asdict(task), "seeds": seeds,
             "seed": seed, "spec": trainer.spec.to_dict()}
    init = jax.jit(jax.vmap(trainer.init))
    chunk = jax.jit(jax.vmap(trainer.chunk))
    finalize = jax.jit(jax.vmap(trainer.finalize))
    keys = jax.random.split(jax.random.key(seed), seeds)
    val = release_sources(jax.random.fold_in(jax.random.key(seed), 2), eval_episodes,
                          task.scenario)
    run_val = _compiled_episodes(env)
    per_chunk = config.steps_per_chunk_total
    history = {"decisions": [], "return": [], "final_error": [], "cost": [], "objective": [],
               "seconds": []}
    start_chunk = 0
    if resume:
        head = read_header(ckpt)
        for k, v in ident.items():
            if head.get(k) != v:
                raise CheckpointError(f"checkpoint mismatch: {k!r} is {head.get(k)!r} in the "
                                      f"checkpoint but {v!r} here")
        mine = {k: v for k, v in config.to_dict().items() if k != "total_steps"}
        theirs = {k: v for k, v in head.get("config", {}).items() if k != "total_steps"}
        if mine != theirs:
            raise CheckpointError("checkpoint mismatch: the learner config differs (only "
                                  "total_steps may change on --resume)")
        state, head = load_checkpoint(ckpt, jax.eval_shape(init, keys))
        start_chunk, history = int(head["chunks_done"]), head["hybrid_history"]
    else:
        state = init(keys)
    (out / "hybrid_task.json").write_text(json.dumps(asdict(task), indent=1))

    def header(chunks_done):
        return {**ident, "config": config.to_dict(), "chunks_done": chunks_done,
                "env_steps": chunks_done * per_chunk, "hybrid_history": history,
                "history": [], "infomarl": __version__}

    t_start = time.perf_counter()
    returns = []
    bar = tqdm(total=trainer.num_chunks * per_chunk, initial=start_chunk * per_chunk,
               disable=not progress, desc=f"{algo} on {task.name or 'hybrid'}", unit="dec")
    for c in range(start_chunk, trainer.num_chunks):
        state, m = chunk(state)
        returns.append(np.asarray(jax.device_get(m["mean_return"]), float))
        bar.update(per_chunk)
        if (c + 1) % eval_every == 0 or c + 1 == trainer.num_chunks:
            params = finalize(state).params
            policies = _stack_seeds(params.policy, seeds)
            # Every seed on every validation release, in one program.
            sidx = np.repeat(np.arange(seeds), eval_episodes)
            eidx = np.tile(np.arange(eval_episodes), seeds)
            o = jax.tree.map(np.asarray, jax.device_get(
                run_val(val[1][eidx], take(val[0], eidx), take(policies, sidx))))
            eps = [episode_metrics(take(o, slice(s * eval_episodes, (s + 1) * eval_episodes)),
                                   env.reward) for s in range(seeds)]
            rets = np.stack(returns[-eval_every:])  # [chunks, seeds]
            history["decisions"].append((c + 1) * per_chunk)
            history["return"].append(np.nanmean(np.where(np.isfinite(rets), rets, np.nan),
                                                axis=0).tolist())
            for k in ("final_error", "cost", "objective"):
                history[k].append([float(np.mean(e[k])) for e in eps])
            history["seconds"].append(time.perf_counter() - t_start)
            bar.set_postfix({"objective": f"{np.mean(history['objective'][-1]):.3g}",
                             "error": f"{np.mean(history['final_error'][-1]):.2f}"})
            save_checkpoint(ckpt, state, header(c + 1))
            save_checkpoint(pol, params, header(c + 1))
    bar.close()
    seconds = time.perf_counter() - t_start
    curves = {"decisions": history["decisions"],
              **{k: np.asarray(history[k], float).T.tolist()
                 for k in ("return", "final_error", "cost", "objective")}}
    figure = plot_hybrid_curves(out / "learning_curve.png", curves,
                                title=f"{algo} on the {task.name or 'hybrid'} task")
    done = trainer.num_chunks - start_chunk
    summary = {"algorithm": algo, "task": asdict(task), "seeds": seeds, "seed": seed,
               "env_steps_per_seed": trainer.num_chunks * per_chunk, "seconds": seconds,
               "decisions_per_second": done * per_chunk * seeds / max(seconds, 1e-9),
               "resumed_from_chunk": start_chunk, "config": config.to_dict(),
               "curves": curves,
               "final_mean_return_per_seed": [r[-1] for r in curves["return"]],
               "checkpoint": str(pol) + ".json", "figure": str(figure)}
    (out / "train.json").write_text(json.dumps(summary, indent=1))
    return summary


def _tuned_rules(task: HybridTask, tuned: dict | None, train_episodes: int, seed: int,
                 progress: bool) -> dict:
    families = rule_families(task)
    if tuned is None:
        env = make_hybrid_env(task)
        train = release_sources(jax.random.fold_in(jax.random.key(seed), 0), train_episodes,
                                task.scenario)
        tuned = tune_rules(env, families, *train, progress=progress)
    unknown = sorted(set(tuned) - set(families))
    if unknown:
        raise ValueError(f"tuned rules of unknown families {unknown}")
    return {f"tuned: {f}": families[f].build(**tuned[f]["params"]) for f in tuned}


def run_evaluate_hybrid(checkpoints, *, episodes: int = 128, out="results", seed: int = 0,
                        z: str = "zero", tuned: dict | str | Path | None = None,
                        train_episodes: int = 64, progress: bool = True) -> dict:
    """The learned decision layers of ``checkpoints`` (``train hybrid`` run folders of one
    task; every seed's policy) against the fixed policies and every tuned rule family, on
    ``episodes`` held-out releases of the task (the releases of :func:`headroom`).

    The rules are tuned on ``train_episodes`` training releases unless ``tuned`` gives the
    tuned parameters (the ``"tuned"`` entry of a :func:`headroom` result, or its JSON file).
    Writes under ``out``: ``hybrid_eval.json`` (summaries, paired comparisons of every
    learned layer against always-``FOLLOW``, always-``COMMUNICATE`` and the best tuned rule,
    the rules' Pareto frontier), ``hybrid_eval.md``, ``hybrid_pareto.png`` (the frontier and
    the learned layers with intervals), ``hybrid_timeline.png`` and each run's learning
    curves (``<name>_learning_curve.png``).

    Raises:
        ValueError: a checkpoint that was not trained on the hybrid env, or checkpoints of
            different tasks.
    """
    from infomarl.experiments.train import load_policy

    if isinstance(checkpoints, str | Path):
        checkpoints = [checkpoints]
    if not checkpoints:
        raise ValueError("`checkpoints` is empty")
    tasks, learned = [], {}
    for ck in checkpoints:
        run_dir = Path(ck)
        run_dir = run_dir if run_dir.is_dir() else run_dir.parent
        task_file = run_dir / "hybrid_task.json"
        policy, config, header = load_policy(ck)
        if header.get("env") != "hybrid" or not task_file.exists():
            raise ValueError(f"checkpoint {str(ck)!r} was not trained on the hybrid env (env "
                             f"{header.get('env')!r}); train one with `infomarl train hybrid`")
        task = HybridTask.from_dict(json.loads(task_file.read_text()))
        tasks.append(task)
        algo = header.get("algorithm", "vm3ac")
        for s in range(int(header["seeds"])):
            learned[f"learned {algo} ({run_dir.name}, seed {s})"] = learned_policy(
                take(policy, s), z)
    if any(t != tasks[0] for t in tasks):
        raise ValueError("the checkpoints were trained on different hybrid tasks")
    task = tasks[0]
    env = make_hybrid_env(task)
    spec_dim = next(iter(learned.values())).policy.obs_dim
    if spec_dim != env.obs_size:
        raise ValueError(f"the checkpoint's policy reads observations of size {spec_dim}, but "
                         f"this version's hybrid env gives {env.obs_size}: retrain it")
    if isinstance(tuned, str | Path):
        tuned = json.loads(Path(tuned).read_text())
        tuned = tuned.get("tuned", tuned)
    rules = {p: p for p in FIXED_POLICIES}
    rules |= _tuned_rules(task, tuned, train_episodes, seed, progress)
    test = release_sources(jax.random.fold_in(jax.random.key(seed), 1), episodes,
                           task.scenario)
    eps = run_episodes(env, rules | learned, *test, progress=progress, traces=True)
    summary = summarize(eps)
    best = min((n for n in summary if n.startswith("tuned: ")),
               key=lambda n: summary[n]["objective"]["mean"])
    comparisons = {n: {"vs_follow": compare(eps, n, "heuristic alone"),
                       "vs_communicate": compare(eps, n, "heuristic+communicate"),
                       "vs_best_rule": compare(eps, n, best)} for n in learned}
    front = pareto_front({n: summary[n] for n in summary if n not in learned})
    beyond = {n: not any(summary[r]["cost"]["mean"] <= summary[n]["cost"]["mean"]
                         and summary[r]["final_error"]["mean"] <= summary[n]["final_error"]["mean"]
                         for r in front) for n in learned}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"checkpoints": [str(c) for c in checkpoints], "task": asdict(task),
              "episodes": episodes, "best_rule": best, "rules_pareto_front": front,
              "learned_on_or_beyond_front": beyond, "comparisons": comparisons,
              "summary": summary}
    (out / "hybrid_eval.json").write_text(json.dumps(result, indent=1))
    table = markdown_table({task.name or "hybrid": summary})
    (out / "hybrid_eval.md").write_text(table)
    result["table"] = table
    result["figure"] = str(plot_pareto(out / "hybrid_pareto.png", summary,
                                       learned=tuple(learned),
                                       title=f"{task.name or 'hybrid'} task, {episodes} "
                                             "held-out releases"))
    show = ["heuristic alone", "heuristic+communicate", best, next(iter(learned))]
    result["timeline"] = str(plot_timeline(out / "hybrid_timeline.png",
                                           {n: eps[n]["trace"] for n in show}))
    for ck in checkpoints:
        run_dir = Path(ck) if Path(ck).is_dir() else Path(ck).parent
        train_file = run_dir / "train.json"
        if train_file.exists():
            curves = json.loads(train_file.read_text())["curves"]
            curves["references"] = {
                "follow": {k: summary["heuristic alone"][k]["mean"] for k in
                           ("final_error", "cost", "objective")},
                "communicate": {k: summary["heuristic+communicate"][k]["mean"] for k in
                                ("final_error", "cost", "objective")},
                "best_rule": {k: summary[best][k]["mean"] for k in
                              ("final_error", "cost", "objective")}}
            plot_hybrid_curves(out / f"{run_dir.name}_learning_curve.png", curves,
                               title=f"{run_dir.name}: learning curves")
    return result

"""Hybrid information-driven MARL end to end: train the decision layer, evaluate it against
fixed high-level policies on seeded releases, write the table, JSON and figure.

``infomarl train hybrid --algo vm3ac|masac`` and ``infomarl evaluate hybrid CHECKPOINT`` call
:func:`run_train_hybrid` and :func:`run_evaluate_hybrid`.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from types import MappingProxyType

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from infomarl.experiments.localize import make_env as make_plume_env
from infomarl.experiments.localize import sample_release
from infomarl.plumes.scenarios import SCENARIOS, get_scenario
from infomarl.policies.hybrid import (
    COMMUNICATE,
    DECISIONS,
    FOLLOW,
    HOLD,
    QUIET,
    HybridPlumeSearch,
    HybridRewardConfig,
)
from infomarl.tree import take

__all__ = ["HybridTask", "ALGOS", "FIXED_POLICIES", "STAGED_THRESHOLDS", "make_hybrid_env",
           "hybrid_learner_config", "fixed_policy", "learned_policy", "LearnedPolicy",
           "rollout", "evaluate_policies", "run_train_hybrid", "run_evaluate_hybrid",
           "markdown_table", "plot_hybrid_eval"]

ALGOS = ("vm3ac", "masac")
#: The fixed high-level policies the learner is compared with.
FIXED_POLICIES = ("heuristic+communicate", "heuristic alone", "staged heuristic", "hold",
                  "random")
#: The ``"staged heuristic"``'s normalized-entropy thresholds: ``COMMUNICATE`` while
#: ``h > talk``, then ``FOLLOW``, then ``QUIET`` once ``h < quiet``.
STAGED_THRESHOLDS = MappingProxyType({"talk": 0.9, "quiet": 0.1})  # read-only
LOCALIZED_M = 5.0


@dataclass(frozen=True)
class HybridTask:
    """The hybrid task: a named scenario, the team, the decision grain and the reward.

    Attributes:
        scenario: named scenario (``"default"`` or ``"sparse"``).
        num_agents: agents.
        num_particles: particles per agent's filter.
        max_steps: low-level steps per episode (a multiple of ``macro_steps``).
        macro_steps: low-level steps per decision.
        communication: the radio's reach (``"range"``: the scenario's ``comm_range``;
            ``"full"``); only ``COMMUNICATE`` transmits.
        reward: :class:`~infomarl.policies.hybrid.HybridRewardConfig` fields.
    """

    scenario: str = "default"
    num_agents: int = 3
    num_particles: int = 128
    max_steps: int = 60
    macro_steps: int = 5
    communication: str = "range"
    reward: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; choose from "
                             f"{tuple(SCENARIOS)}")
        HybridRewardConfig(**self.reward)  # validates the weights

    @classmethod
    def from_dict(cls, d: dict) -> HybridTask:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown HybridTask fields {unknown}")
        return cls(**d)


def make_hybrid_env(task: HybridTask = HybridTask(), scenario: str | None = None
                    ) -> HybridPlumeSearch:
    """The :class:`HybridPlumeSearch` of ``task`` (optionally on another named scenario)."""
    named = get_scenario(scenario or task.scenario)
    base = make_plume_env(named, task.num_agents, task.max_steps,
                          num_particles=task.num_particles, communication=task.communication)
    return HybridPlumeSearch(base, macro_steps=task.macro_steps,
                             reward=HybridRewardConfig(**task.reward))


def hybrid_learner_config(algo: str, env: HybridPlumeSearch, total_steps: int,
                          overrides: dict | None = None):
    """The learner preset for the hybrid task: short episodes (``num_macro_steps``
    decisions), ``gamma`` 0.95, a buffer as long as the run, critic faster than the actor,
    4 envs in parallel; then ``overrides`` (``VM3ACConfig`` fields)."""
    from infomarl.policies import vm3ac

    if algo not in ALGOS:
        raise ValueError(f"unknown --algo {algo!r}; choose from {ALGOS}")
    num_envs = 4
    cfg = {"total_steps": int(total_steps), "num_envs": num_envs,
           "steps_per_chunk": env.num_macro_steps, "buffer_size": max(int(total_steps), 64),
           "batch_size": 64, "learning_starts": max(min(int(total_steps) // 10, 512), 64),
           "gamma": 0.95, "actor_lr": 1e-4, "critic_lr": 1e-3, "hidden": (64, 64)}
    cfg.update(overrides or {})
    if "hidden" in cfg:
        cfg["hidden"] = tuple(cfg["hidden"])
    try:
        return vm3ac.masac_config(**cfg) if algo == "masac" else vm3ac.VM3ACConfig(**cfg)
    except TypeError as err:
        raise ValueError(f"bad learner option: {err}") from err


# -- high-level policies ----------------------------------------------------------------------
_CONSTANT = {"heuristic+communicate": COMMUNICATE, "heuristic alone": FOLLOW, "hold": HOLD,
             "random": -1, "staged heuristic": -2}


def _fixed_decide(code):
    """The fixed policy ``FIXED_POLICIES[code]``; ``code`` may be traced, so every fixed
    policy shares one compiled rollout."""
    table = jnp.asarray([_CONSTANT[p] for p in FIXED_POLICIES], jnp.int32)

    def decide(key, obs):
        rnd = jax.random.randint(key, (obs.shape[0],), 0, len(DECISIONS)).astype(jnp.int32)
        const = jnp.full((obs.shape[0],), table[code], jnp.int32)
        h = obs[:, 0]  # the agent's normalized posterior entropy (HybridPlumeSearch.get_obs)
        staged = jnp.where(h > STAGED_THRESHOLDS["talk"], COMMUNICATE,
                           jnp.where(h > STAGED_THRESHOLDS["quiet"], FOLLOW, QUIET))
        return jnp.where(table[code] == -1, rnd,
                         jnp.where(table[code] == -2, staged, const)).astype(jnp.int32)

    return decide


def fixed_policy(name: str):
    """``decide(key, obs[A, D]) -> decisions[A]`` of a fixed high-level policy:
    ``"heuristic+communicate"`` (always ``COMMUNICATE``: the pure heuristic with sharing),
    ``"heuristic alone"`` (always ``FOLLOW``), ``"staged heuristic"`` (a hand rule on the
    agent's normalized posterior entropy ``h``, the first observation: ``COMMUNICATE`` while
    ``h > 0.9``, ``FOLLOW``, then ``QUIET`` once ``h < 0.1``; see
    :data:`STAGED_THRESHOLDS`), ``"hold"`` or ``"random"`` decisions."""
    if name not in FIXED_POLICIES:
        raise ValueError(f"unknown fixed policy {name!r}; choose from {FIXED_POLICIES}")
    return _fixed_decide(FIXED_POLICIES.index(name))


class LearnedPolicy(eqx.Module):
    """``decide(key, obs[A, D]) -> decisions[A]`` of a trained actor: deterministic (argmax),
    with execution latent ``z`` (see ``vm3ac.act``). A pytree (the actor's weights are its
    leaves), so :func:`evaluate_policies` passes it to one compiled rollout as an argument
    instead of compiling the weights in."""

    policy: object
    z: object = eqx.field(static=True)

    def __call__(self, key, obs):
        from infomarl.policies import vm3ac

        return vm3ac.act(self.policy, obs, self.z).astype(jnp.int32)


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


def rollout(key, env: HybridPlumeSearch, decide, source):
    """One episode from ``env.reset(key, source)`` under ``decide``; jittable.

    Returns:
        dict: ``error [T, A]`` (m, every low-level step), ``decisions [M, A]``, ``reward
        [M, A]`` (the env's per-agent rewards, :class:`HybridRewardConfig`), and the final
        cumulative ``energy``, ``exposure``, ``messages``, ``distance`` ``[A]``.
    """
    key_reset, key_run = jax.random.split(key)
    obs, state = env.reset(key_reset, source)

    def body(carry, k):
        obs, state = carry
        k_dec, k_step = jax.random.split(k)
        arr = jnp.stack([obs[a] for a in env.agents])
        decisions = decide(k_dec, arr)
        state, reward, infos, trace = env.macro_step(k_step, state, decisions)
        return (env.get_obs(state), state), (trace["estimate_error"], decisions, reward)

    (_, state), (errors, decisions, rewards) = jax.lax.scan(
        body, (obs, state), jax.random.split(key_run, env.num_macro_steps))
    return {"error": errors.reshape(-1, env.base.num_agents), "decisions": decisions,
            "reward": rewards,
            "energy": state.energy, "exposure": state.exposure,
            "messages": state.base.messages, "distance": state.base.distance}


def _interval(x) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "ci95": [None, None], "n": 0}
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size) if x.size > 1 else 0.0
    return {"mean": float(x.mean()), "ci95": [float(x.mean() - half), float(x.mean() + half)],
            "n": int(x.size)}


def episode_metrics(out: dict) -> dict:
    """Team figures of one rollout: ``final_error`` (m, team mean at the end),
    ``steps_to_localize`` (first low-level step with team-mean error < 5 m, NaN if never),
    ``energy``, ``exposure``, ``messages`` (team sums), ``return`` (the learner's objective:
    the team reward, the mean over agents, summed over the decisions, undiscounted),
    decision frequencies."""
    err = np.asarray(out["error"]).mean(axis=1)
    below = np.nonzero(err < LOCALIZED_M)[0]
    dec = np.asarray(out["decisions"]).ravel()
    return {"final_error": float(err[-1]),
            "steps_to_localize": float(below[0] + 1) if below.size else np.nan,
            "energy": float(np.sum(out["energy"])), "exposure": float(np.sum(out["exposure"])),
            "messages": float(np.sum(out["messages"])),
            "return": float(np.asarray(out["reward"]).mean(axis=1).sum()),
            "decision_frequency": {d: float(np.mean(dec == i)) for i, d in enumerate(DECISIONS)}}


def _compiled_rollout(env: HybridPlumeSearch, rules: list):
    """``run(key, source, code)``: one compiled rollout for every policy of an evaluation.

    ``code`` (traced) picks the decision rule: ``0 .. len(FIXED_POLICIES) - 1`` the fixed
    policies, then ``rules`` in order. The rules' arrays (a :class:`LearnedPolicy`'s weights)
    are arguments of the compiled function, other leaves static.
    """
    num_fixed = len(FIXED_POLICIES)

    @eqx.filter_jit
    def run(key, source, code, rules):
        branches = [lambda k, obs: _fixed_decide(jnp.minimum(code, num_fixed - 1))(k, obs)]
        branches += [lambda k, obs, rule=rule: jnp.asarray(rule(k, obs), jnp.int32)
                     for rule in rules]
        branch = jnp.maximum(code - num_fixed + 1, 0)
        return rollout(key, env, lambda k, obs: jax.lax.switch(branch, branches, k, obs),
                       source)

    return lambda key, source, code: run(key, source, code, tuple(rules))


def evaluate_policies(key, env: HybridPlumeSearch, policies: dict, episodes: int, *,
                      scenario: str = "default", progress: bool = True) -> dict:
    """Every policy on the same ``episodes`` seeded releases of ``env``'s scenario.

    Args:
        key: PRNG key (releases and episode keys; the same for every policy).
        env: the hybrid env.
        policies: name -> ``decide(key, obs[A, D]) -> decisions[A]`` (e.g.
            :func:`learned_policy`), or the name of one of :data:`FIXED_POLICIES`. All of
            them run in one rollout compiled once per call (a :class:`LearnedPolicy`'s
            weights are arguments of it, not constants compiled in).
        episodes: releases.
        scenario: the named scenario ``env`` was built on (its release box).

    Returns:
        name -> ``final_error``, ``steps_to_localize``, ``energy``, ``messages``,
        ``exposure``, ``return`` (each ``{"mean", "ci95", "n"}``; ``steps_to_localize`` over the
        localized episodes), ``localized_fraction``, ``decision_frequency``, ``seconds``.

    Raises:
        ValueError: a policy name that is not one of :data:`FIXED_POLICIES`.
    """
    named = get_scenario(scenario)
    key_src, key_eps = jax.random.split(key)
    sources = [sample_release(k, named) for k in jax.random.split(key_src, episodes)]
    keys = jax.random.split(key_eps, episodes)
    unknown = [d for d in policies.values() if isinstance(d, str) and d not in FIXED_POLICIES]
    if unknown:
        raise ValueError(f"unknown fixed policies {unknown}; choose from {FIXED_POLICIES}")
    rules, codes = [], {}  # codes: name -> its rule's index in the one compiled rollout
    for name, decide in policies.items():
        if isinstance(decide, str):
            codes[name] = jnp.int32(FIXED_POLICIES.index(decide))
        else:
            codes[name] = jnp.int32(len(FIXED_POLICIES) + len(rules))
            rules.append(decide)
    run = _compiled_rollout(env, rules)
    results = {}
    with tqdm(total=episodes * len(policies), desc="evaluate", disable=not progress) as bar:
        for name, code in codes.items():
            start, rows = time.perf_counter(), []
            for k, src in zip(keys, sources, strict=True):
                rows.append(episode_metrics(jax.device_get(run(k, src, code))))
                bar.set_postfix(policy=name)
                bar.update(1)
            res = {m: _interval([r[m] for r in rows])
                   for m in ("final_error", "steps_to_localize", "energy", "messages",
                             "exposure", "return")}
            res["localized_fraction"] = float(np.mean([np.isfinite(r["steps_to_localize"])
                                                       for r in rows]))
            res["decision_frequency"] = {d: float(np.mean([r["decision_frequency"][d]
                                                           for r in rows]))
                                         for d in DECISIONS}
            res["seconds"] = time.perf_counter() - start
            results[name] = res
    return results


def markdown_table(results: dict) -> str:
    """The evaluation as a Markdown table (means with 95 % intervals)."""
    def cell(m):
        if m["mean"] is None:
            return "—"
        return f"{m['mean']:.3g} [{m['ci95'][0]:.3g}, {m['ci95'][1]:.3g}]"

    lines = []
    for scenario, res in results.items():
        lines += [f"### {scenario}", "",
                  "| policy | final error (m) | steps to 5 m | localized | energy | messages "
                  "| exposure | return |", "|---|---|---|---|---|---|---|---|"]
        for name, r in res.items():
            lines.append(f"| {name} | {cell(r['final_error'])} | {cell(r['steps_to_localize'])}"
                         f" | {r['localized_fraction']:.0%} | {cell(r['energy'])} | "
                         f"{cell(r['messages'])} | {cell(r['exposure'])} | {cell(r['return'])} |")
        lines.append("")
    return "\n".join(lines)


def plot_hybrid_eval(path: Path, results: dict) -> Path:
    """Bars (final error, energy; 95 % intervals) and the Pareto plot of error against
    energy + exposure, one row per scenario."""
    from infomarl.plotting import new_figure

    scen = list(results)
    fig, axes = new_figure(len(scen), 3, figsize=(15, 4.2 * len(scen)), squeeze=False,
                           constrained_layout=True)
    for row, scenario in enumerate(scen):
        res = results[scenario]
        names = list(res)
        for col, metric in enumerate(("final_error", "energy")):
            ax = axes[row, col]
            means = [res[n][metric]["mean"] or 0.0 for n in names]
            lo = [m - (res[n][metric]["ci95"][0] or m) for n, m in zip(names, means,
                                                                         strict=True)]
            hi = [(res[n][metric]["ci95"][1] or m) - m for n, m in zip(names, means,
                                                                         strict=True)]
            ax.bar(range(len(names)), means, yerr=[lo, hi], capsize=4,
                   color=[f"C{i}" for i in range(len(names))])
            ax.set_xticks(range(len(names)), names, rotation=25, ha="right", fontsize=8)
            ax.set_title(f"{scenario}: {metric.replace('_', ' ')} (95 % CI)", fontsize=10)
        ax = axes[row, 2]
        for i, n in enumerate(names):
            cost = (res[n]["energy"]["mean"] or 0.0) + (res[n]["exposure"]["mean"] or 0.0)
            ax.errorbar(cost, res[n]["final_error"]["mean"] or 0.0,
                        yerr=[[(res[n]["final_error"]["mean"] or 0)
                               - (res[n]["final_error"]["ci95"][0] or 0)],
                              [(res[n]["final_error"]["ci95"][1] or 0)
                               - (res[n]["final_error"]["mean"] or 0)]],
                        fmt="o", color=f"C{i}", label=n, capsize=3)
        ax.set(xlabel="energy + exposure (team, per episode)", ylabel="final error (m)",
               title=f"{scenario}: error vs cost (lower left is better)")
        ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


# -- CLI back ends ----------------------------------------------------------------------------
def run_train_hybrid(algo: str, *, out, steps: int = 4000, seeds: int = 1, seed: int = 0,
                     task: HybridTask = HybridTask(), learner: dict | None = None,
                     resume: bool = False, checkpoint_every: int = 10,
                     progress: bool = True) -> dict:
    """Train the decision layer with ``algo`` (``"vm3ac"`` or ``"masac"``) on ``task``.

    Writes what :func:`infomarl.experiments.train.train_env` writes (checkpoints every
    ``checkpoint_every`` chunks, resumable, ``learning_curve.png``, ``train.json``) plus
    ``hybrid_task.json`` (the task, so that evaluation rebuilds the same env).
    """
    from infomarl.experiments.train import train_env

    if algo not in ALGOS:
        raise ValueError(f"unknown --algo {algo!r}; choose from {ALGOS}")
    env = make_hybrid_env(task)
    config = hybrid_learner_config(algo, env, steps, learner)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "hybrid_task.json").write_text(json.dumps(asdict(task), indent=1))
    summary = train_env(env, config, out=out, seeds=seeds, seed=seed, algorithm=algo,
                        env_name="hybrid", env_kwargs=asdict(task), resume=resume,
                        checkpoint_every=checkpoint_every, progress=progress)
    summary["task"] = asdict(task)
    return summary


def run_evaluate_hybrid(checkpoint, *, episodes: int = 20, out="results",
                        scenarios: tuple[str, ...] = ("default", "sparse"), seed: int = 0,
                        z: str = "zero", progress: bool = True) -> dict:
    """The learned decision layer of ``checkpoint`` (a run folder of
    :func:`run_train_hybrid`; seed 0's policy) against :data:`FIXED_POLICIES` on
    ``episodes`` seeded releases of each scenario. Writes ``hybrid_eval.json``,
    ``hybrid_eval.md`` and ``hybrid_eval.png`` (bars with intervals and the Pareto plot of
    error against energy + exposure) under ``out``.

    Raises:
        ValueError: a checkpoint that was not trained on the hybrid env.
    """
    from infomarl.experiments.train import load_policy

    run_dir = Path(checkpoint)
    run_dir = run_dir if run_dir.is_dir() else run_dir.parent
    task_file = run_dir / "hybrid_task.json"
    policy, config, header = load_policy(checkpoint)
    if header.get("env") != "hybrid" or not task_file.exists():
        raise ValueError(f"checkpoint {str(checkpoint)!r} was not trained on the hybrid env "
                         f"(env {header.get('env')!r}); train one with `infomarl train hybrid`")
    task = HybridTask.from_dict(json.loads(task_file.read_text()))
    policy0 = take(policy, 0)
    name = f"learned ({header.get('algorithm', 'vm3ac')})"
    results = {}
    for scenario in scenarios:
        env = make_hybrid_env(task, scenario)
        policies = {name: learned_policy(policy0, z)} | {p: p for p in FIXED_POLICIES}
        results[scenario] = evaluate_policies(jax.random.key(seed), env, policies, episodes,
                                              scenario=scenario, progress=progress)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"checkpoint": str(checkpoint), "task": asdict(task), "episodes": episodes,
               "results": results}
    (out / "hybrid_eval.json").write_text(json.dumps(summary, indent=1))
    table = markdown_table(results)
    (out / "hybrid_eval.md").write_text(table)
    summary["table"] = table
    summary["figure"] = str(plot_hybrid_eval(out / "hybrid_eval.png", results))
    return summary

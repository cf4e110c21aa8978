"""The 5-agent localization: three motion policies on the same release, with the figure."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from infomarl.envs.plume_search import PlumeSearch
from infomarl.experiments.demo import default_scenario
from infomarl.plumes.source import SourceParams
from infomarl.policies.heuristics import (
    Heuristic,
    cost_weight_motion,
    info_gain_motion,
    random_motion,
    team_actions_dict,
)

__all__ = ["LocalizeConfig", "POLICIES", "make_policy", "make_advance", "run_policy",
           "run_localize", "sample_release", "summarize"]

POLICIES = ("info", "cost", "random")


def make_policy(name: str) -> Heuristic:
    """``"info"`` (EIG), ``"cost"`` (cost-only) or ``"random"``."""
    if name == "info":
        return info_gain_motion()
    if name == "cost":
        return cost_weight_motion()
    if name == "random":
        return random_motion()
    raise ValueError(f"unknown `policy` {name!r}; choose from {POLICIES} or 'all'")


@dataclass(frozen=True)
class LocalizeConfig:
    """Settings of ``infomarl localize``.

    Attributes:
        num_agents: agents in the team.
        num_steps: steps per run.
        policies: which policies to run (subset of :data:`POLICIES`).
        seed: seed of the release, the agents' filters and the policies.
        num_particles: particles per agent.
        communication: ``"full"``, ``"range"`` or ``"none"``.
        out: output folder (must not be an existing file).
        progress: show a progress bar.
        chunk: steps per jitted call (the progress bar's granularity).
    """

    num_agents: int = 5
    num_steps: int = 300
    policies: tuple[str, ...] = POLICIES
    seed: int = 0
    num_particles: int = 1024
    communication: str = "full"
    out: str = "results"
    progress: bool = True
    chunk: int = 25


def _check_out(out) -> Path:
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"`out` {str(path)!r} exists and is not a directory; refusing to "
                         "overwrite it")
    return path


def make_advance(env: PlumeSearch, policy: Heuristic, chunk: int):
    """A jitted ``advance(key, state) -> (state, records)`` running ``chunk`` steps of a policy.

    Build it once per (env, policy) and reuse it across seeds: it compiles on the first call.
    """

    @jax.jit
    def advance(key, state):
        def body(state, k):
            key_act, key_step = jax.random.split(k)
            actions = policy.act(key_act, env, state)
            _, state, _, _, info = env.step_env(key_step, state, team_actions_dict(env, actions))
            return state, (state.positions, state.last_measurement, info["information_gain"],
                           info["estimate_error"], info["distance"])

        return jax.lax.scan(body, state, jax.random.split(key, chunk))

    return advance


def run_policy(key, env: PlumeSearch, policy: Heuristic, source: SourceParams,
               num_steps: int, chunk: int = 25, progress=None, advance=None) -> dict:
    """Run one policy for ``num_steps`` from ``env.reset(key, source)``.

    Args:
        advance: a :func:`make_advance` function to reuse (built here when ``None``).

    Returns numpy arrays: ``positions [T + 1, A, 2]``, ``measurements [T, A]``,
    ``information_gain [T, A]``, ``estimate_error [T, A]``, ``distance [T, A]``, the final
    ``state`` and ``compile_s`` / ``run_s`` timings (``compile_s`` includes the first chunk).
    """
    key_reset, key_run = jax.random.split(key)
    _, state = env.reset(key_reset, source)
    positions0 = np.asarray(state.positions)[None]
    if advance is None:
        advance = make_advance(env, policy, chunk)

    records, start = [], time.perf_counter()
    compile_s = None
    keys = jax.random.split(key_run, -(-num_steps // chunk))
    for k in keys:
        state, rec = advance(k, state)
        jax.block_until_ready(rec)
        if compile_s is None:
            compile_s = time.perf_counter() - start
        records.append(rec)
        if progress is not None:
            progress.update(chunk)
    run_s = time.perf_counter() - start - compile_s
    cat = [np.concatenate([np.asarray(r[i]) for r in records])[:num_steps] for i in range(5)]
    return {"positions": np.concatenate([positions0, cat[0]]), "measurements": cat[1],
            "information_gain": cat[2], "estimate_error": cat[3], "distance": cat[4],
            "state": state, "compile_s": compile_s, "run_s": run_s}


def summarize(run: dict, threshold_m: float = 5.0) -> dict:
    """Per-policy figures of a run (team = mean over agents of each agent's figures)."""
    gain = run["information_gain"].sum(axis=1)  # team gain per step (nats)
    err = run["estimate_error"].mean(axis=1)
    below = np.nonzero(err < threshold_m)[0]
    return {
        "cumulative_information_gain_nats": float(gain.sum()),
        "final_estimate_error_m": float(err[-1]),
        "steps_to_error_below_5m": int(below[0]) + 1 if below.size else None,
        "distance_travelled_m": float(run["distance"][-1].sum()),
        "compile_s": run["compile_s"],
        "run_s": run["run_s"],
    }


def sample_release(key, scenario) -> SourceParams:
    """A release in the upwind part of the default domain (x in [10, 60] m, y in [20, 80] m,
    ``log_rate`` within 0.5 of the prior mean), so that there is a plume inside the domain."""
    u = jax.random.uniform(key, (3,))
    return SourceParams(10.0 + 50.0 * u[0], 20.0 + 60.0 * u[1],
                        scenario.prior.log_rate_mean + 0.5 * (2 * u[2] - 1))


def run_localize(config: LocalizeConfig = LocalizeConfig()) -> dict:
    """Run the policies on one release; write ``localize.png`` and ``summary.json``.

    Returns:
        The summary dictionary.
    """
    from infomarl.plotting import plot_localization

    out = _check_out(config.out)
    for p in config.policies:
        make_policy(p)
    scenario = default_scenario()
    env = PlumeSearch(scenario, config.num_agents, config.num_steps,
                      num_particles=config.num_particles, communication=config.communication)
    key = jax.random.key(config.seed)
    key_src, key_runs = jax.random.split(key)
    source = sample_release(key_src, scenario)
    runs = {}
    total = config.num_steps * len(config.policies)
    with tqdm(total=total, desc="localize", disable=not config.progress, unit="step") as bar:
        for name in config.policies:
            bar.set_postfix(policy=name)
            # Same release, same start, same filter seeds: only the policy differs.
            runs[name] = run_policy(key_runs, env, make_policy(name), source, config.num_steps,
                                    config.chunk, bar)
    summary = {"config": asdict(config),
               "source": {"x": float(source.x), "y": float(source.y),
                          "log_rate": float(source.log_rate)},
               "policies": {name: summarize(run) for name, run in runs.items()}}
    if "info" in runs and "random" in runs:
        info, rnd = summary["policies"]["info"], summary["policies"]["random"]
        summary["info_over_random_information_gain"] = (
            info["cumulative_information_gain_nats"]
            / max(rnd["cumulative_information_gain_nats"], 1e-12))
    out.mkdir(parents=True, exist_ok=True)
    first = config.policies[0]
    final = runs[first]["state"]
    belief = jax.tree.map(lambda v: v[0], final.filters.belief)
    noise = np.asarray(scenario.sensor.noise_std(jnp.asarray(runs[first]["measurements"])))
    png = plot_localization(
        out / "localize.png", bounds=np.asarray(scenario.prior.bounds), runs=runs,
        track_policy=first, particles=np.asarray(belief.array()),
        weights=np.asarray(belief.weights()),
        truth=np.array([float(source.x), float(source.y)]), noise_std=noise)
    summary["figure"] = str(png)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary

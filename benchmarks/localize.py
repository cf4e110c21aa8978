"""The position paper's claim, measured: information vs cost-only vs random motion.

For each named scenario (``default``, ``sparse``) and communication mode (``full``,
``range``, ``none``), runs every policy on the same releases (seeds; 5 agents), and reports
the median and a 95 % interval (2.5-97.5 percentiles over seeds) of: the team's cumulative
information gain; the mean per-step gain over the last 100 steps; the final posterior
entropy (Gaussian, nats); the posterior density at the true source (per m^2); the steps
until the mean estimate error is under 5 m (runs that never get there count as
``steps + 1``); the final error; the fraction of readings above background; messages sent.
Per-seed info/random ratios of the gains, of the posterior volumes ``exp(H_random -
H_info)`` and of the densities at the source come with their intervals. Budgets from the
environment: ``INFOMARL_BENCH_SEEDS`` (20), ``INFOMARL_BENCH_STEPS`` (300),
``INFOMARL_BENCH_PARTICLES`` (1024), ``INFOMARL_BENCH_SCENARIOS`` (default,sparse),
``INFOMARL_BENCH_COMMS`` (full,range,none); ``INFOMARL_BENCH_THROUGHPUT=1`` adds environment
throughput with and without inference, against mpe2's ``simple_spread``. Prints one JSON
line.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from benchmarks._common import emit
from infomarl.envs import PlumeSearch
from infomarl.experiments.localize import (
    POLICIES,
    make_advance,
    make_env,
    make_policy,
    run_policy,
    sample_release,
    summarize,
)
from infomarl.plumes.scenarios import default_scenario, get_scenario

NUM_SEEDS = int(os.environ.get("INFOMARL_BENCH_SEEDS", "20"))
NUM_STEPS = int(os.environ.get("INFOMARL_BENCH_STEPS", "300"))
NUM_PARTICLES = int(os.environ.get("INFOMARL_BENCH_PARTICLES", "1024"))
SCENARIO_NAMES = tuple(os.environ.get("INFOMARL_BENCH_SCENARIOS", "default,sparse").split(","))
COMMS = tuple(os.environ.get("INFOMARL_BENCH_COMMS", "full,range,none").split(","))
MEASURES = ("cumulative_information_gain_nats", "mean_step_information_gain_last100_nats",
            "final_entropy_nats", "density_at_source_per_m2", "steps_to_error_below_5m",
            "final_estimate_error_m", "fraction_above_background", "messages")


def _interval(values) -> dict:
    v = np.asarray(values, float)
    return {"median": float(np.median(v)), "p2.5": float(np.percentile(v, 2.5)),
            "p97.5": float(np.percentile(v, 97.5))}


def _throughput(env, num_envs, steps=50) -> float:
    """Environment steps per second; ``num_envs = 1`` runs one env without ``vmap``.

    (Under ``vmap`` over environments the filters' tempering loop and move branch become
    ``select``s and every stage computes every move, so one env is measured unbatched.)
    """
    if num_envs == 1:
        _, states = env.reset(jax.random.key(0))
        acts = {a: jnp.zeros((), jnp.int32) for a in env.agents}
        step = env.step
    else:
        _, states = jax.vmap(env.reset)(jax.random.split(jax.random.key(0), num_envs))
        acts = {a: jnp.zeros((num_envs,), jnp.int32) for a in env.agents}
        step = jax.vmap(env.step)

    @jax.jit
    def run(states, key):
        def body(states, k):
            ks = k if num_envs == 1 else jax.random.split(k, num_envs)
            _, states, *_ = step(ks, states, acts)
            return states, None
        return jax.lax.scan(body, states, jax.random.split(key, steps))[0]

    jax.block_until_ready(run(states, jax.random.key(1)))
    start = time.perf_counter()
    jax.block_until_ready(run(states, jax.random.key(2)))
    return num_envs * steps / (time.perf_counter() - start)


def _mpe2_throughput(steps=2000):
    try:
        from mpe2 import simple_spread_v4
    except ImportError:
        return None
    env = simple_spread_v4.parallel_env(N=5, max_cycles=steps + 1, continuous_actions=False)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    for _ in range(steps):
        env.step({a: int(rng.integers(5)) for a in env.agents})
    return steps / (time.perf_counter() - start)


def _cell(scenario_name: str, comm: str, bar) -> dict:
    named = get_scenario(scenario_name)
    env = make_env(named, 5, NUM_STEPS, num_particles=NUM_PARTICLES, communication=comm)
    rows = {p: [] for p in POLICIES}
    for p in POLICIES:
        policy = make_policy(p)
        advance = make_advance(env, policy, 25)
        for seed in range(NUM_SEEDS):
            key_src, key_run = jax.random.split(jax.random.key(seed))
            source = sample_release(key_src, named)
            run = run_policy(key_run, env, policy, source, NUM_STEPS, 25, advance=advance)
            s = summarize(run, source=source)
            if s["steps_to_error_below_5m"] is None:
                s["steps_to_error_below_5m"] = NUM_STEPS + 1
            rows[p].append(s)
            bar.update(1)
    out = {p: {m: _interval([r[m] for r in rows[p]]) for m in MEASURES} for p in POLICIES}
    for p in POLICIES:
        out[p]["never_within_5m"] = int(sum(r["steps_to_error_below_5m"] > NUM_STEPS
                                            for r in rows[p]))
    col = lambda p, m: np.asarray([r[m] for r in rows[p]], float)  # noqa: E731
    ratios = {
        "cumulative_gain": col("info", MEASURES[0]) / col("random", MEASURES[0]),
        "last100_gain": col("info", MEASURES[1]) / np.maximum(col("random", MEASURES[1]),
                                                               1e-12),
        "posterior_volume_random_over_info": np.exp(col("random", MEASURES[2])
                                                    - col("info", MEASURES[2])),
        "density_at_source": col("info", MEASURES[3]) / np.maximum(col("random", MEASURES[3]),
                                                                    1e-300),
    }
    out["info_over_random"] = {k: _interval(v) for k, v in ratios.items()}
    out["info_over_random"]["reaches_1e3"] = {k: bool(np.median(v) >= 1e3)
                                              for k, v in ratios.items()}
    return out


def main() -> None:
    figures = {"num_seeds": NUM_SEEDS, "steps": NUM_STEPS, "agents": 5,
               "particles": NUM_PARTICLES}
    total = NUM_SEEDS * len(POLICIES) * len(SCENARIO_NAMES) * len(COMMS)
    with tqdm(total=total, desc="localize benchmark", unit="run") as bar:
        for name in SCENARIO_NAMES:
            for comm in COMMS:
                bar.set_postfix(scenario=name, communication=comm)
                figures[f"{name}/{comm}"] = _cell(name, comm, bar)
    if os.environ.get("INFOMARL_BENCH_THROUGHPUT") == "1":
        scenario = default_scenario()
        env = PlumeSearch(scenario, 5, NUM_STEPS, num_particles=1024)
        bare = PlumeSearch(scenario, 5, NUM_STEPS, num_particles=16, belief_updates=False)
        figures["env_steps_per_s_no_inference_1env"] = _throughput(bare, 1, steps=200)
        figures["env_steps_per_s_no_inference_1024envs"] = _throughput(bare, 1024, steps=50)
        figures["env_steps_per_s_5agents_1024particles_1env"] = _throughput(env, 1, steps=20)
        mpe = _mpe2_throughput()
        figures["mpe2_simple_spread_steps_per_s"] = mpe
        figures["ratio_no_inference_1env_over_mpe2"] = (
            None if mpe is None else figures["env_steps_per_s_no_inference_1env"] / mpe)
    emit("localize", figures)


if __name__ == "__main__":
    main()

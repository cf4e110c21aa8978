"""The position paper's claim, measured: information vs cost-only vs random motion.

Runs every policy on the same >= 20 releases (seeds), 5 agents x 300 steps, and reports the
median and a 95 % interval (2.5-97.5 percentiles over seeds) of the team's cumulative
information gain and of the steps until the mean estimate error is under 5 m (runs that
never get there count as ``steps + 1``), and the ratios of the medians. Also: environment
throughput with and without inference, against mpe2's ``simple_spread`` when installed, and
the default localize run's compile/run split. Prints one JSON line.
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
from infomarl.experiments.demo import default_scenario
from infomarl.experiments.localize import (
    POLICIES,
    make_advance,
    make_policy,
    run_policy,
    sample_release,
    summarize,
)

NUM_SEEDS = int(os.environ.get("INFOMARL_BENCH_SEEDS", "20"))
NUM_STEPS = 300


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


def main() -> None:
    scenario = default_scenario()
    env = PlumeSearch(scenario, 5, NUM_STEPS, num_particles=1024)
    figures = {"num_seeds": NUM_SEEDS, "steps": NUM_STEPS, "agents": 5, "particles": 1024}
    results = {p: {"gain": [], "steps": [], "error": []} for p in POLICIES}
    timing = {}
    with tqdm(total=NUM_SEEDS * len(POLICIES), desc="localize benchmark", unit="run") as bar:
        for p in POLICIES:
            policy = make_policy(p)
            advance = make_advance(env, policy, 25)
            for seed in range(NUM_SEEDS):
                key_src, key_run = jax.random.split(jax.random.key(seed))
                run = run_policy(key_run, env, policy, sample_release(key_src, scenario),
                                 NUM_STEPS, 25, advance=advance)
                s = summarize(run)
                results[p]["gain"].append(s["cumulative_information_gain_nats"])
                steps = s["steps_to_error_below_5m"]
                results[p]["steps"].append(NUM_STEPS + 1 if steps is None else steps)
                results[p]["error"].append(s["final_estimate_error_m"])
                if seed == 0:
                    timing[p] = {"compile_s": s["compile_s"], "run_s": s["run_s"]}
                bar.update(1)
    for p, r in results.items():
        figures[p] = {"cumulative_information_gain_nats": _interval(r["gain"]),
                      "steps_to_5m": _interval(r["steps"]),
                      "final_error_m": _interval(r["error"]),
                      "never_within_5m": int(sum(s > NUM_STEPS for s in r["steps"]))}
    med = lambda p, k: figures[p][k]["median"]
    figures["ratio_info_over_random_gain"] = (med("info", "cumulative_information_gain_nats")
                                              / med("random", "cumulative_information_gain_nats"))
    figures["ratio_info_over_cost_gain"] = (med("info", "cumulative_information_gain_nats")
                                            / med("cost", "cumulative_information_gain_nats"))
    figures["ratio_random_over_info_steps_to_5m"] = (med("random", "steps_to_5m")
                                                     / med("info", "steps_to_5m"))
    gain_ratio = np.asarray(results["info"]["gain"]) / np.asarray(results["random"]["gain"])
    figures["per_seed_gain_ratio_info_over_random"] = _interval(gain_ratio)
    figures["localize_seed0_timing_s"] = timing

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

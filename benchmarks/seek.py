"""Source seeking: arrival times vs OTTO's, throughput of batched infotaxis, teams of 1 vs 2.

``python -m benchmarks seek`` (or ``python benchmarks/seek.py [EPISODES]``) prints one JSON line:

* ``otto``: 2-D, ``lambda_over_dx = 1``, ``R_dt = 2`` (grid 19, ``H = 4``), ``EPISODES``
  (default 1000) episodes per policy: mean / median / 95th percentile arrival time with
  standard errors, and ``z = (ours - OTTO) / combined SE`` against OTTO's own 200-episode
  figures (11.7 +- 0.7 infotaxis, 11.3 +- 0.7 space-aware); ``agrees`` is ``|z| <= 3``.
* ``throughput``: infotaxis agent-steps per second with 256 episodes batched (slots refilled
  as episodes end), at ``lambda_over_dx`` 1 and 3, after compilation: the runner end to end
  (``run_episodes``, useful agent-steps / wall time), its steady state (every slot busy), the
  floor (the same policy + env step ``vmap``ped and scanned, no refill or bookkeeping), one
  episode alone (the like-for-like comparison with OTTO's 13-30 ms per step), and the speed-up
  over OTTO at 30 ms and 13 ms per step.
* ``teams``: 1 vs 2 infotaxis agents sharing hits (complete graph), mean arrival and the
  difference with its standard error, messages per episode.
"""

from __future__ import annotations

import math
import sys
import time

import jax
import jax.numpy as jnp

from benchmarks._common import emit
from infomarl.envs.source_seeking import SourceSeeking
from infomarl.experiments.seek import _init, make_advance, run_episodes, summarize
from infomarl.plumes.otto import HitModel
from infomarl.policies.seeking import make_seeking_policy
from infomarl.tree import take

OTTO = {"infotaxis": (11.7, 0.7), "space_aware_infotaxis": (11.3, 0.7)}
OTTO_MS_PER_STEP = (13.0, 30.0)
CHUNK = 8


def _stats(res, max_steps):
    s = summarize(res, max_steps)
    keep = ("episodes", "mean", "mean_se", "median", "median_se", "p95", "p95_se",
            "failure_rate", "failure_rate_se", "messages_per_episode")
    return {k: round(s[k], 4) if isinstance(s[k], float) else s[k] for k in keep if k in s}


def otto_comparison(episodes: int) -> dict:
    env = SourceSeeking(HitModel.otto(2, 1.0, 2.0), max_steps=1000)
    out = {}
    for name, (ref, ref_se) in OTTO.items():
        res = run_episodes(jax.random.key(2024), env, make_seeking_policy(name), episodes)
        s = _stats(res, env.max_steps)
        z = (s["mean"] - ref) / math.hypot(s["mean_se"], ref_se)
        out[name] = {**s, "otto_mean": ref, "otto_se": ref_se, "z": round(z, 2),
                     "agrees": abs(z) <= 3}
    return out


def _floor(env, policy, slots):
    """The bare computation: act + step for ``slots`` episodes, ``CHUNK`` steps, one jit."""

    def run(key, state):
        def body(s, t):
            keys = jax.random.split(jax.random.fold_in(key, t), slots)

            def one(k, st):
                k_act, k_env = jax.random.split(k)
                a = policy.act(k_act, env.agent_views(st))
                return env.step_env(k_env, st, {n: a[i] for i, n in enumerate(env.agents)})[1]

            return jax.vmap(one)(keys, s), None

        return jax.lax.scan(body, state, jnp.arange(CHUNK))[0]

    return jax.jit(run)


def _rate(fn, *args, repeat=5):
    out = fn(*args)
    jax.block_until_ready(out)
    start = time.perf_counter()
    for _ in range(repeat):
        out = fn(*args)
    jax.block_until_ready(out)
    return (time.perf_counter() - start) / repeat


def throughput(lam: float, episodes: int, slots: int = 256) -> dict:
    env = SourceSeeking(HitModel.otto(2, lam, 2.0), max_steps=1000)
    pol = make_seeking_policy("infotaxis")
    key = jax.random.key(7)
    advance = make_advance(env, pol, CHUNK)
    run_episodes(key, env, pol, episodes, batch=slots, chunk=CHUNK, advance=advance)  # compile
    res = run_episodes(key, env, pol, episodes, batch=slots, chunk=CHUNK, advance=advance)
    end_to_end = res.agent_steps / res.wall_s
    # Steady state: far more episodes than slots, so no slot idles during the timing.
    carry = _init(key, env, slots, 100 * slots)
    steady = slots * CHUNK / _rate(advance, key, carry)
    floor_fn = _floor(env, pol, slots)
    floor = slots * CHUNK / _rate(floor_fn, key, carry.state)
    alone_fn = _floor(env, pol, 1)
    one_state = take(carry.state, slice(0, 1))
    alone = CHUNK / _rate(alone_fn, key, one_state, repeat=20)
    otto_rates = [1000.0 / ms for ms in OTTO_MS_PER_STEP]
    return {"lambda_over_dx": lam, "grid_size": env.model.grid_size, "slots": slots,
            "episodes": episodes, "mean_arrival": round(float(res.arrival.mean()), 3),
            "agent_steps_per_s": round(end_to_end), "steady_agent_steps_per_s": round(steady),
            "floor_agent_steps_per_s": round(floor),
            "floor_over_steady": round(floor / steady, 2),
            "one_episode_ms_per_step": round(1000.0 / alone, 3),
            "speedup_vs_otto_13ms": round(end_to_end / otto_rates[0], 1),
            "speedup_vs_otto_30ms": round(end_to_end / otto_rates[1], 1)}


def teams(episodes: int) -> dict:
    model = HitModel.otto(2, 1.0, 2.0)
    pol = make_seeking_policy("infotaxis")
    out = {}
    for a in (1, 2):
        env = SourceSeeking(model, num_agents=a, max_steps=1000)
        res = run_episodes(jax.random.key(99), env, pol, episodes)
        out[f"agents_{a}"] = _stats(res, env.max_steps)
    m1, m2 = out["agents_1"], out["agents_2"]
    diff = m1["mean"] - m2["mean"]
    se = math.hypot(m1["mean_se"], m2["mean_se"])
    out["mean_1_minus_2"] = round(diff, 3)
    out["mean_1_minus_2_se"] = round(se, 3)
    out["two_faster"] = diff > 3 * se
    return out


def main(episodes: int = 1000) -> None:
    figures = {"otto": otto_comparison(episodes),
               "throughput": [throughput(1.0, episodes), throughput(3.0, episodes)],
               "teams": teams(episodes)}
    emit("seek", figures)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1000)

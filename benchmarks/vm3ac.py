"""VM3-AC against MASAC: matrix games, a short MPE budget with throughput, SMAX win rates.

- **Matrix games** (climbing; penalty ``k`` in -10, -50, -100), the matrix preset, ``SEEDS``
  seeds: for MASAC, VM3-AC ``mi_bound="paper"`` (no warm-up) and ``"marginal"`` (the preset's
  reward-free MI warm-up), how many seeds end with an
  optimal greedy joint action at ``z = 0`` and at the critic-chosen ``z*``, the expected payoff
  of the sampled behaviour (latent and actions drawn), the critic's largest error against the
  payoff table, and the actual MI between the two agents' actions. One compilation per
  algorithm: the four games and the seeds are vmapped together (the payoff table is an input).
- **MPE** ``simple_spread`` (JaxMARL, 3 agents, continuous): the MPE preset for ``MPE_STEPS``
  env steps per seed (default a short 40 000; ``--mpe-steps 1000000 --mpe-seeds 3`` is the
  issue's budget: 18 min for MASAC and 37 min for VM3-AC with the bilinear actor on a 2-core
  CPU), ``MPE_SEEDS`` seeds vmapped: final mean per-agent return of 50 evaluation episodes per
  seed (``z = 0`` and ``z*``), the training curves (``benchmarks/out/vm3ac_mpe.png``), and
  throughput after compilation (env steps/s with updates, time per update, VM3-AC / MASAC).
  VM3-AC runs with both actor architectures (``latent_input="bilinear"``, the MPE preset's: a
  latent-free observation trunk shared by the mixture's latents, and ``"concat"``).
- **SMAX** ``3m`` and ``2s3z`` (JaxMARL, heuristic enemy): win rate of 32 evaluation episodes
  per seed after ``SMAX_STEPS`` env steps per seed, MASAC and VM3-AC (marginal), or those of
  ``--smax-runs``.
- **Throughput** at the MPE preset (``simple_spread``, 16 envs, 2 updates per iteration,
  batch 256): after compilation, the median over ``THROUGHPUT_REPEATS`` chunks of 125
  iterations of the env steps per second with updates and the wall time per update (and per
  update and seed), for 1 and ``THROUGHPUT_SEEDS`` vmapped seeds; MASAC, and VM3-AC (marginal
  bound) with the concat and bilinear actors at mixture sizes ``THROUGHPUT_MIXTURES``, each with
  its ratio to MASAC's time per update at the same number of seeds.

- **SMAX throughput** (``smax_throughput``): env steps/s with updates at the ``smax`` preset
  (64 envs, one update per iteration, batch 256) and ms per update from chunk differences,
  the learners alternating round by round; **SMAX update** (``smax_update``): the update alone
  on a fixed batch, ms per update, XLA FLOPs, and the time over MASAC's, with variants that
  split VM3-AC's extra cost (latent only, MI bound only, and two cheaper presets that are not
  the preset: ``q_hidden=(16, 16)``, 2 latent values).

  Measured (2-core CPU shared with training runs, load 6-9; base = a88a6c4, new = the
  one-pass discrete actor step; both checkouts alternating in one process, best of 5 rounds,
  ``python -m benchmarks.vm3ac --parts smax_update`` and ``--parts smax_throughput`` give
  the same quantities for one checkout). Update alone, ms per update and seed:

  ========  ==============  ==============  =====================
  map       MASAC           VM3-AC          VM3-AC / MASAC
  ========  ==============  ==============  =====================
  3m        3.83 -> 3.08    5.72 -> 4.72    1.49 -> 1.54 (rounds 1.54-1.62)
  2s3z      9.25 -> 7.98    14.04 -> 12.62  1.52 -> 1.58 (rounds 1.44-1.58)
  ========  ==============  ==============  =====================

  (XLA: 3m 107 / 146 MFLOP per update, 1.36x; 2s3z 197 / 289 MFLOP, 1.47x; the time ratio
  follows the FLOP ratio.) Env steps/s with updates at the preset, best of 6 alternating
  chunks (load 6.0-6.6): 3m MASAC 3 883 -> 4 676, VM3-AC 3 680 -> 3 999; 2s3z MASAC
  1 975 -> 1 999, VM3-AC 1 647 -> 1 846 (a chunk is mostly the 64 SMAX envs' steps: 1 600
  env steps with 25 updates). The chunk-difference time per update is too noisy at this
  load to give a ratio (per round 0.8x-6.6x): the update-alone figures are the comparison.
  Update alone at 2s3z (new, load 7.4), over MASAC: latent only 1.09x, MI bound without a
  latent 1.24x, both (the preset) 1.49x; ``q_hidden=(16, 16)`` 1.38x, 2 latents 1.36x.

``python -m benchmarks.vm3ac [--parts matrix,mpe,smax,throughput]`` prints one JSON line
(``python -m benchmarks vm3ac`` runs every part).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import emit
from infomarl.envs import MatrixGame
from infomarl.envs.matrix_game import payoff_matrix
from infomarl.policies import vm3ac
from infomarl.policies.vm3ac import losses
from infomarl.tree import take

SEEDS = 16
GAMES = (("climbing", None), ("penalty", -10.0), ("penalty", -50.0), ("penalty", -100.0))
# "vm3ac_paper": the published bound without the MI warm-up (the paper's method; a warm-up
# on a bound that is never positive only teaches the actors to ignore z); "vm3ac_marginal":
# the preset, with the reward-free MI warm-up on the matrix games.
ALGOS = {"masac": ("masac", {}),
         "vm3ac_paper": ("vm3ac", {"mi_bound": "paper", "mi_warmup_updates": 0}),
         "vm3ac_marginal": ("vm3ac", {"mi_bound": "marginal"})}
MPE = "MPE_simple_spread_v3"
MPE_STEPS, MPE_SEEDS = 40_000, 2
SMAX_STEPS, SMAX_SEEDS, SMAX_EVAL_EVERY, SMAX_EVAL_EPISODES = 200_000, 3, 20_000, 100
THROUGHPUT_SEEDS, THROUGHPUT_MIXTURES, THROUGHPUT_REPEATS = (1, 4, 8), (2, 4, 8), 3
SMAX_TP_ROUNDS = 7
PRESETS_MPE_CHUNK = vm3ac.PRESETS["mpe"]["steps_per_chunk"]


def _ci95(x) -> list[float]:
    x = np.asarray(x, float)
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size) if x.size > 1 else float("nan")
    return [float(x.mean() - half), float(x.mean() + half)]


def _matrix(name: str) -> dict:
    algorithm, extra = ALGOS[name]
    cfg = vm3ac.preset("matrix", algorithm, **extra)
    env0 = MatrixGame("climbing")
    tables = jnp.stack([jnp.asarray(payoff_matrix(g, k=k if k is not None else -10.0))
                        for g, k in GAMES])

    def _train_on(key, table):
        env = eqx.tree_at(lambda e: e.payoff, env0, table)
        return vm3ac.make_train(cfg, env)(key)

    keys = jax.random.split(jax.random.key(1), SEEDS)
    run = jax.jit(jax.vmap(jax.vmap(_train_on, in_axes=(0, None)), in_axes=(None, 0)))
    t0 = time.perf_counter()
    state, metrics = run(keys, tables)
    jax.block_until_ready(metrics)
    seconds = time.perf_counter() - t0
    obs = jnp.ones((2, 1))
    enc_all = jax.nn.one_hot(jnp.array([[i, j] for i in range(3) for j in range(3)]), 3)
    out = {"seconds_incl_compile": seconds}
    for g, (game, k) in enumerate(GAMES):
        pay = np.asarray(tables[g])
        best_value = pay.max()
        res = {"optimal_z0": 0, "optimal_zstar": 0, "sampled_payoff": [], "critic_max_error": [],
               "mi_actions": [], "mi_latent": []}
        for s in range(SEEDS):
            pol = jax.tree.map(lambda x, g=g, s=s: x[g, s], state.params.policy)
            crit = jax.tree.map(lambda x, g=g, s=s: x[g, s], state.params.critics)
            for mode, key_name in ((None, "optimal_z0"), ("best", "optimal_zstar")):
                a = vm3ac.act(None, pol, obs, mode)
                res[key_name] += int(pay[int(a[0]), int(a[1])] >= best_value)
            zs, lw = vm3ac.mixture_latents(jax.random.key(s), pol.zero_latent(), pol.latent,
                                           pol.z_size, 64)
            probs = np.asarray(losses.mixture_probs(pol, obs, zs, None), float)  # [M, 2, 3]
            w = np.exp(np.asarray(lw))
            res["sampled_payoff"].append(float(np.einsum("m,ma,mb,ab->", w, probs[:, 0],
                                                         probs[:, 1], pay)))
            q = jax.vmap(lambda e, c=crit: jnp.min(losses.q_values(c, jnp.ones(2), e)))(enc_all)
            res["critic_max_error"].append(float(np.max(np.abs(np.asarray(q) / cfg.reward_scale
                                                               - pay.reshape(-1)))))
            res["mi_actions"].append(float(metrics["mi_actions"][g, s, -1]))
            res["mi_latent"].append(float(metrics["mi_latent"][g, s, -1]))
        for key_name in ("sampled_payoff", "critic_max_error", "mi_actions", "mi_latent"):
            vals = res[key_name]
            res[key_name] = {"mean": float(np.mean(vals)), "ci95": _ci95(vals)}
        out[f"{game}{'' if k is None else f'_k{int(k)}'}"] = res
    return out


def _train_timed(cfg, env, seeds: int, desc: str | None = None):
    from tqdm.auto import tqdm

    trainer = vm3ac.make_trainer(cfg, env)
    init = jax.jit(jax.vmap(trainer.init))
    chunk = jax.jit(jax.vmap(trainer.chunk))
    finalize = jax.jit(jax.vmap(trainer.finalize))
    t0 = time.perf_counter()
    state = init(jax.random.split(jax.random.key(0), seeds))
    state, m = chunk(state)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    rows, times = [jax.device_get(m)], []
    for _ in tqdm(range(trainer.num_chunks - 1), desc=desc, unit="chunk", disable=desc is None,
                  mininterval=10):
        t1 = time.perf_counter()
        state, m = chunk(state)
        rows.append(jax.device_get(m))
        times.append(time.perf_counter() - t1)
    state = finalize(state)
    run_s = float(np.sum(times))
    steps = len(times) * cfg.steps_per_chunk_total * seeds
    updates = len(times) * cfg.steps_per_chunk * cfg.updates_per_step * seeds
    return state, rows, {"compile_and_first_chunk_s": compile_s, "train_s_after_compile": run_s,
                         "env_steps_per_s": steps / run_s if run_s else None,
                         "ms_per_update_per_seed": 1e3 * run_s / updates if updates else None}


def _evaluate(state, env, seeds, episodes, modes=("zero", "best")):
    out = {}
    for mode in modes:
        rets, wins = [], []
        for s in range(seeds):
            pol = take(state.params.policy, s)
            r = vm3ac.evaluate_episodes(jax.random.key(100 + s), pol, env, episodes, mode=mode,
                                        max_steps=200)
            rets.append(np.asarray(r.returns))
            wins.append(np.asarray(r.won, float))
        allr, allw = np.concatenate(rets), np.concatenate(wins)
        out[mode] = {"mean_return": float(allr.mean()), "ci95": _ci95(allr),
                     "per_seed": [float(r.mean()) for r in rets],
                     "win_rate": float(allw.mean()),
                     "win_rate_per_seed": [float(w.mean()) for w in wins]}
    return out


MPE_RUNS = {"masac": ALGOS["masac"], "vm3ac_marginal": ALGOS["vm3ac_marginal"],
            "vm3ac_marginal_bilinear": ("vm3ac", {"mi_bound": "marginal",
                                                "latent_input": "bilinear"}),
            "vm3ac_marginal_concat": ("vm3ac", {"mi_bound": "marginal",
                                              "latent_input": "concat"}),
            "vm3ac_paper_bilinear": ("vm3ac", {"mi_bound": "paper", "latent_input": "bilinear"})}
MPE_DEFAULT_RUNS = ("masac", "vm3ac_marginal", "vm3ac_marginal_concat")  # the preset: bilinear


def _mpe(run_names=MPE_DEFAULT_RUNS) -> dict:
    import jaxmarl

    env = jaxmarl.make(MPE, action_type="Continuous")
    out = {"env": MPE, "env_steps_per_seed": MPE_STEPS, "seeds": MPE_SEEDS}
    runs = {name: MPE_RUNS[name] for name in run_names}
    for name, (algorithm, extra) in runs.items():
        cfg = vm3ac.preset("mpe", algorithm, total_steps=MPE_STEPS, buffer_size=MPE_STEPS,
                           learning_starts=5_000, **extra)
        state, rows, timing = _train_timed(cfg, env, MPE_SEEDS, desc=f"MPE {name}")
        curve = rows[::max(1, len(rows) // 50)]  # about 50 points of the training curve
        out[name] = {**timing, **_evaluate(state, env, MPE_SEEDS, 50),
                     "last_chunk_train_return": [float(x) for x in rows[-1]["mean_return"]],
                     # mean return of the episodes ending in each chunk, per seed
                     "curve_env_steps": [float(np.asarray(r["env_steps"]).ravel()[0])
                                         for r in curve],
                     "curve_mean_return": [[float(x) for x in np.asarray(r["mean_return"])]
                                           for r in curve]}
        # Progress on stderr: stdout is the one JSON line.
        print(name, {k: out[name][k] for k in ("zero", "best")}, file=sys.stderr, flush=True)
    for name in runs:
        if name != "masac" and "masac" in out:
            out[f"{name}_over_masac_time_per_update"] = (
                out[name]["ms_per_update_per_seed"] / out["masac"]["ms_per_update_per_seed"])
    return out


MPE_LABELS = {"masac": "MASAC", "vm3ac_marginal": "VM3-AC (marginal bound)",
              "vm3ac_marginal_bilinear": "VM3-AC (marginal bound, bilinear actor)",
              "vm3ac_paper_bilinear": "VM3-AC (paper bound, bilinear actor)"}


def plot_mpe(mpe: dict, path) -> None:
    """Training curves of the MPE part (thin: seeds, thick: their mean), with the evaluation
    return at ``z = 0`` and its 95 % interval in the legend, against random and the oracle."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4), layout="constrained")
    runs = [(k, v) for k, v in mpe.items() if isinstance(v, dict) and "curve_env_steps" in v]
    for i, (name, r) in enumerate(runs):
        x, y = np.asarray(r["curve_env_steps"]), np.asarray(r["curve_mean_return"])
        ax.plot(x, y, color=f"C{i}", alpha=0.35, lw=1)
        lo, hi = r["zero"]["ci95"]
        ax.plot(x, y.mean(1), color=f"C{i}", lw=2, label=f"{MPE_LABELS.get(name, name)}: "
                f"eval {r['zero']['mean_return']:.1f} [{lo:.1f}, {hi:.1f}]")
    ax.axhline(-26, color="k", ls="--", lw=1, label="random actions (about -26)")
    ax.axhline(-6.4, color="k", ls=":", lw=1, label="assignment oracle (about -6.4)")
    ax.set(xlabel="env steps per seed", ylabel="mean return per agent (training episodes)",
           title=f"MPE simple_spread, {mpe['seeds']} seeds, {mpe['env_steps_per_seed']:,} "
                 f"env steps")
    ax.legend(fontsize=8, loc="lower right")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _chunk_throughput(cfg, env, seeds: int) -> dict:
    """Median chunk time after compilation (and two chunks with learning on)."""
    trainer = vm3ac.make_trainer(cfg, env)
    chunk = jax.jit(jax.vmap(trainer.chunk))
    t0 = time.perf_counter()
    state = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), seeds))
    for _ in range(2):  # compilation; learning is on from the second chunk
        state, m = chunk(state)
        jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(THROUGHPUT_REPEATS):
        t1 = time.perf_counter()
        state, m = chunk(state)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t1)
    t = float(np.median(times))
    updates = cfg.steps_per_chunk * cfg.updates_per_step
    return {"env_steps_per_s": cfg.steps_per_chunk_total * seeds / t,
            "ms_per_update": 1e3 * t / updates, "ms_per_update_per_seed": 1e3 * t / updates / seeds,
            "chunk_s": times, "compile_s": compile_s}


def _throughput() -> dict:
    """Env steps/s with updates and time per update at the MPE preset (see the docstring)."""
    import jaxmarl

    env = jaxmarl.make(MPE, action_type="Continuous")
    # Learning from the second chunk on: 1 024 random transitions, a small buffer (the
    # preset's 10^6 only cost memory here).
    base = dict(total_steps=10**7, buffer_size=50_000, learning_starts=1_024)
    out = {"env": MPE, "chunk_iterations": PRESETS_MPE_CHUNK, "repeats": THROUGHPUT_REPEATS}
    for seeds in THROUGHPUT_SEEDS:
        res = {"masac": _chunk_throughput(vm3ac.preset("mpe", "masac", **base), env, seeds)}
        ref = res["masac"]["ms_per_update"]
        for latent_input in ("concat", "bilinear"):
            for m in THROUGHPUT_MIXTURES:
                cfg = vm3ac.preset("mpe", mi_bound="marginal", latent_input=latent_input,
                                   mixture_size=m, **base)
                r = _chunk_throughput(cfg, env, seeds)
                res[f"vm3ac_{latent_input}_mixture{m}"] = {
                    **r, "time_per_update_over_masac": r["ms_per_update"] / ref}
        out[f"seeds_{seeds}"] = res
    return out


SMAX_RUNS = ("masac", "vm3ac", "maddpg")
SMAX_LABELS = {"masac": "MASAC", "vm3ac": "VM3-AC", "maddpg": "MADDPG", "mappo": "MAPPO (JaxMARL)"}


def _wilson(wins: int, n: int) -> list[float]:
    """95 % Wilson interval of a binomial proportion."""
    if n == 0:
        return [float("nan")] * 2
    z, p = 1.96, wins / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [centre - half, centre + half]


def _win_rates(policy, env, seeds: int, episodes: int, key) -> dict:
    """Deterministic win rate of every seed's policy (argmax actions; VM3-AC at its ``z*``):
    ``episodes`` evaluation episodes per seed."""
    per_seed, wins = [], 0
    for s, k in enumerate(jax.random.split(key, seeds)):
        res = vm3ac.evaluate_episodes(k, take(policy, s), env, episodes, mode="best",
                                      max_steps=env.max_steps + 5)
        w = int(np.sum(np.asarray(res.won)))
        per_seed.append(w / episodes)
        wins += w
    return {"win_rate": wins / (episodes * seeds), "win_rate_ci95": _wilson(wins, episodes * seeds),
            "per_seed": per_seed, "seed_ci95": _ci95(per_seed)}


def _smax_run(name: str, env, steps: int, seeds: int, eval_every: int, episodes: int,
              desc: str, overrides: dict | None = None) -> dict:
    """One learner on one map: deterministic win-rate curves against env steps and against
    training wall time (evaluations excluded from the wall time); ``overrides``: fields of
    the ``smax`` preset to change (the tuning runs)."""
    from tqdm.auto import tqdm

    cfg = vm3ac.preset("smax", name, **{"total_steps": steps, **(overrides or {})})
    trainer = vm3ac.make_trainer(cfg, env)
    init = jax.jit(jax.vmap(trainer.init))
    chunk = jax.jit(jax.vmap(trainer.chunk))
    finalize = jax.jit(jax.vmap(trainer.finalize))
    per_chunk = cfg.steps_per_chunk_total
    every = max(1, eval_every // per_chunk)
    t0 = time.perf_counter()
    state = init(jax.random.split(jax.random.key(0), seeds))
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0  # training wall time, compilation included
    compile_s = None
    curve = []
    for c in tqdm(range(trainer.num_chunks), desc=desc, unit="chunk", mininterval=30):
        t1 = time.perf_counter()
        state, m = chunk(state)
        m = jax.device_get(m)
        dt = time.perf_counter() - t1
        wall += dt
        if compile_s is None:
            compile_s = wall
        if (c + 1) % every == 0 or c + 1 == trainer.num_chunks:
            t2 = time.perf_counter()
            fin = finalize(state)
            wall += time.perf_counter() - t2  # choosing z* is part of the run
            point = {"env_steps": int((c + 1) * per_chunk), "wall_s": wall,
                     **_win_rates(fin.params.policy, env, seeds, episodes,
                                  jax.random.key(1000 + c)),
                     "train_win_rate": [None if not np.isfinite(x) else float(x)
                                        for x in np.asarray(m["win_rate"])]}
            for k in ("mi_actions", "mi_latent", "mi_bound", "alpha", "entropy"):
                point[k] = [None if not np.isfinite(x) else float(x) for x in np.asarray(m[k])]
            curve.append(point)
            print(f"{desc}: {point['env_steps']} steps, {wall:.0f} s, win rate "
                  f"{point['win_rate']:.3f} {np.round(point['per_seed'], 2).tolist()}",
                  file=sys.stderr, flush=True)
    run_s = wall - compile_s
    trained = (trainer.num_chunks - 1) * per_chunk
    return {"config": cfg.to_dict(), "seeds": seeds, "env_steps_per_seed": trainer.num_chunks
            * per_chunk, "eval_episodes_per_seed": episodes, "compile_and_first_chunk_s":
            compile_s, "train_s": wall, "wall_s_per_1e6_env_steps_per_seed":
            1e6 * run_s / trained if trained else None, "curve": curve}


def _smax(maps=("3m", "2s3z", "5m_vs_6m"), runs=SMAX_RUNS, *, steps=SMAX_STEPS,
          seeds=SMAX_SEEDS, eval_every=SMAX_EVAL_EVERY, episodes=SMAX_EVAL_EPISODES,
          out_path=None) -> dict:
    """Every learner on every map (see the module docstring). With ``out_path`` the results
    are merged into that JSON file after each run, and runs already there (same steps and
    seeds) are skipped: a sweep can be split over several processes."""
    from infomarl.experiments.train import make_env

    done = {}
    if out_path is not None and Path(out_path).exists():
        done = json.loads(Path(out_path).read_text())
    out = {"env_steps_per_seed": steps, "seeds": seeds, "eval_every": eval_every,
           "eval_episodes_per_seed": episodes, **{k: v for k, v in done.items()
                                                  if isinstance(v, dict)}}
    for map_name in maps:
        env = make_env(f"smax:{map_name}")
        res = dict(out.get(map_name, {}))
        for name in runs:
            old = res.get(name)
            if old and old.get("env_steps_per_seed", 0) >= steps and old.get("seeds") == seeds:
                continue
            res[name] = _smax_run(name, env, steps, seeds, eval_every, episodes,
                                  f"{map_name} {name}")
            out[map_name] = res
            if out_path is not None:
                Path(out_path).parent.mkdir(parents=True, exist_ok=True)
                Path(out_path).write_text(json.dumps(out))
        out[map_name] = res
    return out


def plot_smax(smax: dict, path, peer: dict | None = None) -> None:
    """Deterministic win rate against env steps and against training wall time, one row per
    map: the mean over seeds (line) and the seeds' range (band); a peer's points (e.g.
    JaxMARL's MAPPO, its training-episode win rate) as markers."""
    import matplotlib.pyplot as plt

    maps = [m for m, v in smax.items() if isinstance(v, dict) and any(
        isinstance(r, dict) and "curve" in r for r in v.values())]
    fig, axes = plt.subplots(len(maps), 2, figsize=(10, 3.2 * len(maps)), squeeze=False,
                             layout="constrained")
    for row, map_name in zip(axes, maps, strict=True):
        for i, (name, r) in enumerate(smax[map_name].items()):
            if not isinstance(r, dict) or "curve" not in r:
                continue
            x = np.asarray([p["env_steps"] for p in r["curve"]], float)
            w = np.asarray([p["wall_s"] for p in r["curve"]], float)
            y = np.asarray([p["per_seed"] for p in r["curve"]], float)
            for ax, xs in ((row[0], x), (row[1], w)):
                ax.plot(xs, y.mean(1), color=f"C{i}", lw=2,
                        label=f"{SMAX_LABELS.get(name, name)} ({y.shape[1]} seeds)")
                ax.fill_between(xs, y.min(1), y.max(1), color=f"C{i}", alpha=0.2, lw=0)
        for p in (peer or {}).get(map_name, []):
            row[0].plot(p["env_steps"], p["win_rate"], "k*", ms=10)
            row[1].plot(p["wall_s"], p["win_rate"], "k*", ms=10,
                        label=SMAX_LABELS["mappo"] + " (training episodes)")
        row[0].set(xlabel="env steps per seed", ylabel="win rate (deterministic)",
                   title=f"SMAX {map_name}", ylim=(-0.02, 1.02))
        row[1].set(xlabel="training wall time (s), all seeds together, shared 2-core CPU",
                   ylim=(-0.02, 1.02), title=f"SMAX {map_name}")
        for ax in row:
            ax.grid(alpha=0.3)
        row[1].legend(fontsize=7, loc="lower right")
    fig.savefig(path, dpi=110)
    plt.close(fig)


SMAX_UPDATE_VARIANTS = {
    "masac": ("masac", {}),
    "vm3ac": ("vm3ac", {}),
    "vm3ac_latent_only": ("vm3ac", {"beta_mi": 0.0}),  # the bilinear latent, no MI bound
    "vm3ac_mi_only": ("vm3ac", {"latent": "gaussian", "latent_dim": 0}),  # q and bound, no z
    "vm3ac_q16": ("vm3ac", {"q_hidden": (16, 16)}),  # preset alternatives, not the preset
    "vm3ac_2_latents": ("vm3ac", {"num_latents": 2}),
}


def _random_batch(key, spec, b: int) -> dict:
    """A replay batch of the ``smax`` preset's layout (``b`` transitions, about 60 % of the
    actions legal, the no-op always): the update's cost depends on the shapes only."""
    n, a = spec.num_agents, spec.action_dim
    ks = jax.random.split(key, 8)
    mask, nmask = ((jax.random.uniform(k, (b, n, a)) < 0.6).at[..., 1].set(True)
                   for k in ks[:2])
    action = jax.random.categorical(ks[2], jnp.where(mask, 0.0, -1e9)).astype(jnp.int32)
    return {"obs": jax.random.normal(ks[3], (b, n, spec.obs_dim)),
            "next_obs": jax.random.normal(ks[4], (b, n, spec.obs_dim)),
            "state": jax.random.normal(ks[5], (b, spec.state_dim)),
            "next_state": jax.random.normal(ks[6], (b, spec.state_dim)),
            "action": action, "reward": jax.random.normal(ks[7], (b,)),
            "discount": jnp.full((b,), 0.97), "terminated": jnp.zeros((b,)), "mask": mask,
            "next_mask": nmask}


def _smax_update(maps=("3m", "2s3z"), variants=tuple(SMAX_UPDATE_VARIANTS), rounds: int = 5,
                 reps: int = 10) -> dict:
    """The gradient update alone at the ``smax`` preset (critic, actor, variational q and
    temperature steps on one fixed batch, ``reps`` updates per jitted call, no env and no
    replay): ms per update (best of 2 calls per round, the variants alternating in each of
    ``rounds`` rounds), XLA's FLOP count of one update, and each variant's time over
    MASAC's, per round and best over best. The variants split VM3-AC's extra cost between
    its latent (bilinear actor, mixture) and its MI bound (variational q)."""
    from infomarl.envs.spec import vectorize
    from infomarl.experiments.train import make_env
    from infomarl.policies.vm3ac import train as vm3ac_train

    out = {"rounds": rounds, "updates_per_call": reps, "load_before": list(os.getloadavg())}
    for map_name in maps:
        spec = vectorize(make_env(f"smax:{map_name}"), 1).spec
        fns = {}
        for name in variants:
            algorithm, extra = SMAX_UPDATE_VARIANTS[name]
            cfg = vm3ac.preset("smax", algorithm, **extra)
            upd = vm3ac_train._Updater(cfg, spec, vm3ac_train.Optimizers.build(cfg))
            params = vm3ac_train.init_params(jax.random.key(0), cfg, spec)
            opt = upd.opts.init(params)
            batch = _random_batch(jax.random.key(1), spec, cfg.batch_size)

            def one(p, o, k, upd=upd, batch=batch):
                return upd.update(k, p, o, batch, True, 0.5)

            def many(p, o, key, one=one):
                def body(carry, key_u):
                    p, o, _ = one(*carry, key_u)
                    return (p, o), None
                return jax.lax.scan(body, (p, o), jax.random.split(key, reps))[0]

            cost = jax.jit(one).lower(params, opt, jax.random.key(2)).compile().cost_analysis()
            cost = cost[0] if isinstance(cost, list) else cost
            run = jax.jit(many)
            jax.block_until_ready(run(params, opt, jax.random.key(3)))
            fns[name] = (run, params, opt, float(cost["flops"]))
        times = {name: [] for name in fns}
        for _ in range(rounds):
            for name, (run, params, opt, _) in fns.items():
                best = math.inf
                for _ in range(2):
                    t1 = time.perf_counter()
                    jax.block_until_ready(run(params, opt, jax.random.key(4)))
                    best = min(best, time.perf_counter() - t1)
                times[name].append(1e3 * best / reps)
        res = {name: {"ms_per_update": min(t), "ms_per_update_per_round": t,
                      "mflop_per_update": fns[name][3] / 1e6} for name, t in times.items()}
        if "masac" in res:
            ref = times["masac"]
            for name in res:
                res[name]["over_masac_best"] = min(times[name]) / min(ref)
                res[name]["over_masac_per_round"] = [a / b for a, b in zip(times[name], ref,
                                                                           strict=True)]
        print(map_name, {k: round(v["ms_per_update"], 2) for k, v in res.items()},
              file=sys.stderr, flush=True)
        out[map_name] = res
    out["load_after"] = list(os.getloadavg())
    return out


def _smax_throughput(maps=("3m", "2s3z"), runs=SMAX_RUNS, rounds: int = SMAX_TP_ROUNDS) -> dict:
    """Env steps/s with updates at the ``smax`` preset and the time per update, every learner
    of ``runs`` on each map (1 seed; learning on from the second chunk).

    Per learner two trainers are compiled: the preset's ``updates_per_step`` (``u``) and
    ``u + 2``. Then ``rounds`` rounds each time one chunk of every trainer, in turn and in
    the same process (the load of a shared CPU changes within minutes, so the learners are
    compared round by round, not run after run). Reported: env steps/s at the preset from
    the best chunk, and the time per update as the difference of the best chunk times at
    ``u + 2`` and ``u`` over the extra updates (env stepping and replay writes cancel; the
    replay's sampling and the batch's assembly are part of an update), with the per-round
    figures and ``<name>_over_masac_time_per_update`` (the ratio of the best times, and per
    round)."""
    from infomarl.experiments.train import make_env

    out = {"rounds": rounds, "load_before": list(os.getloadavg())}
    start_steps = vm3ac.PRESETS["smax"]["num_envs"] * vm3ac.PRESETS["smax"]["steps_per_chunk"]
    for map_name in maps:
        env = make_env(f"smax:{map_name}")
        chunks, states = {}, {}
        for name in runs:
            cfg = vm3ac.preset("smax", name, total_steps=10**7, buffer_size=50_000,
                               learning_starts=start_steps)
            for extra in (0, 2):
                c = dataclasses.replace(cfg, updates_per_step=cfg.updates_per_step + extra)
                trainer = vm3ac.make_trainer(c, env)
                chunk = jax.jit(jax.vmap(trainer.chunk))
                state = jax.jit(jax.vmap(trainer.init))(jax.random.split(jax.random.key(0), 1))
                for _ in range(2):  # compilation; learning is on from the second chunk
                    state, m = chunk(state)
                    jax.block_until_ready(m)
                chunks[name, extra], states[name, extra] = (chunk, c), state
        times = {k: [] for k in chunks}
        for r in range(rounds):
            order = list(chunks)
            order = order[r % len(order):] + order[:r % len(order)]
            for k in order:
                chunk, c = chunks[k]
                t1 = time.perf_counter()
                states[k], m = chunk(states[k])
                jax.block_until_ready(m)
                times[k].append(time.perf_counter() - t1)
        res = {}
        for name in runs:
            chunk_cfg = chunks[name, 0][1]
            lo, hi = np.asarray(times[name, 0]), np.asarray(times[name, 2])
            per = 2 * chunk_cfg.steps_per_chunk
            res[name] = {"env_steps_per_s": chunk_cfg.steps_per_chunk_total / float(lo.min()),
                         "ms_per_update": 1e3 * float(hi.min() - lo.min()) / per,
                         "ms_per_update_per_round": (1e3 * (hi - lo) / per).tolist(),
                         "chunk_s": {"preset": lo.tolist(), "plus_2_updates": hi.tolist()}}
            print(map_name, name, {k: v for k, v in res[name].items() if k != "chunk_s"},
                  file=sys.stderr, flush=True)
        for name in runs:
            if name != "masac" and "masac" in res:
                res[f"{name}_over_masac_time_per_update"] = {
                    "best": res[name]["ms_per_update"] / res["masac"]["ms_per_update"],
                    "per_round": [a / b for a, b in zip(res[name]["ms_per_update_per_round"],
                                                        res["masac"]["ms_per_update_per_round"],
                                                        strict=True)]}
        out[map_name] = res
    out["load_after"] = list(os.getloadavg())
    return out


def main(argv: list[str] | None = None) -> None:
    global MPE_STEPS, MPE_SEEDS
    parser = argparse.ArgumentParser(prog="python -m benchmarks.vm3ac")
    parser.add_argument("--parts",
                        default="matrix,mpe,smax,throughput,smax_throughput,smax_update")
    parser.add_argument("--mpe-steps", type=int, default=MPE_STEPS)
    parser.add_argument("--mpe-seeds", type=int, default=MPE_SEEDS)
    parser.add_argument("--mpe-runs", default=",".join(MPE_DEFAULT_RUNS),
                        help=f"comma-separated, of {', '.join(MPE_RUNS)}")
    parser.add_argument("--smax-steps", type=int, default=SMAX_STEPS,
                        help="env steps per seed of each SMAX run")
    parser.add_argument("--smax-seeds", type=int, default=SMAX_SEEDS)
    parser.add_argument("--smax-maps", default="3m,2s3z,5m_vs_6m")
    parser.add_argument("--smax-runs", default=",".join(SMAX_RUNS),
                        help=f"comma-separated, of {', '.join(SMAX_RUNS)}")
    parser.add_argument("--smax-eval-every", type=int, default=SMAX_EVAL_EVERY,
                        help="env steps per seed between two evaluations")
    parser.add_argument("--smax-eval-episodes", type=int, default=SMAX_EVAL_EPISODES,
                        help="evaluation episodes per point and seed")
    parser.add_argument("--smax-out", default="benchmarks/out/vm3ac_smax.json",
                        help="the SMAX results, merged after each run (runs already there "
                             "are skipped)")
    parser.add_argument("--smax-peer", default=None,
                        help="a JSON file {map: [{env_steps, wall_s, win_rate}, ...]} of a "
                             "peer learner run in the same session (JaxMARL's MAPPO), drawn "
                             "on the SMAX figure")
    parser.add_argument("--throughput-maps", default="3m,2s3z")
    parser.add_argument("--throughput-rounds", type=int, default=SMAX_TP_ROUNDS,
                        help="smax_throughput: alternating rounds of one chunk per learner")
    args = parser.parse_args(argv or [])
    unknown = set(args.mpe_runs.split(",")) - set(MPE_RUNS)
    if unknown:
        parser.error(f"--mpe-runs: unknown {sorted(unknown)}; choose from {list(MPE_RUNS)}")
    MPE_STEPS, MPE_SEEDS = args.mpe_steps, args.mpe_seeds
    parts = args.parts.split(",")
    figures = {"device": jax.devices()[0].device_kind, "seeds_matrix": SEEDS}
    start = time.perf_counter()
    out = Path("benchmarks/out")
    if "matrix" in parts:
        figures["matrix"] = {name: _matrix(name) for name in ALGOS}
    if "mpe" in parts:
        figures["mpe"] = _mpe(tuple(args.mpe_runs.split(",")))
        out.mkdir(parents=True, exist_ok=True)
        plot_mpe(figures["mpe"], out / "vm3ac_mpe.png")
        figures["mpe"]["figure"] = str(out / "vm3ac_mpe.png")
    runs = tuple(args.smax_runs.split(","))
    if set(runs) - set(SMAX_RUNS):
        parser.error(f"--smax-runs: unknown {sorted(set(runs) - set(SMAX_RUNS))}; choose "
                     f"from {list(SMAX_RUNS)}")
    if "smax" in parts:
        figures["smax"] = _smax(tuple(args.smax_maps.split(",")), runs, steps=args.smax_steps,
                                seeds=args.smax_seeds, eval_every=args.smax_eval_every,
                                episodes=args.smax_eval_episodes, out_path=args.smax_out)
        peer = json.loads(Path(args.smax_peer).read_text()) if args.smax_peer else None
        out.mkdir(parents=True, exist_ok=True)
        plot_smax(figures["smax"], out / "vm3ac_smax.png", peer)
        figures["smax"]["figure"] = str(out / "vm3ac_smax.png")
    if "throughput" in parts:
        figures["throughput"] = _throughput()
    if "smax_throughput" in parts:
        figures["smax_throughput"] = _smax_throughput(tuple(args.throughput_maps.split(",")),
                                                      runs, args.throughput_rounds)
    if "smax_update" in parts:
        figures["smax_update"] = _smax_update(tuple(args.throughput_maps.split(",")))
    figures["total_s"] = time.perf_counter() - start
    emit("vm3ac", figures)


if __name__ == "__main__":
    main(sys.argv[1:])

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

``python -m benchmarks.vm3ac [--parts matrix,mpe,smax,throughput]`` prints one JSON line
(``python -m benchmarks vm3ac`` runs every part).
"""

from __future__ import annotations

import argparse
import math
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
SMAX_STEPS, SMAX_SEEDS = 20_000, 2
THROUGHPUT_SEEDS, THROUGHPUT_MIXTURES, THROUGHPUT_REPEATS = (1, 4, 8), (2, 4, 8), 3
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
                a = vm3ac.act(pol, obs, mode)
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


SMAX_RUNS = ("masac", "vm3ac_marginal")


def _smax(maps=("3m", "2s3z"), runs=SMAX_RUNS) -> dict:
    from infomarl.experiments.train import make_env

    out = {"env_steps_per_seed": SMAX_STEPS, "seeds": SMAX_SEEDS}
    for map_name in maps:
        env = make_env(f"smax:{map_name}")
        res = {}
        for name in runs:
            algorithm, extra = ALGOS[name]
            cfg = vm3ac.preset("smax", algorithm, total_steps=SMAX_STEPS,
                               buffer_size=SMAX_STEPS, learning_starts=2_000, **extra)
            state, rows, timing = _train_timed(cfg, env, SMAX_SEEDS)
            res[name] = {**timing, **_evaluate(state, env, SMAX_SEEDS, 32, ("best",)),
                         "last_chunk_train_win_rate": [float(x) for x in rows[-1]["win_rate"]]}
        out[map_name] = res
    return out


def main(argv: list[str] | None = None) -> None:
    global MPE_STEPS, MPE_SEEDS, SMAX_STEPS
    parser = argparse.ArgumentParser(prog="python -m benchmarks.vm3ac")
    parser.add_argument("--parts", default="matrix,mpe,smax,throughput")
    parser.add_argument("--mpe-steps", type=int, default=MPE_STEPS)
    parser.add_argument("--mpe-seeds", type=int, default=MPE_SEEDS)
    parser.add_argument("--mpe-runs", default=",".join(MPE_DEFAULT_RUNS),
                        help=f"comma-separated, of {', '.join(MPE_RUNS)}")
    parser.add_argument("--smax-steps", type=int, default=SMAX_STEPS)
    parser.add_argument("--smax-maps", default="3m,2s3z")
    parser.add_argument("--smax-runs", default=",".join(SMAX_RUNS),
                        help=f"comma-separated, of {', '.join(SMAX_RUNS)}")
    args = parser.parse_args(argv or [])
    unknown = set(args.mpe_runs.split(",")) - set(MPE_RUNS)
    if unknown:
        parser.error(f"--mpe-runs: unknown {sorted(unknown)}; choose from {list(MPE_RUNS)}")
    MPE_STEPS, MPE_SEEDS, SMAX_STEPS = args.mpe_steps, args.mpe_seeds, args.smax_steps
    parts = args.parts.split(",")
    figures = {"device": jax.devices()[0].device_kind, "seeds_matrix": SEEDS}
    start = time.perf_counter()
    if "matrix" in parts:
        figures["matrix"] = {name: _matrix(name) for name in ALGOS}
    if "mpe" in parts:
        figures["mpe"] = _mpe(tuple(args.mpe_runs.split(",")))
        out = Path("benchmarks/out")
        out.mkdir(parents=True, exist_ok=True)
        plot_mpe(figures["mpe"], out / "vm3ac_mpe.png")
        figures["mpe"]["figure"] = str(out / "vm3ac_mpe.png")
    if "smax" in parts:
        runs = tuple(args.smax_runs.split(","))
        if set(runs) - set(SMAX_RUNS):
            parser.error(f"--smax-runs: unknown {sorted(set(runs) - set(SMAX_RUNS))}; choose "
                         f"from {list(SMAX_RUNS)}")
        figures["smax"] = _smax(tuple(args.smax_maps.split(",")), runs)
    if "throughput" in parts:
        figures["throughput"] = _throughput()
    figures["total_s"] = time.perf_counter() - start
    emit("vm3ac", figures)


if __name__ == "__main__":
    main(sys.argv[1:])

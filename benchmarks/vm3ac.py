"""VM3-AC against its MASAC baseline: throughput, learning curves, returns, coordination.

On JaxMARL's ``MPE_simple_spread_v3`` (3 agents, continuous actions, 25-step episodes, time-limit
truncation bootstrapped) both learners train 3 seeds (vmapped) for the same number of env
steps; reported: env steps/s and gradient updates/s (wall time of the jitted chunks after the
first, which includes compilation), the cost of the MI term (VM3-AC time / MASAC time), the
learning curves (PNG), and the final mean per-agent return of 100 evaluation episodes per seed
with ``z = 0`` and with the shared-seed latent (the execution ablation), next to a uniform
random policy's on the same env. On the three MatrixGames, 8 seeds each: how many seeds end
with the optimal joint action (greedy, ``z = 0``) for VM3-AC and for MASAC.

``python -m benchmarks vm3ac`` (or ``python -m benchmarks.vm3ac --out DIR``) prints one JSON
line; the PNG goes to ``benchmarks/results/vm3ac_learning_curves.png`` by default.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import emit
from infomarl.envs import MatrixGame
from infomarl.plotting import plot_learning_curves
from infomarl.policies import vm3ac

MPE = "MPE_simple_spread_v3"
SEEDS = 3
NUM_ENVS = 8
STEPS_PER_CHUNK = 100
NUM_CHUNKS = 40  # 40 x 100 x 8 = 32 000 env steps and 4 000 updates per seed
EVAL_EPISODES = 100
MATRIX_SEEDS = 8


def _mpe_config(algorithm: str) -> vm3ac.VM3ACConfig:
    kw = dict(total_steps=NUM_CHUNKS * STEPS_PER_CHUNK * NUM_ENVS, num_envs=NUM_ENVS,
              steps_per_chunk=STEPS_PER_CHUNK, batch_size=256, buffer_size=50_000,
              learning_starts=2_000, bootstrap="truncation", hidden=(64, 64))
    return vm3ac.VM3ACConfig(**kw) if algorithm == "vm3ac" else vm3ac.masac_config(**kw)


def _ci95(x) -> list[float]:
    x = np.asarray(x, float)
    half = 1.96 * x.std(ddof=1) / math.sqrt(x.size)
    return [float(x.mean() - half), float(x.mean() + half)]


def _random_returns(env, key, episodes: int) -> np.ndarray:
    """Mean per-agent return of uniform random actions, one value per episode."""
    agents = env.agents

    def episode(k):
        key_reset, key_loop = jax.random.split(k)
        obs, state = env.reset(key_reset)

        def body(c, kk):
            state, total, done = c
            key_act, key_step = jax.random.split(kk)
            acts = {a: env.action_space(a).sample(ka)
                    for a, ka in zip(agents, jax.random.split(key_act, len(agents)),
                                     strict=True)}
            _, state, rewards, dones, _ = env.step(key_step, state, acts)
            r = jnp.mean(jnp.stack([rewards[a] for a in agents]))
            total = total + jnp.where(done, 0.0, r)
            return (state, total, done | dones["__all__"]), None

        (_, total, _), _ = jax.lax.scan(body, (state, 0.0, False),
                                        jax.random.split(key_loop, env.max_steps + 1))
        return total

    return np.asarray(jax.jit(jax.vmap(episode))(jax.random.split(key, episodes)))


def _train_mpe(env, algorithm: str) -> dict:
    config = _mpe_config(algorithm)
    trainer = vm3ac.make_trainer(config, env)
    init, chunk = jax.jit(jax.vmap(trainer.init)), jax.jit(jax.vmap(trainer.chunk))
    start = time.perf_counter()
    state = init(jax.random.split(jax.random.key(0), SEEDS))
    state, m = chunk(state)
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - start
    rows, times = [jax.device_get(m)], []
    for _ in range(trainer.num_chunks - 1):
        t0 = time.perf_counter()
        state, m = chunk(state)
        m = jax.device_get(m)
        times.append(time.perf_counter() - t0)
        rows.append(m)
    run_s = float(np.sum(times))
    steps = np.asarray([r["env_steps"][0] for r in rows], float)
    curve = np.stack([np.asarray(r["mean_return"], float) for r in rows], axis=1)  # [S, T]
    timed_chunks = len(times)
    env_steps = timed_chunks * config.steps_per_chunk_total * SEEDS
    updates = timed_chunks * config.steps_per_chunk * config.updates_per_step * SEEDS
    out = {"compile_and_first_chunk_s": compile_s, "train_s_after_compile": run_s,
           "env_steps_per_s": env_steps / run_s, "updates_per_s": updates / run_s,
           "env_steps_per_seed": int(steps[-1]), "updates_per_seed":
           trainer.num_chunks * config.steps_per_chunk * config.updates_per_step,
           "last_chunk_train_return_per_seed": curve[:, -1].tolist()}
    for mode in ("zero", "shared") if config.latent_dim else ("zero",):
        rets = [np.asarray(vm3ac.evaluate(jax.random.key(100 + s),
                                          jax.tree.map(lambda x, s=s: x[s],
                                                       state.params.policy),
                                          env, EVAL_EPISODES, mode=mode))
                for s in range(SEEDS)]
        allr = np.concatenate(rets)
        out[f"eval_return_{mode}"] = float(allr.mean())
        out[f"eval_return_{mode}_ci95"] = _ci95(allr)
        out[f"eval_return_{mode}_per_seed"] = [float(r.mean()) for r in rets]
    return {"figures": out, "curve": (steps, curve)}


def _matrix(game: str, algorithm: str) -> dict:
    env = MatrixGame(game)
    kw = dict(total_steps=4800, num_envs=16, steps_per_chunk=75, batch_size=64,
              buffer_size=2000, learning_starts=320, hidden=(32,), gamma=0.0, actor_lr=3e-3,
              critic_lr=3e-3, q_lr=3e-3, alpha_lr=3e-3, alpha=0.5)
    config = (vm3ac.VM3ACConfig(beta_mi=0.5, latent_dim=4, **kw) if algorithm == "vm3ac"
              else vm3ac.masac_config(**kw))
    state, _ = jax.jit(jax.vmap(vm3ac.make_train(config, env)))(
        jax.random.split(jax.random.key(1), MATRIX_SEEDS))
    payoffs = []
    for s in range(MATRIX_SEEDS):
        policy = jax.tree.map(lambda x, s=s: x[s], state.params.policy)
        o = env.options(vm3ac.act(policy, jnp.ones((2, 1))))
        payoffs.append(float(env.payoff[o[0], o[1]]))
    return {"optimal_seeds": int(sum(p >= env.optimal_value for p in payoffs)),
            "greedy_payoff_per_seed": payoffs}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.vm3ac")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = parser.parse_args(argv or [])
    import jaxmarl

    env = jaxmarl.make(MPE, action_type="Continuous")
    figures = {"env": MPE, "agents": env.num_agents, "episode_steps": env.max_steps,
               "seeds": SEEDS, "num_envs": NUM_ENVS, "batch_size": 256,
               "hidden": [64, 64], "eval_episodes_per_seed": EVAL_EPISODES}
    start = time.perf_counter()
    curves = {}
    for algorithm in ("vm3ac", "masac"):
        res = _train_mpe(env, algorithm)
        figures[algorithm] = res["figures"]
        curves[algorithm] = res["curve"]
    rnd = _random_returns(env, jax.random.key(7), EVAL_EPISODES * SEEDS)
    figures["random_policy_return"] = float(rnd.mean())
    figures["random_policy_return_ci95"] = _ci95(rnd)
    figures["mi_cost_time_ratio_vm3ac_over_masac"] = (
        figures["vm3ac"]["train_s_after_compile"] / figures["masac"]["train_s_after_compile"])
    png = plot_learning_curves(Path(args.out) / "vm3ac_learning_curves.png", curves,
                               title=f"{MPE}, continuous, {SEEDS} seeds")
    figures["learning_curve_png"] = str(png)
    matrix = {}
    for game in ("climbing", "penalty", "same"):
        matrix[game] = {a: _matrix(game, a) for a in ("vm3ac", "masac")}
    figures["matrix_games"] = {"seeds": MATRIX_SEEDS, "env_steps_per_seed": 4800, **matrix}
    figures["total_s"] = time.perf_counter() - start
    emit("vm3ac", figures)


if __name__ == "__main__":
    main(sys.argv[1:])

"""Decisions per second of batched hybrid envs, alone and inside MASAC training.

Self-contained (it imports only ``infomarl`` and JAX), so that the same measurement runs on
another checkout of the library, side by side with this one::

    PYTHONPATH=/path/to/checkout python benchmarks/_hybrid_speed.py --task paper --envs 1,8

prints one JSON line. ``benchmarks/hybrid.py --parts speed --baseline DIR`` does this for
``DIR`` after measuring the current tree. On a checkout from before the named tasks, the
``paper`` task is its default ``HybridTask()`` (the same setting).
"""

from __future__ import annotations

import argparse
import json
import time

import jax


def _env(task_name: str):
    from infomarl.experiments import hybrid as H

    if hasattr(H, "get_task"):
        return H.make_hybrid_env(H.get_task(task_name))
    if task_name != "paper":
        raise ValueError(f"this checkout has no named tasks; only 'paper' runs, not "
                         f"{task_name!r}")
    return H.make_hybrid_env(H.HybridTask())


def measure(task_name: str, envs=(1, 8, 32), repeats: int = 3) -> dict:
    """Per number of envs: env-decisions/s and agent-decisions/s, the env alone (random
    decisions through ``VectorEnv`` steps in a scan, one episode) and inside MASAC training
    (a chunk: every env's step plus one update of batch 64 per iteration, past the warm-up);
    the best of ``repeats`` timed runs after compilation."""
    from infomarl.envs.spec import vectorize
    from infomarl.experiments.hybrid import hybrid_learner_config
    from infomarl.policies import vm3ac

    env = _env(task_name)
    a, m = env.num_agents, env.num_macro_steps
    rows = {}
    for e in envs:
        venv = vectorize(env, e)
        st = jax.jit(venv.reset)(jax.random.key(0))[0]

        @jax.jit
        def run(key, st, venv=venv, e=e):
            def body(st, k):
                acts = jax.random.randint(k, (e, a), 0, 4)
                return venv.step(k, st, acts).env_state, None
            return jax.lax.scan(body, st, jax.random.split(key, m))[0]

        jax.block_until_ready(run(jax.random.key(1), st))
        times = []
        for r in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(run(jax.random.key(2 + r), st))
            times.append(time.perf_counter() - t)
        alone = m * e / min(times)
        cfg = hybrid_learner_config("masac", env, m * e * (2 + repeats) + m * e,
                                    {"num_envs": e, "updates_per_step": 1,
                                     "learning_starts": m * e, "batch_size": 64})
        trainer = vm3ac.make_trainer(cfg, env)
        init, chunk = jax.jit(trainer.init), jax.jit(trainer.chunk)
        state = init(jax.random.key(0))
        for _ in range(2):  # past the warm-up: updates run
            state, _ = chunk(state)
        jax.block_until_ready(state)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            state, _ = chunk(state)
            jax.block_until_ready(state)
            times.append(time.perf_counter() - t)
        training = cfg.steps_per_chunk * e / min(times)
        rows[e] = {"env_decisions_per_s": alone, "agent_decisions_per_s": alone * a,
                   "training_env_decisions_per_s": training,
                   "training_agent_decisions_per_s": training * a}
        print(f"speed {task_name} E={e}: {rows[e]}", flush=True)
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="paper")
    parser.add_argument("--envs", default="1,8,32")
    args = parser.parse_args()
    import infomarl

    out = measure(args.task, [int(x) for x in args.envs.split(",")])
    print(json.dumps({"checkout": infomarl.__file__, "rows": out}))

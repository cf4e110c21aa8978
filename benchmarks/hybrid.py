"""Hybrid information-driven MARL, measured: the learned decision layer vs fixed policies.

Trains the decision layer (``HybridPlumeSearch`` on the ``default`` scenario, 3 agents x 128
particles, 60 low-level steps = 12 decisions of 5 steps) with MASAC and VM3-AC for
``HYBRID_STEPS`` decisions per seed (default 2400, 4 envs in parallel), then evaluates each
learned policy (deterministic, ``z = 0``) and the fixed high-level policies — always
``COMMUNICATE`` (the pure heuristic with sharing), always ``FOLLOW`` (no communication),
always ``HOLD``, random decisions — on the same ``HYBRID_EPISODES`` (default 20) seeded
releases of the ``default`` and ``sparse`` scenarios. Writes ``hybrid_eval.{json,md,png}``
and the learning curves under ``HYBRID_OUT`` (default ``benchmarks/out/hybrid``) and prints
one JSON line: per scenario and policy the final error (m), steps to a 5 m estimate, energy,
messages, exposure and return (the learner's objective; means with 95 % intervals), plus
the training cost per decision.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import jax

from benchmarks._common import emit
from infomarl.experiments.hybrid import (
    FIXED_POLICIES,
    HybridTask,
    evaluate_policies,
    learned_policy,
    make_hybrid_env,
    markdown_table,
    plot_hybrid_eval,
    run_train_hybrid,
)
from infomarl.experiments.train import load_policy
from infomarl.tree import take

STEPS = int(os.environ.get("HYBRID_STEPS", 2400))
EPISODES = int(os.environ.get("HYBRID_EPISODES", 20))
OUT = Path(os.environ.get("HYBRID_OUT", "benchmarks/out/hybrid"))
ALGOS = tuple(os.environ.get("HYBRID_ALGOS", "masac,vm3ac").split(","))
SCENARIOS = tuple(os.environ.get("HYBRID_SCENARIOS", "default,sparse").split(","))


def main() -> None:
    task = HybridTask()
    training, learned = {}, {}
    for algo in ALGOS:
        start = time.perf_counter()
        summary = run_train_hybrid(algo, out=OUT / algo, steps=STEPS, seeds=1, task=task)
        seconds = time.perf_counter() - start
        hist = summary["history"]
        training[algo] = {"seconds": seconds, "decisions": summary["env_steps_per_seed"],
                          "seconds_per_decision": seconds / max(summary["env_steps_per_seed"],
                                                                1),
                          "first_return": next((h["mean_return"][0] for h in hist
                                                if h["mean_return"][0] is not None), None),
                          "final_return": summary["final_mean_return_per_seed"][0]}
        policy, _, _ = load_policy(OUT / algo)
        learned[f"learned ({algo})"] = learned_policy(take(policy, 0))
    results = {}
    for scenario in SCENARIOS:
        env = make_hybrid_env(task, scenario)
        policies = learned | {p: p for p in FIXED_POLICIES}
        results[scenario] = evaluate_policies(jax.random.key(0), env, policies, EPISODES,
                                              scenario=scenario)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "hybrid_eval.json").write_text(json.dumps({"results": results,
                                                      "training": training}, indent=1))
    (OUT / "hybrid_eval.md").write_text(markdown_table(results))
    plot_hybrid_eval(OUT / "hybrid_eval.png", results)
    print(markdown_table(results))
    emit("hybrid", {"task": task.__dict__, "steps_per_seed": STEPS, "episodes": EPISODES,
                    "training": training, "results": results})


if __name__ == "__main__":
    main()

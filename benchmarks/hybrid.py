"""Hybrid information-driven MARL, measured: batched speed, the task's headroom with rules,
and the learned decision layer against every fixed and tuned rule.

``python -m benchmarks.hybrid [--parts speed,headroom,train,evaluate] [--task battery]``

- ``speed``: env-decisions/s and agent-decisions/s of batches of 1, 8 and 32 hybrid envs,
  the env alone (random decisions, ``VectorEnv`` steps in a scan) and inside MASAC training
  (its chunk: every env's step plus one update per iteration), on the ``paper`` task (the
  setting of the earlier measurements) and on ``--task``; ``--baseline DIR`` measures
  another checkout (``git worktree add DIR COMMIT``) right after, for the ratio.
- ``headroom``: :func:`infomarl.experiments.hybrid.headroom` on ``--task`` (every rule family
  tuned on ``HYBRID_TRAIN`` training releases, then ``HYBRID_TEST`` held-out releases):
  paired comparisons against always-``FOLLOW`` and always-``COMMUNICATE``, the Pareto
  frontier, the hindsight bound; also the reward ranking check (return against the
  objective over the held-out rules) for the task's reward and for the paper's schedule.
- ``train``: VM3-AC and MASAC, ``HYBRID_SEEDS`` seeds of ``HYBRID_DECISIONS`` decisions each.
- ``evaluate``: the trained layers on the held-out releases against every rule (tuned
  parameters from the headroom part's JSON).

Writes JSON and figures under ``HYBRID_OUT`` (default ``benchmarks/out/hybrid``) and prints
one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
from scipy import stats

from benchmarks._common import emit

OUT = Path(os.environ.get("HYBRID_OUT", "benchmarks/out/hybrid"))
TRAIN = int(os.environ.get("HYBRID_TRAIN", 64))
TEST = int(os.environ.get("HYBRID_TEST", 128))
SEEDS = int(os.environ.get("HYBRID_SEEDS", 3))
DECISIONS = int(os.environ.get("HYBRID_DECISIONS", 100_000))


def speed(task_name: str, baseline: str | None = None) -> dict:
    """Decisions per second of batched hybrid envs, alone and inside training
    (:func:`benchmarks._hybrid_speed.measure`), on the ``paper`` task and ``task_name``;
    with ``baseline`` (another checkout's root), the same on the ``paper`` task for 1 and 8
    envs in a subprocess that imports that checkout, right after."""
    from benchmarks._hybrid_speed import measure

    out = {name: measure(name) for name in dict.fromkeys(("paper", task_name))}
    if baseline:
        script = Path(__file__).parent / "_hybrid_speed.py"
        run = subprocess.run([sys.executable, str(script), "--task", "paper", "--envs", "1,8"],
                             env={**os.environ, "PYTHONPATH": str(Path(baseline).resolve())},
                             capture_output=True, text=True, check=True)
        base = json.loads(run.stdout.strip().splitlines()[-1])
        out["baseline"] = {"checkout": baseline, "paper": base["rows"]}
        for e, row in base["rows"].items():
            now = out["paper"][int(e)]
            out["baseline"][f"speedup_E{e}"] = {
                k: now[k] / row[k] for k in ("env_decisions_per_s",
                                             "training_env_decisions_per_s")}
    return out


def ranking(result: dict, reward) -> dict:
    """Return against objective over the held-out rules (the episodes of ``result``)."""
    eps = result["episodes"]
    names = list(eps)
    ret = np.array([np.mean(eps[n]["return"]) for n in names])
    obj = np.array([np.mean(eps[n]["objective"]) for n in names])
    rho = stats.spearmanr(ret, -obj).statistic
    best_return = names[int(np.argmax(ret))]
    return {"spearman": float(rho), "best_by_return": best_return,
            "best_by_objective": names[int(np.argmin(obj))]}


def paper_schedule_ranking(task_name: str, tuned: dict) -> dict:
    """The same held-out rules scored by the paper's reward (objective at the task's
    prices): does its return rank them as the objective does?"""
    from infomarl.envs.hybrid import HybridRewardConfig
    from infomarl.experiments.hybrid import (
        FIXED_POLICIES,
        _tuned_rules,
        get_task,
        make_hybrid_env,
        release_sources,
        run_episodes,
    )

    task = get_task(task_name)
    paper = task.replace(reward={**task.reward, **{
        k: v for k, v in HybridRewardConfig.paper().__dict__.items()
        if k in ("information", "error", "schedule", "error_term", "gain")}})
    env = make_hybrid_env(paper)
    rules = {p: p for p in FIXED_POLICIES} | _tuned_rules(task, tuned, 0, 0, False)
    test = release_sources(jax.random.fold_in(jax.random.key(0), 1), min(TEST, 64),
                           task.scenario)
    eps = run_episodes(env, rules, *test)
    # The objective at the task's own prices, recomputed from the same episodes.
    cfg = task.reward_config
    for n in rules:
        eps[n]["objective"] = (cfg.error * eps[n]["final_error"]
                               + (cfg.energy * eps[n]["energy"] + cfg.exposure
                                  * eps[n]["exposure"] + cfg.loss * eps[n]["lost"])
                               / task.num_agents)
    return ranking({"episodes": {n: eps[n] for n in rules}}, cfg)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.hybrid")
    parser.add_argument("--parts", default="speed,headroom")
    parser.add_argument("--task", default="battery")
    parser.add_argument("--baseline", default=None, metavar="DIR",
                        help="speed part: also measure the checkout at DIR (e.g. a git "
                             "worktree of an older commit) right after, for the ratio")
    parser.add_argument("--algos", default="vm3ac,masac",
                        help="the learners of the train part (comma-separated)")
    args = parser.parse_args(argv if argv is not None else [])
    from infomarl.experiments.hybrid import (
        get_task,
        headroom,
        markdown_table,
        plot_pareto,
        plot_timeline,
        run_evaluate_hybrid,
        run_train_hybrid,
    )

    parts = args.parts.split(",")
    OUT.mkdir(parents=True, exist_ok=True)
    figures = {"task": args.task}
    if "speed" in parts:
        figures["speed"] = speed(args.task, args.baseline)
        (OUT / "speed.json").write_text(json.dumps(figures["speed"], indent=1))
    head_file = OUT / f"headroom_{args.task}.json"
    if "headroom" in parts:
        res = headroom(args.task, train_episodes=TRAIN, test_episodes=TEST)
        res["ranking"] = ranking(res, get_task(args.task).reward_config)
        res["paper_schedule_ranking"] = paper_schedule_ranking(args.task, res["tuned"])
        head_file.write_text(json.dumps(res, indent=1))
        plot_pareto(OUT / f"headroom_{args.task}.png", res["summary"],
                    title=f"{args.task}: rules tuned on {TRAIN} releases, {TEST} held out")
        shown = ["heuristic alone", "heuristic+communicate", res["best_state_dependent"]]
        plot_timeline(OUT / f"headroom_{args.task}_timeline.png",
                      {n: {k: np.asarray(v) for k, v in res["traces"][n].items()}
                       for n in shown})
        (OUT / f"headroom_{args.task}.md").write_text(markdown_table({args.task:
                                                                      res["summary"]}))
        figures["headroom"] = {k: res[k] for k in (
            "best_state_dependent", "best_dominates_constants", "dominating_rules",
            "pareto_front", "hindsight", "ranking", "paper_schedule_ranking", "seconds")}
        figures["headroom"]["best"] = res["summary"][res["best_state_dependent"]]
        figures["headroom"]["best_vs"] = res["comparisons"][res["best_state_dependent"]]
        for ref in ("heuristic alone", "heuristic+communicate"):
            figures["headroom"][ref] = res["summary"][ref]
    algos = args.algos.split(",")
    runs = [OUT / f"train_{args.task}_{algo}" for algo in ("vm3ac", "masac")]
    if "train" in parts:
        figures["train"] = {}
        for algo, run in zip(("vm3ac", "masac"), runs, strict=True):
            if algo not in algos:
                continue
            summary = run_train_hybrid(algo, out=run, steps=DECISIONS, seeds=SEEDS,
                                       task=args.task, resume=(run / "checkpoint.json").exists())
            figures["train"][algo] = {k: summary[k] for k in (
                "seconds", "decisions_per_second", "env_steps_per_seed", "curves")}
    if "evaluate" in parts:
        tuned = json.loads(head_file.read_text())["tuned"] if head_file.exists() else None
        res = run_evaluate_hybrid([r for r in runs if r.exists()], episodes=TEST,
                                  out=OUT / f"eval_{args.task}", tuned=tuned)
        figures["evaluate"] = {k: res[k] for k in ("best_rule", "rules_pareto_front",
                                                   "learned_on_or_beyond_front",
                                                   "comparisons")}
        figures["evaluate"]["learned"] = {n: res["summary"][n] for n in res["comparisons"]}
    emit("hybrid", figures)


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])

"""The ``infomarl`` command line."""

from __future__ import annotations

import argparse
import sys

from infomarl import __version__

__all__ = ["main", "build_parser", "configure_runtime", "compilation_cache_dir", "CACHE_ENV"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``infomarl`` console script."""
    parser = argparse.ArgumentParser(
        prog="infomarl",
        description="Information-driven multi-agent sensing and coordination in JAX.")
    parser.add_argument("--version", action="version", version=f"infomarl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser(
        "demo", help="simulate a release, localize it with a particle filter, write a PNG",
        description="One sensor sweeps the domain; a resample-move particle filter localizes "
                    "the source. Prints the posterior and writes OUT/demo.png and demo.json.")
    demo.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    demo.add_argument("--particles", type=int, default=4000, help="particles (default 4000)")
    demo.add_argument("--steps", type=int, default=200, help="measurements (default 200)")
    demo.add_argument("--source", type=float, nargs=3, default=(30.0, 55.0, 0.5),
                      metavar=("X", "Y", "LOG_RATE"), help="true source (m, m, log g/s)")
    demo.add_argument("--out", default="results", help="output folder (default results/)")
    demo.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    loc = sub.add_parser(
        "localize", help="a team of agents localizes a release under several motion policies",
        description="Runs the information, cost-only and random motion policies on the same "
                    "release; writes OUT/localize.png (four panels) and OUT/summary.json.")
    loc.add_argument("--agents", type=int, default=5, help="agents (default 5)")
    loc.add_argument("--steps", type=int, default=300, help="steps (default 300)")
    loc.add_argument("--policy", default="all", help="info, cost, random or all (default)")
    loc.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    loc.add_argument("--particles", type=int, default=1024,
                     help="particles per agent (default 1024)")
    loc.add_argument("--communication", default="full", help="full (default), range or none")
    loc.add_argument("--scenario", default="default",
                     help="named scenario: default (100 m, dense plume) or sparse (500 m, "
                          "narrow plume, most readings background)")
    loc.add_argument("--message-loss", type=float, default=0.0,
                     help="probability a message is lost (default 0)")
    loc.add_argument("--out", default="results", help="output folder (default results/)")
    loc.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    env_help = ("matrix:climbing|penalty|same, plume, smax:MAP (JaxMARL's SMAX against its "
                "heuristic enemy, e.g. smax:3m, smax:2s3z), jaxmarl:NAME (e.g. "
                "jaxmarl:MPE_simple_spread_v3) or pettingzoo:MODULE (e.g. "
                "pettingzoo:mpe2.simple_spread_v4)")
    tr = sub.add_parser(
        "train", help="train VM3-AC, or its MASAC / MADDPG baselines, on an env, over several "
                      "seeds",
        description="Trains with a progress bar; writes OUT/checkpoint.{eqx,json} (resumable "
                    "state), OUT/policy.{eqx,json}, OUT/learning_curve.png and OUT/train.json.")
    tr.add_argument("algorithm", choices=("vm3ac", "masac", "maddpg", "hybrid"),
                    help="the learner, or hybrid: the high-level decision layer over the "
                         "information heuristic (HybridPlumeSearch), trained with --algo")
    tr.add_argument("--env", default=None, help=env_help + " (not with hybrid)")
    tr.add_argument("--algo", default="vm3ac", help="hybrid only: vm3ac (default) or masac")
    tr.add_argument("--task", default="battery",
                    help="hybrid only: the named task, battery (default) or paper")
    tr.add_argument("--task-kwargs", default="{}", metavar="JSON",
                    help="hybrid only: HybridTask fields over the named task's, a JSON object "
                         "(e.g. '{\"num_agents\": 4, \"reward\": {\"energy\": 2}}')")
    tr.add_argument("--eval-every", type=int, default=10, metavar="CHUNKS",
                    help="hybrid only: chunks between validation evaluations and checkpoints "
                         "(default 10)")
    tr.add_argument("--eval-episodes", type=int, default=32,
                    help="hybrid only: validation releases per evaluation (default 32)")
    tr.add_argument("--env-kwargs", default="{}", metavar="JSON",
                    help="constructor arguments of the env, a JSON object")
    tr.add_argument("--steps", type=int, default=10_000,
                    help="environment steps per seed (default 10000)")
    tr.add_argument("--seeds", type=int, default=3, help="seeds (default 3)")
    tr.add_argument("--seed", type=int, default=0, help="base PRNG seed (default 0)")
    tr.add_argument("--out", default="results", help="output folder (default results/)")
    tr.add_argument("--resume", action="store_true", help="continue from OUT's checkpoint")
    tr.add_argument("--checkpoint-every", type=int, default=None, metavar="CHUNKS",
                    help="chunks between checkpoints (default 10; hybrid: --eval-every)")
    tr.add_argument("--learner-kwargs", default="{}", metavar="JSON",
                    help="VM3ACConfig overrides of the env family's preset, a JSON object "
                         "(e.g. '{\"batch_size\": 64, \"mi_bound\": \"paper\"}')")
    tr.add_argument("--no-progress", action="store_true", help="hide the progress bar")

    ev = sub.add_parser(
        "evaluate", help="evaluate a trained policy with decentralized execution",
        description="Runs every seed's policy for EPISODES episodes; prints and writes "
                    "OUT/evaluation.json (mean per-agent return with a 95%% interval).")
    ev.add_argument("checkpoint", nargs="+", metavar="CHECKPOINT",
                    help="a train OUT folder, or its policy.json; or the word hybrid "
                         "followed by one or more `train hybrid` OUT folders of one task")
    ev.add_argument("--env", default=None, help=env_help + " (not with hybrid)")
    ev.add_argument("--env-kwargs", default="{}", metavar="JSON",
                    help="constructor arguments of the env, a JSON object")
    ev.add_argument("--episodes", type=int, default=100, help="episodes per seed (default 100)")
    ev.add_argument("--mode", default="zero", choices=("zero", "best", "shared", "sample"),
                    help="latent at execution: z = 0 (default), the critic-chosen z* (best), "
                         "a shared-seed sequence, or sampled (the training behaviour)")
    ev.add_argument("--tune-episodes", type=int, default=None,
                    help="hybrid only: training releases the rules are tuned on (default 64)")
    ev.add_argument("--tuned", default=None, metavar="FILE",
                    help="hybrid only: tuned rule parameters instead of tuning (the headroom "
                         "benchmark's headroom_TASK.json, or a JSON of its 'tuned' entry)")
    ev.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    ev.add_argument("--out", default="results", help="output folder (default results/)")

    sk = sub.add_parser(
        "seek", help="source seeking on OTTO's grid POMDP: arrival times of the heuristics",
        description="Runs infotaxis, space-aware infotaxis, greedy, mean-distance and random "
                    "search on the same episodes (batched with vmap); writes OUT/seek.json "
                    "(arrival-time statistics with standard errors) and OUT/seek.png.")
    sk.add_argument("--dims", type=int, default=2, help="space dimensions, 1-3 (default 2)")
    sk.add_argument("--lambda-over-dx", type=float, default=3.0,
                    help="plume length scale in cells, >= 1 (default 3)")
    sk.add_argument("--r-dt", type=float, default=2.0,
                    help="source rate times the time step, > 0 (default 2)")
    sk.add_argument("--policy", default="all",
                    help="infotaxis, space_aware_infotaxis, greedy, mean_distance, random, a "
                         "comma-separated list, or all (default)")
    sk.add_argument("--episodes", type=int, default=1000, help="episodes (default 1000)")
    sk.add_argument("--agents", type=int, default=1,
                    help="agents sharing hits (default 1, OTTO's task)")
    sk.add_argument("--max-steps", type=int, default=1000,
                    help="step cap; later arrivals count as failures (default 1000)")
    sk.add_argument("--batch", type=int, default=256, help="parallel episodes (default 256)")
    sk.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    sk.add_argument("--out", default="results", help="output folder (default results/)")
    sk.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    return parser


def _json_object(parser, name, text):
    import json

    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        parser.error(f"{name} must be a JSON object: {err}")
    if not isinstance(value, dict):
        parser.error(f"{name} must be a JSON object, got {type(value).__name__}")
    return value


def _positive(parser, name, value):
    if value <= 0:
        parser.error(f"{name} must be a positive integer, got {value}")


def _train_hybrid(parser, args) -> int:
    from dataclasses import asdict

    from infomarl.experiments.hybrid import ALGOS, HybridTask, get_task, run_train_hybrid

    if args.algo not in ALGOS:
        parser.error(f"unknown --algo {args.algo!r}; choose from {ALGOS}")
    if args.env is not None:
        parser.error("--env is not used by `train hybrid` (the env is HybridPlumeSearch; "
                     "choose it with --task and --task-kwargs)")
    if args.checkpoint_every is not None:
        parser.error("--checkpoint-every is not used by `train hybrid` (it checkpoints at "
                     "every validation, --eval-every)")
    for name in ("--eval-every", "--eval-episodes"):
        _positive(parser, name, getattr(args, name.strip("-").replace("-", "_")))
    try:
        task = get_task(args.task)
        changes = _json_object(parser, "--task-kwargs", args.task_kwargs)
        if isinstance(changes.get("reward"), dict):  # prices over the task's own
            changes["reward"] = {**task.reward, **changes["reward"]}
        task = HybridTask.from_dict({**asdict(task), **changes})
        summary = run_train_hybrid(
            args.algo, out=args.out, steps=args.steps, seeds=args.seeds, seed=args.seed,
            task=task, learner=_json_object(parser, "--learner-kwargs", args.learner_kwargs),
            resume=args.resume, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
            progress=not args.no_progress)
    except (ValueError, TypeError, ImportError) as err:
        parser.error(str(err))
    finals = ", ".join("-" if f is None else f"{f:.3f}"
                       for f in summary["final_mean_return_per_seed"])
    print(f"hybrid ({args.algo}): {summary['env_steps_per_seed']} decisions per seed, final "
          f"mean per-agent return per seed [{finals}], {summary['seconds']:.1f} s")
    print(f"wrote {summary['figure']} and {summary['checkpoint']}")
    return 0


def _evaluate_hybrid(parser, args) -> int:
    from pathlib import Path

    runs = args.checkpoint[1:]
    if not runs:
        parser.error("`evaluate hybrid` needs the CHECKPOINT of a `train hybrid` run")
    if args.env is not None:
        parser.error("--env is not used by `evaluate hybrid` (the task is in the checkpoint)")
    for run in runs:
        if not Path(run).exists():
            parser.error(f"no checkpoint at {run!r}")
    tune_episodes = 64 if args.tune_episodes is None else args.tune_episodes
    _positive(parser, "--tune-episodes", tune_episodes)
    if args.tuned is not None and not Path(args.tuned).is_file():
        parser.error(f"--tuned: no file at {args.tuned!r}")
    if args.mode not in ("zero", "best"):
        parser.error(f"`evaluate hybrid` runs the learned policy deterministically with z = 0 "
                     f"(--mode zero) or z* (--mode best), got --mode {args.mode!r}")
    from infomarl.experiments.hybrid import run_evaluate_hybrid

    try:
        summary = run_evaluate_hybrid(runs, episodes=args.episodes, out=args.out,
                                      seed=args.seed, z=args.mode, tuned=args.tuned,
                                      train_episodes=tune_episodes)
    except (ValueError, TypeError, ImportError) as err:
        parser.error(str(err))
    print(summary["table"])
    print(f"wrote {Path(args.out) / 'hybrid_eval.json'} and {summary['figure']}")
    return 0


#: Environment variable naming the persistent compilation cache folder; ``off`` disables it.
CACHE_ENV = "INFOMARL_COMPILATION_CACHE"


def compilation_cache_dir() -> str | None:
    """The JAX persistent compilation cache folder the CLI uses: ``$INFOMARL_COMPILATION_CACHE``
    if set (``off``, ``0`` or empty: no cache), else ``$XDG_CACHE_HOME/infomarl/jax`` (default
    ``~/.cache/infomarl/jax``)."""
    import os
    from pathlib import Path

    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "0", "off", "false", "no") else value
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return str(Path(base) / "infomarl" / "jax")


def configure_runtime() -> str | None:
    """What the CLI does before any work: turn on JAX's persistent compilation cache (so a
    second run with the same settings compiles nothing it already compiled; equinox's
    in-program checks then run in ``EQX_ON_ERROR=nan`` mode unless the user set it) and keep
    third-party warnings (deprecations in dependencies) away from the user. Returns the
    cache folder, or ``None``."""
    import warnings

    import jax

    for category in (DeprecationWarning, FutureWarning, PendingDeprecationWarning):
        warnings.filterwarnings("ignore", category=category)
    warnings.filterwarnings("ignore", message=".*IProgress not found.*")
    cache = compilation_cache_dir()
    if cache is not None:
        # JAX does not persist executables that hold host callbacks, which equinox's runtime
        # checks (``error_if``) are; the CLI's inputs are validated eagerly, so with the cache
        # on those in-program guards return NaN instead (``EQX_ON_ERROR=raise`` keeps them,
        # at the price of recompiling those programs every run).
        import os
        import sys

        if "equinox" not in sys.modules:
            os.environ.setdefault("EQX_ON_ERROR", "nan")
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``infomarl`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_runtime()
    if args.command is None:
        parser.print_help()
        return 0
    if args.command == "demo":
        _positive(parser, "--particles", args.particles)
        _positive(parser, "--steps", args.steps)
        x, y, _ = args.source
        if not (0 < x < 100 and 0 < y < 100):
            parser.error("--source X Y must lie inside the 100 m x 100 m domain")
        from infomarl.experiments.demo import DemoConfig, run_demo

        summary = run_demo(DemoConfig(seed=args.seed, num_particles=args.particles,
                                      num_steps=args.steps, source=tuple(args.source),
                                      out=args.out, progress=not args.no_progress))
        t, m, s = summary["truth"], summary["posterior_mean"], summary["posterior_sd"]
        print(f"{'':>10} {'truth':>9} {'mean':>9} {'sd':>9}")
        for k in ("x", "y", "log_rate"):
            print(f"{k:>10} {t[k]:9.3f} {m[k]:9.3f} {s[k]:9.3f}")
        print(f"final error {summary['final_error_m']:.2f} m, "
              f"information gained {summary['cumulative_information_gain_nats']:.2f} nats, "
              f"{summary['seconds']:.1f} s")
        print(f"wrote {summary['figure']}")
        return 0
    if args.command == "localize":
        from infomarl.envs.plume_search import COMMUNICATION_MODES
        from infomarl.experiments.localize import POLICIES, LocalizeConfig, run_localize

        for name in ("--agents", "--steps", "--particles"):
            _positive(parser, name, getattr(args, name.strip("-")))
        policies = POLICIES if args.policy == "all" else (args.policy,)
        if args.policy != "all" and args.policy not in POLICIES:
            parser.error(f"--policy must be one of {POLICIES} or 'all', got {args.policy!r}")
        if args.communication not in COMMUNICATION_MODES:
            parser.error(f"--communication must be one of {COMMUNICATION_MODES}, got "
                         f"{args.communication!r}")
        from infomarl.plumes.scenarios import SCENARIOS

        if args.scenario not in SCENARIOS:
            parser.error(f"--scenario must be one of {tuple(SCENARIOS)}, got {args.scenario!r}")
        if not 0.0 <= args.message_loss <= 1.0:
            parser.error(f"--message-loss must be a probability, got {args.message_loss}")
        from pathlib import Path

        if Path(args.out).exists() and not Path(args.out).is_dir():
            parser.error(f"--out {args.out!r} is an existing file, not a directory")
        summary = run_localize(LocalizeConfig(
            num_agents=args.agents, num_steps=args.steps, policies=policies, seed=args.seed,
            num_particles=args.particles, communication=args.communication,
            scenario=args.scenario, message_loss=args.message_loss, out=args.out,
            progress=not args.no_progress))
        print(f"{'policy':>8} {'info gain':>10} {'error m':>8} {'steps<5m':>9} {'dist m':>8} "
              f"{'messages':>9} {'in plume':>9}")
        for name, s in summary["policies"].items():
            steps = s["steps_to_error_below_5m"]
            print(f"{name:>8} {s['cumulative_information_gain_nats']:10.2f} "
                  f"{s['final_estimate_error_m']:8.2f} {str(steps):>9} "
                  f"{s['distance_travelled_m']:8.1f} {s['messages']:9d} "
                  f"{s['fraction_above_background']:9.1%}")
        if "info_over_random_information_gain" in summary:
            print(f"information gain, info / random: "
                  f"{summary['info_over_random_information_gain']:.2f}x")
        print(f"wrote {summary['figure']}")
        return 0
    if args.command == "train":
        for name in ("--steps", "--seeds"):
            _positive(parser, name, getattr(args, name.strip("-").replace("-", "_")))
        if args.checkpoint_every is not None:
            _positive(parser, "--checkpoint-every", args.checkpoint_every)
        from pathlib import Path

        if Path(args.out).exists() and not Path(args.out).is_dir():
            parser.error(f"--out {args.out!r} is an existing file, not a directory")
        if args.algorithm == "hybrid":
            return _train_hybrid(parser, args)
        if args.env is None:
            parser.error("--env is required (except for `train hybrid`)")
        from infomarl.experiments.train import TrainRunConfig, run_train

        run = TrainRunConfig(
            algorithm=args.algorithm, env=args.env,
            env_kwargs=_json_object(parser, "--env-kwargs", args.env_kwargs),
            steps=args.steps, seeds=args.seeds, out=args.out, resume=args.resume,
            checkpoint_every=10 if args.checkpoint_every is None else args.checkpoint_every,
            learner=_json_object(parser, "--learner-kwargs", args.learner_kwargs),
            seed=args.seed, progress=not args.no_progress)
        try:
            summary = run_train(run)
        except (ValueError, TypeError, ImportError) as err:
            parser.error(str(err))
        finals = summary["final_mean_return_per_seed"]
        shown = ", ".join("-" if f is None else f"{f:.3f}" for f in finals)
        print(f"{summary['algorithm']} on {summary['env']}: {summary['env_steps_per_seed']} "
              f"steps per seed, final mean per-agent return per seed [{shown}], "
              f"{summary['seconds']:.1f} s")
        if "final_win_rate_per_seed" in summary:
            wins = ", ".join("-" if w is None else f"{w:.3f}"
                             for w in summary["final_win_rate_per_seed"])
            print(f"win rate of the last chunk's training episodes per seed [{wins}] "
                  f"(`infomarl evaluate` for the deterministic policy's)")
        print(f"wrote {summary['figure']} and {summary['checkpoint']}")
        return 0
    if args.command == "evaluate":
        _positive(parser, "--episodes", args.episodes)
        if args.checkpoint[0] == "hybrid":
            return _evaluate_hybrid(parser, args)
        if len(args.checkpoint) > 1:
            parser.error(f"unexpected arguments {args.checkpoint[1:]} (more than one "
                         "CHECKPOINT is for `evaluate hybrid`)")
        for name in ("--tune-episodes", "--tuned"):
            if getattr(args, name.strip("-").replace("-", "_")) is not None:
                parser.error(f"{name} is for `evaluate hybrid` only")
        if args.env is None:
            parser.error("--env is required (except for `evaluate hybrid`)")
        from infomarl.experiments.train import run_evaluate

        try:
            summary = run_evaluate(args.checkpoint[0], args.env, episodes=args.episodes,
                                   out=args.out, mode=args.mode, seed=args.seed,
                                   env_kwargs=_json_object(parser, "--env-kwargs",
                                                           args.env_kwargs))
        except (ValueError, TypeError, ImportError) as err:
            parser.error(str(err))
        lo, hi = summary["ci95"]
        interval = "n/a" if lo is None else f"[{lo:.3f}, {hi:.3f}]"
        print(f"{summary['algorithm']} on {summary['env']} ({summary['mode']} latent): mean "
              f"per-agent return {summary['mean_return']:.3f}, 95% interval {interval}, "
              f"{summary['episodes']} episodes")
        if "win_rate" in summary:
            lo, hi = summary["win_rate_ci95"]
            per_seed = ", ".join(f"{w:.3f}" for w in summary["per_seed_win_rate"])
            print(f"win rate {summary['win_rate']:.3f}, 95% interval [{lo:.3f}, {hi:.3f}] "
                  f"(Wilson), per seed [{per_seed}]")
        from pathlib import Path

        print(f"wrote {Path(args.out) / 'evaluation.json'}")
        return 0
    if args.command == "seek":
        for name in ("--episodes", "--agents", "--max-steps", "--batch"):
            _positive(parser, name, getattr(args, name.strip("-").replace("-", "_")))
        from infomarl.experiments.seek import SeekConfig, run_seek
        from infomarl.policies.seeking import SEEKING_POLICIES

        policies = SEEKING_POLICIES if args.policy == "all" else tuple(
            p.strip() for p in args.policy.split(","))
        try:
            summary = run_seek(SeekConfig(
                dims=args.dims, lambda_over_dx=args.lambda_over_dx, r_dt=args.r_dt,
                policies=policies, episodes=args.episodes, num_agents=args.agents,
                max_steps=args.max_steps, batch=args.batch, seed=args.seed, out=args.out,
                progress=not args.no_progress))
        except (ValueError, TypeError) as err:
            parser.error(str(err))
        print(f"grid {summary['grid_size']}^{args.dims}, H = {summary['num_hits']}, "
              f"{args.agents} agent(s), {args.episodes} episodes")
        print(f"{'policy':>22} {'mean':>13} {'median':>13} {'p95':>13} {'failed':>13}")
        for name, s in summary["policies"].items():
            if s["found"]:
                cols = [f"{s[k]:.1f} ± {s[k + '_se']:.1f}" for k in ("mean", "median", "p95")]
            else:
                cols = ["-"] * 3
            cols.append(f"{100 * s['failure_rate']:.1f} ± {100 * s['failure_rate_se']:.1f}%")
            print(f"{name:>22} " + " ".join(f"{c:>13}" for c in cols))
        from pathlib import Path

        print(f"wrote {Path(args.out) / 'seek.json'} and {Path(args.out) / 'seek.png'}")
        return 0
    parser.error(f"unknown command {args.command!r}")
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""The ``infomarl`` command line: one subcommand per run, each with its own handler.

The parsers only parse (types, choices, JSON objects); every value is validated once, by the
run's config (``__post_init__``) or its run function, and a failure there is reported as a
usage error that names the option (``--agents``) rather than the config field
(``num_agents``). ``infomarl evaluate hybrid CHECKPOINT...`` is a command of its own
(:func:`build_evaluate_hybrid_parser`), next to ``infomarl evaluate CHECKPOINT --env ENV``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys

from infomarl import __version__

__all__ = ["main", "build_parser", "build_evaluate_hybrid_parser", "configure_runtime",
           "compilation_cache_dir", "CACHE_ENV"]

_ENV_HELP = ("matrix:climbing|penalty|same, plume, smax:MAP (JaxMARL's SMAX against its "
             "heuristic enemy, e.g. smax:3m, smax:2s3z), jaxmarl:NAME (e.g. "
             "jaxmarl:MPE_simple_spread_v3) or pettingzoo:MODULE (e.g. "
             "pettingzoo:mpe2.simple_spread_v4)")


# -- parsing helpers ------------------------------------------------------------------------------
def _json_object(text: str) -> dict:
    """An argparse ``type``: a JSON object (``--env-kwargs '{"N": 3}'``)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"must be a JSON object: {err}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object, got {type(value).__name__}")
    return value


def _option(parser: argparse.ArgumentParser, flag: str, *, field: str | None = None, **kw):
    """``parser.add_argument(flag, ...)``, remembering which config field (``field``, by
    default the option's own name) it sets, so that a config's error names the option."""
    action = parser.add_argument(flag, **kw)
    parser.get_default("flags")[field or action.dest] = flag
    return action


def _leaf(sub, name: str, handler, **kw) -> argparse.ArgumentParser:
    parser = sub.add_parser(name, **kw)
    parser.set_defaults(handler=handler, parser=parser, flags={})
    return parser


def _as_usage_error(args, err: Exception):
    """Exit with ``err`` as a usage error of the command that failed, each backquoted config
    field it names (``num_agents``) shown as its option (``--agents``)."""
    flags = args.flags

    def name(match):
        return flags.get(match.group(1), match.group(0))

    args.parser.error(re.sub(r"`([A-Za-z_][A-Za-z0-9_]*)`", name, str(err)))


def _out_and_progress(parser: argparse.ArgumentParser, progress: bool = True) -> None:
    _option(parser, "--out", default="results", help="output folder (default results/)")
    if progress:
        _option(parser, "--no-progress", field="progress", action="store_true",
                help="hide the progress bar")


# -- demo -----------------------------------------------------------------------------------------
def _add_demo(sub) -> None:
    p = _leaf(sub, "demo", _demo,
              help="simulate a release, localize it with a particle filter, write a PNG",
              description="One sensor sweeps the domain; a resample-move particle filter "
                          "localizes the source. Prints the posterior and writes OUT/demo.png "
                          "and demo.json.")
    _option(p, "--seed", type=int, default=0, help="PRNG seed (default 0)")
    _option(p, "--particles", field="num_particles", type=int, default=4000,
            help="particles (default 4000)")
    _option(p, "--steps", field="num_steps", type=int, default=200,
            help="measurements (default 200)")
    _option(p, "--source", type=float, nargs=3, default=(30.0, 55.0, 0.5),
            metavar=("X", "Y", "LOG_RATE"), help="true source (m, m, log g/s)")
    _out_and_progress(p)


def _demo(args) -> int:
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


# -- localize -------------------------------------------------------------------------------------
def _add_localize(sub) -> None:
    p = _leaf(sub, "localize",
              _localize, help="a team of agents localizes a release under several motion "
                              "policies",
              description="Runs the information, cost-only and random motion policies on the "
                          "same release; writes OUT/localize.png (four panels) and "
                          "OUT/summary.json.")
    _option(p, "--agents", field="num_agents", type=int, default=5, help="agents (default 5)")
    _option(p, "--steps", field="num_steps", type=int, default=300, help="steps (default 300)")
    _option(p, "--policy", field="policies", default="all",
            help="info, cost, random or all (default)")
    _option(p, "--seed", type=int, default=0, help="PRNG seed (default 0)")
    _option(p, "--particles", field="num_particles", type=int, default=1024,
            help="particles per agent (default 1024)")
    _option(p, "--communication", default="full", help="full (default), range or none")
    _option(p, "--scenario", default="default",
            help="named scenario: default (100 m, dense plume) or sparse (500 m, narrow plume, "
                 "most readings background)")
    _option(p, "--world", default="model",
            help="where readings come from: model (default; the scenario's plume and "
                 "sensor) or puff (an intermittent, meandering puff plume the agents do not "
                 "model)")
    _option(p, "--sensor", default="auto",
            help="the agents' sensor model: auto (default; robust in a puff world), plain, "
                 "or robust (an IntermittentSensor fitted on calibration releases)")
    _option(p, "--message-loss", type=float, default=0.0,
            help="probability a message is lost (default 0)")
    _out_and_progress(p)


def _localize(args) -> int:
    from infomarl.experiments.localize import LocalizeConfig, run_localize

    summary = run_localize(LocalizeConfig(
        num_agents=args.agents, num_steps=args.steps, policies=args.policy, seed=args.seed,
        num_particles=args.particles, communication=args.communication,
        scenario=args.scenario, world=args.world, sensor=args.sensor,
        message_loss=args.message_loss, out=args.out,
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


# -- train ----------------------------------------------------------------------------------------
def _run_options(p: argparse.ArgumentParser) -> None:
    """The options every training run has (learners and the hybrid layer)."""
    _option(p, "--steps", type=int, default=10_000,
            help="environment steps per seed (default 10000)")
    _option(p, "--seeds", type=int, default=3, help="seeds (default 3)")
    _option(p, "--seed", type=int, default=0, help="base PRNG seed (default 0)")
    _option(p, "--resume", action="store_true", help="continue from OUT's checkpoint")
    _option(p, "--learner-kwargs", field="learner", type=_json_object, default={},
            metavar="JSON",
            help="VM3ACConfig overrides of the preset, a JSON object (e.g. "
                 "'{\"batch_size\": 64, \"mi_bound\": \"paper\"}')")
    _out_and_progress(p)


def _add_train(sub) -> None:
    train = sub.add_parser(
        "train", help="train VM3-AC, or its MASAC / MADDPG baselines, on an env, over several "
                      "seeds; or the hybrid decision layer",
        description="Trains with a progress bar; writes OUT/checkpoint.{eqx,json} (resumable "
                    "state), OUT/policy.{eqx,json}, OUT/learning_curve.png and OUT/train.json.")
    algorithms = train.add_subparsers(dest="algorithm", metavar="ALGORITHM", required=True)
    for name, what in (("vm3ac", "VM3-AC"), ("masac", "MASAC (VM3-AC without the latent)"),
                       ("maddpg", "MADDPG")):
        p = _leaf(algorithms, name, _train, help=f"train {what} on --env",
                  description=f"Trains {what} on --env over --seeds seeds; writes "
                              "OUT/checkpoint.{eqx,json}, OUT/policy.{eqx,json}, "
                              "OUT/learning_curve.png and OUT/train.json.")
        _option(p, "--env", required=True, help=_ENV_HELP)
        _option(p, "--env-kwargs", type=_json_object, default={}, metavar="JSON",
                help="constructor arguments of the env, a JSON object")
        _option(p, "--checkpoint-every", type=int, default=10, metavar="CHUNKS",
                help="chunks between checkpoints (default 10)")
        _run_options(p)
    p = _leaf(algorithms, "hybrid", _train_hybrid,
              help="the high-level decision layer over the information heuristic "
                   "(HybridPlumeSearch), trained with --algo",
              description="Trains the decision layer of a named hybrid task; checkpoints at "
                          "every validation (--eval-every).")
    _option(p, "--algo", default="vm3ac", help="vm3ac (default) or masac")
    _option(p, "--task", default="battery", help="the named task, battery (default) or paper")
    _option(p, "--task-kwargs", type=_json_object, default={}, metavar="JSON",
            help="HybridTask fields over the named task's, a JSON object (e.g. "
                 "'{\"num_agents\": 4, \"reward\": {\"energy\": 2}}')")
    _option(p, "--eval-every", type=int, default=10, metavar="CHUNKS",
            help="chunks between validation evaluations and checkpoints (default 10)")
    _option(p, "--eval-episodes", type=int, default=32,
            help="validation releases per evaluation (default 32)")
    _run_options(p)


def _print_finals(label: str, summary: dict, unit: str) -> None:
    finals = ", ".join("-" if f is None else f"{f:.3f}"
                       for f in summary["final_mean_return_per_seed"])
    print(f"{label}: {summary['env_steps_per_seed']} {unit} per seed, final mean per-agent "
          f"return per seed [{finals}], {summary['seconds']:.1f} s")


def _train(args) -> int:
    from infomarl.experiments.train import TrainRunConfig, run_train

    summary = run_train(TrainRunConfig(
        algorithm=args.algorithm, env=args.env, env_kwargs=args.env_kwargs, steps=args.steps,
        seeds=args.seeds, out=args.out, resume=args.resume,
        checkpoint_every=args.checkpoint_every, learner=args.learner_kwargs, seed=args.seed,
        progress=not args.no_progress))
    _print_finals(f"{summary['algorithm']} on {summary['env']}", summary, "steps")
    if "final_win_rate_per_seed" in summary:
        wins = ", ".join("-" if w is None else f"{w:.3f}"
                         for w in summary["final_win_rate_per_seed"])
        print(f"win rate of the last chunk's training episodes per seed [{wins}] "
              f"(`infomarl evaluate` for the deterministic policy's)")
    print(f"wrote {summary['figure']} and {summary['checkpoint']}")
    return 0


def _train_hybrid(args) -> int:
    from dataclasses import asdict

    from infomarl._validation import check_out_dir
    from infomarl.experiments.hybrid import HybridTask, get_task, run_train_hybrid

    task = get_task(args.task)
    changes = dict(args.task_kwargs)
    if isinstance(changes.get("reward"), dict):  # prices over the task's own
        changes["reward"] = {**task.reward, **changes["reward"]}
    task = HybridTask.from_dict({**asdict(task), **changes})
    summary = run_train_hybrid(
        args.algo, out=check_out_dir("out", args.out), steps=args.steps, seeds=args.seeds,
        seed=args.seed, task=task, learner=args.learner_kwargs, resume=args.resume,
        eval_every=args.eval_every, eval_episodes=args.eval_episodes,
        progress=not args.no_progress)
    _print_finals(f"hybrid ({args.algo})", summary, "decisions")
    print(f"wrote {summary['figure']} and {summary['checkpoint']}")
    return 0


# -- evaluate -------------------------------------------------------------------------------------
def _add_evaluate(sub) -> None:
    p = _leaf(sub, "evaluate", _evaluate,
              help="evaluate a trained policy with decentralized execution "
                   "(`evaluate hybrid CHECKPOINT...` for the hybrid decision layer)",
              description="Runs every seed's policy for EPISODES episodes; prints and writes "
                          "OUT/evaluation.json (mean per-agent return with a 95%% interval). "
                          "Runs of `train hybrid` evaluate with `infomarl evaluate hybrid "
                          "CHECKPOINT [CHECKPOINT ...]` (see its --help).")
    p.add_argument("checkpoint", metavar="CHECKPOINT",
                   help="a train OUT folder, or its policy.json")
    _option(p, "--env", required=True, help=_ENV_HELP)
    _option(p, "--env-kwargs", type=_json_object, default={}, metavar="JSON",
            help="constructor arguments of the env, a JSON object")
    _option(p, "--episodes", type=int, default=100, help="episodes per seed (default 100)")
    _option(p, "--mode", default="zero", choices=("zero", "best", "shared", "sample"),
            help="latent at execution: z = 0 (default), the critic-chosen z* (best), a "
                 "shared-seed sequence, or sampled (the training behaviour)")
    _option(p, "--seed", type=int, default=0, help="PRNG seed (default 0)")
    _out_and_progress(p, progress=False)


def _evaluate(args) -> int:
    from pathlib import Path

    from infomarl.experiments.train import run_evaluate

    summary = run_evaluate(args.checkpoint, args.env, episodes=args.episodes, out=args.out,
                           mode=args.mode, seed=args.seed, env_kwargs=args.env_kwargs)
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
    print(f"wrote {Path(args.out) / 'evaluation.json'}")
    return 0


def _existing_file(text: str) -> str:
    """An argparse ``type``: the path of an existing file."""
    from pathlib import Path

    if not Path(text).is_file():
        raise argparse.ArgumentTypeError(f"no file at {text!r}")
    return text


def build_evaluate_hybrid_parser() -> argparse.ArgumentParser:
    """The parser of ``infomarl evaluate hybrid CHECKPOINT [CHECKPOINT ...]``: the learned
    decision layers of ``train hybrid`` runs against the fixed and tuned rules."""
    p = argparse.ArgumentParser(
        prog="infomarl evaluate hybrid",
        description="Evaluates the learned decision layers of `train hybrid` runs of one task "
                    "against the fixed and tuned rules on held-out releases; writes "
                    "OUT/hybrid_eval.{json,md} and the figures.")
    p.set_defaults(handler=_evaluate_hybrid, parser=p, flags={})
    p.add_argument("checkpoint", nargs="+", metavar="CHECKPOINT",
                   help="`train hybrid` OUT folders of one task")
    _option(p, "--episodes", type=int, default=100,
            help="held-out releases (default 100)")
    _option(p, "--mode", default="zero", choices=("zero", "best"),
            help="the learned policy runs deterministically with z = 0 (default) or the "
                 "critic-chosen z* (best)")
    _option(p, "--tune-episodes", type=int, default=64,
            help="training releases the rules are tuned on (default 64)")
    _option(p, "--tuned", type=_existing_file, default=None, metavar="FILE",
            help="tuned rule parameters instead of tuning (the headroom benchmark's "
                 "headroom_TASK.json, or a JSON of its 'tuned' entry)")
    _option(p, "--seed", type=int, default=0, help="PRNG seed (default 0)")
    _out_and_progress(p, progress=False)
    return p


def _evaluate_hybrid(args) -> int:
    from pathlib import Path

    from infomarl._validation import check_out_dir, check_positive_int
    from infomarl.experiments.hybrid import run_evaluate_hybrid

    # run_evaluate_hybrid takes these as given: their one check is here.
    episodes = check_positive_int("episodes", args.episodes)
    tune_episodes = check_positive_int("tune_episodes", args.tune_episodes)
    summary = run_evaluate_hybrid(args.checkpoint, episodes=episodes,
                                  out=check_out_dir("out", args.out), seed=args.seed,
                                  z=args.mode, tuned=args.tuned, train_episodes=tune_episodes)
    print(summary["table"])
    print(f"wrote {Path(args.out) / 'hybrid_eval.json'} and {summary['figure']}")
    return 0


# -- seek -----------------------------------------------------------------------------------------
def _add_seek(sub) -> None:
    p = _leaf(sub, "seek", _seek,
              help="source seeking on OTTO's grid POMDP: arrival times of the heuristics",
              description="Runs infotaxis, space-aware infotaxis, greedy, mean-distance and "
                          "random search on the same episodes (batched with vmap); writes "
                          "OUT/seek.json (arrival-time statistics with standard errors) and "
                          "OUT/seek.png.")
    _option(p, "--dims", type=int, default=2, help="space dimensions, 1-3 (default 2)")
    _option(p, "--lambda-over-dx", type=float, default=3.0,
            help="plume length scale in cells, >= 1 (default 3)")
    _option(p, "--r-dt", type=float, default=2.0,
            help="source rate times the time step, > 0 (default 2)")
    _option(p, "--policy", field="policies", default="all",
            help="infotaxis, space_aware_infotaxis, greedy, mean_distance, random, a "
                 "comma-separated list, or all (default)")
    _option(p, "--episodes", type=int, default=1000, help="episodes (default 1000)")
    _option(p, "--agents", field="num_agents", type=int, default=1,
            help="agents sharing hits (default 1, OTTO's task)")
    _option(p, "--max-steps", type=int, default=1000,
            help="step cap; later arrivals count as failures (default 1000)")
    _option(p, "--batch", type=int, default=256, help="parallel episodes (default 256)")
    _option(p, "--seed", type=int, default=0, help="PRNG seed (default 0)")
    _out_and_progress(p)


def _seek(args) -> int:
    from pathlib import Path

    from infomarl.experiments.seek import SeekConfig, run_seek

    summary = run_seek(SeekConfig(
        dims=args.dims, lambda_over_dx=args.lambda_over_dx, r_dt=args.r_dt,
        policies=args.policy, episodes=args.episodes, num_agents=args.agents,
        max_steps=args.max_steps, batch=args.batch, seed=args.seed, out=args.out,
        progress=not args.no_progress))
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
    print(f"wrote {Path(args.out) / 'seek.json'} and {Path(args.out) / 'seek.png'}")
    return 0


# -- the console script ---------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``infomarl`` console script (``evaluate hybrid`` has its own,
    :func:`build_evaluate_hybrid_parser`, which :func:`main` hands those arguments to)."""
    parser = argparse.ArgumentParser(
        prog="infomarl",
        description="Information-driven multi-agent sensing and coordination in JAX.")
    parser.add_argument("--version", action="version", version=f"infomarl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in (_add_demo, _add_localize, _add_train, _add_evaluate, _add_seek):
        add(sub)
    return parser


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

        if "equinox" not in sys.modules:
            os.environ.setdefault("EQX_ON_ERROR", "nan")
        jax.config.update("jax_compilation_cache_dir", cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return cache


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``infomarl`` console script; returns the exit status.

    Exits with status 2 and the command's usage on a bad argument, whether argparse or the
    run's own validation finds it.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:2] == ["evaluate", "hybrid"]:
        parser, argv = build_evaluate_hybrid_parser(), argv[2:]
    else:
        parser = build_parser()
    args = parser.parse_args(argv)
    configure_runtime()
    if getattr(args, "handler", None) is None:
        parser.print_help()
        return 0
    try:
        return args.handler(args)
    except (ValueError, TypeError, ImportError) as err:  # bad values, found by the run
        _as_usage_error(args, err)
    return 2


if __name__ == "__main__":
    sys.exit(main())

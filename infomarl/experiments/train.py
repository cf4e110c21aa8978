"""Scripted VM3-AC / MASAC runs behind ``infomarl train`` and ``infomarl evaluate``."""

from __future__ import annotations

import importlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from infomarl import __version__
from infomarl.envs.matrix_game import GAMES, MatrixGame
from infomarl.envs.pettingzoo import PettingZooEnv, from_pettingzoo
from infomarl.policies import vm3ac

__all__ = ["ALGORITHMS", "TrainRunConfig", "make_env", "learner_config", "run_train",
           "run_evaluate", "checkpoint_paths"]

ALGORITHMS = ("vm3ac", "masac")


def make_env(name: str, kwargs: dict | None = None):
    """An env from its command-line name.

    Args:
        name: ``matrix:climbing|penalty|same``, ``plume`` (``PlumeSearch`` on the demo
            scenario), ``jaxmarl:NAME`` (``jaxmarl.make(NAME, **kwargs)``) or
            ``pettingzoo:MODULE`` (``MODULE.parallel_env(**kwargs)`` through
            :func:`~infomarl.envs.pettingzoo.from_pettingzoo`).
        kwargs: constructor keyword arguments.

    Raises:
        ValueError: an unknown name, or a module that cannot be imported.
    """
    kwargs = dict(kwargs or {})
    if not isinstance(name, str):
        raise TypeError(f"`env` must be a string, got {type(name).__name__}")
    kind, _, arg = name.partition(":")
    if kind == "matrix":
        if arg not in GAMES:
            raise ValueError(f"unknown matrix game {arg!r}; choose from {GAMES}")
        return MatrixGame(arg, **kwargs)
    if kind == "plume" and not arg:
        from infomarl.envs.plume_search import PlumeSearch
        from infomarl.experiments.demo import default_scenario

        return PlumeSearch(default_scenario(), **kwargs)
    if kind == "jaxmarl" and arg:
        try:
            import jaxmarl
        except ImportError as err:
            raise ValueError("`jaxmarl:` envs need the jaxmarl package (pip install "
                             "'infomarl[jaxmarl]')") from err
        try:
            return jaxmarl.make(arg, **kwargs)
        except ValueError as err:
            raise ValueError(f"unknown JaxMARL env {arg!r}: {err}") from err
    if kind == "pettingzoo" and arg:
        try:
            module = importlib.import_module(arg)
        except ImportError as err:
            raise ValueError(f"cannot import PettingZoo module {arg!r}: {err}") from err
        if not callable(getattr(module, "parallel_env", None)):
            raise ValueError(f"module {arg!r} has no parallel_env()")
        return from_pettingzoo(module.parallel_env(**kwargs))
    raise ValueError(f"unknown env {name!r}; use matrix:{'|'.join(GAMES)}, plume, "
                     f"jaxmarl:NAME or pettingzoo:MODULE")


def learner_config(algorithm: str, env_name: str, env, total_steps: int,
                   overrides: dict | None = None) -> vm3ac.VM3ACConfig:
    """The learner's config for a CLI run: library defaults, per-env adjustments, overrides.

    PettingZoo envs run one host env (``num_envs = 1``); JaxMARL's MPE episodes end by a time
    limit only (``bootstrap = "truncation"``).
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; choose from {ALGORITHMS}")
    base = {"total_steps": int(total_steps)}
    if isinstance(env, PettingZooEnv):
        base["num_envs"] = 1
    if env_name.startswith("jaxmarl:MPE"):
        base["bootstrap"] = "truncation"
    base.update(overrides or {})
    try:
        return vm3ac.masac_config(**base) if algorithm == "masac" else vm3ac.VM3ACConfig(**base)
    except TypeError as err:
        raise ValueError(f"bad learner option: {err}") from err


@dataclass(frozen=True)
class TrainRunConfig:
    """Settings of ``infomarl train``.

    Attributes:
        algorithm: ``"vm3ac"`` or ``"masac"``.
        env: env name (see :func:`make_env`); env_kwargs: its constructor arguments.
        steps: environment transitions per seed.
        seeds: independent runs (vmapped for JAX envs, one after another for PettingZoo).
        out: output folder.
        resume: continue from ``out``'s checkpoint (JAX envs).
        checkpoint_every: chunks between checkpoints (the last chunk always writes one).
        learner: overrides of :class:`~infomarl.policies.vm3ac.VM3ACConfig` fields.
        seed: base PRNG seed.
        progress: show a progress bar.
    """

    algorithm: str = "vm3ac"
    env: str = "matrix:climbing"
    env_kwargs: dict = field(default_factory=dict)
    steps: int = 10_000
    seeds: int = 3
    out: str = "results"
    resume: bool = False
    checkpoint_every: int = 10
    learner: dict = field(default_factory=dict)
    seed: int = 0
    progress: bool = True


def checkpoint_paths(out) -> tuple[Path, Path]:
    """``(training state, policy)`` checkpoint prefixes of a run folder."""
    out = Path(out)
    return out / "checkpoint", out / "policy"


def _check_out(out) -> Path:
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"`out` {str(path)!r} exists and is not a directory")
    path.mkdir(parents=True, exist_ok=True)
    return path


def _jsonable(x):
    x = float(x)
    return None if not math.isfinite(x) else x


def _header(run: TrainRunConfig, config, spec, chunks_done, history) -> dict:
    return {"algorithm": run.algorithm, "env": run.env, "env_kwargs": run.env_kwargs,
            "seeds": run.seeds, "seed": run.seed, "config": config.to_dict(),
            "spec": spec.to_dict(), "chunks_done": chunks_done,
            "env_steps": chunks_done * config.steps_per_chunk_total, "history": history,
            "infomarl": __version__}


def _resumable(config_dict: dict) -> dict:
    d = dict(config_dict)
    d.pop("total_steps", None)
    return d


def _write_checkpoints(out: Path, run, config, spec, state, chunks_done, history):
    ckpt, pol = checkpoint_paths(out)
    header = _header(run, config, spec, chunks_done, history)
    if state.env_state is not None:  # JAX env: the whole state, for --resume
        vm3ac.save_checkpoint(ckpt, state, header)
    vm3ac.save_checkpoint(pol, state.params, header)


def run_train(run: TrainRunConfig) -> dict:
    """Train ``run.seeds`` seeds; write checkpoints, ``learning_curve.png`` and
    ``train.json`` under ``run.out``.

    Returns:
        the summary written to ``train.json``: final mean per-agent return per seed (mean of
        the last chunk with a finished episode), steps, timings, paths.
    """
    from infomarl.plotting import plot_learning_curves

    if isinstance(run.seeds, bool) or not isinstance(run.seeds, int) or run.seeds <= 0:
        raise ValueError(f"`seeds` must be a positive integer, got {run.seeds!r}")
    if isinstance(run.steps, bool) or not isinstance(run.steps, int) or run.steps <= 0:
        raise ValueError(f"`steps` must be a positive integer, got {run.steps!r}")
    if run.checkpoint_every <= 0:
        raise ValueError(f"`checkpoint_every` must be positive, got {run.checkpoint_every!r}")
    out = _check_out(run.out)
    env = make_env(run.env, run.env_kwargs)
    config = learner_config(run.algorithm, run.env, env, run.steps, run.learner)
    trainer = vm3ac.make_trainer(config, env)
    keys = jax.random.split(jax.random.key(run.seed), run.seeds)
    history: list[dict] = []
    start_chunk = 0
    start = time.perf_counter()

    if trainer.host:
        if run.resume:
            raise ValueError("--resume needs a JAX env: a PettingZoo env's state cannot be "
                             "restored")
        states, per_seed = [], []
        for k in keys:
            state = trainer.init(k)
            rows = []
            for _ in tqdm(range(trainer.num_chunks), disable=not run.progress,
                          desc=f"{run.algorithm} seed {len(states)}"):
                state, m = trainer.chunk(state)
                rows.append({n: float(v) for n, v in m.items()})
            states.append(state)
            per_seed.append(rows)
        history = [{n: [_jsonable(per_seed[s][c][n]) for s in range(run.seeds)]
                    for n in per_seed[0][c]} for c in range(trainer.num_chunks)]
        state = jax.tree.map(lambda *xs: np.stack(xs), *[s.params for s in states])
        _write_checkpoints(out, run, config, trainer.spec,
                           states[0]._replace(params=state), trainer.num_chunks, history)
    else:
        if run.resume:  # check the header before compiling anything
            ckpt, _ = checkpoint_paths(out)
            header = vm3ac.read_header(ckpt)
            expect = {"algorithm": run.algorithm, "env": run.env, "env_kwargs": run.env_kwargs,
                      "seeds": run.seeds, "seed": run.seed, "spec": trainer.spec.to_dict()}
            for k, v in expect.items():
                if header.get(k) != v:
                    raise vm3ac.CheckpointError(
                        f"checkpoint mismatch: {k!r} is {header.get(k)!r} in the checkpoint "
                        f"but {v!r} here")
            if _resumable(header.get("config", {})) != _resumable(config.to_dict()):
                raise vm3ac.CheckpointError("checkpoint mismatch: the learner config differs "
                                            "(only total_steps may change on --resume)")
            if int(header.get("chunks_done", 0)) > trainer.num_chunks:
                raise ValueError(f"the checkpoint has {header['chunks_done']} chunks, more "
                                 f"than the {trainer.num_chunks} of --steps {run.steps}")
        init = jax.jit(jax.vmap(trainer.init))
        chunk = jax.jit(jax.vmap(trainer.chunk))
        if run.resume:
            state, header = vm3ac.load_checkpoint(ckpt, jax.eval_shape(init, keys))
            start_chunk, history = int(header["chunks_done"]), list(header["history"])
        else:
            state = init(keys)
        bar = tqdm(total=trainer.num_chunks * config.steps_per_chunk_total,
                   initial=start_chunk * config.steps_per_chunk_total, disable=not run.progress,
                   desc=run.algorithm, unit="step")
        for c in range(start_chunk, trainer.num_chunks):
            t0 = time.perf_counter()
            state, m = chunk(state)
            m = jax.device_get(m)
            dt = time.perf_counter() - t0
            history.append({n: [_jsonable(v) for v in np.asarray(m[n]).tolist()] for n in m})
            rets = np.asarray(m["mean_return"], float)
            bar.update(config.steps_per_chunk_total)
            bar.set_postfix({"steps/s": f"{config.steps_per_chunk_total * run.seeds / dt:.0f}",
                             "return": (f"{np.nanmean(rets):.3g}" if np.isfinite(rets).any()
                                        else "-")})
            if (c + 1) % run.checkpoint_every == 0 or c + 1 == trainer.num_chunks:
                _write_checkpoints(out, run, config, trainer.spec, state, c + 1, history)
        bar.close()
    seconds = time.perf_counter() - start

    steps = np.asarray([h["env_steps"][0] for h in history], float)
    returns = np.asarray([[np.nan if v is None else v for v in h["mean_return"]]
                          for h in history], float).T  # [S, T]
    figure = plot_learning_curves(out / "learning_curve.png", {run.algorithm: (steps, returns)},
                                  title=f"{run.algorithm} on {run.env}")
    final = []
    for r in returns:
        ok = np.isfinite(r)
        final.append(float(r[ok][-1]) if ok.any() else None)
    summary = {"algorithm": run.algorithm, "env": run.env, "env_kwargs": run.env_kwargs,
               "seeds": run.seeds, "env_steps_per_seed": int(steps[-1]) if len(steps) else 0,
               "final_mean_return_per_seed": final, "seconds": seconds,
               "resumed_from_chunk": start_chunk, "config": config.to_dict(),
               "figure": str(figure), "checkpoint": str(checkpoint_paths(out)[1]) + ".json",
               "history": history}
    (out / "train.json").write_text(json.dumps(summary, indent=1))
    return summary


def _resolve_policy_checkpoint(path) -> Path:
    p = Path(path)
    if p.is_dir():
        return checkpoint_paths(p)[1]
    if p.suffix in (".json", ".eqx"):
        return p.with_suffix("")
    return p


def run_evaluate(checkpoint, env_name: str, *, episodes: int = 100, out="results",
                 env_kwargs: dict | None = None, mode: str = "zero", seed: int = 0) -> dict:
    """Evaluate a trained policy (every seed of the checkpoint) on ``env_name``.

    Args:
        checkpoint: a run folder, or its ``policy.json`` / ``policy.eqx``.
        env_name: env to evaluate on (its spaces must match the training env's).
        episodes: episodes per seed.
        out: folder of ``evaluation.json``.
        env_kwargs: constructor arguments of the env.
        mode: ``"zero"`` (``z = 0``), ``"shared"`` (shared-seed latent) or ``"sample"``.
        seed: PRNG seed of the evaluation.

    Returns:
        the summary written to ``evaluation.json``: mean per-agent return over all episodes
        with a 95 % interval (normal approximation, ``1.96`` standard errors), the per-seed
        means, episodes, env.

    Raises:
        CheckpointError: missing, corrupted or mismatched checkpoint.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes <= 0:
        raise ValueError(f"`episodes` must be a positive integer, got {episodes!r}")
    prefix = _resolve_policy_checkpoint(checkpoint)
    header = vm3ac.read_header(prefix)
    try:
        config = vm3ac.VM3ACConfig.from_dict(header["config"])
        spec_d = dict(header["spec"])
        spec_d["agents"] = tuple(spec_d["agents"])
        train_spec = vm3ac.EnvSpec(**spec_d)
        seeds = int(header["seeds"])
    except (KeyError, TypeError, ValueError) as err:
        raise vm3ac.CheckpointError(f"checkpoint header {str(prefix)!r}.json is incomplete: "
                                    f"{err}") from err
    env = make_env(env_name, env_kwargs)
    spec = vm3ac.env_spec(env)
    for name in ("num_agents", "obs_dim", "discrete", "action_dim", "low", "high"):
        a, b = getattr(train_spec, name), getattr(spec, name)
        if a != b:
            raise vm3ac.CheckpointError(f"checkpoint mismatch: the policy was trained with "
                                        f"{name} = {a!r}, env {env_name!r} has {b!r}")
    like = jax.eval_shape(lambda key: jax.vmap(
        lambda k: vm3ac.init_params(k, config, train_spec))(jax.random.split(key, seeds)),
        jax.random.key(0))
    params, _ = vm3ac.load_checkpoint(prefix, like)
    returns = []
    for s, k in enumerate(jax.random.split(jax.random.key(seed), seeds)):
        policy = jax.tree.map(lambda x, s=s: x[s], params.policy)
        returns.append(np.asarray(vm3ac.evaluate(k, policy, env, episodes, mode=mode)))
    allr = np.concatenate(returns)
    mean = float(allr.mean())
    half = float(1.96 * allr.std(ddof=1) / math.sqrt(allr.size)) if allr.size > 1 else math.nan
    summary = {"env": env_name, "env_kwargs": dict(env_kwargs or {}),
               "checkpoint": str(prefix) + ".json", "algorithm": header.get("algorithm"),
               "trained_on": header.get("env"), "mode": mode, "seeds": seeds,
               "episodes": int(allr.size), "episodes_per_seed": episodes,
               "mean_return": mean, "ci95": [_jsonable(mean - half), _jsonable(mean + half)],
               "per_seed_mean_return": [float(r.mean()) for r in returns]}
    out = _check_out(out)
    (out / "evaluation.json").write_text(json.dumps(summary, indent=1))
    return summary

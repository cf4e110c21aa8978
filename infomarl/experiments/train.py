"""Scripted VM3-AC / MASAC runs behind ``infomarl train`` and ``infomarl evaluate``.

Two layers:

- :func:`train_env` trains a given env *instance* with a given config over several seeds and
  writes checkpoints, ``learning_curve.png`` and ``train.json``; :func:`evaluate_env` loads a
  run's policy checkpoint (:func:`load_policy`) and evaluates it on a given env instance and
  writes ``evaluation.json``. Any env the learner accepts works (e.g. a ``HybridPlumeSearch``).
- :func:`run_train` / :func:`run_evaluate` build the env from its command-line name
  (:func:`make_env`) and the config from the env family's preset (:func:`learner_config`).
"""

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
from infomarl._validation import check_out_dir, check_positive_int
from infomarl.checkpoint import CheckpointError, load_checkpoint, read_header, save_checkpoint
from infomarl.envs.matrix_game import GAMES, MatrixGame
from infomarl.envs.spec import EnvSpec, env_spec
from infomarl.experiments._common import mean_and_se, wilson_interval
from infomarl.policies import vm3ac
from infomarl.tree import take

__all__ = ["ALGORITHMS", "TrainRunConfig", "make_env", "env_family", "learner_config",
           "train_env", "run_train", "load_policy", "evaluate_env", "run_evaluate",
           "checkpoint_paths", "SMAX_MAPS"]

ALGORITHMS = ("vm3ac", "masac", "maddpg")
SMAX_MAPS = ("3m", "2s3z", "3s5z", "8m", "5m_vs_6m", "3s_vs_5z", "6h_vs_8z", "10m_vs_11m",
             "25m", "27m_vs_30m", "3s5z_vs_3s6z")


def _jaxmarl():
    try:
        import jaxmarl
    except ImportError as err:
        raise ValueError('`jaxmarl:` and `smax:` envs need the jaxmarl package: pip install '
                         '"infomarl[rl]"') from err
    return jaxmarl


def _smax(name: str, map_name: str, kwargs: dict):
    jaxmarl = _jaxmarl()
    from jaxmarl.environments.smax import map_name_to_scenario

    if not isinstance(map_name, str):
        raise ValueError(f"a SMAX `scenario` must be a map name, got {map_name!r}")
    try:
        scenario = map_name_to_scenario(map_name)
    except KeyError:
        raise ValueError(f"unknown SMAX map {map_name!r}; maps: {SMAX_MAPS}") from None
    return jaxmarl.make(name, **{**kwargs, "scenario": scenario})


def make_env(name: str, kwargs: dict | None = None):
    """An env from its command-line name.

    Args:
        name: ``matrix:climbing|penalty|same``, ``plume`` (``PlumeSearch`` on the demo
            scenario), ``smax:MAP`` (JaxMARL's SMAX against its heuristic enemy,
            ``jaxmarl.make("HeuristicEnemySMAX", scenario=map_name_to_scenario(MAP))``, e.g.
            ``smax:3m``, ``smax:2s3z``), ``jaxmarl:NAME`` (``jaxmarl.make(NAME, **kwargs)``; a
            string ``scenario`` of a SMAX env is a map name) or ``pettingzoo:MODULE``
            (``MODULE.parallel_env(**kwargs)`` through
            :func:`~infomarl.envs.pettingzoo.from_pettingzoo`).
        kwargs: constructor keyword arguments.

    Raises:
        ValueError: an unknown name or SMAX map, or a module that cannot be imported.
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
    if kind == "smax" and arg:
        return _smax("HeuristicEnemySMAX", arg, kwargs)
    if kind == "jaxmarl" and arg:
        if "SMAX" in arg and isinstance(kwargs.get("scenario"), str):
            return _smax(arg, kwargs.pop("scenario"), kwargs)
        jaxmarl = _jaxmarl()
        try:
            return jaxmarl.make(arg, **kwargs)
        except ValueError as err:
            raise ValueError(f"unknown JaxMARL env {arg!r}: {err}") from err
    if kind == "pettingzoo" and arg:
        from infomarl.envs.pettingzoo import from_pettingzoo

        try:
            module = importlib.import_module(arg)
        except ImportError as err:
            raise ValueError(f"cannot import PettingZoo module {arg!r}: {err}") from err
        if not callable(getattr(module, "parallel_env", None)):
            raise ValueError(f"module {arg!r} has no parallel_env()")
        return from_pettingzoo(module.parallel_env(**kwargs))
    raise ValueError(f"unknown env {name!r}; use matrix:{'|'.join(GAMES)}, plume, smax:MAP, "
                     f"jaxmarl:NAME or pettingzoo:MODULE")


def env_family(env_name: str) -> str | None:
    """The preset family of an env name: ``"matrix"``, ``"mpe"``, ``"smax"`` or ``None``."""
    kind, _, arg = env_name.partition(":")
    if kind == "matrix":
        return "matrix"
    if kind == "smax" or (kind == "jaxmarl" and "SMAX" in arg):
        return "smax"
    if (kind == "jaxmarl" and arg.startswith("MPE")) or (kind == "pettingzoo"
                                                         and "mpe" in arg):
        return "mpe"
    return None


def learner_config(algorithm: str, env_name: str, env, total_steps: int,
                   overrides: dict | None = None) -> vm3ac.VM3ACConfig:
    """The learner's config for a run: the env family's preset (library defaults for other
    envs), then ``total_steps``, then ``overrides``.

    A host env (PettingZoo) runs ``num_envs = 1``; the replay buffer is never longer than the
    run; ``learning_starts`` is capped at a tenth of the run.

    Raises:
        ValueError: unknown algorithm or a bad learner option.
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; choose from {ALGORITHMS}")
    family = env_family(env_name)
    base = dict(vm3ac.PRESETS[family]) if family else {}
    if family:
        from infomarl.policies.vm3ac.config import VM3AC_EXTRAS

        if algorithm == "vm3ac":
            base.update(VM3AC_EXTRAS[family])
        elif algorithm == "maddpg":
            from infomarl.policies.maddpg import MADDPG_EXTRAS

            base.update(MADDPG_EXTRAS[family])
    if algorithm == "maddpg":
        base.pop("learn_alpha", None)
    base["total_steps"] = int(total_steps)
    if callable(getattr(env, "vectorize", None)):
        base["num_envs"] = 1
    default = vm3ac.VM3ACConfig()
    buffer = min(base.get("buffer_size", default.buffer_size), int(total_steps))
    base["buffer_size"] = max(buffer, base.get("batch_size", default.batch_size))
    base["learning_starts"] = min(base.get("learning_starts", default.learning_starts),
                                  int(total_steps) // 10)
    base.update(overrides or {})
    if "hidden" in base:
        base["hidden"] = tuple(base["hidden"])
    try:
        if algorithm == "maddpg":
            from infomarl.policies.maddpg import maddpg_config

            return maddpg_config(**base)
        return vm3ac.masac_config(**base) if algorithm == "masac" else vm3ac.VM3ACConfig(**base)
    except TypeError as err:
        raise ValueError(f"bad learner option: {err}") from err


@dataclass(frozen=True)
class TrainRunConfig:
    """Settings of ``infomarl train``, validated on construction.

    Attributes:
        algorithm: ``"vm3ac"``, ``"masac"`` or ``"maddpg"``.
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

    def __post_init__(self):
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"unknown `algorithm` {self.algorithm!r}; choose from "
                             f"{ALGORITHMS}")
        if not isinstance(self.env, str):
            raise TypeError(f"`env` must be a string, got {type(self.env).__name__}")
        for name in ("env_kwargs", "learner"):
            if not isinstance(getattr(self, name), dict):
                raise TypeError(f"`{name}` must be a dict, got "
                                f"{type(getattr(self, name)).__name__}")
        for name in ("steps", "seeds", "checkpoint_every"):
            check_positive_int(name, getattr(self, name))
        check_out_dir("out", self.out)


def checkpoint_paths(out) -> tuple[Path, Path]:
    """``(training state, policy)`` checkpoint prefixes of a run folder."""
    out = Path(out)
    return out / "checkpoint", out / "policy"


def _jsonable(x):
    x = float(x)
    return None if not math.isfinite(x) else x


def train_env(env, config: vm3ac.VM3ACConfig, *, out, seeds: int = 1, seed: int = 0,
              algorithm: str | None = None, env_name: str | None = None,
              env_kwargs: dict | None = None, resume: bool = False,
              checkpoint_every: int = 10, progress: bool = True) -> dict:
    """Train ``seeds`` seeds of ``config`` on the env instance ``env``.

    Writes under ``out``: ``checkpoint.{eqx,json}`` (the whole vmapped training state, for
    ``resume``; JAX envs only) every ``checkpoint_every`` chunks and at the end,
    ``policy.{eqx,json}`` (the parameters of every seed, with the chosen ``z*``) alongside,
    ``learning_curve.png`` and ``train.json``. Checkpoints are written atomically.

    Args:
        env: any env the learner trains on (a JAX env with the JaxMARL API, or a host
            ``PettingZooEnv``).
        config: the learner's config.
        out: output folder.
        seeds: independent runs, vmapped (host envs: one after another).
        seed: base PRNG seed (seed ``s`` uses ``split(key(seed), seeds)[s]``).
        algorithm: name in the outputs (default ``config.algorithm``).
        env_name, env_kwargs: how ``env`` was made, recorded in the headers (a resumed run
            must match them).
        resume: continue from ``out``'s checkpoint (same env, seeds, seed and config; only
            ``total_steps`` may grow).
        checkpoint_every: chunks between checkpoints.
        progress: a progress bar.

    Returns:
        the summary written to ``train.json``: ``final_mean_return_per_seed`` (mean of the
        last chunk with a finished episode), ``final_win_rate_per_seed`` (SMAX), steps,
        timings, paths, ``history`` (every chunk's metrics, lists over seeds).

    Raises:
        ValueError: bad arguments; CheckpointError: a checkpoint that does not match.
    """
    from infomarl.plotting import plot_learning_curves

    seeds = check_positive_int("seeds", seeds)
    checkpoint_every = check_positive_int("checkpoint_every", checkpoint_every)
    algorithm = algorithm or config.algorithm
    env_name = env_name or type(env).__name__
    env_kwargs = dict(env_kwargs or {})
    out = check_out_dir("out", out, create=True)
    trainer = vm3ac.make_trainer(config, env)
    spec = trainer.spec
    keys = jax.random.split(jax.random.key(seed), seeds)
    ident = {"algorithm": algorithm, "env": env_name, "env_kwargs": env_kwargs,
             "seeds": seeds, "seed": seed, "spec": spec.to_dict()}
    ckpt, pol = checkpoint_paths(out)
    per_chunk = config.steps_per_chunk_total

    def header(chunks_done, history):
        return {**ident, "config": config.to_dict(), "chunks_done": chunks_done,
                "env_steps": chunks_done * per_chunk, "history": history,
                "infomarl": __version__}

    history: list[dict] = []
    start_chunk = 0
    start = time.perf_counter()
    if trainer.host:
        if resume:
            raise ValueError("--resume needs a JAX env: a PettingZoo env's state cannot be "
                             "restored")
        init, chunk, finalize = (jax.jit(f) for f in (trainer.init, trainer.chunk,
                                                      trainer.finalize))
        rows, params = [], []
        for s, k in enumerate(keys):
            state = init(k)
            seed_rows = []
            for _ in tqdm(range(trainer.num_chunks), disable=not progress,
                          desc=f"{algorithm} seed {s}"):
                state, m = chunk(state)
                seed_rows.append(jax.device_get(m))
            params.append(finalize(state).params)
            rows.append(seed_rows)
        history = [{n: [_jsonable(rows[s][c][n]) for s in range(seeds)] for n in rows[0][c]}
                   for c in range(trainer.num_chunks)]
        stacked = jax.tree.map(lambda *xs: np.stack(xs), *params)
        save_checkpoint(pol, stacked, header(trainer.num_chunks, history))
    else:
        init = jax.jit(jax.vmap(trainer.init))
        chunk = jax.jit(jax.vmap(trainer.chunk))
        finalize = jax.jit(jax.vmap(trainer.finalize))
        if resume:  # check the header before compiling anything
            head = read_header(ckpt)
            for k, v in ident.items():
                if head.get(k) != v:
                    raise CheckpointError(f"checkpoint mismatch: {k!r} is {head.get(k)!r} in "
                                          f"the checkpoint but {v!r} here")
            mine = {k: v for k, v in config.to_dict().items() if k != "total_steps"}
            theirs = {k: v for k, v in head.get("config", {}).items() if k != "total_steps"}
            if mine != theirs:
                raise CheckpointError("checkpoint mismatch: the learner config differs (only "
                                      "total_steps may change on --resume)")
            if int(head.get("chunks_done", 0)) > trainer.num_chunks:
                raise ValueError(f"the checkpoint has {head['chunks_done']} chunks, more than "
                                 f"the {trainer.num_chunks} of this run")
            state, head = load_checkpoint(ckpt, jax.eval_shape(init, keys))
            start_chunk, history = int(head["chunks_done"]), list(head["history"])
        else:
            state = init(keys)
        bar = tqdm(total=trainer.num_chunks * per_chunk, initial=start_chunk * per_chunk,
                   disable=not progress, desc=algorithm, unit="step")
        for c in range(start_chunk, trainer.num_chunks):
            t0 = time.perf_counter()
            state, m = chunk(state)
            m = jax.device_get(m)
            dt = time.perf_counter() - t0
            history.append({n: [_jsonable(v) for v in np.asarray(m[n]).tolist()] for n in m})
            rets = np.asarray(m["mean_return"], float)
            bar.update(per_chunk)
            bar.set_postfix({"steps/s": f"{per_chunk * seeds / dt:.0f}",
                             "return": (f"{np.nanmean(rets):.3g}" if np.isfinite(rets).any()
                                        else "-")})
            if (c + 1) % checkpoint_every == 0 or c + 1 == trainer.num_chunks:
                save_checkpoint(ckpt, state, header(c + 1, history))
                save_checkpoint(pol, finalize(state).params, header(c + 1, history))
        bar.close()
    seconds = time.perf_counter() - start

    steps = np.asarray([h["env_steps"][0] for h in history], float)

    def series(name):
        return np.asarray([[np.nan if v is None else v for v in h[name]] for h in history],
                          float).T  # [S, T]

    def last_finite(rows):
        out_ = []
        for r in rows:
            ok = np.isfinite(r)
            out_.append(float(r[ok][-1]) if ok.any() else None)
        return out_

    returns = series("mean_return")
    curves = {algorithm: (steps, returns)}
    summary = {"algorithm": algorithm, "env": env_name, "env_kwargs": env_kwargs,
               "seeds": seeds, "env_steps_per_seed": int(steps[-1]) if len(steps) else 0,
               "final_mean_return_per_seed": last_finite(returns), "seconds": seconds,
               "resumed_from_chunk": start_chunk, "config": config.to_dict(),
               "checkpoint": str(pol) + ".json", "history": history}
    win_curves = None
    if history and "win_rate" in history[0]:
        wins = series("win_rate")
        summary["final_win_rate_per_seed"] = last_finite(wins)
        win_curves = {algorithm: (steps, wins)}
    figure = plot_learning_curves(out / "learning_curve.png", curves,
                                  title=f"{algorithm} on {env_name}", win_rates=win_curves)
    summary["figure"] = str(figure)
    (out / "train.json").write_text(json.dumps(summary, indent=1))
    return summary


def run_train(run: TrainRunConfig) -> dict:
    """Train ``run.seeds`` seeds on the env named ``run.env`` with its family's preset
    (:func:`learner_config`); see :func:`train_env` for what is written and returned.
    ``run`` was validated when it was made."""
    env = make_env(run.env, run.env_kwargs)
    config = learner_config(run.algorithm, run.env, env, run.steps, run.learner)
    return train_env(env, config, out=run.out, seeds=run.seeds, seed=run.seed,
                     algorithm=run.algorithm, env_name=run.env, env_kwargs=run.env_kwargs,
                     resume=run.resume, checkpoint_every=run.checkpoint_every,
                     progress=run.progress)


def _resolve_policy_checkpoint(path) -> Path:
    p = Path(path)
    if p.is_dir():
        return checkpoint_paths(p)[1]
    if p.suffix in (".json", ".eqx"):
        return p.with_suffix("")
    return p


def load_policy(checkpoint):
    """Load a run's policies.

    Args:
        checkpoint: a run folder, or its ``policy.json`` / ``policy.eqx``.

    Returns:
        ``(policy, config, header)``: the :class:`~infomarl.policies.vm3ac.Policy` of every
        seed stacked on a leading axis (``infomarl.tree.take(policy, s)`` is seed
        ``s``), the :class:`~infomarl.policies.vm3ac.VM3ACConfig`, and the JSON header
        (``header["spec"]`` describes the training env, ``header["seeds"]`` the seeds).

    Raises:
        CheckpointError: missing, corrupted or incomplete checkpoint.
    """
    prefix = _resolve_policy_checkpoint(checkpoint)
    header = read_header(prefix)
    try:
        config = vm3ac.VM3ACConfig.from_dict(header["config"])
        spec = EnvSpec.from_dict(header["spec"])
        seeds = int(header["seeds"])
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint header {str(prefix)!r}.json is incomplete: "
                              f"{err}") from err
    like = jax.eval_shape(lambda key: jax.vmap(
        lambda k: vm3ac.init_params(k, config, spec))(jax.random.split(key, seeds)),
        jax.random.key(0))
    params, header = load_checkpoint(prefix, like)
    return params.policy, config, header


def evaluate_env(checkpoint, env, *, episodes: int = 100, mode: str = "zero", seed: int = 0,
                 out=None, env_name: str | None = None, env_kwargs: dict | None = None) -> dict:
    """Evaluate every seed's policy of ``checkpoint`` on the env instance ``env``.

    Args:
        checkpoint: a run folder, or its ``policy.json``.
        env: an env with the training env's spaces.
        episodes: episodes per seed.
        mode: ``"zero"`` (``z = 0``), ``"best"`` (the critic-chosen ``z*``), ``"shared"``
            (shared-seed latent) or ``"sample"`` (the training behaviour).
        seed: PRNG seed of the evaluation.
        out: folder of ``evaluation.json`` (``None``: nothing written).
        env_name, env_kwargs: recorded in the summary.

    Returns:
        the summary: mean per-agent return over all episodes with a 95 % interval (normal
        approximation, ``1.96`` standard errors), per-seed means, and for SMAX the win rate
        (with a 95 % Wilson interval) and per-seed win rates.

    Raises:
        CheckpointError: missing, corrupted or mismatched checkpoint (spaces that differ).
    """
    episodes = check_positive_int("episodes", episodes)
    return _evaluate_env(checkpoint, env, episodes=episodes, mode=mode, seed=seed, out=out,
                         env_name=env_name, env_kwargs=env_kwargs)


def _evaluate_env(checkpoint, env, *, episodes, mode, seed, out, env_name, env_kwargs) -> dict:
    policy, config, header = load_policy(checkpoint)
    train_spec = EnvSpec.from_dict(header["spec"])
    spec = env_spec(env)
    for name in ("num_agents", "obs_dim", "discrete", "action_dim", "low", "high"):
        a, b = getattr(train_spec, name), getattr(spec, name)
        if a != b:
            raise CheckpointError(f"checkpoint mismatch: the policy was trained with "
                                  f"{name} = {a!r}, env {env_name or type(env).__name__!r} "
                                  f"has {b!r}")
    seeds = int(header["seeds"])
    returns, wins = [], []
    for s, k in enumerate(jax.random.split(jax.random.key(seed), seeds)):
        one = take(policy, s)
        one = vm3ac.Policy(one.actors, one.best_z, one.has_best, spec.agents, one.discrete,
                           one.latent, one.z_size, one.low, one.high, one.shared, one.history)
        res = vm3ac.evaluate_episodes(k, one, env, episodes, mode=mode)
        returns.append(np.asarray(res.returns))
        wins.append(np.asarray(res.won))
    allr = np.concatenate(returns)
    mean, se = mean_and_se(allr)
    half = 1.96 * se
    summary = {"env": env_name or type(env).__name__, "env_kwargs": dict(env_kwargs or {}),
               "checkpoint": str(_resolve_policy_checkpoint(checkpoint)) + ".json",
               "algorithm": header.get("algorithm"), "trained_on": header.get("env"),
               "mode": mode, "seeds": seeds, "episodes": int(allr.size),
               "episodes_per_seed": episodes, "mean_return": mean,
               "ci95": [_jsonable(mean - half), _jsonable(mean + half)],
               "per_seed_mean_return": [float(r.mean()) for r in returns]}
    if "win_rate" in (header.get("history") or [{}])[-1] or hasattr(env, "num_allies"):
        allw = np.concatenate(wins).astype(float)
        p = float(allw.mean())
        summary.update({"win_rate": p, "win_rate_ci95": list(wilson_interval(p, allw.size)),
                        "per_seed_win_rate": [float(w.mean()) for w in wins]})
    if out is not None:
        path = check_out_dir("out", out, create=True) / "evaluation.json"
        path.write_text(json.dumps(summary, indent=1))
    return summary


def run_evaluate(checkpoint, env_name: str, *, episodes: int = 100, out="results",
                 env_kwargs: dict | None = None, mode: str = "zero", seed: int = 0) -> dict:
    """Evaluate a trained policy (every seed of the checkpoint) on the env named
    ``env_name``; see :func:`evaluate_env`. Writes ``out/evaluation.json``."""
    episodes = check_positive_int("episodes", episodes)
    read_header(_resolve_policy_checkpoint(checkpoint))  # a clear error before the env is built
    env = make_env(env_name, env_kwargs)
    return _evaluate_env(checkpoint, env, episodes=episodes, mode=mode, seed=seed, out=out,
                         env_name=env_name, env_kwargs=env_kwargs)

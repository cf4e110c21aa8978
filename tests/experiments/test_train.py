"""experiments.train: env names and presets, and crash safety: ``infomarl train`` killed with
SIGKILL after its first checkpoint, then ``--resume``d, ends exactly where an uninterrupted run
ends, and the checkpoint on disk is always whole."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from infomarl.checkpoint import CheckpointError, read_header
from infomarl.envs import MatrixGame
from infomarl.experiments.train import (
    TrainRunConfig,
    env_family,
    learner_config,
    load_policy,
    make_env,
    run_evaluate,
    run_train,
)

LEARNER = {"num_envs": 2, "steps_per_chunk": 4, "batch_size": 8, "buffer_size": 64,
           "learning_starts": 8, "hidden": [8], "updates_per_step": 1, "actor_every": 1}
CHUNKS = 100  # long enough (about 2 s of chunks on this CPU) for the kill to land mid-run


def test_env_names_and_presets():
    env = make_env("matrix:penalty", {"k": -30.0})
    assert isinstance(env, MatrixGame) and float(env.payoff[0, 2]) == -30.0
    for bad in ("matrix:chess", "gym:CartPole", "pettingzoo:no.such.module", "plume:x",
                "smax:4m"):
        with pytest.raises(ValueError, match="unknown|cannot import"):
            make_env(bad)
    assert [env_family(n) for n in ("matrix:climbing", "smax:3m", "jaxmarl:MPE_simple_spread_v3",
                                    "pettingzoo:mpe2.simple_spread_v4", "plume")] == [
        "matrix", "smax", "mpe", "mpe", None]
    cfg = learner_config("masac", "matrix:climbing", env, 1000, {"batch_size": 32})
    assert cfg.gamma == 0.0 and cfg.buffer_size == 1000 and cfg.batch_size == 32
    assert cfg.beta_mi == 0 and cfg.z_size == 0
    with pytest.raises(ValueError, match="algorithm"):
        learner_config("dqn", "matrix:climbing", env, 1000)


def _cli(out, *extra):
    # MASAC: the same checkpoint machinery as VM3-AC, a third of the compilation.
    return [sys.executable, "-m", "infomarl.cli", "train", "masac", "--env", "matrix:climbing",
            "--steps", str(CHUNKS * 8), "--seeds", "2", "--checkpoint-every", "1",
            "--learner-kwargs", json.dumps(LEARNER), "--no-progress", "--out", str(out), *extra]


@pytest.mark.slow  # three `infomarl train` processes: ~7 min on a loaded 2-core CPU
def test_sigkill_then_resume_ends_at_the_uninterrupted_run(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           # One compilation for the three processes (JAX's persistent cache).
           "JAX_COMPILATION_CACHE_DIR": str(tmp_path / "jax_cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}
    full, cut = tmp_path / "full", tmp_path / "cut"
    done = subprocess.run(_cli(full), env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]

    proc = subprocess.Popen(_cli(cut), env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 600
    while not (cut / "checkpoint.json").exists() and proc.poll() is None:
        assert time.monotonic() < deadline, "no checkpoint within 10 minutes"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before the kill"
    # Whatever instant the kill hit, the checkpoint on disk is whole: its header parses and
    # the leaves match the header's SHA-256 (load_checkpoint checks it).
    header = read_header(cut / "checkpoint")
    assert 1 <= header["chunks_done"] < CHUNKS
    resumed_from = header["chunks_done"]

    again = subprocess.run(_cli(cut, "--resume"), env=env, capture_output=True, text=True,
                           timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    a = json.loads((full / "train.json").read_text())
    b = json.loads((cut / "train.json").read_text())
    assert b["resumed_from_chunk"] >= resumed_from and len(b["history"]) == CHUNKS
    assert b["history"] == a["history"]  # every chunk's metrics, bit for bit
    assert (cut / "policy.eqx").read_bytes() == (full / "policy.eqx").read_bytes()

    # The policy checkpoint carries z*; mismatched resumes are refused before compiling.
    policy, config, _ = load_policy(full)
    assert config.algorithm == "masac" and np.all(np.asarray(policy.has_best) == 1.0)
    run = dict(algorithm="masac", env="matrix:climbing", steps=CHUNKS * 8, out=str(full),
               progress=False, resume=True)
    with pytest.raises(CheckpointError, match="seeds"):
        run_train(TrainRunConfig(seeds=3, learner=LEARNER, **run))
    with pytest.raises(CheckpointError, match="config"):
        run_train(TrainRunConfig(seeds=2, learner={**LEARNER, "gamma": 0.5}, **run))
    ev = run_evaluate(full, "matrix:climbing", episodes=2, out=tmp_path / "ev", mode="best")
    assert ev["seeds"] == 2 and ev["episodes"] == 4
    assert all(r in (11.0, -30.0, 0.0, 7.0, 6.0, 5.0) for r in ev["per_seed_mean_return"])
    raw = bytearray((full / "policy.eqx").read_bytes())
    raw[-1] ^= 0xFF
    (full / "policy.eqx").write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="corrupted"):
        run_evaluate(full, "matrix:climbing", episodes=2, out=tmp_path / "ev")

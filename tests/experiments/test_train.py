"""experiments.train: env names, and --resume continuing a run from its checkpoint."""

import json

import numpy as np
import pytest

from infomarl.envs import MatrixGame
from infomarl.experiments.train import TrainRunConfig, make_env, run_evaluate, run_train
from infomarl.policies.vm3ac import CheckpointError

LEARNER = {"num_envs": 2, "steps_per_chunk": 8, "batch_size": 8, "buffer_size": 64,
           "learning_starts": 8, "hidden": [8], "latent_dim": 2}


def test_env_names():
    env = make_env("matrix:penalty", {"k": -30.0})
    assert isinstance(env, MatrixGame) and float(env.payoff[0, 2]) == -30.0
    for bad in ("matrix:chess", "gym:CartPole", "pettingzoo:no.such.module", "plume:x"):
        with pytest.raises(ValueError, match="unknown|cannot import"):
            make_env(bad)


def test_resume_continues_the_run(tmp_path):
    """A 1-chunk run, resumed to 2 chunks: the first chunk's metrics are kept, one more chunk
    runs, and a changed learner config or seed count is refused."""
    out = tmp_path / "run"
    first = run_train(TrainRunConfig(env="matrix:climbing", steps=16, seeds=2, out=str(out),
                                     learner=LEARNER, progress=False))
    assert len(first["history"]) == 1
    header = json.loads((out / "checkpoint.json").read_text())
    assert header["chunks_done"] == 1 and header["env"] == "matrix:climbing"
    resumed = run_train(TrainRunConfig(env="matrix:climbing", steps=32, seeds=2, out=str(out),
                                       learner=LEARNER, progress=False, resume=True))
    assert resumed["resumed_from_chunk"] == 1 and len(resumed["history"]) == 2
    assert resumed["history"][0] == first["history"][0]
    assert resumed["history"][1]["env_steps"] == [32, 32]
    assert np.isfinite(resumed["history"][1]["critic_loss"]).all()
    with pytest.raises(CheckpointError, match="seeds"):
        run_train(TrainRunConfig(env="matrix:climbing", steps=32, seeds=3, out=str(out),
                                 learner=LEARNER, progress=False, resume=True))
    with pytest.raises(CheckpointError, match="config"):
        run_train(TrainRunConfig(env="matrix:climbing", steps=32, seeds=2, out=str(out),
                                 learner={**LEARNER, "gamma": 0.5}, progress=False,
                                 resume=True))
    ev = run_evaluate(out, "matrix:climbing", episodes=2, out=tmp_path / "ev")
    assert ev["seeds"] == 2 and ev["episodes"] == 4
    assert all(r in (11.0, -30.0, 0.0, 7.0, 6.0, 5.0) for r in ev["per_seed_mean_return"])
    raw = bytearray((out / "policy.eqx").read_bytes())
    raw[-1] ^= 0xFF
    (out / "policy.eqx").write_bytes(bytes(raw))
    with pytest.raises(CheckpointError, match="corrupted"):
        run_evaluate(out, "matrix:climbing", episodes=2, out=tmp_path / "ev")

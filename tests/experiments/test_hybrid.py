"""`infomarl train hybrid` / `evaluate hybrid`: a tiny run end to end, learning, bad input."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from infomarl.cli import main
from infomarl.experiments.hybrid import (
    FIXED_POLICIES,
    HybridTask,
    episode_metrics,
    evaluate_policies,
    fixed_policy,
    learned_policy,
    make_hybrid_env,
)
from infomarl.policies.hybrid import COMMUNICATE, FOLLOW, HOLD, QUIET

TINY_TASK = {"num_agents": 2, "num_particles": 32, "max_steps": 10, "macro_steps": 5}


def test_fixed_policies_and_episode_metrics():
    obs = jnp.zeros((3, 12))
    decide = {p: fixed_policy(p) for p in FIXED_POLICIES}
    np.testing.assert_array_equal(decide["heuristic+communicate"](jax.random.key(0), obs),
                                  [COMMUNICATE] * 3)
    np.testing.assert_array_equal(decide["heuristic alone"](jax.random.key(0), obs),
                                  [FOLLOW] * 3)
    np.testing.assert_array_equal(decide["hold"](jax.random.key(0), obs), [HOLD] * 3)
    # The staged rule reads h, the first observation: talk while uninformed, quiet when sure.
    staged = obs.at[:, 0].set(jnp.array([0.95, 0.5, 0.05]))
    np.testing.assert_array_equal(decide["staged heuristic"](jax.random.key(0), staged),
                                  [COMMUNICATE, FOLLOW, QUIET])
    draws = jax.vmap(lambda k: decide["random"](k, obs))(jax.random.split(jax.random.key(1),
                                                                           400))
    assert set(np.unique(draws).tolist()) == {0, 1, 2, 3}
    # Team-mean error 12, 6, 4 m over three steps: localized (< 5 m) at step 3.
    out = {"error": np.array([[12.0, 12.0], [6.0, 6.0], [3.0, 5.0]]),
           "decisions": np.array([[0, 2]]), "energy": np.array([1.0, 2.0]),
           "exposure": np.array([0.5, 0.0]), "messages": np.array([4, 0]),
           "reward": np.array([[1.0, 3.0], [-1.0, 0.0]])}
    m = episode_metrics(out)
    assert m["final_error"] == 4.0 and m["steps_to_localize"] == 3.0
    assert m["return"] == 1.5  # team means 2.0 and -0.5 over the two decisions
    assert (m["energy"], m["exposure"], m["messages"]) == (3.0, 0.5, 4.0)
    assert m["decision_frequency"]["follow"] == 0.5
    with pytest.raises(ValueError, match="fixed policy"):
        fixed_policy("teleport")


# A cost-dominated reward (constant schedule, energy and exposure weighted 20x, no information
# or error term): the return is -20 x (energy + exposure), so a policy that learned anything
# spends less than uniform decisions (the learner's first chunk, and the `random` policy).
COST_REWARD = {"schedule": "constant", "information": 0.0, "error": 0.0, "energy": 20.0,
               "exposure": 20.0}


@pytest.mark.slow
def test_train_then_evaluate_hybrid_on_the_command_line(tmp_path, capfd):
    """Train (MASAC, 2 seeds vmapped, 640 decisions) and evaluate through the CLI; the
    deterministic learned policy spends less than uniform decisions on the same releases."""
    out = tmp_path / "run"
    learner = {"num_envs": 4, "batch_size": 32, "learning_starts": 64, "updates_per_step": 4,
               "hidden": [32]}
    assert main(["train", "hybrid", "--algo", "masac", "--steps", "640", "--seeds", "2",
                 "--task-kwargs", json.dumps(TINY_TASK | {"communication": "full",
                                                         "reward": COST_REWARD}),
                 "--learner-kwargs", json.dumps(learner), "--out", str(out),
                 "--no-progress"]) == 0
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    assert json.loads((out / "hybrid_task.json").read_text())["num_agents"] == 2
    history = json.loads((out / "train.json").read_text())["history"]
    start = np.asarray(history[0]["mean_return"], float)  # [seeds]: uniform decisions
    assert start.shape == (2,) and np.all(np.isfinite(start)) and np.all(start < 0)
    ev = tmp_path / "ev"
    assert main(["evaluate", "hybrid", str(out), "--episodes", "4", "--out", str(ev)]) == 0
    summary = json.loads((ev / "hybrid_eval.json").read_text())
    for scenario in ("default", "sparse"):
        res = summary["results"][scenario]
        assert set(res) == {"learned (masac)", *FIXED_POLICIES}
        for r in res.values():
            assert {"final_error", "steps_to_localize", "energy", "messages",
                    "exposure", "return"} <= set(r)
        assert res["hold"]["messages"]["mean"] == 0.0
        assert res["heuristic+communicate"]["messages"]["mean"] > 0  # full radio reach
        cost = {name: r["energy"]["mean"] + r["exposure"]["mean"] for name, r in res.items()}
        assert cost["learned (masac)"] < cost["random"], (scenario, cost)
    assert (ev / "hybrid_eval.png").read_bytes()[:4] == b"\x89PNG"
    assert "| heuristic alone |" in capfd.readouterr().out
    # A checkpoint of another env is refused with a clear message: the same run relabelled as
    # a matrix-game run (the header names the env; its SHA-256 covers the leaves only), then
    # the run without its task file.
    other = tmp_path / "other"
    shutil.copytree(out, other)
    header = json.loads((other / "policy.json").read_text())
    (other / "policy.json").write_text(json.dumps(header | {"env": "matrix:climbing"}))
    bare = tmp_path / "bare"
    shutil.copytree(out, bare)
    (bare / "hybrid_task.json").unlink()
    for run in (other, bare):
        with pytest.raises(SystemExit) as exc:
            main(["evaluate", "hybrid", str(run), "--out", str(tmp_path / "x")])
        assert exc.value.code == 2
        assert "was not trained on the hybrid env" in capfd.readouterr().err


def test_evaluation_rejects_unknown_policies():
    env = make_hybrid_env(HybridTask(**TINY_TASK))
    with pytest.raises(ValueError, match="unknown fixed policies"):
        evaluate_policies(jax.random.key(0), env, {"mine": "teleport"}, 1, progress=False)
    with pytest.raises(TypeError, match="vm3ac.Policy"):
        learned_policy(object())


@pytest.mark.parametrize("argv", [
    ["train", "hybrid", "--algo", "dqn"],
    ["train", "hybrid", "--env", "matrix:climbing"],
    ["train", "hybrid", "--task-kwargs", '{"scenario": "dense"}'],
    ["train", "hybrid", "--task-kwargs", '{"reward": {"energy": -1}}'],
    ["train", "hybrid", "--task-kwargs", '{"macro_steps": 0}'],
    ["train", "vm3ac"],
    ["evaluate", "hybrid"],
    ["evaluate", "hybrid", "/nonexistent/run"],
])
def test_bad_hybrid_arguments(argv, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2

"""The hybrid experiments: tasks, rules, batched episodes, the reward's ranking, tuning, the
headroom analysis, training and evaluation end to end, bad input."""

import json
import re
import shutil
from dataclasses import asdict

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from infomarl.cli import main
from infomarl.experiments import hybrid as H
from infomarl.policies.hybrid import (
    COMMUNICATE,
    FOLLOW,
    HOLD,
    OBS_FEATURES,
    QUIET,
    ThresholdRule,
)

# 2 agents, 24 particles, 3 decisions of 4 steps, a radio that reaches everyone, a budget
# that the talkers exhaust: the battery task in miniature (cheap to compile and run).
TINY = H.get_task("battery").replace(num_agents=2, num_particles=24, max_steps=12,
                                     macro_steps=4, energy_budget=0.25, name="tiny")


def test_fixed_policies_and_episode_metrics():
    obs = jnp.zeros((3, len(OBS_FEATURES) + 4)).at[:, OBS_FEATURES.index("alive")].set(1.0)
    decide = {p: H.fixed_policy(p) for p in H.FIXED_POLICIES}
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
           "final_error": np.array([3.0, 5.0]),
           "decisions": np.array([[0, 2]]), "energy": np.array([1.0, 2.0]),
           "exposure": np.array([0.5, 0.0]), "messages": np.array([4, 0]),
           "lost": np.array([False, True]), "reward": np.array([[1.0, 3.0], [-1.0, 0.0]])}
    cfg = TINY.reward_config
    m = H.episode_metrics(out, cfg)
    assert m["final_error"] == 4.0 and m["steps_to_localize"] == 3.0
    assert m["return"] == 1.5  # team means 2.0 and -0.5 over the two decisions
    assert (m["energy"], m["exposure"], m["messages"], m["lost"]) == (3.0, 0.5, 4.0, 1.0)
    assert m["cost"] == pytest.approx(3.0 + 0.5 + cfg.loss)
    # Objective: the team mean of error + energy + exposure + loss price x lost.
    assert m["objective"] == pytest.approx(((3.0 + 1.0 + 0.5) + (5.0 + 2.0 + cfg.loss)) / 2)
    assert m["share_follow"] == 0.5 and m["share_communicate"] == 0.5
    with pytest.raises(ValueError, match="fixed policy"):
        H.fixed_policy("teleport")


def test_compare_and_pareto_front():
    eps = {"a": {"final_error": np.array([1.0, 2.0, 3.0, 4.0]),
                 "cost": np.array([5.0, 5.0, 5.0, 5.0])},
           "b": {"final_error": np.array([2.0, 3.1, 3.9, 5.2]),
                 "cost": np.array([5.1, 4.9, 5.0, 5.0])}}
    c = H.compare(eps, "a", "b")
    # a - b errors: -1, -1.1, -0.9, -1.2 (mean -1.05, s.d. 0.13): better; costs tie.
    assert c["final_error"]["verdict"] == "better" and c["cost"]["verdict"] == "tie"
    assert c["dominates"] and not H.compare(eps, "b", "a")["dominates"]
    summary = {n: {"cost": {"mean": c_}, "final_error": {"mean": e}}
               for n, c_, e in (("cheap", 1.0, 5.0), ("mid", 2.0, 2.0), ("bad", 3.0, 3.0),
                                ("good", 9.0, 0.5))}
    assert H.pareto_front(summary) == ["cheap", "mid", "good"]


def test_tasks_and_bad_input():
    assert set(H.TASKS) == {"paper", "battery"}
    paper = H.get_task("paper")
    assert paper.reward_config.entropy_schedule and paper.num_decisions == 12
    battery = H.get_task("battery")
    assert battery.reward_config.schedule == "fixed" and battery.energy_budget == 3.2
    with pytest.raises(ValueError, match="unknown hybrid task"):
        H.get_task("sprint")
    with pytest.raises(ValueError, match=r"`max_steps` \(10\) must be a multiple of "
                                         r"`macro_steps` \(3\)"):
        H.HybridTask(max_steps=10, macro_steps=3)
    with pytest.raises(ValueError, match="`energy` must be a finite number >= 0"):
        H.HybridTask(reward={"energy": -1.0})
    with pytest.raises(ValueError, match="`energy_budget`"):
        H.HybridTask(energy_budget=-2.0)
    with pytest.raises(ValueError, match="`detection_rate`"):
        H.HybridTask(detection_rate=float("inf"))
    with pytest.raises(ValueError, match="unknown HybridTask fields"):
        H.HybridTask.from_dict({"agents": 3})
    with pytest.raises(ValueError, match="unknown --algo"):
        H.hybrid_learner_config("dqn", H.make_hybrid_env(TINY), 100)
    with pytest.raises(TypeError, match="vm3ac.Policy"):
        H.learned_policy(object())


@pytest.fixture(scope="module")
def tiny_episodes():
    env = H.make_hybrid_env(TINY)
    rules = {"follow": "heuristic alone", "talk": "heuristic+communicate", "hold": "hold",
             "talk then hold": ThresholdRule([("log_sd", "<", 0.5, HOLD)], COMMUNICATE),
             "random": "random"}
    sources, keys = H.release_sources(jax.random.key(3), 8)
    return env, rules, sources, keys, H.run_episodes(env, rules, sources, keys, batch=20,
                                                     progress=False, traces=True)


@pytest.mark.slow
def test_batched_episodes_equal_one_episode_at_a_time(tiny_episodes):
    """The rules x releases batch (one vmapped program, every episode's filters one team)
    gives each episode what running it alone gives: the decisions exactly, the figures to
    float32 rounding of the differently batched programs (2e-3 relative: an error of a few m
    summed over differently fused reductions)."""
    env, rules, sources, keys, eps = tiny_episodes
    one = jax.jit(lambda k, s: H.rollout(k, env, H.fixed_policy("heuristic+communicate"), s))
    for r in (0, 5):
        out = one(keys[r], jax.tree.map(lambda v, r=r: v[r], sources))
        np.testing.assert_array_equal(out["decisions"], eps["talk"]["trace"]["decisions"][r])
        m = H.episode_metrics(jax.device_get(out), env.reward)
        for k in ("final_error", "energy", "exposure", "messages", "objective"):
            np.testing.assert_allclose(m[k], eps["talk"][k][r], rtol=2e-3, atol=1e-3)


@pytest.mark.slow
def test_the_return_ranks_rules_as_the_objective(tiny_episodes):
    """Fixed prices and a telescoped error: an episode's return is minus its objective plus
    the initial error (the same for every rule on a release) plus the information bonus,
    which is at most ``information x (H_prior - H_floor)`` per agent. So whenever two rules'
    mean objectives differ by more than that bound, their mean returns are ordered the
    other way round — a check of the env's reward against the evaluation's independent
    accounting (a cost the reward forgot, or a loss charged twice, breaks it) — and the rank
    correlation of return and objective over the rules is at least 0.9 (5 rules: one
    swapped neighbour pair gives 0.9)."""
    env, rules, _, _, eps = tiny_episodes
    names = list(rules)
    ret = np.array([np.mean(eps[n]["return"]) for n in names])
    obj = np.array([np.mean(eps[n]["objective"]) for n in names])
    h_prior, h_floor = (float(v) for v in env._entropy_bounds())
    bound = env.reward.information * (h_prior - h_floor)
    checked = 0
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(obj[i] - obj[j]) > bound:
                assert (ret[i] - ret[j]) * (obj[i] - obj[j]) < 0, (names[i], names[j])
                checked += 1
    assert checked >= 4  # the rules differ enough for the check to bite
    assert stats.spearmanr(ret, -obj).statistic >= 0.9
    # The talkers exhaust their budget: talking to everyone is not free here.
    assert np.mean(eps["talk"]["energy"]) > np.mean(eps["follow"]["energy"])


@pytest.mark.slow
def test_tuning_keeps_the_best_setting_and_headroom_reports(tiny_episodes):
    env, _, sources, keys, _ = tiny_episodes
    families = {k: H.rule_families(TINY)[k] for k in ("follow, hold when confident",
                                                      "talk first decisions")}
    tuned = H.tune_rules(env, families, sources, keys, progress=False, batch=20)
    for fam, entry in tuned.items():
        scores = [s for _, s in entry["grid"]]
        assert len(scores) == len(families[fam].settings())
        assert entry["objective"] == min(scores)
        assert entry["params"] == entry["grid"][int(np.argmin(scores))][0]
    res = H.headroom(TINY, train_episodes=4, test_episodes=6, families=families,
                     progress=False, batch=24)
    assert res["best_state_dependent"] in {f"tuned: {f}" for f in families}
    assert set(res["summary"]) == {*H.FIXED_POLICIES, *(f"tuned: {f}" for f in families)}
    # The hindsight bound: per release the best of the rules, so at most the best rule's.
    best = res["summary"][res["best_state_dependent"]]["objective"]["mean"]
    assert res["hindsight"]["objective"]["mean"] <= best + 1e-9
    assert isinstance(res["best_dominates_constants"], bool)
    json.dumps(res)  # JSON-ready


@pytest.mark.slow
def test_train_then_evaluate_hybrid_on_the_command_line(tmp_path, capfd):
    """Train (MASAC, 2 seeds vmapped, 192 decisions each) and evaluate through the CLI; the
    curves, figures and comparisons are written; a killed run resumes; a checkpoint of
    another env or task is refused with a clear message."""
    out = tmp_path / "run"
    learner = {"num_envs": 4, "batch_size": 32, "learning_starts": 32, "updates_per_step": 2,
               "hidden": [32]}
    task = json.dumps(asdict(TINY))
    args = ["train", "hybrid", "--algo", "masac", "--steps", "96", "--seeds", "2",
            "--task-kwargs", task, "--learner-kwargs", json.dumps(learner), "--out", str(out),
            "--eval-every", "2", "--eval-episodes", "4", "--no-progress"]
    assert main(args) == 0
    first = json.loads((out / "train.json").read_text())
    assert first["curves"]["decisions"] == [24, 48, 72, 96]
    assert np.asarray(first["curves"]["final_error"]).shape == (2, 4)
    # Longer, resumed: the first chunks are not repeated.
    assert main([*args[:5], "192", *args[6:], "--resume"]) == 0
    second = json.loads((out / "train.json").read_text())
    # 96 decisions = 8 chunks of 3 decisions x 4 envs.
    assert second["resumed_from_chunk"] == 8 and second["curves"]["decisions"][-1] == 192
    assert second["curves"]["decisions"][:4] == first["curves"]["decisions"]
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    ev = tmp_path / "ev"
    assert main(["evaluate", "hybrid", str(out), "--episodes", "4", "--tune-episodes", "2",
                 "--out", str(ev)]) == 0
    res = json.loads((ev / "hybrid_eval.json").read_text())
    learned = [n for n in res["summary"] if n.startswith("learned masac")]
    assert len(learned) == 2 and set(res["comparisons"]) == set(learned)
    assert {"vs_follow", "vs_communicate", "vs_best_rule"} <= set(res["comparisons"][learned[0]])
    assert res["best_rule"].startswith("tuned: ")
    for name in ("hybrid_pareto.png", "hybrid_timeline.png", "run_learning_curve.png"):
        assert (ev / name).read_bytes()[:4] == b"\x89PNG"
    assert "| heuristic alone |" in capfd.readouterr().out
    # A checkpoint of another env is refused: the same run relabelled as a matrix-game run
    # (the header names the env; its SHA-256 covers the leaves only), then without its task.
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
    # Resuming with another task is refused, naming what differs.
    with pytest.raises(SystemExit) as exc:
        main([*args[:8], "--task", "battery", *args[10:], "--resume"])
    assert exc.value.code == 2
    assert "checkpoint mismatch: 'env_kwargs'" in capfd.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["train", "hybrid", "--algo", "dqn"], "unknown --algo 'dqn'"),
    (["train", "hybrid", "--env", "matrix:climbing"], "unrecognized arguments: --env"),
    (["train", "hybrid", "--task", "sprint"], "unknown hybrid task 'sprint'"),
    (["train", "hybrid", "--task-kwargs", '{"scenario": "dense"}'], "unknown scenario"),
    (["train", "hybrid", "--task-kwargs", '{"reward": {"energy": -1}}'],
     "`energy` must be a finite number >= 0"),
    (["train", "hybrid", "--task-kwargs", '{"max_steps": 10, "macro_steps": 3}'],
     r"`max_steps` \(10\) must be a multiple of `macro_steps` \(3\)"),
    (["train", "vm3ac"], "arguments are required: --env"),
    (["evaluate", "hybrid"], "arguments are required: CHECKPOINT"),
    (["evaluate", "hybrid", "/nonexistent/run"], "no checkpoint header at '/nonexistent/run"),
])
def test_bad_hybrid_arguments(argv, message, tmp_path, capfd):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert re.search(message, capfd.readouterr().err)

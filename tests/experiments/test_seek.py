"""infomarl seek: OTTO's arrival times, the batched runner, the summary, the CLI."""

import json
import math

import jax
import numpy as np
import pytest

from infomarl.cli import main
from infomarl.envs.source_seeking import SourceSeeking
from infomarl.experiments.seek import (
    EpisodeResults,
    SeekConfig,
    make_advance,
    run_episodes,
    run_seek,
    summarize,
)
from infomarl.plumes.otto import HitModel
from infomarl.policies.seeking import make_seeking_policy

# OTTO's own code, 200 episodes on 2-D, lambda_over_dx = 1, R_dt = 2 (grid 19, H = 4): mean
# arrival time and its standard error (the reference figures).
OTTO = {"infotaxis": (11.7, 0.7), "space_aware_infotaxis": (11.3, 0.7)}


@pytest.fixture(scope="module")
def env():
    return SourceSeeking(HitModel.otto(2, lambda_over_dx=1.0, r_dt=2.0), max_steps=400)


@pytest.mark.parametrize("policy", [
    "infotaxis", pytest.param("space_aware_infotaxis", marks=pytest.mark.slow)])
@pytest.mark.slow
def test_arrival_times_agree_with_otto(env, policy):
    # 300 episodes: our standard error ~0.65, OTTO's 0.7; the means must agree within 3
    # combined standard errors (a 0.3% false-alarm rate for a correct model). The >= 1000
    # episode comparison is in benchmarks/seek.py.
    res = run_episodes(jax.random.key(11), env, make_seeking_policy(policy), 300, batch=150,
                       compact=False)  # one compilation
    stats = summarize(res, env.max_steps)
    assert stats["failure_rate"] == 0.0
    ref, ref_se = OTTO[policy]
    tol = 3 * math.hypot(stats["mean_se"], ref_se)
    assert abs(stats["mean"] - ref) <= tol, (stats["mean"], stats["mean_se"], ref)


@pytest.mark.slow
def test_results_do_not_depend_on_batching(env):
    pol = make_seeking_policy("greedy")  # the cheapest to compile; the runner is the same
    a = run_episodes(jax.random.key(3), env, pol, 12, batch=4, chunk=4, compact=False)
    b = run_episodes(jax.random.key(3), env, pol, 12, batch=8, chunk=4,  # compacts to 1 slot
                     advance=make_advance(env, pol, 4))
    np.testing.assert_array_equal(a.arrival, b.arrival)
    np.testing.assert_array_equal(a.initial_hit, b.initial_hit)
    assert a.agent_steps == int(a.arrival.sum())


def test_summarize_standard_errors():
    arrival = np.array([4, 6, 8, 10, 50, 50])
    found = np.array([True, True, True, True, False, False])
    res = EpisodeResults(arrival, found, np.zeros(6, int), np.ones(6, int), 0, 1.0)
    s = summarize(res, 50)
    assert s["mean"] == 7.0 and s["median"] == 7.0 and s["found"] == 4
    assert math.isclose(s["mean_se"], np.std([4, 6, 8, 10], ddof=1) / 2)
    assert math.isclose(s["failure_rate"], 1 / 3)
    assert math.isclose(s["failure_rate_se"], math.sqrt((1 / 3) * (2 / 3) / 6))
    # The bootstrap standard errors against the exact bootstrap (all 4^4 resamples of the
    # four arrivals, equally likely): 400 resamples estimate an s.e. to a relative
    # 1 / sqrt(2 * 399) = 3.5 %; 4 of those (14 %) is the tolerance.
    t = np.array([4.0, 6.0, 8.0, 10.0])
    every = t[np.stack(np.meshgrid(*[np.arange(4)] * 4, indexing="ij"), -1).reshape(-1, 4)]
    for key, stat in (("median_se", np.median), ("p95_se", lambda v: np.percentile(v, 95))):
        exact = np.std([stat(v) for v in every])
        assert s[key] == pytest.approx(exact, rel=0.14), key
    one = summarize(EpisodeResults(np.array([5, 9]), np.array([True, False]), np.zeros(2, int),
                                   np.ones(2, int), 0, 1.0), 9)
    assert one["mean"] == 5.0 and one["mean_se"] == one["median_se"] == math.inf


@pytest.mark.slow
def test_cli_seek_writes_summary_and_figure(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["seek", "--lambda-over-dx", "1", "--policy", "greedy", "--episodes", "6",
                 "--agents", "2", "--max-steps", "30", "--batch", "6", "--out", str(out),
                 "--no-progress"]) == 0
    assert "greedy" in capsys.readouterr().out
    on_disk = json.loads((out / "seek.json").read_text())
    assert on_disk["grid_size"] == 19 and set(on_disk["policies"]) == {"greedy"}
    s = on_disk["policies"]["greedy"]
    for k in ("mean", "mean_se", "median", "p95", "failure_rate", "agent_steps_per_s"):
        assert k in s
    assert s["announcements_per_step"] == 1 and s["messages_per_episode"] > 0
    assert on_disk["config"]["num_agents"] == 2
    assert (out / "seek.png").stat().st_size > 0


def test_config_and_cli_errors(tmp_path, capsys):
    with pytest.raises(ValueError, match="policy"):
        SeekConfig(policies=("levy",))
    with pytest.raises(ValueError, match="episodes"):
        SeekConfig(episodes=0)
    assert SeekConfig(policies="greedy, random").policies == ("greedy", "random")
    with pytest.raises(ValueError, match="lambda_over_dx"):
        run_seek(SeekConfig(lambda_over_dx=0.5, out=str(tmp_path)))
    for bad, message in ((["--lambda-over-dx", "0.5"], "--lambda-over-dx"),
                         (["--r-dt", "0"], "--r-dt"), (["--dims", "4"], "--dims"),
                         (["--policy", "levy"], "--policy: unknown policy 'levy'"),
                         (["--episodes", "0"], "--episodes must be a positive integer"),
                         (["--batch", "0"], "--batch must be a positive integer")):
        with pytest.raises(SystemExit):
            main(["seek", *bad, "--out", str(tmp_path)])
        assert message in capsys.readouterr().err, bad

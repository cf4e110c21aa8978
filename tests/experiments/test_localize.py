"""`infomarl localize`: a small run end to end, and its argument checks."""

import json

import jax
import numpy as np
import pytest

from infomarl.cli import main


@pytest.mark.slow
def test_localize_writes_figure_and_summary(tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["localize", "--agents", "2", "--steps", "6", "--particles", "64",
                 "--out", str(out), "--no-progress"]) == 0
    assert (out / "localize.png").read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["policies"]) == {"info", "cost", "random"}
    for figures in summary["policies"].values():
        # The first readings always rule something out, and every policy moves (random
        # and cost surely; info when a move is worth more than staying).
        assert figures["cumulative_information_gain_nats"] > 0
        assert figures["distance_travelled_m"] > 0
        assert {"final_estimate_error_m", "steps_to_error_below_5m"} <= set(figures)
    assert summary["info_over_random_information_gain"] > 0
    assert "info / random" in capsys.readouterr().out
    info = summary["policies"]["info"]
    # Full communication, 2 agents: 1 measurement + 1 announcement per agent per step.
    assert info["messages"] == 2 * 2 * 6
    assert summary["policies"]["random"]["messages"] == 2 * 6  # announces nothing
    assert 0.0 <= info["fraction_above_background"] <= 1.0
    assert np.isfinite(info["final_entropy_nats"]) and info["density_at_source_per_m2"] >= 0


@pytest.mark.slow
def test_run_policy_runs_exactly_the_steps_asked(tmp_path):
    from infomarl.experiments.localize import make_env, run_policy, sample_release
    from infomarl.plumes.scenarios import get_scenario
    from infomarl.policies import random_motion

    named = get_scenario("default")
    env = make_env(named, 2, 7, num_particles=16)
    run = run_policy(jax.random.key(0), env, random_motion(), sample_release(
        jax.random.key(1), named), num_steps=7, chunk=5)
    assert int(run["state"].step) == 7  # not ceil(7 / 5) * 5 = 10
    assert run["measurements"].shape == (7, 2) and run["positions"].shape == (8, 2, 2)
    np.testing.assert_array_equal(run["state"].filters.log.count, [14, 14])


@pytest.mark.parametrize("argv", [["localize", "--policy", "greedy"],
                                  ["localize", "--agents", "0"], ["localize", "--steps", "0"],
                                  ["localize", "--communication", "radio"],
                                  ["localize", "--scenario", "dense"],
                                  ["localize", "--message-loss", "1.5"]])
def test_bad_arguments(argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2


def test_out_must_not_be_an_existing_file(tmp_path):
    target = tmp_path / "results"
    target.write_text("keep me")
    with pytest.raises(SystemExit):
        main(["localize", "--steps", "2", "--out", str(target)])
    assert target.read_text() == "keep me"

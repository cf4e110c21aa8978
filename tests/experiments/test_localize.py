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
    gains = {n: f["cumulative_information_gain_nats"] for n, f in summary["policies"].items()}
    assert summary["info_over_random_information_gain"] == pytest.approx(
        gains["info"] / gains["random"])
    assert "info / random" in capsys.readouterr().out
    info = summary["policies"]["info"]
    # Full communication, 2 agents: 1 measurement + 1 announcement per agent per step.
    assert info["messages"] == 2 * 2 * 6
    assert summary["policies"]["random"]["messages"] == 2 * 6  # announces nothing
    assert np.isfinite(info["final_entropy_nats"])


def test_density_at_is_scotts_weighted_kernel_density():
    """Against scipy's weighted Gaussian KDE with Scott's factor ``ESS^(-1/6)`` in 2-D. scipy
    takes the unbiased weighted covariance, ``density_at`` the plain one: for ``n`` equal-ish
    weights the bandwidths differ by a factor ``~ 1 + 1/ESS`` per axis, about 0.1 % here."""
    from scipy.stats import gaussian_kde

    from infomarl.experiments.localize import density_at

    rng = np.random.default_rng(0)
    xy = rng.normal([30.0, 50.0], [4.0, 2.0], (2000, 2))
    w = rng.uniform(0.5, 1.5, 2000)
    kde = gaussian_kde(xy.T, bw_method="scott", weights=w)
    for point in ([30.0, 50.0], [36.0, 47.0], [20.0, 55.0]):
        assert density_at(xy, w, np.array(point)) == pytest.approx(
            float(kde(np.array(point)[:, None])[0]), rel=5e-3)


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


@pytest.mark.parametrize("argv, message", [
    (["localize", "--policy", "greedy"], "--policy: unknown policy 'greedy'"),
    (["localize", "--agents", "0"], "--agents must be a positive integer, got 0"),
    (["localize", "--steps", "0"], "--steps must be a positive integer, got 0"),
    (["localize", "--particles", "-3"], "--particles must be a positive integer, got -3"),
    (["localize", "--communication", "radio"], "--communication must be one of"),
    (["localize", "--scenario", "dense"], "--scenario must be one of ('default', 'sparse')"),
    (["localize", "--message-loss", "1.5"], "--message-loss must be a probability"),
    (["localize", "--world", "lab"], "--world must be one of ('model', 'puff')"),
    (["localize", "--sensor", "best"], "--sensor must be one of ('auto', 'plain', 'robust')")])
def test_bad_arguments(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_the_config_validates_what_the_cli_passes():
    from infomarl.experiments.localize import POLICIES, LocalizeConfig

    assert LocalizeConfig(policies="all").policies == POLICIES
    assert LocalizeConfig(policies="cost").policies == ("cost",)
    with pytest.raises(TypeError, match="num_agents"):
        LocalizeConfig(num_agents=2.5)
    with pytest.raises(ValueError, match="policies"):
        LocalizeConfig(policies=())


def test_out_must_not_be_an_existing_file(tmp_path, capsys):
    target = tmp_path / "results"
    target.write_text("keep me")
    with pytest.raises(SystemExit):
        main(["localize", "--steps", "2", "--out", str(target)])
    assert "is an existing file" in capsys.readouterr().err
    assert target.read_text() == "keep me"


@pytest.mark.slow  # 20 calibration releases and two fits: ~20 s on 2 cores
def test_the_robust_scenario_fits_the_world_it_is_calibrated_on():
    """Calibrated on the scenario's own model the fitted sensor is (nearly) the plain one;
    calibrated on the puff world it expects a mostly empty, heavy-tailed signal and the
    plume it believes is widened by the world's meander."""
    from infomarl.experiments.localize import puff_world, robust_scenario
    from infomarl.plumes import get_scenario

    named = get_scenario("default")
    model = robust_scenario(jax.random.key(3), named, None)
    # 15 000 noise-only-spread readings: every plume reading is its mean, so the ML fit sits
    # at the boundary (intermittency 1, spread 0) up to the optimiser's tolerance
    assert model.sensor.intermittency > 0.9 and model.sensor.spread < 0.2, model.sensor
    world = puff_world(named)
    puff = robust_scenario(jax.random.key(3), named, world)
    # the puff world is read above 1 mg/m^3 in ~4 % of the readings, against ~8 % for its
    # mean plume: well under half of the time a puff is at a sensor
    assert puff.sensor.intermittency < 0.5 and puff.sensor.spread > 0.5, puff.sensor
    assert float(puff.plume.wind_direction_sd) == float(world.meander_sd)

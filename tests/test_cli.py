"""The console script: --version, the demo end to end (small), and argument errors."""

import json

import pytest

from infomarl import __version__
from infomarl.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert __version__ in capsys.readouterr().out


@pytest.mark.slow
def test_demo_writes_png_and_summary(tmp_path, capsys):
    assert main(["demo", "--steps", "30", "--particles", "300", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    png = tmp_path / "demo.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["config"]["num_steps"] == 30
    assert set(summary["posterior_mean"]) == {"x", "y", "log_rate"}
    assert summary["cumulative_information_gain_nats"] > 0  # 30 readings on a sweep
    out = capsys.readouterr().out
    assert "log_rate" in out and "wrote" in out


@pytest.mark.parametrize("argv", [["demo", "--steps", "0"], ["demo", "--particles", "-1"],
                                  ["demo", "--source", "150", "50", "0"], ["bogus"]])
def test_bad_arguments_exit_with_usage(argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2


@pytest.mark.slow
def test_train_on_mpe2_then_evaluate_on_jaxmarl(tmp_path, capfd):
    """MASAC through the host loop on mpe2 (from_pettingzoo); the policy evaluates on
    JaxMARL's MPE, which has the same spaces. (capfd: an imported library rebinds
    sys.stdout, which capsys would miss.)"""
    learner = ('{"steps_per_chunk": 10, "batch_size": 8, "buffer_size": 64, '
               '"learning_starts": 8, "hidden": [8]}')
    out = tmp_path / "run"
    assert main(["train", "masac", "--env", "pettingzoo:mpe2.simple_spread_v4",
                 "--env-kwargs", '{"N": 3, "max_cycles": 5, "continuous_actions": true}',
                 "--steps", "20", "--seeds", "1", "--out", str(out), "--learner-kwargs",
                 learner, "--no-progress"]) == 0
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "train.json").read_text())
    assert summary["env_steps_per_seed"] == 20 and summary["config"]["latent_dim"] == 0
    assert (out / "policy.json").exists() and not (out / "checkpoint.json").exists()
    assert main(["evaluate", str(out), "--env", "jaxmarl:MPE_simple_spread_v3",
                 "--env-kwargs", '{"action_type": "Continuous", "max_steps": 5}',
                 "--episodes", "3", "--out", str(tmp_path / "ev")]) == 0
    ev = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert ev["episodes"] == 3 and ev["env"] == "jaxmarl:MPE_simple_spread_v3"
    assert ev["ci95"][0] <= ev["mean_return"] <= ev["ci95"][1]
    captured = capfd.readouterr()
    assert "95% interval" in captured.out, (captured.out[-500:], captured.err[-500:])
    # Spaces that differ: a clear error naming the mismatch.
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", str(out), "--env", "matrix:climbing", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "num_agents" in capfd.readouterr().err


@pytest.mark.parametrize("argv", [
    ["train", "vm3ac", "--env", "matrix:climbing", "--steps", "0"],
    ["train", "vm3ac", "--env", "matrix:climbing", "--seeds", "-1"],
    ["train", "dqn", "--env", "matrix:climbing"],
    ["train", "vm3ac", "--env", "matrix:chess"],
    ["train", "vm3ac", "--env", "matrix:climbing", "--env-kwargs", "[1, 2]"],
    ["train", "vm3ac", "--env", "matrix:climbing", "--learner-kwargs", '{"actor_lr": -1}'],
    ["train", "vm3ac", "--env", "matrix:climbing", "--learner-kwargs", '{"bogus": 1}'],
    ["evaluate", "/nonexistent/run", "--env", "matrix:climbing"],
    ["evaluate", "/nonexistent/run", "--env", "matrix:climbing", "--episodes", "0"]])
def test_bad_train_and_evaluate_arguments(argv, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path)] if argv[0] == "train" else argv)
    assert exc.value.code == 2


def test_the_cli_configures_a_persistent_compilation_cache(tmp_path, monkeypatch):
    import jax

    from infomarl.cli import compilation_cache_dir, configure_runtime

    monkeypatch.setenv("INFOMARL_COMPILATION_CACHE", "off")
    assert compilation_cache_dir() is None
    monkeypatch.delenv("INFOMARL_COMPILATION_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compilation_cache_dir() == str(tmp_path / "infomarl" / "jax")
    monkeypatch.setenv("INFOMARL_COMPILATION_CACHE", str(tmp_path / "c"))
    before = jax.config.jax_compilation_cache_dir
    try:
        assert configure_runtime() == str(tmp_path / "c")
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / "c")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)

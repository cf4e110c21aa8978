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


def _usage_error(capsys, argv) -> str:
    """Run the CLI on ``argv``, which must fail as a usage error; its stderr."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: infomarl" in err
    return err


@pytest.mark.parametrize("argv, message", [
    (["demo", "--steps", "0"], "--steps must be a positive integer, got 0"),
    (["demo", "--particles", "-1"], "--particles must be a positive integer, got -1"),
    (["demo", "--source", "150", "50", "0"], "--source X Y = (150, 50) must lie inside"),
    (["demo", "--steps", "ten"], "argument --steps: invalid int value: 'ten'"),
    (["bogus"], "argument COMMAND: invalid choice: 'bogus'")])
def test_bad_arguments_name_the_argument(capsys, argv, message):
    assert message in _usage_error(capsys, argv)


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


@pytest.mark.parametrize("argv, message", [
    (["train", "vm3ac", "--env", "matrix:climbing", "--steps", "0"],
     "--steps must be a positive integer, got 0"),
    (["train", "vm3ac", "--env", "matrix:climbing", "--seeds", "-1"],
     "--seeds must be a positive integer, got -1"),
    (["train", "masac", "--env", "matrix:climbing", "--checkpoint-every", "0"],
     "--checkpoint-every must be a positive integer, got 0"),
    (["train", "dqn", "--env", "matrix:climbing"], "invalid choice: 'dqn'"),
    (["train", "vm3ac"], "the following arguments are required: --env"),
    (["train", "vm3ac", "--env", "matrix:chess"], "unknown matrix game 'chess'"),
    (["train", "vm3ac", "--env", "matrix:climbing", "--env-kwargs", "[1, 2]"],
     "argument --env-kwargs: must be a JSON object, got list"),
    (["train", "vm3ac", "--env", "matrix:climbing", "--learner-kwargs", "{"],
     "argument --learner-kwargs: must be a JSON object"),
    (["train", "vm3ac", "--env", "matrix:climbing", "--learner-kwargs", '{"actor_lr": -1}'],
     "actor_lr"),
    (["train", "vm3ac", "--env", "matrix:climbing", "--learner-kwargs", '{"bogus": 1}'],
     "bogus"),
    (["train", "hybrid", "--env", "matrix:climbing"], "unrecognized arguments: --env"),
    (["train", "hybrid", "--algo", "dqn"], "unknown --algo 'dqn'"),
    (["train", "hybrid", "--task", "chess"], "unknown hybrid task 'chess'"),
    (["evaluate", "/nonexistent/run", "--env", "matrix:climbing"],
     "no checkpoint header at '/nonexistent/run"),
    (["evaluate", "/nonexistent/run", "--env", "matrix:climbing", "--episodes", "0"],
     "--episodes must be a positive integer, got 0"),
    (["evaluate", "/nonexistent/run"], "the following arguments are required: --env"),
    (["evaluate", "a", "b", "--env", "matrix:climbing"], "unrecognized arguments: b"),
    (["evaluate", "/nonexistent/run", "--env", "matrix:climbing", "--tuned", "x.json"],
     "unrecognized arguments: --tuned"),
    (["evaluate", "hybrid"], "the following arguments are required: CHECKPOINT"),
    (["evaluate", "hybrid", "/nonexistent/run"], "no checkpoint header at '/nonexistent/run"),
    (["evaluate", "hybrid", "/nonexistent/run", "--tune-episodes", "0"],
     "--tune-episodes must be a positive integer, got 0"),
    (["evaluate", "hybrid", "/nonexistent/run", "--tuned", "/nonexistent/tuned.json"],
     "argument --tuned: no file at '/nonexistent/tuned.json'"),
    (["evaluate", "hybrid", "/nonexistent/run", "--mode", "sample"],
     "argument --mode: invalid choice: 'sample'"),
    (["evaluate", "hybrid", "/nonexistent/run", "--env", "matrix:climbing"],
     "unrecognized arguments: --env")])
def test_bad_train_and_evaluate_arguments(capsys, tmp_path, argv, message):
    argv = [*argv, "--out", str(tmp_path)] if argv[0] == "train" else argv
    assert message in _usage_error(capsys, argv)


def test_evaluate_hybrid_reads_hybrid_as_the_command(tmp_path, capsys):
    """`evaluate hybrid CHECKPOINT`: the checkpoint is CHECKPOINT, not the word hybrid, and
    several of them are read in order."""
    from infomarl.cli import build_evaluate_hybrid_parser, build_parser

    args = build_evaluate_hybrid_parser().parse_args(["a", "b", "--episodes", "3"])
    assert args.checkpoint == ["a", "b"] and args.episodes == 3
    args = build_parser().parse_args(["evaluate", "run", "--env", "matrix:climbing"])
    assert args.checkpoint == "run"
    assert "'/nonexistent/b" in _usage_error(capsys, ["evaluate", "hybrid", "/nonexistent/b"])


def test_an_existing_file_is_not_an_output_folder(tmp_path, capsys):
    target = tmp_path / "results"
    target.write_text("keep me")
    for argv in (["demo"], ["seek"], ["train", "vm3ac", "--env", "matrix:climbing"],
                 ["train", "hybrid"]):
        err = _usage_error(capsys, [*argv, "--out", str(target)])
        assert f"--out {str(target)!r} is an existing file" in err, (argv, err)
    assert target.read_text() == "keep me"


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

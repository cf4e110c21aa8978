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


def test_demo_writes_png_and_summary(tmp_path, capsys):
    assert main(["demo", "--steps", "30", "--particles", "300", "--out", str(tmp_path),
                 "--no-progress"]) == 0
    png = tmp_path / "demo.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["config"]["num_steps"] == 30
    assert set(summary["posterior_mean"]) == {"x", "y", "log_rate"}
    assert summary["cumulative_information_gain_nats"] >= 0
    out = capsys.readouterr().out
    assert "log_rate" in out and "wrote" in out


@pytest.mark.parametrize("argv", [["demo", "--steps", "0"], ["demo", "--particles", "-1"],
                                  ["demo", "--source", "150", "50", "0"], ["bogus"]])
def test_bad_arguments_exit_with_usage(argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2

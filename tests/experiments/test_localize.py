"""`infomarl localize`: a small run end to end, and its argument checks."""

import json

import pytest

from infomarl.cli import main


def test_localize_writes_figure_and_summary(tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["localize", "--agents", "2", "--steps", "6", "--particles", "64",
                 "--out", str(out), "--no-progress"]) == 0
    assert (out / "localize.png").read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["policies"]) == {"info", "cost", "random"}
    for figures in summary["policies"].values():
        assert figures["cumulative_information_gain_nats"] >= 0
        assert figures["distance_travelled_m"] >= 0
        assert {"final_estimate_error_m", "steps_to_error_below_5m"} <= set(figures)
    assert summary["info_over_random_information_gain"] > 0
    assert "info / random" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["localize", "--policy", "greedy"],
                                  ["localize", "--agents", "0"], ["localize", "--steps", "0"],
                                  ["localize", "--communication", "radio"]])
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

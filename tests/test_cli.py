"""The command line: real outputs and clear errors."""

import json

import pytest

from toolbox.cli import main


def test_certify_prints_the_papers_coverage(capsys):
    assert main(["certify", "--n", "20000", "--k", "438", "--beta", "1e-5"]) == 0
    assert "97.3357 %" in capsys.readouterr().out


def test_certify_rejects_k_above_n(capsys):
    assert main(["certify", "--n", "10", "--k", "11", "--beta", "0.1"]) == 2
    assert "n_failures" in capsys.readouterr().err


def test_certify_rejects_beta_outside_unit_interval():
    with pytest.raises(SystemExit):
        main(["certify", "--n", "10", "--k", "1", "--beta", "1.5"])


def test_simulate_writes_json_and_names_the_opponent(tmp_path, capsys):
    path = tmp_path / "sim.json"
    assert main(["simulate", "--n", "64", "--seed", "2", "--json", str(path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "nominal opponent" in out and "safe rate" in out
    summary = json.loads(path.read_text())
    assert summary["n"] == 64 and 0.0 <= summary["safe_rate"] <= 1.0
    assert summary["completion_rate"] > 0.5  # the lane keeper reaches x = 110 m within 10 s from most starts


def test_simulate_is_seeded(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    main(["simulate", "--n", "32", "--seed", "5", "--json", str(a), "--no-progress"])
    main(["simulate", "--n", "32", "--seed", "5", "--json", str(b), "--no-progress"])
    ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
    ja.pop("wall_time_s"), jb.pop("wall_time_s")
    assert ja == jb


def test_study_level_commands_take_n_samples_as_well_as_n():
    """Issue 12, deliverable 8: one name for N on the command line (``--n-samples``, as ``verify``); ``--n`` stays."""
    from toolbox.cli import build_parser

    parser = build_parser()
    for command in (["simulate"], ["evaluate"], ["attack"], ["study", "--out", "x"], ["regimes", "--out", "x"]):
        assert parser.parse_args(command + ["--n-samples", "7"]).n == 7
        assert parser.parse_args(command + ["--n", "7"]).n == 7

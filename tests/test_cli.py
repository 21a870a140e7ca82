"""The command line: real outputs and clear errors."""

import json

import pytest

from toolbox.cli import main


def test_certify_prints_the_papers_coverage(capsys):
    assert main(["certify", "--n-samples", "20000", "--k", "438", "--confidence", "1e-5"]) == 0
    assert "97.3357 %" in capsys.readouterr().out


def test_certify_rejects_k_above_n(capsys):
    assert main(["certify", "--n-samples", "10", "--k", "11", "--confidence", "0.1"]) == 2
    assert "n_failures" in capsys.readouterr().err


def test_certify_rejects_beta_outside_unit_interval():
    with pytest.raises(SystemExit):
        main(["certify", "--n-samples", "10", "--k", "1", "--confidence", "1.5"])


def test_simulate_writes_json_and_names_the_opponent(tmp_path, capsys):
    path = tmp_path / "sim.json"
    assert main(["simulate", "--n-samples", "64", "--seed", "2", "--json", str(path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "nominal opponent" in out and "safe rate" in out
    summary = json.loads(path.read_text())
    assert summary["n"] == 64 and 0.0 <= summary["safe_rate"] <= 1.0
    assert summary["completion_rate"] > 0.5  # the lane keeper reaches x = 110 m within 10 s from most starts


def test_simulate_is_seeded(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    main(["simulate", "--n-samples", "32", "--seed", "5", "--json", str(a), "--no-progress"])
    main(["simulate", "--n-samples", "32", "--seed", "5", "--json", str(b), "--no-progress"])
    ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
    ja.pop("wall_time_s"), jb.pop("wall_time_s")
    assert ja == jb


COMMANDS = (["simulate"], ["evaluate"], ["attack"], ["study", "--out", "x"], ["regimes", "--out", "x"])


def test_n_is_n_samples_on_every_command_and_the_old_spellings_are_errors(capsys):
    """One name for N on the command line (``--n-samples``); ``--n``, ``--beta`` and ``--delta`` are gone, and
    no prefix of a longer option is accepted in their place."""
    from toolbox.cli import build_parser

    parser = build_parser()
    for command in COMMANDS:
        assert parser.parse_args(command + ["--n-samples", "7"]).n_samples == 7
        with pytest.raises(SystemExit):
            parser.parse_args(command + ["--n", "7"])
        assert "unrecognized arguments: --n 7" in capsys.readouterr().err
    certify = ["certify", "--n-samples", "10", "--k", "1", "--confidence", "0.1"]
    assert parser.parse_args(certify).confidence == 0.1
    for old, new in (("--n", "--n-samples"), ("--beta", "--confidence")):
        with pytest.raises(SystemExit):
            parser.parse_args([old if word == new else word for word in certify])
    verify = ["verify", "--method", "jist", "--level", "0.1", "--n-samples", "5", "--confidence", "0.1", "--seed", "0"]
    assert parser.parse_args(verify).level == 0.1
    for old, new in (("--delta", "--level"), ("--n", "--n-samples"), ("--beta", "--confidence")):
        with pytest.raises(SystemExit):
            parser.parse_args([old if word == new else word for word in verify])


def test_rollout_commands_default_to_one_worker_per_available_core(monkeypatch):
    """``--workers`` left out is one process per core this process may run on; ``--workers 0`` runs in process."""
    import toolbox.cli as cli
    from toolbox.pools import available_cores
    from toolbox.study.case_study import FULL

    parser = cli.build_parser()
    for command in COMMANDS[1:]:
        assert parser.parse_args(command).workers is None  # resolved where the pool is made
        assert parser.parse_args(command + ["--workers", "0"]).workers == 0
    for command in (["study", "--out", "x"], ["regimes", "--out", "x"]):
        assert cli._study_settings(FULL, parser.parse_args(command)).workers == available_cores()
        assert cli._study_settings(FULL, parser.parse_args(command + ["--workers", "0"])).workers == 0
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1, 2})
    assert available_cores() == 3


def test_the_parser_is_one_short_function_per_command():
    """``build_parser`` lists the sub-commands, one line each, and no function of the CLI exceeds 60 lines."""
    import ast
    import inspect

    import toolbox.cli as cli

    tree = ast.parse(inspect.getsource(cli))
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef):
            body = node.body[1:] if isinstance(node.body[0], ast.Expr) and len(node.body) > 1 else node.body
            assert node.end_lineno - body[0].lineno + 1 <= 60, node.name
    assert not hasattr(cli, "_EXTRA_COMMANDS")
    assert set(cli.build_parser()._subparsers._group_actions[0].choices) == {
        "certify", "simulate", "train", "select", "study", "regimes", "evaluate", "attack", "verify", "export"}

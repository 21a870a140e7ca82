"""``toolbox select`` (`toolbox.synthesis.selection`): V chosen among the value iteration's candidates by the league.

Two systems of different shape: the 18-D running example (candidates made from its shipped V: itself, a slightly
cautious copy, an optimistic one shifted up by a constant, and a collapsed one shifted down) and a declared 4-D
system (the corridor's declaration) whose candidates a tiny training run writes; on the latter the selected V is
written back into the work directory and the pipeline trains the fallback from it without retraining V.
"""

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from safetensors.torch import save_file

from toolbox import scenarios
from toolbox.networks.artifacts import load_network, network_hash
from toolbox.synthesis import selection
from toolbox.synthesis.pipeline import train_all
from toolbox.synthesis.selection import CandidateRow, select_value, write_selected

from test_pipeline_capabilities import DeclaredCorridor, _tiny

# the 18-D example: the league's strongest scripted member (one-step greedy in V) on 16 starts: the whole league and
# the search play the declared system below, where they are cheap
VP = dict(n_starts=16, members=("greedy",), n_coverage=2000, workers=0, progress=False, log=None)
SHIFTS = {10: 0.0, 30: 2.0, 40: -3.0}  # iteration: constant added to V (30 optimistic, 40 collapsed)


def _write_candidate(directory: Path, iteration: int, weights: dict, **meta) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"iteration_{iteration:05d}.safetensors"
    save_file({k: v.detach().float().contiguous() for k, v in weights.items()}, str(path),
              metadata={"toolbox": json.dumps({"iteration": iteration, **meta})})
    return path


@pytest.fixture(scope="module")
def vp_candidates(tmp_path_factory):
    directory = tmp_path_factory.mktemp("vp") / "value.candidates"
    state = scenarios.get("vehicle_pedestrian").value.state_dict()
    last_bias = [k for k in state if k.endswith("bias")][-1]  # V's output bias: V + c
    for iteration, shift in SHIFTS.items():
        _write_candidate(directory, iteration, {**state, last_bias: state[last_bias] + shift})
    return directory


@pytest.fixture(scope="module")
def vp_report(vp_candidates):
    return select_value("vehicle_pedestrian", vp_candidates, **VP)


def test_the_league_rejects_an_optimistic_v_and_the_coverage_guard_a_collapsed_one(vp_report):
    rows = {r.iteration: r for r in vp_report.rows}
    assert list(rows) == sorted(SHIFTS) and vp_report.members == ("greedy",)
    # V + 2 covers more of P_0 than the shipped V, V − 3 none of it
    assert rows[30].coverage > rows[10].coverage and rows[40].coverage == 0.0
    assert not rows[40].eligible and "too small" in rows[40].note and rows[40].members == ()
    # the optimistic V loses to the league: its filter hardly intervenes
    assert rows[30].worst < rows[10].worst and rows[30].eligible
    assert vp_report.chosen_iteration == 10 and vp_report.reference_coverage == pytest.approx(
        (rows[10].coverage + rows[30].coverage) / 2)  # the median of the candidates the league played
    assert vp_report.stream == "selection" and vp_report.seed == 0
    text = vp_report.table()
    assert "chosen: iteration" in text and "greedy" in text and "too small" in text
    json.dumps(vp_report.to_dict(), allow_nan=False)  # JSON-able (NaN and -inf as None)


def test_without_the_league_the_optimistic_v_would_win(vp_candidates, monkeypatch):
    """The fault the previous test rules out: a selection that ignores the league (every start safe) chooses the
    optimistic V, whose Ω_δ is the largest."""
    class IgnoredLeague:
        def __init__(self, scenario, safety_filter, members):
            self.members = members

        def run(self, initial, evaluate=None):
            safe = [SimpleNamespace(name=m.name, safe_rate=1.0) for m in self.members]
            return SimpleNamespace(members=tuple(safe), best_response=SimpleNamespace(safe_rate=1.0))

    monkeypatch.setattr(selection, "League", IgnoredLeague)
    assert select_value("vehicle_pedestrian", vp_candidates, **VP).chosen_iteration == 30


def test_the_same_seed_gives_the_same_rows_whatever_the_workers(vp_candidates, vp_report):
    honest = vp_candidates / "iteration_00010.safetensors"
    pooled = select_value("vehicle_pedestrian", [honest], **{**VP, "workers": 2})
    assert pooled.rows[0].to_dict(timing=False) == vp_report.rows[0].to_dict(timing=False)


def test_the_rule_guards_coverage_by_the_median():
    def row(iteration, coverage, worst):
        return CandidateRow(iteration=iteration, file="f", sha256="s", heldout_score=float("nan"), coverage=coverage,
                            members=(("m", worst),), worst=worst)

    rows = [row(1, 0.90, 0.95), row(2, 0.05, 1.0), row(3, 0.99, 0.60), row(4, 0.88, 0.95)]
    chosen_rows, reference, chosen = selection._choose(rows, 0.8)
    assert reference == pytest.approx(0.89) and chosen == 1  # 2 shrank Ω_δ; 1 and 4 tie: the larger coverage
    assert [r.eligible for r in chosen_rows] == [True, False, True, True]
    assert selection._choose(rows, 1e-9)[2] == 2  # without the guard the collapsed candidate would win


@pytest.mark.parametrize("kwargs, match", [
    ({"n_starts": 0}, "n_starts"), ({"n_starts": -3}, "n_starts"), ({"n_starts": 2.5}, "n_starts"),
    ({"n_coverage": 0}, "n_coverage"), ({"coverage_fraction": 0.0}, "coverage_fraction"),
    ({"mpc_budget": (9,)}, "mpc_budget"), ({"mpc_budget": (0, 1)}, "mpc_budget"), ({"stage": "fallback"}, "stage"),
    ({"mpc_budget": (8, 1)}, "mpc_budget plans must be at least the search's 9 constant plans"),
    ({"delta": float("nan")}, "delta"), ({"seed": -1}, "seed"),
])
def test_bad_arguments_name_themselves(vp_candidates, kwargs, match):
    with pytest.raises(ValueError, match=match):
        select_value("vehicle_pedestrian", vp_candidates, **{**VP, **kwargs})


def test_the_search_plays_every_constant_plan_up_to_two_dimensions_and_the_corners_beyond():
    assert len(selection.search_constants(1)) == 3 and len(selection.search_constants(2)) == 9
    four = selection.search_constants(4)  # the noisy variant's opponent control: 81 points would be 81 plans
    assert len(four) == 17 and four[-1] == (0.5,) * 4 and all(set(c) <= {0.0, 1.0} for c in four[:-1])


def test_bad_candidates_name_the_argument(tmp_path, vp_candidates):
    empty = tmp_path / "empty"
    empty.mkdir()
    for bad in (empty, tmp_path / "missing", [], [tmp_path / "nope.safetensors"]):
        with pytest.raises(ValueError, match="candidates"):
            select_value("vehicle_pedestrian", bad, **VP)
    (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="candidates: .*junk"):
        select_value("vehicle_pedestrian", [tmp_path / "junk.safetensors"], **VP)
    wrong = _write_candidate(tmp_path / "w", 5, {"body.layers.0.weight": torch.zeros(3, 3)})
    with pytest.raises(ValueError, match="does not fit the network spec"):
        select_value("vehicle_pedestrian", [wrong], **VP)
    twice = [vp_candidates / "iteration_00010.safetensors",
             _write_candidate(tmp_path / "t", 10, scenarios.get("vehicle_pedestrian").value.state_dict())]
    with pytest.raises(ValueError, match="two files of one iteration"):
        select_value("vehicle_pedestrian", twice, **VP)


def test_the_spec_of_a_run_in_progress_comes_from_the_candidates_weights(tmp_path):
    """Before the stage is finished there is no <stage>.json: the width and depth are read off the weights (a run
    may train another width than the shipped V), and a V of several heads is refused, not read as its first head."""
    from toolbox.networks.modules import ValueNetwork

    sc = scenarios.get("vehicle_pedestrian")
    shipped = sc.value.spec
    small = ValueNetwork(dataclasses.replace(shipped, width=16, depth=2), sc.feature_function(shipped.features))
    path = _write_candidate(tmp_path / "value.candidates", 7, small.state_dict())
    spec = selection._template_spec(sc, "value", [path], None, small.state_dict())
    assert (spec.width, spec.depth, spec.input_dim, spec.features) == (16, 2, shipped.input_dim, shipped.features)
    heads = ValueNetwork(dataclasses.replace(shipped, output_dim=3), sc.feature_function(shipped.features))
    three = _write_candidate(tmp_path / "heads", 7, heads.state_dict())
    with pytest.raises(ValueError, match="does not fit the network spec"):
        select_value(sc, [three], **VP)
    with pytest.raises(ValueError, match="plain ValueNetwork"):
        select_value(sc, [three], **{**VP, "spec": heads.spec})


# ---- a declared 4-D system: candidates from a training run, the selected V written back --------------------------
@pytest.fixture(scope="module")
def corridor_run(tmp_path_factory):
    work = tmp_path_factory.mktemp("corridor") / "work"
    preset = _tiny().derive("smoke", "", value={"max_iterations": 4, "gamma_mid_iteration": 2,
                                                 "gamma_end_iteration": 4, "evaluate_every": 1})
    train_all(preset=preset, seed=1, scenario=DeclaredCorridor(), work_dir=work, stages=("value", "fallback"),
              progress=False, command="pytest", install=False)
    sc = DeclaredCorridor()
    fallback = load_network(work / "fallback.safetensors", sc.feature_function("belief_features"))
    report = select_value(sc, work / "value.candidates", n_starts=16, mpc_budget=(3, 2), n_coverage=500, workers=0,
                          progress=False, log=None, fallback_network=fallback)
    return SimpleNamespace(work=work, preset=preset, scenario=sc, report=report, fallback=fallback)


def test_a_declared_system_selects_among_its_training_candidates(corridor_run):
    report = corridor_run.report
    assert [r.iteration for r in report.rows] == [1, 2, 3, 4]
    meta = json.loads((corridor_run.work / "value.json").read_text())
    history = {h["iteration"]: h["score"] for h in meta["metrics"]["history"]}
    assert {r.iteration: r.heldout_score for r in report.rows} == history  # what value iteration recorded
    assert "mpc_search" in report.members and report.chosen_iteration is not None
    again = select_value(corridor_run.scenario, corridor_run.work / "value.candidates", n_starts=16, mpc_budget=(3, 2),
                         n_coverage=500, workers=0, progress=False, log=None, fallback_network=corridor_run.fallback)
    assert again.to_dict(timing=False) == report.to_dict(timing=False)  # bit for bit


def test_the_selected_v_becomes_the_artifact_the_pipeline_trains_from(corridor_run, tmp_path):
    import shutil

    work = tmp_path / "work"
    shutil.copytree(corridor_run.work, work)
    sc = corridor_run.scenario
    before = json.loads((work / "value.json").read_text())
    held_out_best = network_hash(load_network(work / "value.safetensors", sc.feature_function("belief_features")))
    # the writer's mechanics on a report that chooses a candidate other than the held-out best (whatever the league
    # chose on this tiny run): the fallback, trained from the held-out best, is then stale and refused
    other = next(r for r in corridor_run.report.rows if _selected_hash(work, r.file, sc) != held_out_best)
    report = dataclasses.replace(corridor_run.report, chosen_iteration=other.iteration)
    selected = _selected_hash(work, other.file, sc)
    with pytest.raises(ValueError, match="fallback in .* trained from the previous value"):
        write_selected(report, work)
    for suffix in (".safetensors", ".json"):
        (work / f"fallback{suffix}").unlink()
    path = write_selected(report, work)
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["selection"]["stream"] == "selection" and meta["selection"]["chosen_iteration"] == other.iteration
    for key in ("command", "seed", "commit", "cache_key", "preset", "metrics", "spec"):
        assert meta[key] == before[key], key
    assert network_hash(load_network(path, sc.feature_function("belief_features"))) == selected != held_out_best
    # the pipeline finds value finished (not retrained) and trains the fallback from the selected V
    metrics = train_all(preset=corridor_run.preset, seed=1, scenario=DeclaredCorridor(), work_dir=work,
                        stages=("value", "fallback"), progress=False, command="pytest", install=False)
    assert list(metrics) == ["fallback"]
    assert json.loads((work / "fallback.json").read_text())["inputs"]["value"] == selected
    assert network_hash(load_network(path, sc.feature_function("belief_features"))) == selected
    # shipping checks the selection's commit as well as the training's
    from toolbox.synthesis.pipeline import check_clean_provenance

    dirty = {**meta, "commit": "0" * 40, "selection": {**meta["selection"], "commit": "0" * 40 + "-dirty"}}
    (work / "value.json").write_text(json.dumps(dirty))
    with pytest.raises(ValueError, match="value's selection"):
        check_clean_provenance(work, ("value",))
    (work / "value.json").write_text(json.dumps({**dirty, "selection": {**meta["selection"], "commit": "0" * 40}}))
    check_clean_provenance(work, ("value",))
    # a candidate file edited after the report was made is refused
    candidate = work / "value.candidates" / other.file
    candidate.write_bytes(candidate.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(ValueError, match="not the file the report measured"):
        write_selected(report, work)


def _selected_hash(work: Path, file: str, sc) -> str:
    """network_hash of candidate ``file`` in the stage's spec."""
    from toolbox.networks.modules import NetworkSpec, build_network
    from safetensors.torch import load_file

    spec = NetworkSpec.from_dict(json.loads((work / "value.json").read_text())["spec"])
    net = build_network(spec, sc.feature_function(spec.features))
    net.load_state_dict(load_file(str(work / "value.candidates" / file)))
    return network_hash(net)


def test_write_selected_refuses_what_it_cannot_do_honestly(corridor_run, tmp_path):
    with pytest.raises(ValueError, match="work_dir: stage 'value' is not finished"):
        write_selected(corridor_run.report, tmp_path)
    with pytest.raises(ValueError, match="stage"):
        write_selected(corridor_run.report, corridor_run.work, stage="physical_value")


def test_the_default_league_leaves_out_only_what_the_search_plays(corridor_run):
    """The default members omit the constant plans because the search plays each of them as one of its first plans:
    the per-start worst is the same as with the whole league."""
    options = dict(n_starts=16, mpc_budget=(5, 2), n_coverage=500, workers=0, progress=False, log=None,
                   fallback_network=corridor_run.fallback)
    whole = select_value(corridor_run.scenario, corridor_run.work / "value.candidates", members=("all",), **options)
    default = select_value(corridor_run.scenario, corridor_run.work / "value.candidates", **options)
    assert any(m.startswith("const_") for m in whole.members)
    assert set(default.members) == {m for m in whole.members if not m.startswith("const_")}
    played = [r for r in whole.rows if r.members]
    assert played and [r.worst for r in played] == [r.worst for r in default.rows if r.members]
    assert default.chosen_iteration == whole.chosen_iteration


def test_the_command_prints_the_table_and_writes_only_when_asked(vp_candidates, tmp_path, capsys):
    import shutil

    from toolbox.cli import main

    work = tmp_path / "work"
    (work / "value.candidates").mkdir(parents=True)
    shutil.copy(vp_candidates / "iteration_00010.safetensors", work / "value.candidates")
    argv = ["select", "--work-dir", str(work), "--n-starts", "4", "--members", "nominal", "--workers", "0",
            "--no-progress", "--json", str(tmp_path / "r.json")]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "chosen: iteration 10" in out and "pass --write" in out
    assert json.loads((tmp_path / "r.json").read_text())["chosen_iteration"] == 10
    assert main(argv + ["--write"]) == 2  # the value stage is not finished in this work dir: nothing to replace
    assert "not finished" in capsys.readouterr().err
    from toolbox.networks.artifacts import save_network

    sc = scenarios.get("vehicle_pedestrian")
    save_network(sc.value, work / "value.safetensors", {"scenario": sc.name, "command": "c", "seed": 0, "commit": "x"})
    assert main(argv + ["--write"]) == 0 and "written to" in capsys.readouterr().out
    meta = json.loads((work / "value.json").read_text())
    assert meta["selection"]["chosen_iteration"] == 10 and meta["command"] == "c"
    assert main(["select", "--work-dir", str(tmp_path / "none"), "--no-progress"]) == 2
    assert "candidates" in capsys.readouterr().err

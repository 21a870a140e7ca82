"""Scenario settings and variants, the typed and free opponent models, and the permissiveness measures."""

import dataclasses

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.conformal.certificate import Certificate
from toolbox.conformal.verify import verify
from toolbox.filters import make_filter
from toolbox.rollout.closed_loop import rollout
from toolbox.rollout.league import ConstantPlan, default_members
from toolbox.rollout.opponents import (FreeOpponent, GreedyOpponent, NominalOpponent, TaskActionPolicy, confine,
                                       free_adversary, opponent_model_of)
from toolbox.scenarios.base import InitialStates
from toolbox.scenarios.vehicle_pedestrian_model import (NARROW_PARAMETERS, PriorBox, VehiclePedestrianParameters,
                                                        left_road_edge)


@pytest.fixture(scope="module")
def sc():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def flt(sc):
    return make_filter(sc, "switch", level=0.0)


@pytest.fixture(scope="module")
def initial(sc):
    return sc.sample_initial_states(24, np.random.default_rng(3))


# ---- settings and variants ---------------------------------------------------------------------------
def test_paper_road_is_the_spec_formula():
    x = ca.SX.sym("x")
    edge = ca.Function("edge", [x], [left_road_edge(x, VehiclePedestrianParameters())])
    for xv in (-10.0, 0.0, 45.0, 60.0, 61.3, 75.0, 89.9, 90.0, 130.0):
        assert float(edge(xv)) == 5.0 + min(max(6.5 + 11.0 * (xv - 60.0) / 30.0, 6.5), 17.5)


def test_narrow_variant_is_registered_with_its_settings():
    narrow = scenarios.get("vehicle_pedestrian_narrow")
    assert narrow.name == "vehicle_pedestrian_narrow" and narrow.parameters == NARROW_PARAMETERS
    assert narrow.opponent_control_low.tolist() == [-0.75, -8.0]
    assert narrow.opponent_control_high.tolist() == [0.75, 8.0]
    x = ca.SX.sym("x")
    edge = ca.Function("edge", [x], [left_road_edge(x, NARROW_PARAMETERS)])
    assert all(float(edge(xv)) == 11.5 for xv in (0.0, 75.0, 120.0))
    init = narrow.sample_initial_states(500, 0)
    assert float(init.states[:, 6].max()) <= 11.5 and float(init.states[:, 6].min()) >= 0.0
    # the same car, 1 m below the paper road's left edge at x = 100, is off the narrow road
    z = torch.tensor([[100.0, 20.0, 15.0, 0.0, 0.0, 80.0, 5.0, 0.5, 0.5] + [1.0 / 9] * 9])
    assert float(scenarios.get("vehicle_pedestrian").margin(z)) > 0 > float(narrow.margin(z))


def test_settings_are_frozen_and_checked():
    p = VehiclePedestrianParameters()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.goal_x_m = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="class box 'seg'"):
        dataclasses.replace(p, class_velocity_high_mps=((0.75, 2.0), (0.75, 8.0)))  # outside D
    for widths in ((11.5, 0.0), (0.0, 22.5)):
        with pytest.raises(ValueError, match="road widths must be positive"):
            dataclasses.replace(p, road_width_start_m=widths[0], road_width_end_m=widths[1])
    with pytest.raises(ValueError, match="road_widening_x_m"):
        dataclasses.replace(p, road_widening_x_m=(90.0, 60.0))
    with pytest.raises(ValueError, match="PriorBox.y_h_m"):
        PriorBox(y_h_m=(5.0, 1.0))
    with pytest.raises(TypeError, match="parameters must be"):
        scenarios.get("vehicle_pedestrian").__class__(parameters={"goal_x_m": 1.0})


# ---- the two opponent models -----------------------------------------------------------------------------
def test_confine_typed_and_free(sc, initial):
    wild = torch.tensor([[5.0, -20.0], [-5.0, 20.0]]).repeat(12, 1)
    typed = confine(sc, "typed", initial.states, initial.true_types, wild)
    free = confine(sc, "free", initial.states, initial.true_types, wild)
    low, high = sc.true_type_box(initial.states, initial.true_types)
    assert torch.all((typed >= low - 1e-6) & (typed <= high + 1e-6))
    assert torch.equal(free, torch.minimum(torch.maximum(wild, sc.opponent_control_low), sc.opponent_control_high))
    with pytest.raises(ValueError, match="opponent_model must be one of"):
        confine(sc, "mixed", initial.states, initial.true_types, wild)


def test_free_rollout_clips_to_d_and_ignores_the_true_type(sc, flt, initial):
    adversary = free_adversary(sc, flt)
    assert opponent_model_of(adversary) == "free" and opponent_model_of(sc.adversary) == "typed"
    other = InitialStates(initial.states, (initial.true_types + 5) % sc.n_types, initial.n_drawn)
    a, b = rollout(sc, flt, adversary, initial, horizon=30), rollout(sc, flt, adversary, other, horizon=30)
    # a deterministic function of z_0: θ* changes nothing, so inference failure is a function of z_0
    assert torch.equal(a.safety_score, b.safety_score) and torch.equal(a.inference_failed, b.inference_failed)
    r = rollout(sc, None, FreeOpponent(sc, lambda z, t: torch.full((z.shape[0], 2), 50.0)), initial, horizon=5,
                record=True)
    step = (r.states[:, 1:, 5:7] - r.states[:, :-1, 5:7]) / sc.dt_s
    assert torch.allclose(step, sc.opponent_control_high.expand_as(step), atol=1e-4)


def test_free_greedy_is_the_brute_force_argmin(sc, flt, initial):
    z, theta = initial.states[:8], initial.true_types[:8]
    low_t, high_t = sc.type_boxes(z)
    plausible = sc.plausible_types(z)
    b_low, b_high, _ = sc.inferred_bounding_box(z)
    levels = (0.0, 0.5, 1.0)
    low, high = sc.opponent_control_low, sc.opponent_control_high
    grid = [torch.stack([low[0] + a * (high[0] - low[0]), low[1] + b * (high[1] - low[1])]) for a in levels
            for b in levels]
    u_task = sc.task_policy(z)
    for margin in (0.0, 0.3):
        g = GreedyOpponent(sc, flt.value, TaskActionPolicy(sc), opponent_model="free", strike_margin=margin)
        chosen = g(z, theta)
        for i in range(z.shape[0]):
            def score(u):
                inside = bool(sc.in_inferred_bound(z[i:i + 1], u[None])[0])
                return float(flt.value(sc.step(z[i:i + 1], u_task[i:i + 1], u[None]))) + (0.0 if inside else margin)

            options = [0.5 * (low_t[i, k] + high_t[i, k]) for k in range(sc.n_types) if plausible[i, k]]
            corners = [torch.stack([b_low[i, 0] if a == 0 else b_high[i, 0], b_low[i, 1] if b == 0 else b_high[i, 1]])
                       for a in (0, 1) for b in (0, 1)]
            best = min(score(u) for u in options + corners + grid)
            assert score(chosen[i]) == pytest.approx(best, abs=1e-5)


def test_a_large_strike_margin_keeps_the_free_adversary_inside_u_hat(sc, flt, initial):
    honest = free_adversary(sc, flt, strike_margin=1e6)
    r = rollout(sc, flt, honest, initial, horizon=20)
    assert not bool(r.inference_failed.any())
    with pytest.raises(ValueError, match="strike_margin"):
        free_adversary(sc, flt, strike_margin=-1.0)


def test_free_league_members_act_in_d(sc, flt, initial):
    members = default_members(sc, flt, adversary=sc.adversary, include_mpc=False, opponent_model="free")
    low, high = sc.opponent_control_low, sc.opponent_control_high
    for m in members:
        u = m(initial.states, initial.true_types)
        assert torch.all((u >= low - 1e-6) & (u <= high + 1e-6)), m.name
    corner = ConstantPlan(sc, (1.0, 0.0), opponent_model="free")(initial.states, initial.true_types)
    assert torch.equal(corner, torch.tensor([[0.75, -8.0]]).expand_as(corner))


def test_certificates_record_the_opponent_model(sc, flt):
    cert = verify(sc, flt, method="directcp", n_samples=8, confidence=0.1, seed=1, horizon=10, progress=False,
                  opponent_model="free").certificate
    assert cert.opponent_model == "free" and "[free" in cert.opponent
    typed = verify(sc, flt, method="directcp", n_samples=8, confidence=0.1, seed=1, horizon=10,
                   progress=False).certificate
    assert typed.opponent_model == "typed"
    data = typed.to_dict()
    del data["opponent_model"]  # a certificate written before the field existed reads as typed
    assert Certificate.from_dict(data).opponent_model == "typed"
    with pytest.raises(ValueError, match="opponent_model must be one of"):
        Certificate.from_dict(dict(data, opponent_model="random"))
    with pytest.raises(ValueError, match="declares 'typed'"):
        verify(sc, flt, method="directcp", n_samples=8, confidence=0.1, seed=1, horizon=10, progress=False,
               opponent=sc.adversary, opponent_model="free")


# ---- permissiveness ------------------------------------------------------------------------------------
def test_permissiveness_measures(sc, flt, initial):
    r = rollout(sc, flt, NominalOpponent(sc), initial, record=True)
    assert r.horizon == sc.horizon
    assert torch.allclose(r.progress, r.states[:, -1, 0] - r.states[:, 0, 0])
    assert r.intervention_rate == pytest.approx(float(r.interventions.sum()) / (len(r) * sc.horizon))
    done = sc.task_completed(r.states)  # (N, T+1)
    first = torch.where(done.any(1), done.float().argmax(1), torch.tensor(-1))
    assert torch.equal(r.completion_step.long(), first.long())
    assert torch.equal(r.completed, r.completion_step >= 0)
    joined = type(r).concatenate([r, r])
    assert joined.horizon == r.horizon and joined.mean_progress == pytest.approx(r.mean_progress)


# ---- the comparisons per regime ------------------------------------------------------------------------------
def test_parse_regimes():
    from toolbox.study.regimes import REGIMES, parse_regimes

    assert parse_regimes("all") == REGIMES
    assert parse_regimes("vehicle_pedestrian:free, corridor:typed") == (("vehicle_pedestrian", "free"),
                                                                        ("corridor", "typed"))
    for bad in ("vehicle_pedestrian", "vehicle_pedestrian:mixed", "a:free,a:free", ""):
        with pytest.raises(ValueError):
            parse_regimes(bad)


def test_regimes_run_the_study_and_both_comparisons(tmp_path):
    from toolbox.study.case_study import StudySettings
    from toolbox.study.regimes import run_regimes

    settings = StudySettings(n=16, confidence=0.1, levels=(0.0, 0.1), rejection_samples=200, workers=1,
                             shard_size=16, comparison_n=12, baseline_search="grid")
    result = run_regimes(settings, tmp_path, regimes=(("vehicle_pedestrian", "typed"),), progress=False,
                         log=lambda line: None)
    (row,) = result.rows
    assert row["scenario"] == "vehicle_pedestrian" and row["opponent_model"] == "typed"
    belief, physical = row["comparison"]["BeliefSF"], row["comparison"]["physical"]
    for m in (belief, physical):
        assert m["n"] == 12 and 0.0 <= m["safe_rate"] <= 1.0 and 0.0 <= m["intervention_rate"] <= 1.0
        assert m["mean_progress"] > 0 and 0.0 < m["volume"] <= 1.0
    study = result.studies["vehicle_pedestrian-typed"]
    assert all(c.opponent_model == "typed" for c in study.sweep.certificates)
    j = row["jist_vs_directcp"]
    assert j["directcp_coverage"] == study.sweep.certificate("directcp", 0.1).coverage
    table = (tmp_path / "regimes.md").read_text()
    assert "vehicle_pedestrian / typed" in table and "physical" in table and "JIST 1−ε" in table
    assert (tmp_path / "vehicle_pedestrian-typed" / "study.json").exists()
    with pytest.raises(ValueError, match="reference_level"):
        run_regimes(settings, tmp_path, reference_level=0.3)


def test_cli_passes_scenario_and_opponent_model(monkeypatch, tmp_path):
    import toolbox.study as study
    from toolbox.cli import main

    seen = []

    class Stop(Exception):
        pass

    def fake_run_study(settings, out, progress, checkpoint_dir=None):
        seen.append(settings)
        raise Stop

    monkeypatch.setattr(study, "run_study", fake_run_study)
    with pytest.raises(Stop):
        main(["study", "--quick", "--out", str(tmp_path), "--scenario", "vehicle_pedestrian_narrow",
              "--opponent-model", "free", "--levels", "0,0.2", "--comparison-n", "0"])
    assert (seen[-1].scenario, seen[-1].opponent_model, seen[-1].levels, seen[-1].comparison_n) == (
        "vehicle_pedestrian_narrow", "free", (0.0, 0.2), 0)
    with pytest.raises(SystemExit):
        main(["study", "--out", str(tmp_path), "--opponent-model", "adaptive"])


def test_artifacts_load_onto_their_own_scenario_only(tmp_path, monkeypatch):
    import json
    import shutil

    from toolbox.networks.artifacts import ARTIFACT_ROOT, load_artifact, parameters_hash
    from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian

    shutil.copy(ARTIFACT_ROOT / "vehicle_pedestrian" / "value.safetensors", tmp_path / "value.safetensors")
    meta = json.loads((ARTIFACT_ROOT / "vehicle_pedestrian" / "value.json").read_text())
    custom = VehiclePedestrian(dataclasses.replace(VehiclePedestrianParameters(), goal_x_m=120.0))
    monkeypatch.setenv("TOOLBOX_ARTIFACT_DIR", str(tmp_path))
    for recorded, match in ((dict(meta, parameters_hash=parameters_hash(VehiclePedestrian())), "other parameters"),
                            (dict(meta, scenario="vehicle_pedestrian_narrow"), "trained on scenario")):
        (tmp_path / "value.json").write_text(json.dumps(recorded))
        with pytest.raises(ValueError, match=match):
            load_artifact(custom, "value")
    (tmp_path / "value.json").write_text(json.dumps(dict(meta, parameters_hash=parameters_hash(custom))))
    net = load_artifact(custom, "value")  # wired to the custom scenario's own features, not the registered one's
    z = custom.sample_initial_states(4, 0).states
    assert torch.isfinite(net(z)).all()


def test_reregistering_a_scenario_replaces_the_cached_instance():
    from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian

    scenarios.register("test_variant", lambda **kw: VehiclePedestrian(name="test_variant", **kw))
    first = scenarios.get("test_variant")
    assert scenarios.get("test_variant") is first
    longer = dataclasses.replace(VehiclePedestrianParameters(), goal_x_m=130.0)
    scenarios.register("test_variant", lambda **kw: VehiclePedestrian(longer, name="test_variant", **kw))
    assert scenarios.get("test_variant").parameters.goal_x_m == 130.0
    with pytest.raises(ValueError, match="factory must be callable"):
        scenarios.register("test_variant", None)

"""`toolbox train` runs the stages a scenario supports, and checks everything before the first stage trains.

The declared scenario here is the corridor's declaration built as a `DeclaredScenario`, with two feature sets
and no physical one (a small stand-in for a user's system until every declaration derives its features).
"""

import dataclasses
import json
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.networks.artifacts import save_network
from toolbox.networks.modules import NetworkSpec, ValueNetwork
from toolbox.scenarios.declaration import DeclaredScenario
from toolbox.symbolic.adapters import SingleOutput
from toolbox.synthesis.pipeline import PRESETS, STAGES, plan_stages, stage_key, train_all


class DeclaredCorridor(DeclaredScenario):
    """The corridor's declaration as a trainable declared scenario: features (gap, b(rogue), g); no physical set."""

    PROVIDED: tuple[str, ...] | None = ("belief_features", "inference_features")

    def __init__(self, declaration=None, *, extra_feature: bool = False):
        super().__init__(declaration or scenarios.get("corridor").declaration)
        self.FEATURES = self.PROVIDED  # after the declared scenario's own (its defaults name all three sets)
        z = ca.SX.sym("z", 4)
        (g,) = self.margin_function.call([z])
        entries = [z[0] - z[1], z[3], g] + ([z[2]] if extra_feature else [])
        self._features = SingleOutput(self.lower(ca.Function("features", [z], [ca.vertcat(*entries)], ["z"], ["phi"])))

    def feature_function(self, name):
        if name not in (self.PROVIDED or ()):
            raise ValueError(f"unknown feature set {name!r}; expected one of {self.PROVIDED}")
        return self._features

    def separable_features(self, name):
        return None  # value iteration evaluates the whole map per pair

    def draw_training_states(self, n, rng):
        x_o, r, b = rng.uniform(-6, 6, n), rng.uniform(-2, 2, n), rng.uniform(0, 1, n)
        return torch.as_tensor(np.column_stack([x_o + r, x_o, 1 - b, b]), dtype=self.dtype)


class ProbedCorridor(DeclaredCorridor):
    """The same without a FEATURES attribute: the pipeline has to try feature_function(name)."""

    def __init__(self):
        super().__init__()
        del self.FEATURES
        assert getattr(self, "FEATURES", None) is None

    def feature_function(self, name):
        if name not in ("belief_features", "inference_features"):
            raise ValueError(f"unknown feature set {name!r}")
        return self._features


def _tiny(preset=PRESETS["smoke"]):
    """The smoke preset, smaller still: a declared 4-D system trains every stage in seconds."""
    return preset.derive("smoke", "", value={"max_iterations": 2, "gamma_mid_iteration": 1, "gamma_end_iteration": 2,
                                             "evaluate_every": 2, "evaluation_trials": 8},
                         fallback={"steps": 5, "imitation_steps": 3},
                         adversary={"steps": 1, "imitation_trajectories": 2, "imitation_steps": 2},
                         inference_score={"n_train": 32, "n_test": 16, "shard_size": 32, "epochs": 1})


def test_default_stages_follow_the_features_the_scenario_provides():
    sc = DeclaredCorridor()
    plan = plan_stages(sc, PRESETS["smoke"])
    assert plan.stages == ("value", "fallback", "adversary", "inference_score")
    skipped = dict(plan.skipped)
    assert set(skipped) == {"physical_value", "physical_fallback"}
    assert "'physical_features'" in skipped["physical_value"] and "does not provide" in skipped["physical_value"]
    assert "needs physical_value" in skipped["physical_fallback"] and "skipped" in skipped["physical_fallback"]
    # the same without FEATURES: found by trying feature_function
    probed = ProbedCorridor()
    probed_plan = plan_stages(probed, PRESETS["smoke"])
    assert probed_plan.stages == plan.stages and dict(probed_plan.skipped).keys() == skipped.keys()
    # the shipped scenario provides everything
    vp = scenarios.get("vehicle_pedestrian")
    assert plan_stages(vp, PRESETS["smoke"]).stages == STAGES


def test_a_named_stage_that_cannot_run_is_an_error_before_anything_trains(tmp_path):
    work = tmp_path / "work"
    with pytest.raises(ValueError, match=r"stage physical_value reads the feature set 'physical_features'"):
        train_all(preset=_tiny(), scenario=DeclaredCorridor(), work_dir=work, stages=("value", "physical_value"),
                  progress=False)
    assert not work.exists()  # value was not trained either


def test_skipped_stages_are_reported_and_the_rest_trains(tmp_path):
    lines = []
    work = tmp_path / "work"
    metrics = train_all(preset=_tiny(), seed=1, scenario=DeclaredCorridor(), work_dir=work, progress=False,
                        command="pytest", log=lines.append)
    assert tuple(metrics) == ("value", "fallback", "adversary", "inference_score")
    assert [line.split(":")[0] for line in lines[:2]] == ["skipping stage physical_value", "skipping stage physical_fallback"]
    assert len(lines) == 3 and lines[2].startswith("bundle installed in ")  # what every other command finds
    installed = Path(lines[2].removeprefix("bundle installed in "))
    assert json.loads((installed / "bundle.json").read_text())["fingerprint"] == DeclaredCorridor().declaration.fingerprint()
    meta = json.loads((work / "value.json").read_text())
    assert meta["scenario_fingerprint"] == DeclaredCorridor().declaration.fingerprint()
    assert meta["metrics"]["stopped_by"] == "iterations" and meta["metrics"]["iterations"] == 2
    # a rerun finds every stage finished
    assert train_all(preset=_tiny(), seed=1, scenario=DeclaredCorridor(), work_dir=work, progress=False,
                     log=lines.append) == {}


def test_a_scenario_that_can_run_nothing_is_refused():
    class Featureless(DeclaredCorridor):
        PROVIDED = ("other",)

    sc = Featureless()
    with pytest.raises(ValueError, match=r"can run none of the default stages:\n  value: reads the feature set"):
        plan_stages(sc, PRESETS["smoke"])


def test_a_feature_map_that_is_not_finite_on_p0_is_named():
    class Broken(DeclaredCorridor):
        def feature_function(self, name):
            features = super().feature_function(name)
            return lambda z: features(z) / torch.zeros(())

    sc = Broken()
    with pytest.raises(ValueError, match=r"stage value reads the feature set 'belief_features', whose map is not finite"):
        plan_stages(sc, PRESETS["smoke"], stages=("value",))


def test_a_split_that_disagrees_with_its_feature_map_is_named():
    class Split(DeclaredCorridor):
        def separable_features(self, name):
            return lambda z: self._features(z)[..., :2]  # drops g

    sc = Split()
    with pytest.raises(ValueError, match=r"stage value reads the feature set 'belief_features', whose split for value "
                                         r"iteration .* \(8, 2\)\) disagrees with feature_function"):
        plan_stages(sc, PRESETS["smoke"], stages=("value",))


def test_a_finished_input_built_for_another_feature_size_is_named(tmp_path):
    """A value finished in the work dir for 3 features cannot feed a fallback on a map that gives 4."""
    small = DeclaredCorridor()
    spec = NetworkSpec(kind="value", features="belief_features", input_dim=3, output_dim=1, width=4, depth=1)
    save_network(ValueNetwork(spec, small.feature_function("belief_features")), tmp_path / "value.safetensors",
                 {"artifact": "value"})
    assert plan_stages(small, PRESETS["smoke"], stages=("fallback",), work_dir=tmp_path).stages == ("fallback",)
    wider = DeclaredCorridor(extra_feature=True)
    with pytest.raises(ValueError, match=r"stage fallback reads value finished in .*, built for 3 inputs, but the "
                                         r"scenario's 'belief_features' gives 4"):
        plan_stages(wider, PRESETS["smoke"], stages=("fallback",), work_dir=tmp_path)


def test_shipped_inputs_are_checked_against_the_feature_map():
    vp = scenarios.get("vehicle_pedestrian")
    plan = plan_stages(vp, PRESETS["smoke"], stages=("adversary_br",))  # the shipped V, π^shield and adversary
    assert plan.stages == ("adversary_br",)
    with pytest.raises(ValueError, match=r"stage adversary_br needs value: .* and scenario 'corridor_declared' ships no value"):
        sc = DeclaredCorridor(dataclasses.replace(scenarios.get("corridor").declaration, name="corridor_declared"))
        plan_stages(sc, PRESETS["smoke"], stages=("adversary_br",))


def test_h_l_looks_up_its_features_before_labelling_any_rollout(monkeypatch):
    import toolbox.synthesis.inference_score as inference_score
    from toolbox.filters import SwitchFilter

    calls = []
    monkeypatch.setattr(inference_score, "label_inference", lambda *a, **k: calls.append(1))
    sc = DeclaredCorridor()
    corridor = scenarios.get("corridor")
    flt = SwitchFilter(sc, corridor.value, corridor.fallback, level=0.0)
    settings = dataclasses.replace(PRESETS["smoke"].inference_score, features="physical_features")
    with pytest.raises(ValueError, match="physical_features"):
        inference_score.train_inference_score(sc, flt, corridor.adversary, settings, progress=False)
    assert calls == []


# ---- overrides from the command line ---------------------------------------------------------------------
def test_cli_overrides_reach_the_preset_the_metadata_and_the_keys(monkeypatch):
    import toolbox.synthesis.pipeline as pipeline
    from toolbox.cli import build_parser

    seen = {}
    monkeypatch.setattr(pipeline, "train_all", lambda **kwargs: seen.update(kwargs) or {})
    args = build_parser().parse_args(["train", "--preset", "smoke", "--seed", "2", "--width", "16", "--depth", "1",
                                      "--budget-scale", "0.5", "--no-progress"])
    assert args.run(args) == 0
    preset = seen["preset"]
    assert dict(preset.overrides) == {"width": 16, "depth": 1, "budget_scale": 0.5} and seen["seed"] == 2
    assert (preset.value.width, preset.value.depth) == (16, 1)
    smoke = PRESETS["smoke"]
    assert preset.value.max_iterations == smoke.value.max_iterations // 2
    assert preset.value.time_budget_s == smoke.value.time_budget_s * 0.5
    assert seen["stages"] is None and seen["extra_stages"] == ()
    args = build_parser().parse_args(["train", "--preset", "smoke"])  # no overrides: the preset as it is
    assert args.run(args) == 0 and seen["preset"] == PRESETS["smoke"] and seen["preset"].overrides == ()
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "--budget-scale", "0"])
    sc = DeclaredCorridor()
    keys = {stage_key("value", "smoke", smoke.value, 0, sc, {}, overrides=o) for o in ({}, {"width": 16})}
    assert len(keys) == 2


def test_overrides_are_recorded_in_the_metadata(tmp_path):
    preset = _tiny().with_overrides(width=8, budget_scale=1.0)
    train_all(preset=preset, scenario=DeclaredCorridor(), work_dir=tmp_path, stages=("value",), progress=False)
    meta = json.loads((tmp_path / "value.json").read_text())
    assert meta["overrides"] == {"width": 8, "budget_scale": 1.0} and meta["spec"]["width"] == 8


# ---- γ by iteration, constants stated in terms of g ------------------------------------------------------
def test_gamma_follows_the_iteration_not_the_clock(monkeypatch):
    """A machine ten times slower (a fake clock) runs the same γ sequence and trains the same V."""
    import toolbox.synthesis.value_iteration as vi
    from toolbox.networks.artifacts import network_hash

    settings = dataclasses.replace(_tiny().value, max_iterations=4, gamma_mid_iteration=2, gamma_end_iteration=4,
                                   evaluate_every=1, time_budget_s=1e6)
    assert [round(settings.gamma(i), 6) for i in range(6)] == [0.8, 0.895, 0.99, 0.9925, 0.995, 0.995]
    sc = DeclaredCorridor()
    fast = vi.train_value(sc, settings, progress=False, log=lambda _: None)
    clock = iter(range(0, 10**9, 1000))
    monkeypatch.setattr(vi.time, "perf_counter", lambda: float(next(clock)))  # 1000 s pass at every look
    slow = vi.train_value(sc, settings, progress=False, log=lambda _: None)
    assert [h.get("gamma") for h in fast.history] == [h.get("gamma") for h in slow.history]
    assert network_hash(fast.value) == network_hash(slow.value)
    # the time budget is only a cap: it stops the run, and says so
    capped = vi.train_value(sc, dataclasses.replace(settings, time_budget_s=2500.0), progress=False, log=lambda _: None)
    assert capped.stopped_by == "time_budget" and capped.iterations < 4


def test_margin_constants_scale_with_the_margin_cap():
    from toolbox.synthesis.policies import FallbackSettings
    from toolbox.synthesis.value_iteration import shaped_margin

    g = torch.linspace(-5, 5, 101, dtype=torch.float64)
    for c in (0.1, 1.0, 30.0):
        assert torch.allclose(shaped_margin(c * g, c), c * shaped_margin(g, 1.0))
        assert torch.equal(shaped_margin(c * g, c) < 0, g < 0)  # g_s < 0 iff g < 0
    with pytest.raises(ValueError, match="margin_cap"):
        PRESETS["smoke"].derive("x", "", value={"margin_cap": 2.0})  # its fallback and adversary read c = 1
    same = PRESETS["smoke"].derive("x", "", value={"margin_cap": 2.0}, fallback={"margin_cap": 2.0},
                                   adversary={"margin_cap": 2.0})
    assert same.value.margin_cap == 2.0
    with pytest.raises(ValueError, match="pool_window"):
        FallbackSettings(pool_window=(0.9, -0.5))


def test_lead_pursuit_plays_only_where_the_layout_supports_it():
    from toolbox.filters import make_filter
    from toolbox.synthesis.best_response import BestResponseSettings, distillation_members
    from toolbox.synthesis.scripted_opponents import lead_pursuit_applies, use_lead_pursuit
    from toolbox.synthesis.value_iteration import ValueIterationSettings

    vp, corridor = scenarios.get("vehicle_pedestrian"), scenarios.get("corridor")
    declared_vp = DeclaredScenario(vp.declaration)  # a read-only StateLayout, not a dict
    assert lead_pursuit_applies(vp) and lead_pursuit_applies(declared_vp) and not lead_pursuit_applies(corridor)
    assert use_lead_pursuit(corridor, "auto") is False and use_lead_pursuit(vp, "never") is False
    with pytest.raises(ValueError, match="lead_pursuit='always'"):
        use_lead_pursuit(corridor, "always")
    with pytest.raises(ValueError, match="lead_pursuit must be one of"):
        ValueIterationSettings(lead_pursuit="sometimes")
    names = [m.name for m in distillation_members(corridor, make_filter(corridor, "switch"),
                                                  BestResponseSettings(mpc_plans=0))]
    assert names[0] == "greedy" and not any(n.startswith("lead_pursuit") for n in names)
    names = [m.name for m in distillation_members(declared_vp, make_filter(vp, "switch"),
                                                  BestResponseSettings(mpc_plans=0))]
    assert "lead_pursuit_adaptive" in names

"""`toolbox train --preset smoke`: every stage runs, writes weights-only artifacts with metadata, and loads."""

import json

import pytest
import torch
from safetensors import safe_open

from toolbox import scenarios
from toolbox.networks.artifacts import load_network
from toolbox.scenarios.capabilities import Trainable, require
from toolbox.synthesis.keys import feature_hashes
from toolbox.synthesis.pipeline import PRESETS, STAGES, stage_key, stage_table, train_all


def test_smoke_training_writes_loadable_artifacts_with_metadata(tmp_path):
    work, out = tmp_path / "work", tmp_path / "out"
    metrics = train_all(preset="smoke", seed=3, work_dir=work, out_dir=out, progress=False, command="pytest")
    assert set(metrics) == set(STAGES)
    sc = scenarios.get("vehicle_pedestrian")
    z = sc.sample_initial_states(8, 0).states
    for stage in STAGES:
        meta = json.loads((out / f"{stage}.json").read_text())
        assert meta["seed"] == 3 and meta["command"] == "pytest" and meta["preset"] == "smoke"
        assert meta["commit"] and "metrics" in meta and meta["spec"]["kind"]
        with safe_open(str(out / f"{stage}.safetensors"), framework="pt") as f:  # weights only, no pickle
            assert json.loads(f.metadata()["toolbox"])["artifact"] == stage
        net = load_network(out / f"{stage}.safetensors", sc.feature_function(meta["spec"]["features"]))
        y = net(z, torch.zeros(8, dtype=torch.long)) if meta["spec"]["kind"] == "opponent_policy" else net(z)
        assert torch.isfinite(y).all()
        # the key is recomputed from what the metadata records, the scenario's declaration fingerprint included
        assert meta["scenario_fingerprint"] == sc.declaration.fingerprint() and meta["overrides"] == {}
        settings = {s.name: s.settings for s in stage_table(PRESETS["smoke"].with_seed(3))}[stage]
        features = feature_hashes(sc, {s.name: s.features for s in stage_table(PRESETS["smoke"])}[stage])
        assert stage_key(stage, "smoke", settings, 3, sc, meta["inputs"], features=features) == meta["cache_key"]
    # a rerun resumes: every stage is found finished and nothing is retrained
    assert train_all(preset="smoke", seed=3, work_dir=work, progress=False) == {}


def test_work_dir_stages_are_keyed_by_their_inputs(tmp_path, monkeypatch):
    """A finished stage (or a checkpoint) made with another seed is refused, never silently reused."""
    import toolbox.synthesis.pipeline as pipeline

    work = tmp_path / "work"
    train_all(preset="smoke", seed=3, work_dir=work, stages=("value",), progress=False, command="pytest")
    meta = json.loads((work / "value.json").read_text())
    assert len(meta["cache_key"]) == 64 and meta["inputs"] == {}
    assert train_all(preset="smoke", seed=3, work_dir=work, stages=("value",), progress=False) == {}  # reused
    with pytest.raises(ValueError, match="made by other inputs"):
        train_all(preset="smoke", seed=4, work_dir=work, stages=("value",), progress=False)
    # a checkpoint left by another run is refused too
    other = tmp_path / "other"
    other.mkdir()
    (other / "value.ckpt").write_bytes(b"from some other run")
    with pytest.raises(ValueError, match="checkpoint .* made by other inputs"):
        train_all(preset="smoke", seed=3, work_dir=other, stages=("value",), progress=False)
    # downstream stages record the hashes of what they were trained from
    key = pipeline.stage_key("fallback", "smoke", pipeline.PRESETS["smoke"].with_seed(3).fallback, 3,
                             scenarios.get("vehicle_pedestrian"), {"value": "x"})
    assert key != pipeline.stage_key("fallback", "smoke", pipeline.PRESETS["smoke"].with_seed(3).fallback, 3,
                                     scenarios.get("vehicle_pedestrian"), {"value": "y"})


# ---- the stage table: declared inputs, checked before anything runs ----------------------------------------
def test_every_stage_reads_only_stages_before_it():
    from toolbox.synthesis.pipeline import OPTIONAL_STAGES

    table = stage_table(PRESETS["smoke"])
    assert tuple(s.name for s in table) == STAGES + OPTIONAL_STAGES
    for i, stage in enumerate(table):
        assert set(stage.inputs) <= {s.name for s in table[:i]}, stage.name
        assert stage.features or stage.name == "adversary_br", stage.name  # adversary_br copies the adversary


def test_missing_inputs_are_named_before_any_stage_runs(tmp_path):
    work = tmp_path / "work"
    with pytest.raises(ValueError, match=r"stage fallback needs value: it is not among the stages of this run") as e:
        train_all(preset="smoke", seed=3, work_dir=work, stages=("physical_value", "fallback", "adversary"),
                  progress=False)
    missing = str(e.value).splitlines()[1:]  # one line per missing input; physical_value is there
    assert len(missing) == 2 and "stage adversary needs value" in missing[1]
    assert not work.exists()  # nothing was trained, not even physical_value


def test_a_missing_feature_set_is_named_before_any_stage_runs(tmp_path):
    from toolbox.synthesis.pipeline import plan_stages

    preset = PRESETS["smoke"].derive("smoke", "", inference_score={"features": "no_such_features"})
    with pytest.raises(ValueError, match=r"stage inference_score reads the feature set 'no_such_features'"):
        train_all(preset=preset, seed=3, work_dir=tmp_path, stages=STAGES, progress=False)
    assert not (tmp_path / "value.safetensors").exists()
    sc = scenarios.get("vehicle_pedestrian")  # by default the stage is skipped, with the reason
    plan = plan_stages(sc, preset.with_seed(3))
    assert plan.stages == STAGES[:-1] and [name for name, _ in plan.skipped] == ["inference_score"]
    assert "'no_such_features'" in plan.skipped[0][1]


def test_two_stages_shipping_as_one_artifact_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"would all ship as \['adversary'\]"):
        train_all(preset="smoke", seed=3, work_dir=tmp_path, out_dir=tmp_path / "out",
                  stages=STAGES + ("adversary_br",), progress=False)


# ---- presets: one base, overrides ----------------------------------------------------------------------
def test_presets_are_the_full_preset_with_overrides():
    import dataclasses

    from toolbox.synthesis.pipeline import FULL

    assert PRESETS["full"] is FULL
    derived = FULL.derive("x", "a test", value={"width": 7}, fallback=dataclasses.replace(FULL.fallback, steps=3))
    assert derived.value == dataclasses.replace(FULL.value, width=7) and derived.fallback.steps == 3
    assert derived.physical_value == FULL.physical_value and (derived.name, derived.description) == ("x", "a test")
    with pytest.raises(ValueError, match=r"unknown stage settings \['valu'\]"):
        FULL.derive("x", "", valu={"width": 7})


def test_overrides_reach_every_stage():

    smoke = PRESETS["smoke"]
    changed = smoke.with_overrides(seed=5, width=16, depth=1, budget_scale=0.5)
    for name in ("value", "physical_value", "fallback", "physical_fallback", "adversary", "inference_score"):
        s = getattr(changed, name)
        assert (s.seed, s.width, s.depth) == (5, 16, 1), name
    assert changed.value.time_budget_s == smoke.value.time_budget_s * 0.5
    assert changed.adversary_br.time_budget_s == smoke.adversary_br.time_budget_s * 0.5
    assert changed.adversary_br.seed == 5 and changed.name == "smoke"
    # value iteration's budget is its iterations, and γ's schedule stretches with them
    full = PRESETS["full"].with_overrides(budget_scale=2.0).value
    assert (full.max_iterations, full.gamma_mid_iteration, full.gamma_end_iteration) == (578, 290, 578)
    assert changed.physical_value.max_iterations == 1  # at least one iteration
    assert dict(changed.overrides) == {"width": 16, "depth": 1, "budget_scale": 0.5}  # the seed is keyed on its own
    assert smoke.with_overrides() == smoke
    for bad in ({"width": 0}, {"depth": 1.5}, {"budget_scale": float("nan")}, {"budget_scale": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            smoke.with_overrides(**bad)


# ---- the same inputs, the same keys and networks --------------------------------------------------------
def test_shipped_cache_keys_are_recomputed_or_refused():
    """A shipped stage that records its scenario's fingerprint gets the key it recorded (where its settings are
    the current preset's); one made before the fingerprint entered the key gets another key, so a work dir
    holding it is retrained, never silently reused."""
    import dataclasses
    from pathlib import Path

    recomputed = refused = 0
    for meta_path in sorted((Path(__file__).resolve().parents[1] / "toolbox" / "artifacts").glob("*/*.json")):
        meta = json.loads(meta_path.read_text())
        if "cache_key" not in meta:
            continue
        # the recorded overrides are with_overrides' own arguments (width, depth, budget scale, time cap)
        preset = PRESETS[meta["preset"]].with_seed(meta["seed"]).with_overrides(**(meta.get("overrides") or {}))
        stage = {s.name: s for s in stage_table(preset)}[meta_path.stem]
        sc = scenarios.get(meta["scenario"])
        key = stage_key(stage.name, meta["preset"], stage.settings, meta["seed"], sc, meta["inputs"],
                        overrides=meta.get("overrides"),
                        features=feature_hashes(require(sc, Trainable, purpose="test"), stage.features))
        if "scenario_fingerprint" not in meta:
            assert key != meta["cache_key"], meta_path
            refused += 1
        elif json.loads(json.dumps(dataclasses.asdict(stage.settings))) == meta["settings"]:
            assert key == meta["cache_key"], meta_path
            recomputed += 1
    assert recomputed + refused >= 10


def test_same_seed_same_networks(tmp_path):
    """With γ by iteration and step counts (the time caps far away) nothing depends on the wall clock: two runs
    with one seed give bit-identical networks and cache keys."""
    from toolbox.networks.artifacts import network_hash

    caps = dict(time_budget_s=1e6, max_iterations=2, gamma_mid_iteration=1, gamma_end_iteration=2, evaluate_every=2,
                evaluation_trials=8)
    preset = PRESETS["smoke"].derive("smoke-capped", "", value=caps, fallback={"time_budget_s": 1e6})
    sc = scenarios.get("vehicle_pedestrian")
    runs = []
    for work in (tmp_path / "a", tmp_path / "b"):
        train_all(preset=preset, seed=2, work_dir=work, stages=("value", "fallback"), progress=False, command="t")
        metas = {s: json.loads((work / f"{s}.json").read_text()) for s in ("value", "fallback")}
        nets = {s: load_network(work / f"{s}.safetensors", sc.feature_function(m["spec"]["features"]))
                for s, m in metas.items()}
        runs.append({s: (network_hash(nets[s]), metas[s]["cache_key"]) for s in metas})
    assert runs[0] == runs[1]
    assert runs[0]["value"][1] != runs[0]["fallback"][1]

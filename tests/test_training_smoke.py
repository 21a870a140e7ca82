"""`toolbox train --preset smoke`: every stage runs, writes weights-only artifacts with metadata, and loads."""

import json

import pytest
import torch
from safetensors import safe_open

from toolbox import scenarios
from toolbox.networks.artifacts import load_network
from toolbox.synthesis.pipeline import STAGES, train_all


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

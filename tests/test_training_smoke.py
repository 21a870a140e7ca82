"""`toolbox train --preset smoke`: every stage runs, writes weights-only artifacts with metadata, and loads."""

import json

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

"""A scenario edit (dynamics, margin or prior) invalidates every cached stage and label; no edit reuses them.

The keys hash ``scenario.declaration.fingerprint()``. The declared scenario is the corridor's declaration
(`DeclaredScenario(dataclasses.replace(corridor.declaration, ...))`) with a feature map, so that it trains.
`test_without_the_fingerprint_the_edits_go_unnoticed` injects the old key (name and ``repr(parameters)``,
which is None for a declared scenario) in place of the fingerprint and shows that the check of the first test
then fails for every edit.
"""

import dataclasses
import json
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

import toolbox.synthesis.inference_score as inference_score
import toolbox.synthesis.pipeline as pipeline
from toolbox import scenarios
from toolbox.filters import SwitchFilter
from toolbox.scenarios.corridor import (CorridorFallback, CorridorParameters, CorridorPusher, CorridorValue,
                                        build_system)
from toolbox.scenarios.declaration import DeclaredScenario
from toolbox.symbolic.adapters import SingleOutput
from toolbox.synthesis.inference_score import InferenceScoreSettings, label_cache_key, train_inference_score
from toolbox.synthesis.pipeline import PRESETS, TrainingRun, stage_table, train_all

LABELS = InferenceScoreSettings(n_train=16, n_test=8, width=8, depth=1, epochs=1, batch_size=8, shard_size=16)
BASE = scenarios.get("corridor").declaration


class Trainable(DeclaredScenario):
    """A declared scenario with one feature map (gap, b(rogue), g) under the names the stages read."""

    FEATURES = ("belief_features", "physical_features", "inference_features")

    def __init__(self, declaration, *, with_belief: bool = False):
        super().__init__(declaration)
        self.FEATURES = type(self).FEATURES  # ours, also where the declared scenario sets its own
        z = ca.SX.sym("z", 4)
        (g,) = self.margin_function.call([z])
        entries = [z[0] - z[1], z[3], g] + ([z[2]] if with_belief else [])
        self._features = SingleOutput(self.lower(ca.Function("phi", [z], [ca.vertcat(*entries)])))

    def feature_function(self, name):
        if name not in self.FEATURES:
            raise ValueError(f"unknown feature set {name!r}; expected one of {self.FEATURES}")
        return self._features

    def separable_features(self, name):
        return None

    def draw_training_states(self, n, rng):
        x_o, r, b = rng.uniform(-6, 6, n), rng.uniform(-2, 2, n), rng.uniform(0, 1, n)
        return torch.as_tensor(np.column_stack([x_o + r, x_o, 1 - b, b]), dtype=self.dtype)


def _narrower_margin() -> ca.Function:
    z = ca.SX.sym("z", 4)
    return ca.Function("margin", [z], [0.8 - ca.fabs(z[0] - z[1])], ["z"], ["g"])


def _other_prior(n, rng):
    """The corridor's P_0 with b_0(rogue) ~ U[0, 0.3] instead of U[0, 0.4]."""
    x_o, r, b_rogue = rng.uniform(-5, 5, n), rng.uniform(-1, 1, n), rng.uniform(0, 0.3, n)
    theta = np.where(rng.uniform(size=n) < b_rogue, 1, 0)
    return np.column_stack([x_o + r, x_o, 1 - b_rogue, b_rogue]), theta


EDITS = {
    "dynamics": lambda: dataclasses.replace(BASE, system=build_system(CorridorParameters(dt_s=0.05))),
    "margin": lambda: dataclasses.replace(BASE, margin=_narrower_margin()),
    "prior": lambda: dataclasses.replace(BASE, draw_prior=_other_prior),
}


def cache_keys(declaration, work: Path, **scenario_options) -> dict[str, str]:
    """Every stage's key (as a run computes it, upstream hashes fixed) and the h_L label-cache key."""
    sc = Trainable(declaration, **scenario_options)
    preset = PRESETS["smoke"].with_seed(0)
    run = TrainingRun(preset=preset, seed=0, scenario=sc, trainable=sc, work=work, command="t", progress=False)
    keys = {stage.name: run.key(stage, {up: "fixed" for up in stage.inputs}) for stage in stage_table(preset)}
    flt = SwitchFilter(sc, CorridorValue(), CorridorFallback(), level=0.0)
    keys["h_L labels"] = label_cache_key(sc, flt, CorridorPusher(), LABELS)[0]
    return keys


def keys_an_edit_leaves_unchanged(edit: str, work: Path) -> list[str]:
    base, edited = cache_keys(BASE, work), cache_keys(EDITS[edit](), work)
    return sorted(k for k in base if base[k] == edited[k])


@pytest.mark.parametrize("edit", sorted(EDITS))
def test_an_edit_changes_every_stage_key_and_the_label_key(edit, tmp_path):
    assert len(cache_keys(BASE, tmp_path)) == len(stage_table(PRESETS["smoke"])) + 1
    assert keys_an_edit_leaves_unchanged(edit, tmp_path) == []


def test_an_unchanged_declaration_reuses_them(tmp_path):
    same = dataclasses.replace(BASE)  # another object, the same declaration
    assert cache_keys(same, tmp_path) == cache_keys(BASE, tmp_path)
    renamed_parameters = dataclasses.replace(BASE, parameters=CorridorParameters(dt_s=0.05))
    assert cache_keys(renamed_parameters, tmp_path) != cache_keys(BASE, tmp_path)  # the parameters are hashed


def test_a_feature_map_edit_changes_the_key_of_every_stage_that_reads_it(tmp_path):
    """A feature map the scenario defines outside its declaration is hashed into the keys of the stages that
    read it (every stage but the best-response one, which reads its warm start's); labels do not read it."""
    base, edited = cache_keys(BASE, tmp_path), cache_keys(BASE, tmp_path, with_belief=True)
    assert sorted(k for k in base if base[k] == edited[k]) == ["adversary_br", "h_L labels"]


def test_without_the_fingerprint_the_edits_go_unnoticed(tmp_path, monkeypatch):
    """The fault the keys guard against: the key of before (name and repr(parameters)) misses every edit."""
    def old_identity(scenario, fingerprint=None):
        return {"name": scenario.name, "parameters": repr(getattr(scenario, "parameters", None))}

    monkeypatch.setattr(pipeline, "scenario_identity", old_identity)
    monkeypatch.setattr(inference_score, "scenario_identity", old_identity)
    every = sorted(cache_keys(BASE, tmp_path))
    assert keys_an_edit_leaves_unchanged("dynamics", tmp_path) == every
    assert keys_an_edit_leaves_unchanged("prior", tmp_path) == every
    # the margin enters this scenario's feature map, which the stage keys hash: only those stages notice
    assert keys_an_edit_leaves_unchanged("margin", tmp_path) == ["adversary_br", "h_L labels"]


# ---- the caches themselves ----------------------------------------------------------------------------
def _tiny():
    return PRESETS["smoke"].derive("smoke", "", value={"max_iterations": 1, "gamma_mid_iteration": 1,
                                                       "gamma_end_iteration": 1, "evaluate_every": 1,
                                                       "evaluation_trials": 4, "warmup_steps": 2})


def test_a_finished_stage_is_reused_for_the_same_declaration_and_refused_after_an_edit(tmp_path):
    work = tmp_path / "work"
    train_all(preset=_tiny(), scenario=Trainable(BASE), work_dir=work, stages=("value",), progress=False)
    assert json.loads((work / "value.json").read_text())["scenario_fingerprint"] == BASE.fingerprint()
    assert train_all(preset=_tiny(), scenario=Trainable(dataclasses.replace(BASE)), work_dir=work, stages=("value",),
                     progress=False) == {}
    for edit in sorted(EDITS):
        with pytest.raises(ValueError, match=r"value.safetensors was made by other inputs .* fingerprint"):
            train_all(preset=_tiny(), scenario=Trainable(EDITS[edit]()), work_dir=work, stages=("value",),
                      progress=False)
    (work / "value.safetensors").unlink()  # the checkpoint left behind is refused after an edit too
    with pytest.raises(ValueError, match=r"checkpoint .*value.ckpt was made by other inputs"):
        train_all(preset=_tiny(), scenario=Trainable(EDITS["margin"]()), work_dir=work, stages=("value",),
                  progress=False)


def test_labels_are_reused_for_the_same_declaration_and_relabelled_after_an_edit(tmp_path, monkeypatch):
    calls = []

    def fake_label_inference(scenario, safety_filter, opponent, initial, *, shard_size, progress):
        calls.append(len(initial))
        return initial.states[:, 3] > 0.2

    monkeypatch.setattr(inference_score, "label_inference", fake_label_inference)
    cache = tmp_path / "labels.safetensors"

    def train(declaration):
        sc = Trainable(declaration)
        messages = []
        train_inference_score(sc, SwitchFilter(sc, CorridorValue(), CorridorFallback(), level=0.0), CorridorPusher(),
                              LABELS, progress=False, log=messages.append, label_cache=cache)
        return messages

    train(BASE)
    assert calls == [16, 8]
    train(dataclasses.replace(BASE))
    assert calls == [16, 8]  # reused
    for edit in sorted(EDITS):
        calls.clear()
        messages = train(EDITS[edit]())
        assert calls == [16, 8] and any("relabelling" in m and "scenario" in m for m in messages), (edit, messages)
        train(BASE)  # back to the base declaration: relabelled, since the cache now holds the edit's labels
        assert calls == [16, 8, 16, 8]

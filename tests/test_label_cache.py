"""The h_L label cache is keyed by everything that made the labels: reused only for the same inputs."""

import copy
import dataclasses

import pytest
import torch
from safetensors.torch import save_file

import toolbox.synthesis.inference_score as inference_score
from toolbox import scenarios
from toolbox.filters import SwitchFilter
from toolbox.synthesis.inference_score import InferenceScoreSettings, label_cache_key, train_inference_score

SETTINGS = InferenceScoreSettings(n_train=40, n_test=20, width=8, depth=1, epochs=1, batch_size=20, shard_size=40)


@pytest.fixture(scope="module")
def scenario():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture
def labelled(monkeypatch):
    """Replace the rollout labelling by a fast deterministic stand-in; count its calls."""
    calls = []

    def fake_label_inference(scenario, safety_filter, opponent, initial, *, shard_size, progress):
        calls.append(len(initial))
        return initial.states[:, 0] > initial.states[:, 0].median()

    monkeypatch.setattr(inference_score, "label_inference", fake_label_inference)
    return calls


def train(scenario, flt, opponent, settings, cache):
    messages = []
    train_inference_score(scenario, flt, opponent, settings, progress=False, log=messages.append, label_cache=cache)
    return messages


def test_cache_is_reused_only_for_the_inputs_that_made_it(scenario, labelled, tmp_path):
    cache = tmp_path / "labels.safetensors"
    flt = SwitchFilter(scenario, scenario.value, scenario.fallback, level=0.0)
    adversary = scenario.adversary
    train(scenario, flt, adversary, SETTINGS, cache)
    assert labelled == [40, 20] and cache.exists()  # labelled, then written
    train(scenario, flt, adversary, SETTINGS, cache)
    assert labelled == [40, 20]  # same inputs: reused

    def relabels(*, flt=flt, opponent=adversary, settings=SETTINGS, changed):
        before = len(labelled)
        messages = train(scenario, flt, opponent, settings, cache)
        assert len(labelled) == before + 2, changed
        assert any("relabelling" in m and changed in m for m in messages), messages

    relabels(settings=dataclasses.replace(SETTINGS, seed=1), changed="seed")
    relabels(settings=SETTINGS, changed="seed")  # back to seed 0: the cache now holds seed 1, so relabel again
    relabels(settings=dataclasses.replace(SETTINGS, n_train=41), changed="n_train")
    relabels(settings=SETTINGS, changed="n_train")
    relabels(flt=SwitchFilter(scenario, scenario.value, scenario.fallback, level=0.2), changed="filter")
    other = copy.deepcopy(adversary)
    with torch.no_grad():
        next(other.parameters()).add_(1e-3)  # same architecture and description, other weights
    relabels(opponent=other, changed="opponent")
    other_value = copy.deepcopy(scenario.value)
    with torch.no_grad():
        next(other_value.parameters()).mul_(1.001)
    relabels(flt=SwitchFilter(scenario, other_value, scenario.fallback, level=0.0), changed="filter")


def test_a_cache_without_a_key_is_never_trusted(scenario, labelled, tmp_path):
    cache = tmp_path / "legacy.safetensors"  # as written before the key existed: labels only
    save_file({"train": torch.ones(40, dtype=torch.uint8), "test": torch.ones(20, dtype=torch.uint8)}, str(cache))
    flt = SwitchFilter(scenario, scenario.value, scenario.fallback, level=0.0)
    messages = train(scenario, flt, scenario.adversary, SETTINGS, cache)
    assert labelled == [40, 20] and any("relabelling" in m for m in messages)


def test_key_covers_the_labelling_code_and_scenario(scenario):
    flt = SwitchFilter(scenario, scenario.value, scenario.fallback, level=0.0)
    key, description = label_cache_key(scenario, flt, scenario.adversary, SETTINGS)
    assert len(key) == 64 and key == label_cache_key(scenario, flt, scenario.adversary, SETTINGS)[0]
    assert set(description) >= {"labelling_code", "seed", "n_train", "n_test", "shard_size", "scenario", "filter",
                                "opponent"}
    assert description["filter"]["value"]["hash"] != description["filter"]["fallback"]["hash"]
    corridor = scenarios.get("corridor")
    corridor_filter = SwitchFilter(corridor, corridor.value, corridor.fallback, level=0.0)
    assert label_cache_key(corridor, corridor_filter, corridor.adversary, SETTINGS)[0] != key

"""Scenarios and their lowered twins pickle (for process pools and Ray) and compute the same numbers."""

import pickle

import torch

from toolbox import scenarios
from toolbox.rollout import NominalOpponent, rollout


def test_scenario_round_trips_through_pickle_bit_for_bit():
    sc = scenarios.get("vehicle_pedestrian")
    clone = pickle.loads(pickle.dumps(sc))
    init = sc.sample_initial_states(64, 3)
    a = rollout(sc, None, NominalOpponent(sc), init, horizon=20)
    b = rollout(clone, None, NominalOpponent(clone), init, horizon=20)
    assert torch.equal(a.safety_score, b.safety_score)
    assert torch.equal(a.inference_failed, b.inference_failed)

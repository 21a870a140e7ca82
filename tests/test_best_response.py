"""The best-response adversary (DAgger over the league): a tiny run returns its strongest held-out iterate."""

import pytest
import torch

from toolbox import scenarios
from toolbox.filters import make_filter
from toolbox.synthesis.best_response import BestResponseSettings, distillation_members, train_best_response


def test_best_response_distillation_runs_and_keeps_the_strongest_iterate():
    sc = scenarios.get("vehicle_pedestrian")
    flt = make_filter(sc, "switch", level=0.0)
    settings = BestResponseSettings(iterations=2, rollouts=6, labels=10, label_horizon=4, mpc_plans=9, mpc_pieces=2,
                                    fit_steps=20, batch_size=8, heldout=6, seed=1)
    warm = sc.adversary
    before = {k: v.clone() for k, v in warm.state_dict().items()}
    net, info = train_best_response(sc, flt, warm, settings, progress=False, log=lambda s: None)
    assert all(torch.equal(before[k], v) for k, v in warm.state_dict().items())  # the warm start is copied
    hist = info["history"]
    assert [h["iteration"] for h in hist] == [0, 1, 2] and hist[-1]["labels"] == 20
    best = min(hist, key=lambda h: (h["heldout_safe_rate"], h["heldout_mean_J"]))
    assert info["chosen_iteration"] == best["iteration"]
    assert info["heldout_safe_rate"] == best["heldout_safe_rate"] <= hist[0]["heldout_safe_rate"]
    assert sum(info["label_wins"].values()) == 20
    assert info["experts"][0] == "greedy"
    z = sc.sample_initial_states(5, 0)
    assert net(z.states, z.true_types).shape == (5, 2)
    # same seed, same result
    net2, info2 = train_best_response(sc, flt, warm, settings, progress=False, log=lambda s: None)
    assert info2["history"][1:] == [dict(h, wall_time_s=h2["wall_time_s"]) for h, h2 in zip(info["history"][1:], info2["history"][1:])]
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), net2.state_dict().values()))


def test_best_response_settings_are_validated():
    with pytest.raises(ValueError, match="labels"):
        BestResponseSettings(labels=0)
    with pytest.raises(ValueError, match="mpc_plans"):
        BestResponseSettings(mpc_plans=-1)
    sc = scenarios.get("vehicle_pedestrian")
    names = [m.name for m in distillation_members(sc, make_filter(sc, "switch"), BestResponseSettings(mpc_plans=0))]
    assert "mpc_search" not in names and names[0] == "greedy"

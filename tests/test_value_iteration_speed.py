"""Issue 9, deliverable 5: value iteration's speed-ups change nothing but the speed.

- the separable split of φ (``toolbox.symbolic.separable``) reassembles φ, and its opponent part does not read
  the ego block;
- the max–min grid with separable features equals the plain one;
- the collected rollouts' targets are the Bellman targets of the states they return;
- the deployed-filter score and the boundary-first replay behave as documented.
"""

import casadi as ca
import numpy as np
import pytest
import torch
from dataclasses import replace

from toolbox import scenarios
from toolbox.streams import generator
from toolbox.filters.maxmin import ego_candidates, minimax_grid
from toolbox.symbolic.separable import SeparableFeatures, separate
from toolbox.synthesis.value_iteration import (ValueIterationSettings, bellman_targets, collect_rollouts,
                                               evaluate_deployed, sample_replay)


@pytest.fixture(scope="module")
def sc():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def states(sc):
    return sc.sample_initial_states(64, np.random.default_rng(3)).states


def test_separate_splits_by_dependency():
    z = ca.SX.sym("z", 4)
    phi = ca.Function("phi", [z], [ca.vertcat(z[0] * z[2], z[3] ** 2, ca.sin(z[1]), z[2] + 1.0)])
    parts = separate(phi, 2)
    assert parts.pair_index == (0, 2) and parts.opponent_index == (1, 3)
    sep = SeparableFeatures(parts)
    x = torch.randn(7, 4, dtype=torch.float64)
    full = torch.stack([x[:, 0] * x[:, 2], x[:, 3] ** 2, torch.sin(x[:, 1]), x[:, 2] + 1.0], dim=-1)
    torch.testing.assert_close(sep(x), full, rtol=0, atol=1e-15)


@pytest.mark.parametrize("ego_dim", [0, 4, -1, 2.0, True])
def test_separate_refuses_a_bad_split(ego_dim):
    z = ca.SX.sym("z", 4)
    with pytest.raises(ValueError, match="ego_dim"):
        separate(ca.Function("phi", [z], [z[0] + z[3]]), ego_dim)


def test_separate_refuses_a_matrix_output():
    z = ca.SX.sym("z", 4)
    with pytest.raises(ValueError, match="column vector"):
        separate(ca.Function("phi", [z], [ca.horzcat(z, z)]), 2)


@pytest.mark.parametrize("name", ["belief_features", "physical_features"])
def test_scenario_features_reassemble_exactly(sc, states, name):
    sep = sc.separable_features(name)
    assert sep.ego_dim == 5
    torch.testing.assert_close(sep(states), sc.feature_function(name)(states), rtol=0, atol=0)
    # the opponent part does not read the car's state: moving the car changes only the pair part
    moved = states.clone()
    moved[:, :5] += 0.5
    torch.testing.assert_close(sep.opponent(moved[:, 5:]), sep.opponent(states[:, 5:]), rtol=0, atol=0)
    assert sep.opponent_dim > 0 and sep.pair_dim > 0


def test_belief_features_move_the_belief_part_out_of_the_pairs(sc):
    sep = sc.separable_features("belief_features")
    # beliefs (11), plausibility indicators (11), Û's box (4) and the scaled human position (2) read no ego state
    assert sep.opponent_dim == 28 and sep.pair_dim == 15


def test_separable_minimax_grid_equals_the_plain_one(sc, states):
    bound = sc.inferred_bound()
    with torch.no_grad():
        E = ego_candidates(sc, states)
        plain = minimax_grid(sc, sc.value, bound, states, E)
        split = minimax_grid(sc, sc.value, bound, states, E, separable=sc.separable_features("belief_features"))
    finite = torch.isfinite(plain.table)
    assert torch.equal(finite, torch.isfinite(split.table))
    torch.testing.assert_close(split.table[finite], plain.table[finite], rtol=0, atol=2e-5)
    torch.testing.assert_close(split.maxmin, plain.maxmin, rtol=0, atol=2e-5)


def test_separable_grid_refuses_a_mismatched_split(sc, states):
    z = ca.SX.sym("z", 18)
    wrong = SeparableFeatures(separate(ca.Function("phi", [z], [ca.vertcat(z[0] + z[17], z[10])]), 3))
    with pytest.raises(ValueError, match="split z after 3"):
        minimax_grid(sc, sc.value, sc.inferred_bound(), states[:2], ego_candidates(sc, states[:2]), separable=wrong)


@pytest.mark.parametrize("league_fraction", [0.0, 0.5])
def test_collected_targets_are_the_bellman_targets_of_the_collected_states(sc, league_fraction):
    """Only live rows are stepped: each returned state comes with its own Bellman target, and trajectories stop
    (deep in the failure set, or complete) instead of padding the data."""
    settings = ValueIterationSettings(rollouts=6, rollout_horizon=60, league_fraction=league_fraction)
    with torch.no_grad():
        z, y = collect_rollouts(sc, sc.value, sc.inferred_bound(), settings, generator(0, "value_data"), 0.99,
                                torch.Generator().manual_seed(0))
        again, _ = bellman_targets(sc, sc.value, sc.inferred_bound(), z, 0.99, settings.chunk_rows)
    assert z.shape[0] == y.shape[0] and 6 < z.shape[0] < 6 * 60
    torch.testing.assert_close(y, again, rtol=0, atol=1e-6)


def test_settings_refuse_bad_values():
    with pytest.raises(ValueError, match="league_fraction"):
        ValueIterationSettings(league_fraction=1.5)
    with pytest.raises(ValueError, match="boundary_oversampling"):
        ValueIterationSettings(boundary_oversampling=0.5)
    with pytest.raises(ValueError, match="boundary_band"):
        ValueIterationSettings(boundary_band=0.0)


def test_replay_sample_keeps_boundary_states_first():
    replay = torch.linspace(-3, 3, 601, dtype=torch.float32)[:, None]

    def target(z):
        return z[:, 0]

    settings = ValueIterationSettings(replay_states=50, boundary_oversampling=4.0, boundary_band=0.25)
    picked = sample_replay(replay, target, settings, np.random.default_rng(0))
    assert picked.shape == (50, 1)
    draws = replay[torch.as_tensor(np.random.default_rng(0).integers(0, 601, 200))]
    n_near = int((draws[:, 0].abs() < 0.25).sum())
    assert n_near > 0
    assert bool((picked[:min(n_near, 50), 0].abs() < 0.25).all())
    uniform = sample_replay(replay, target, replace(settings, boundary_oversampling=1.0), np.random.default_rng(0))
    torch.testing.assert_close(uniform, draws[:50])


def test_evaluate_deployed_scores_the_switch_filter_in_omega(sc):
    held = sc.sample_initial_states(12, generator(0, "value_heldout"))
    m = evaluate_deployed(sc, sc.value, sc.inferred_bound(), held)
    assert 0 < m["trials"] <= 12
    assert m["coverage_of_p0"] == pytest.approx(m["trials"] / 12)
    assert 0.0 <= m["safe_rate"] <= 1.0 and 0.0 <= m["completion_rate"] <= 1.0
    assert m["score"] == pytest.approx(m["safe_rate"] + 0.1 * m["completion_rate"])

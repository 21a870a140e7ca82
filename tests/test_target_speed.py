"""The pruned search of toolbox.synthesis.targets gives value iteration's Bellman targets bit for bit: on the 18-D
shipped scenario with its V, on a small declared system with a fresh V, along collected rollouts, through a short
training run; an unsound prune is caught; NaN goes to the full grid."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.filters.maxmin import ego_candidates
from toolbox.networks.modules import NetworkSpec, ValueNetwork
from toolbox.streams import generator
from toolbox.synthesis import targets, value_iteration
from toolbox.synthesis.targets import GridEntries, batch_targets, pruned_targets, supports_pruning
from toolbox.synthesis.value_iteration import (ValueIterationSettings, bellman_targets, collect_rollouts,
                                               shaped_margin, train_value)


@pytest.fixture(scope="module")
def shipped():
    sc = scenarios.get("vehicle_pedestrian")
    return sc, sc.value, sc.separable_features("belief_features")


@pytest.fixture(scope="module")
def declared():
    sc = scenarios.get("examples.unicycle_crossing:declaration")
    features = sc.feature_function("belief_features")
    in_dim = int(features(torch.zeros(1, sc.state_dim, dtype=sc.dtype)).shape[-1])
    torch.manual_seed(3)
    value = ValueNetwork(NetworkSpec(kind="value", features="belief_features", input_dim=in_dim, output_dim=1,
                                     width=32, depth=2), features).requires_grad_(False)
    return sc, value, sc.separable_features("belief_features")


def _states(sc, n=300):
    rng = np.random.default_rng(11)
    return torch.cat([sc.sample_initial_states(n, rng).states, sc.draw_training_states(n, rng)])


@pytest.mark.parametrize("case", ["shipped", "declared"])
@pytest.mark.parametrize("chunk_rows", [32768, 1000])  # 1000: many chunks, each with a short last block
def test_batch_targets_equal_the_full_grid_bit_for_bit(case, chunk_rows, request):
    sc, value, separable = request.getfixturevalue(case)
    assert supports_pruning(value, separable)
    z = _states(sc)
    with torch.no_grad():
        before, _ = bellman_targets(sc, value, sc.inferred_bound(), z, 0.97, chunk_rows, separable, 0.5)
        after = batch_targets(sc, value, sc.inferred_bound(), z, 0.97, chunk_rows, separable, 0.5)
    assert torch.equal(before, after)


@pytest.mark.parametrize("case", ["shipped", "declared"])
@pytest.mark.parametrize("chunk_rows", [516, 700, 2570])  # chunks whose last block is 4, 184 (12 candidates); 10
def test_every_entry_is_the_full_grids_in_any_order(case, chunk_rows, request):
    """Also the entries of a chunk's short last block (a matrix product of a few rows rounds differently)."""
    sc, value, separable = request.getfixturevalue(case)
    z = _states(sc, 100)
    ego, bound = ego_candidates(sc, z), sc.inferred_bound()
    with torch.no_grad():
        entries = GridEntries(sc, value, bound, z, ego, chunk_rows, separable)
        grid = value_iteration.minimax_grid(sc, value, bound, z, ego, chunk_rows=chunk_rows, separable=separable)
        order = torch.randperm(entries.P * entries.I, generator=torch.Generator().manual_seed(0))
        entries.compute(order[:entries.P])  # a few first, then the rest
        entries.compute(order)
    assert entries.evaluations == entries.P * entries.I
    assert torch.equal(entries.values.reshape(entries.P, entries.I), grid.table.transpose(1, 2)[entries.rows, entries.cols])


def test_the_search_evaluates_far_fewer_entries(shipped):
    sc, value, separable = shipped
    z = _states(sc)
    ego = ego_candidates(sc, z)
    with torch.no_grad():
        found = pruned_targets(sc, value, sc.inferred_bound(), z, ego, shaped_margin(sc.margin(z, check=False)),
                               0.99, 32768, separable)
    full = int(sc.inferred_bound().candidates(z)[1].sum()) * ego.shape[1]
    assert found.evaluations < full / 4


@pytest.mark.parametrize("case", ["shipped", "declared"])
@pytest.mark.parametrize("search_from", [0, targets.SEARCH_FROM_ROWS])  # 0: every step by the search
def test_collected_rollouts_equal_the_full_grids(case, search_from, request, monkeypatch):
    sc, value, separable = request.getfixturevalue(case)
    monkeypatch.setattr(targets, "SEARCH_FROM_ROWS", search_from)
    settings = ValueIterationSettings(rollouts=6, rollout_horizon=15, league_fraction=0.5)
    with torch.no_grad():
        runs = [collect_rollouts(sc, value, sc.inferred_bound(), settings, generator(5, "value_data"), 0.95,
                                 torch.Generator().manual_seed(5), separable, fast=fast) for fast in (False, True)]
    (z0, y0), (z1, y1) = runs
    assert z0.shape[0] > 20 and torch.equal(z0, z1) and torch.equal(y0, y1)


def test_an_unsound_prune_is_caught(shipped, monkeypatch):
    """A too-tight bound (a candidate ruled out while its upper bound is up to 0.05 above the floor) changes
    targets: the equality tests above would fail."""
    sc, value, separable = shipped
    z = _states(sc)
    with torch.no_grad():
        before, _ = bellman_targets(sc, value, sc.inferred_bound(), z, 0.99, 32768, separable)
        monkeypatch.setattr(targets, "_ruled_out", lambda upper, floor: upper < floor + 0.05)
        after = batch_targets(sc, value, sc.inferred_bound(), z, 0.99, 32768, separable)
    assert not torch.equal(before, after)


@pytest.mark.parametrize("search_from", [0, 10**9])  # the search; every entry
def test_a_nan_gives_the_full_grids_targets(declared, search_from, monkeypatch):
    """A NaN in some states' successors: the search sends the call to the full grid; every entry is the full grid's
    arithmetic. Either way the NaN lands where the full grid puts it."""
    sc, value, separable = declared
    monkeypatch.setattr(targets, "SEARCH_FROM_ROWS", search_from)
    z = _states(sc, 300)
    z[[3, 77], -1] = float("nan")  # a belief entry: V is NaN there, g is not
    ego = ego_candidates(sc, z)
    with torch.no_grad():
        found = pruned_targets(sc, value, sc.inferred_bound(), z, ego, shaped_margin(sc.margin(z, check=False)),
                               0.9, 32768, separable)
        before, _ = bellman_targets(sc, value, sc.inferred_bound(), z, 0.9, 32768, separable)
    assert found.grid is not None
    assert 0 < int(torch.isnan(before).sum()) < before.numel()
    assert torch.equal(torch.isnan(found.y), torch.isnan(before))
    assert torch.equal(torch.nan_to_num(found.y), torch.nan_to_num(before))


def test_a_scenario_without_separable_features_runs_the_full_grid():
    sc = scenarios.get("vehicle_pedestrian_noisy")
    assert sc.separable_features("belief_features") is None and not supports_pruning(sc.value, None)
    z = sc.sample_initial_states(40, np.random.default_rng(2)).states
    with torch.no_grad():
        assert torch.equal(bellman_targets(sc, sc.value, sc.inferred_bound(), z, 0.9, 32768)[0],
                           batch_targets(sc, sc.value, sc.inferred_bound(), z, 0.9, 32768))


def test_training_learns_the_same_weights_as_with_the_full_grid(monkeypatch):
    sc = scenarios.get("examples.unicycle_crossing:declaration")
    settings = ValueIterationSettings(width=16, depth=2, max_iterations=3, fresh_states=64, broad_states=64,
                                      replay_states=64, rollouts=4, rollout_horizon=8, fit_steps=3, batch_size=64,
                                      warmup_steps=5, target_sync_steps=2, evaluate_every=100, evaluation_trials=4,
                                      gamma_mid_iteration=2, gamma_end_iteration=3)
    after = train_value(sc, settings, progress=False, log=lambda _: None)
    full_batch, full_step = value_iteration.batch_targets, value_iteration.rollout_step
    monkeypatch.setattr(value_iteration, "batch_targets", lambda *a, **k: full_batch(*a, **k, fast=False))
    monkeypatch.setattr(value_iteration, "rollout_step", lambda *a, **k: full_step(*a, **{**k, "fast": False}))
    before = train_value(sc, replace(settings), progress=False, log=lambda _: None)
    assert after.targets == before.targets > 0
    for name, weight in before.value.state_dict().items():
        assert torch.equal(weight, after.value.state_dict()[name]), name

"""The filters' fast paths decide bit for bit as the plain computation they replace.

* The exact fallback's pruned max–min (`toolbox.filters.maxmin.maxmin_choice`, behind ``MaxMinFallback.__call__``)
  chooses the action of the full grid (``MaxMinFallback.decide``), ties, NaN values and empty opponent
  sets included, with fewer V evaluations.
"""

import pytest
import torch

from toolbox import scenarios
from toolbox.filters import MaxMinFallback, make_fallback
from toolbox.filters.maxmin import maxmin_choice, minimax_grid
from toolbox.scenarios.base import OpponentBound


@pytest.fixture(scope="module")
def sc():
    torch.set_num_threads(1)
    return scenarios.get("vehicle_pedestrian_narrow")


@pytest.fixture(scope="module")
def states(sc):
    """Starts from P_0 and the same states with the beliefs and positions shaken (many fallback situations)."""
    z = sc.sample_initial_states(96, 3).states
    g = torch.Generator().manual_seed(0)
    shaken = z.clone()
    shaken[:, :7] += 2.0 * torch.randn(shaken[:, :7].shape, generator=g, dtype=z.dtype)
    beliefs = shaken[:, 7:].clone().abs() + 0.05 * torch.rand(shaken[:, 7:].shape, generator=g, dtype=z.dtype)
    shaken[:, 7:9] = beliefs[:, :2] / beliefs[:, :2].sum(1, keepdim=True)
    shaken[:, 9:] = beliefs[:, 2:] / beliefs[:, 2:].sum(1, keepdim=True)
    return torch.cat([z, shaken])


def _same(shield: MaxMinFallback, states: torch.Tensor) -> None:
    with torch.no_grad():
        full = shield.decide(states).actions
        fast = shield(states)
    assert fast.dtype == full.dtype and fast.shape == full.shape
    assert torch.equal(fast, full), f"{int((fast != full).any(1).sum())} of {states.shape[0]} rows differ"


@pytest.mark.parametrize("physical", [False, True], ids=["belief", "physical"])
def test_pruned_maxmin_chooses_the_full_grids_action(sc, states, physical):
    shield = make_fallback(sc, physical=physical)
    _same(shield, states)
    with torch.no_grad():
        candidates = shield._candidates(states)
        choice = maxmin_choice(sc, shield.value, shield.bound, states, candidates)
        grid = minimax_grid(sc, shield.value, shield.bound, states, candidates)
    full = int(grid.opponent_mask.sum()) * candidates.shape[1]
    assert choice.evaluations < 0.6 * full  # it prunes


def test_ties_go_to_the_first_candidate(sc, states):
    """V rounded to a coarse grid: many candidates tie at the max–min; the first of them is chosen."""
    coarse = lambda s: torch.round(sc.value(s) * 4.0) / 4.0  # noqa: E731  (row-invariant, like V)
    shield = MaxMinFallback(sc, coarse, sc.inferred_bound(), sc.fallback)
    with torch.no_grad():
        worst = minimax_grid(sc, coarse, shield.bound, states, shield._candidates(states)).worst_case
    ties = (worst == worst.amax(dim=1, keepdim=True)).sum(dim=1)
    assert int((ties > 1).sum()) > 10  # the test sees ties
    _same(shield, states)


def test_nan_values_and_all_nan_rows(sc, states):
    """V is NaN on a content-defined part of the successors (some rows: everywhere): never chosen, and all-NaN
    rows fail closed to the network, as in the full grid."""
    def value(s):
        v = sc.value(s)
        nan = ((torch.frac(s[:, 2].abs() * 7.0) < 0.25) | (torch.frac(s[:, 5].abs() * 13.0) < 0.02)
               | (s[:, 0] > 70.0))  # per ego candidate, per pair, per row
        return torch.where(nan, torch.full_like(v, float("nan")), v)

    shield = MaxMinFallback(sc, value, sc.inferred_bound(), sc.fallback)
    z = states.clone()
    z[:8, 0] = 75.0  # every successor NaN on these rows
    with torch.no_grad():
        d = shield.decide(z)
        worst = minimax_grid(sc, value, shield.bound, z, shield._candidates(z)).worst_case
    some_nan = torch.isnan(worst).any(dim=1) & ~torch.isnan(worst).all(dim=1)
    assert int((d.status == 3).sum()) >= 8 and int(some_nan.sum()) > 20  # the test sees both kinds of rows
    _same(shield, z)


class _SomeEmpty(OpponentBound):
    """The inferred bound with no valid candidate on every third row."""

    def __init__(self, inner):
        self.inner = inner

    def candidates(self, states):
        cands, mask = self.inner.candidates(states)
        mask = mask.clone()
        mask[::3] = False
        return cands, mask

    def contains(self, states, actions):
        return self.inner.contains(states, actions)


def test_empty_opponent_sets_fail_closed(sc, states):
    _same(MaxMinFallback(sc, sc.value, _SomeEmpty(sc.inferred_bound()), sc.fallback), states)


def test_one_state_and_empty_batch(sc, states):
    shield = make_fallback(sc)
    with torch.no_grad():
        assert torch.equal(shield(states[5]), shield.decide(states[5:6]).actions[0])
        assert shield(states[:0]).shape == (0, sc.ego_control_dim)
    with pytest.raises(ValueError, match="states"):
        shield(states[:, :3])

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


# ---- the switch filter's early exit runs only on batches where it pays -------------------------------------------

def test_early_exit_only_from_min_rows_on_and_the_same_decisions(sc, monkeypatch):
    """Below MIN_ROWS the switch filter enumerates every row (the bound is not computed); from MIN_ROWS on it bounds
    the batch; the decisions are the same either way."""
    from toolbox.filters import SwitchFilter, make_fallback, numerics
    from toolbox.filters.early_exit import MIN_ROWS

    calls = []
    bound_rows = numerics.early_exit_rows
    monkeypatch.setattr(numerics, "early_exit_rows", lambda sc_, v, b, z, *a, **k: calls.append(z.shape[0]) or
                        bound_rows(sc_, v, b, z, *a, **k))
    z = sc.sample_initial_states(MIN_ROWS + 24, 5).states
    u = sc.task_policy(z)
    shield = make_fallback(sc)
    on = SwitchFilter(sc, sc.value, shield, level=0.1, early_exit=True)
    off = SwitchFilter(sc, sc.value, shield, level=0.1, early_exit=False)
    with torch.no_grad():
        small = on(z[:MIN_ROWS - 1], u[:MIN_ROWS - 1])
        assert calls == []
        large = on(z, u)
        assert calls == [MIN_ROWS + 24]
        reference = off(z, u)
    for kept in (small, large):
        n = kept.actions.shape[0]
        assert torch.equal(kept.actions, reference.actions[:n]) and torch.equal(kept.status, reference.status[:n])


# ---- toolbox regimes: side by side in worker processes, the same results ----------------------------------------

def _results(root):
    import hashlib
    import json
    from pathlib import Path

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in ("wall_time_s", "figures", "workers")}
        return [strip(v) for v in x] if isinstance(x, list) else x

    root = Path(root)
    found = {str(p.relative_to(root)): strip(json.loads(p.read_text())) for p in root.rglob("*.json")
             if "checkpoints" not in p.parts}
    found.update({str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*.png")})
    return found


@pytest.mark.slow
def test_regimes_side_by_side_equal_one_after_the_other(tmp_path):
    from dataclasses import replace

    from toolbox.study.case_study import StudySettings
    from toolbox.study.regimes import run_regimes

    settings = StudySettings(n=16, confidence=0.1, levels=(0.0, 0.1), rejection_samples=200, workers=1,
                             shard_size=16, comparison_n=12, baseline_search="bisection", baseline_max_steps=1)
    regimes = (("vehicle_pedestrian", "typed"), ("vehicle_pedestrian_narrow", "free"))
    lines: list[str] = []
    one = run_regimes(settings, tmp_path / "one", regimes=regimes, progress=False, log=lambda line: None)
    two = run_regimes(replace(settings, workers=2), tmp_path / "two", regimes=regimes, progress=False, log=lines.append)
    assert sum("in a worker process" in line for line in lines) == 2
    assert any("DirectCP" in line for line in lines)  # the studies' own lines, replayed
    assert list(two.studies) == list(one.studies) and two.rows == one.rows
    a, b = _results(tmp_path / "one"), _results(tmp_path / "two")
    assert len(a) == 2 * 5 + 1 and a == b  # per regime: study.json and four figures; regimes.json

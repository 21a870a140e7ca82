"""Tests of the switch filter on the corridor, whose V = 1 − |x_e − x_o| is known in closed form."""

import math

import numpy as np
import pytest
import torch

from toolbox.filters import FilterStatus, Switch, SwitchFilter
from toolbox.scenarios.corridor import CorridorScenario

F64 = torch.float64
DT = 0.1


@pytest.fixture(scope="module")
def corridor() -> CorridorScenario:
    return CorridorScenario(dtype=F64)


def corridor_states(rng, n):
    x_o = rng.uniform(-3, 3, n)
    r = rng.uniform(-1.2, 1.2, n)
    b = rng.uniform(0, 0.3, n)
    return torch.tensor(np.column_stack([x_o + r, x_o, 1 - b, b]), dtype=F64)


def closed_form_worst(states, actions, threshold=0.1):
    """min over Û's candidates of 1 − |r + dt(u_e − u_o)| = 1 − |r + dt u_e| − dt c_max (candidates ±c_max, 0)."""
    c_max = torch.where(states[:, 3] >= threshold, 2.0, 0.5).to(F64)
    return 1.0 - (states[:, 0] - states[:, 1] + DT * actions[:, 0]).abs() - DT * c_max


@pytest.mark.parametrize("level", [0.0, 0.1, 0.5])
def test_keeps_task_action_exactly_when_worst_value_reaches_level(corridor, level):
    rng = np.random.default_rng(int(level * 10))
    z = corridor_states(rng, 400)
    u = torch.tensor(rng.uniform(-1, 1, (400, 1)), dtype=F64)
    worst = closed_form_worst(z, u)
    away_from_tie = (worst - level).abs() > 1e-9
    z, u, worst = z[away_from_tie], u[away_from_tie], worst[away_from_tie]
    out = SwitchFilter(corridor, corridor.value, corridor.fallback, level=level)(z, u)
    keep = worst >= level
    assert 20 <= int(keep.sum()) <= len(keep) - 20
    assert torch.equal(out.intervened, ~keep)
    assert torch.equal(out.status, torch.where(keep, FilterStatus.TASK, FilterStatus.FALLBACK).to(torch.int8))
    assert torch.equal(out.actions[keep], u[keep])
    assert torch.equal(out.actions[~keep], corridor.fallback(z[~keep]))
    torch.testing.assert_close(out.value, worst, atol=1e-12, rtol=0)


def test_nan_value_is_an_intervention(corridor):
    value = lambda s: torch.where(s[:, 0] > 2.0, math.nan, corridor.value(s))  # noqa: E731
    z = torch.tensor([[3.0, 3.0, 0.95, 0.05], [0.0, 0.0, 0.95, 0.05]], dtype=F64)
    u = torch.zeros(2, 1, dtype=F64)
    out = SwitchFilter(corridor, value, corridor.fallback)(z, u)
    assert out.status.tolist() == [FilterStatus.NAN_VALUE, FilterStatus.TASK]
    assert out.intervened.tolist() == [True, False]
    assert math.isnan(out.value[0])
    torch.testing.assert_close(out.actions[0], corridor.fallback(z[:1])[0])


@pytest.mark.parametrize(
    "states, actions, match",
    [
        (torch.tensor([[math.nan, 0.0, 0.9, 0.1]], dtype=F64), torch.zeros(1, 1, dtype=F64), "states"),
        (torch.zeros(2, 5, dtype=F64), torch.zeros(2, 1, dtype=F64), "states"),
        (torch.zeros(2, 4, dtype=F64), torch.zeros(2, 2, dtype=F64), "task_actions"),
        (torch.zeros(2, 4, dtype=F64), torch.zeros(3, 1, dtype=F64), "task_actions"),
        (torch.zeros(2, 4, dtype=torch.int64), torch.zeros(2, 1, dtype=F64), "states"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(corridor, states, actions, match):
    with pytest.raises(ValueError, match=match):
        SwitchFilter(corridor, corridor.value, corridor.fallback)(states, actions)


@pytest.mark.parametrize("level", [math.nan, math.inf, -math.inf, "0.1", True])
def test_non_finite_level_raises(corridor, level):
    with pytest.raises(ValueError, match="level"):
        SwitchFilter(corridor, corridor.value, corridor.fallback, level=level)
    with pytest.raises(ValueError, match="level"):
        SwitchFilter(corridor, corridor.value, corridor.fallback).with_level(level)


def test_with_level_describe_and_alias(corridor):
    f = Switch(corridor, corridor.value, corridor.fallback, level=0.1)
    g = f.with_level(0.2)
    assert Switch is SwitchFilter and g.level == 0.2 and g.bound is f.bound
    assert "switch filter" in f.describe() and "δ=0.1" in f.describe()


def test_full_bound_is_more_conservative(corridor):
    """The full box D always contains rogue's ±2: never more permissive than Û."""
    rng = np.random.default_rng(7)
    z = corridor_states(rng, 300)
    u = torch.tensor(rng.uniform(-1, 1, (300, 1)), dtype=F64)
    inferred = SwitchFilter(corridor, corridor.value, corridor.fallback, level=0.1)(z, u)
    full = SwitchFilter(corridor, corridor.value, corridor.fallback, level=0.1, bound=corridor.full_bound())(z, u)
    assert (full.intervened | ~inferred.intervened).all()
    assert full.intervened.sum() > inferred.intervened.sum()

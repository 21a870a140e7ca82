"""The optimism diagnostics of a learned V (toolbox.synthesis.diagnostics) on two scenarios of different shape."""

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.synthesis.diagnostics import value_diagnostics
from toolbox.synthesis.value_iteration import shaped_margin


@pytest.fixture(scope="module", params=["vehicle_pedestrian", "corridor"])
def case(request):
    sc = scenarios.get(request.param)
    states = sc.sample_initial_states(256, np.random.default_rng(3)).states
    return sc, states


def test_the_margin_itself_is_never_above_the_margin(case):
    sc, states = case
    d = value_diagnostics(sc, lambda z: shaped_margin(sc.margin(z, check=False)), states)
    assert d.above_margin == 0.0 and d.above_margin_max == 0.0
    assert d.states == states.shape[0]


def test_an_optimistic_shift_is_caught(case):
    sc, states = case
    g_s = lambda z: shaped_margin(sc.margin(z, check=False))  # noqa: E731
    d = value_diagnostics(sc, lambda z: g_s(z) + 0.1, states)
    safe = sc.margin(states, check=False) >= 0
    assert safe.any()
    assert d.above_margin == 1.0 and d.above_margin_max == pytest.approx(0.1, abs=1e-5)


def test_a_value_that_claims_every_state_safe_is_inconsistent_where_it_fails():
    """V = +1 wherever g ≥ 0 and −1 elsewhere: V(z) ≥ 0 with a successor of V < 0 for every candidate is
    counted (a one-step target < 0), a V that is everywhere ≥ 0 never is."""
    sc = scenarios.get("corridor")
    z = sc.sample_initial_states(512, np.random.default_rng(4)).states
    always = value_diagnostics(sc, lambda s: torch.ones(s.shape[0], dtype=s.dtype), z)
    assert always.inconsistent == 0.0
    tight = value_diagnostics(sc, lambda s: torch.where(sc.margin(s, check=False) >= 0.3, 1.0, -1.0).to(s.dtype), z,
                              band=2.0)
    g = sc.margin(z, check=False)
    assert ((g >= 0.3)).any()
    assert tight.inconsistent > 0.0  # states just inside g ≥ 0.3 can be pushed below it in one step


def test_bad_input_is_refused():
    sc = scenarios.get("corridor")
    z = sc.sample_initial_states(8, np.random.default_rng(0)).states
    v = lambda s: shaped_margin(sc.margin(s, check=False))  # noqa: E731
    with pytest.raises(ValueError, match="states must be"):
        value_diagnostics(sc, v, z[:, :1])
    with pytest.raises(ValueError, match="tolerance"):
        value_diagnostics(sc, v, z, tolerance=-1.0)
    with pytest.raises(ValueError, match="band"):
        value_diagnostics(sc, v, z, band=0.0)
    with pytest.raises(ValueError, match="NaN"):
        value_diagnostics(sc, lambda s: torch.full((s.shape[0],), float("nan"), dtype=s.dtype), z)

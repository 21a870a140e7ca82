"""The exact oracle of the toolbox's Bellman operator (toolbox.synthesis.oracle) and the sign-error metrics.

On the corridor the oracle must reproduce the closed form (V of the calm game, every rogue trial lost within
the horizon, the discounting optimism the issue measured) and an independent dynamic programme in r = x_e − x_o;
on the pursuit game with a hidden drift, where the belief moves, its one-step operator must equal the toolbox's
own :func:`~toolbox.synthesis.value_iteration.bellman_targets`. The sign-error metrics must flag an injected
optimistic (pessimistic) bias, and the regression thresholds of issue 21 must reject a biased V.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from toolbox.scenarios.corridor import CorridorValue
from toolbox.synthesis.oracle import FixedTypeBound, OracleGrid, solve_oracle
from toolbox.synthesis.sign_errors import SignErrors, band_states, sign_errors, unshaped
from toolbox.synthesis.value_iteration import bellman_targets, shaped_margin

ROOT = Path(__file__).resolve().parent.parent

# issue 21's targets for the oracle games: optimistic ≤ 0.5 % on P_0 and ≤ 3 % on the boundary band,
# pessimistic ≤ 5 % on P_0
OPTIMISTIC_P0, OPTIMISTIC_BAND, PESSIMISTIC_P0 = 0.005, 0.03, 0.05


def _games():
    if "oracle_games" in sys.modules:
        return sys.modules["oracle_games"]
    spec = importlib.util.spec_from_file_location("oracle_games", ROOT / "examples" / "oracle_games.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["oracle_games"] = module
    spec.loader.exec_module(module)
    return module


def meets_targets(value, oracle, p0: torch.Tensor, band: torch.Tensor) -> tuple[bool, SignErrors, SignErrors]:
    """Issue 21's regression thresholds for a V on an oracle game."""
    on_p0 = sign_errors(value, oracle, p0)
    on_band = sign_errors(value, oracle, band)
    ok = (on_p0.optimistic_rate <= OPTIMISTIC_P0 and on_band.optimistic_rate <= OPTIMISTIC_BAND
          and on_p0.pessimistic_rate <= PESSIMISTIC_P0)
    return ok, on_p0, on_band


# ---- an independent reference: the corridor's DP in r on its 5 cm lattice --------------------------------------
def corridor_dp_in_r(opponent_speeds, gamma: float, horizon: int | None, *, extent: float = 2.5):
    """V over r = x_e − x_o ∈ 0.05 ℤ, |r| ≤ extent (V = −2 beyond |r| ≥ 2 whatever γ, so the clamp is exact):
    ego shifts 0.1 · {−1, 0, 1} (the task +1 is a grid point), opponent shifts 0.1 · the candidates."""
    h = 0.05
    r = np.round(np.arange(-extent, extent + h / 2, h), 10)
    g = 1.0 - np.abs(r)
    g_s = np.where(g >= 0, np.minimum(g, 1.0), -1.0 + np.maximum(g, -1.0))
    values, steps = g_s.copy(), 0
    while True:
        best = np.full(r.size, -np.inf)
        for a in (-0.1, 0.0, 0.1):
            worst = np.full(r.size, np.inf)
            for o in opponent_speeds:
                index = np.clip(np.round((r + a - 0.1 * o + extent) / h).astype(int), 0, r.size - 1)
                worst = np.minimum(worst, values[index])
            best = np.maximum(best, worst)
        new = (1 - gamma) * g_s + gamma * np.minimum(g_s, best)
        steps += 1
        change = np.abs(new - values).max()
        values = new
        if (horizon is not None and steps == horizon) or (horizon is None and change < 1e-13):
            return r, values


CALM = (-0.5, 0.5, 0.0)
ROGUE_PLAUSIBLE = (-2.0, 2.0, 0.0, -0.5, 0.5)  # the vertices and centres of both boxes


@pytest.fixture(scope="module")
def corridor():
    game = _games().corridor_game()
    return game, game.scenario()


@pytest.fixture(scope="module")
def corridor_undiscounted(corridor):
    """γ = 1, 12 steps to go (every rogue trial fails from 1 + 1/(dt (2 − 1)) = 11 steps), x on [−4.5, 4.5]."""
    _, sc = corridor
    eps = float(sc.default_thresholds[0])
    x = np.round(np.arange(-4.5, 4.5001, 0.05), 10)
    grid = OracleGrid(sc, [x, x], [[0.0, eps - 1e-9, eps, 1.0]])
    return solve_oracle(sc, grid, gamma=1.0, horizon=12, progress=False)


def _corridor_states(r, x_o: float, b_rogue: float) -> torch.Tensor:
    r = torch.as_tensor(r, dtype=torch.float64)
    return torch.stack([x_o + r, torch.full_like(r, x_o), torch.full_like(r, 1 - b_rogue),
                        torch.full_like(r, b_rogue)], -1)


def test_corridor_calm_game_is_the_closed_form(corridor_undiscounted):
    """b(rogue) < ε: V = 1 − max(|r|, 0.1) (V ≥ 0 on all of |r| ≤ 1: a calm trial never fails), on and between
    the lattice's nodes (V is piecewise linear with kinks on it)."""
    o = corridor_undiscounted
    r = torch.linspace(-1.0, 1.0, 401, dtype=torch.float64)
    for x_o, b in ((0.0, 0.0), (0.3, 0.05), (-0.5, 0.0999)):
        z = _corridor_states(r, x_o, b)
        assert bool((o.edge_depth(z) >= o.iterations).all())
        expected = 1.0 - torch.clamp(r.abs(), min=0.1)
        assert torch.allclose(o(z), expected, atol=1e-9), (o(z) - expected).abs().max()


def test_corridor_rogue_plausible_is_lost_within_the_horizon(corridor_undiscounted):
    """b(rogue) ≥ ε: V_12 < 0 on |r| ≤ 1 (every rogue trial fails), equal to the DP in r, and to the closed form
    g_s(|r| + 0.1 T) where |r| ≥ 0.1 (the gap grows by dt (2 − 1) per step)."""
    o = corridor_undiscounted
    r_ref, v_ref = corridor_dp_in_r(ROGUE_PLAUSIBLE, 1.0, 12)
    inside = np.abs(r_ref) <= 1.0 + 1e-12
    for b in (0.1, 0.4, 0.9):
        z = _corridor_states(r_ref[inside], 0.2, b)
        v = o(z)
        assert bool((v < 0).all())
        assert np.allclose(v.numpy(), v_ref[inside], atol=1e-9)
        far = torch.as_tensor(np.abs(r_ref[inside]) >= 0.1 - 1e-12)
        closed = shaped_margin(1.0 - (z[far, 0] - z[far, 1]).abs() - 0.1 * 12)
        assert torch.allclose(v[far], closed, atol=1e-9)


def test_corridor_discounting_is_optimistic(corridor):
    """At γ = 0.8 with rogue plausible the fixed point is ≥ 0 exactly on |r| ≤ 0.4, where the true (γ = 1) value
    is negative: the optimism of discounting that issue 21 measured. Equal to the DP in r."""
    _, sc = corridor
    eps = float(sc.default_thresholds[0])
    x = np.round(np.arange(-6.0, 6.0001, 0.05), 10)
    grid = OracleGrid(sc, [x, x], [[eps, 1.0]])
    o = solve_oracle(sc, grid, gamma=0.8, progress=False)
    assert o.converged
    r_ref, v_ref = corridor_dp_in_r(ROGUE_PLAUSIBLE, 0.8, None)
    inside = np.abs(r_ref) <= 1.0 + 1e-12
    z = _corridor_states(r_ref[inside], 0.0, 0.4)
    assert float(o.edge_error_bound(z).max()) == 0.0
    v = o(z).numpy()
    assert np.allclose(v, v_ref[inside], atol=1e-9)
    safe_r = np.abs(r_ref[inside][v >= 0])
    assert np.isclose(safe_r.max(), 0.4) and (v >= 0).sum() == 17  # r ∈ {−0.4, …, 0.4}


def test_corridor_closed_form_value_is_optimistic_on_p0(corridor, corridor_undiscounted):
    """The corridor's own V = 1 − |r| is the calm game's value: on P_0 it is wrong exactly where rogue is
    plausible, so its optimistic rate is P(b(rogue) ≥ ε) = 1 − ε / b_max = 75 % (the docstring's "every failure
    is a value-model error"), and it fails the issue's thresholds."""
    _, sc = corridor
    z = sc.sample_initial_states(12000, 0).states
    eps, b_max = float(sc.default_thresholds[0]), 0.4
    plausible = z[:, 3] >= eps
    assert abs(float(plausible.double().mean()) - (1 - eps / b_max)) < 4 * np.sqrt(0.75 * 0.25 / 12000)
    z = z[corridor_undiscounted.edge_depth(z) >= corridor_undiscounted.iterations]  # x_o far enough from the edge
    assert z.shape[0] > 4000
    corridor_value = lambda s: CorridorValue()(s.float()).double()
    # between the nodes, within a cell of the jump of g_s at |r| = 1, the interpolated sign is not decided
    straddles = corridor_undiscounted.straddles(z)
    assert 0 < float(straddles.double().mean()) < 0.1
    errors = sign_errors(corridor_value, corridor_undiscounted, z, tolerance=torch.where(straddles, np.inf, 0.0))
    assert errors.decided == int((~straddles).sum())
    assert errors.pessimistic == 0 and errors.optimistic == int(((z[:, 3] >= eps) & ~straddles).sum())
    ok, _, _ = meets_targets(corridor_value, corridor_undiscounted, z, z)
    assert not ok


def test_oracle_reads_the_fixed_type_subgame(corridor):
    """A FixedTypeBound gives the physical subgame of one type: calm alone is the calm game at every belief."""
    _, sc = corridor
    x = np.round(np.arange(-3.0, 3.0001, 0.05), 10)
    grid = OracleGrid(sc, [x, x])  # no belief axis
    o = solve_oracle(sc, grid, horizon=8, bound=FixedTypeBound(sc, 0), progress=False)
    r = torch.linspace(-1.0, 1.0, 41, dtype=torch.float64)
    z = _corridor_states(r, 0.0, 0.5)  # rogue plausible, but the bound is the calm box
    assert torch.allclose(o(z), 1.0 - torch.clamp(r.abs(), min=0.1), atol=1e-9)


# ---- the pursuit with a hidden drift: the belief moves ---------------------------------------------------------
@pytest.fixture(scope="module")
def pursuit():
    game = _games().pursuit_game()
    sc = game.scenario()
    return game, sc, game.solve(sc, progress=False)


def test_pursuit_belief_moves_and_changes_the_value(pursuit):
    """The opponent's candidates move b(right) (by one log-odds unit per m/s), the grid holds the successors on
    its lattice, and V differs between the beliefs that prune a type."""
    game, sc, o = pursuit
    z = torch.tensor([[0.0, 0.0, 0.5, 0.5]], dtype=torch.float64)
    cands, mask = sc.inferred_bound().candidates(z)
    succ = sc.opponent_successors(z.expand(cands.shape[1], -1), cands[0])
    logit = torch.log(succ[:, 2] / succ[:, 1])
    assert torch.allclose(logit, cands[0, :, 0], atol=1e-9) and bool(mask.all())
    beliefs = o.grid.axes[2]
    assert bool((torch.isclose(succ[:, 2:3], beliefs[None, :], atol=1e-12, rtol=0).any(1)).all())
    left_known = torch.tensor([[-0.6, 0.0, 1 - beliefs[10], beliefs[10]]], dtype=torch.float64)  # b(right) ≈ 4e-6
    both = torch.tensor([[-0.6, 0.0, 0.5, 0.5]], dtype=torch.float64)
    assert float(o(left_known)) >= 0 > float(o(both))  # the right drift escapes the ego's right side


def test_pursuit_oracle_is_exact_on_p0(pursuit):
    """P_0 lies on the grid's lattices and its values are free of the grid's edge; some of it is lost, some not."""
    game, sc, o = pursuit
    z = sc.sample_initial_states(2000, 0).states
    assert bool((o.edge_depth(z) >= o.iterations).all())
    lost = float((o(z) < 0).double().mean())
    assert 0.2 < lost < 0.8


def test_operator_is_the_toolboxs_bellman_targets(pursuit):
    """One application of the oracle's operator at its nodes = bellman_targets with the interpolant as V_target."""
    game, sc, o = pursuit
    nodes = o.grid.states()
    pick = torch.as_tensor(np.random.default_rng(0).choice(nodes.shape[0], 3000, replace=False))
    for gamma in (1.0, 0.9):
        o.gamma = gamma
        mine = o.apply()[pick]
        theirs, _ = bellman_targets(sc, o, sc.inferred_bound(), nodes[pick], gamma, chunk_rows=32768)
        assert torch.allclose(mine, theirs, atol=1e-9), (mine - theirs).abs().max()
    o.gamma = 1.0


# ---- sign errors -----------------------------------------------------------------------------------------------
def test_sign_errors_flag_injected_biases(pursuit):
    """V* passes the issue's thresholds; V* with its margin raised by 0.05 (an optimistic bias) trips the
    optimistic ones, lowered by 0.2 the pessimistic one."""
    game, sc, o = pursuit
    p0 = sc.sample_initial_states(2000, 1).states
    nodes = o.grid.states()
    nodes = nodes[o.edge_depth(nodes) >= o.iterations]
    band = nodes[unshaped(o(nodes)).abs() < 0.1]
    assert band.shape[0] > 500 and bool((o(band) < 0).any()) and bool((o(band) >= 0).any())
    ok, on_p0, on_band = meets_targets(o, o, p0, band)
    assert ok and on_p0.optimistic == on_p0.pessimistic == on_band.optimistic == 0
    ok, on_p0, on_band = meets_targets(lambda z: shaped_margin(unshaped(o(z)) + 0.05), o, p0, band)
    assert not ok and on_band.optimistic_rate > OPTIMISTIC_BAND and on_band.pessimistic == 0
    ok, on_p0, on_band = meets_targets(lambda z: shaped_margin(unshaped(o(z)) - 0.2), o, p0, band)
    assert not ok and on_p0.pessimistic_rate > PESSIMISTIC_P0 and on_band.optimistic == 0


def test_sign_errors_counts_and_tolerance():
    states = torch.zeros(6, 2)
    truth = torch.tensor([-1.0, -0.01, 0.0, 0.5, 1.0, -0.5])
    value = torch.tensor([0.2, 0.0, -0.1, -0.2, 1.0, -1.0])
    e = sign_errors(value, truth, states)
    assert (e.states, e.decided, e.optimistic, e.pessimistic) == (6, 6, 2, 2)
    assert e.optimistic_rate == pytest.approx(2 / 6)
    e = sign_errors(value, truth, states, tolerance=0.02)  # −0.01 and 0.0 undecided
    assert (e.decided, e.optimistic, e.pessimistic) == (4, 1, 1)
    e = sign_errors(value, truth, states, band=0.6)  # unshaped: −1 → 0, −0.5 → 0.5, −0.01 → 0.99
    assert (e.states, e.optimistic, e.pessimistic) == (4, 1, 2)
    e = sign_errors(value, truth, states, level=0.5)
    assert (e.optimistic, e.pessimistic) == (0, 2)
    assert "optimistic" in str(e) and set(e.as_dict()) >= {"optimistic_rate", "pessimistic_rate"}


def test_band_states_rejection():
    oracle = lambda z: z[:, 0]
    draw = lambda n, rng: torch.as_tensor(rng.uniform(-0.5, 1, (n, 2)))
    z = band_states(oracle, draw, 100, 0.05, np.random.default_rng(0))
    assert z.shape == (100, 2) and bool(((z[:, 0] >= 0) & (z[:, 0] < 0.05)).all())
    with pytest.raises(ValueError, match="widen"):
        band_states(oracle, draw, 10, 1e-12, np.random.default_rng(0), max_draws=5000)


# ---- bad input -------------------------------------------------------------------------------------------------
def test_bad_input(corridor):
    _, sc = corridor
    x = [-1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="one axis per physical coordinate"):
        OracleGrid(sc, [x])
    with pytest.raises(ValueError, match="strictly increasing"):
        OracleGrid(sc, [x, [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match=r"belief\[0\] nodes must lie in \[0, 1\]"):
        OracleGrid(sc, [x, x], [[0.0, 1.5]])
    with pytest.raises(ValueError, match="one axis per hypothesis family"):
        OracleGrid(sc, [x, x], [[0.0, 1.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="fixed_belief"):
        OracleGrid(sc, [x, x], fixed_belief=[1.0])
    grid = OracleGrid(sc, [x, x], [[0.0, 1.0]])
    for kwargs, match in (({"gamma": 0.0}, "gamma"), ({"gamma": 1.5}, "gamma"), ({"horizon": -1}, "horizon"),
                          ({"outside": "wrap"}, "outside"), ({"bound": "box"}, "bound"),
                          ({"bound": "full", "thresholds": (0.2,)}, "thresholds"), ({"tolerance": -1.0}, "tolerance")):
        with pytest.raises(ValueError, match=match):
            solve_oracle(sc, grid, progress=False, **kwargs)
    with pytest.raises(ValueError, match="same scenario"):
        solve_oracle(_games().pursuit_game().scenario(), grid, progress=False)
    with pytest.raises(ValueError, match="type_index"):
        FixedTypeBound(sc, 2)
    with pytest.raises(ValueError, match="one value per state"):
        sign_errors(torch.zeros(3), torch.zeros(4), torch.zeros(4, 4))
    with pytest.raises(ValueError, match="NaN"):
        sign_errors(torch.tensor([float("nan")]), torch.zeros(1), torch.zeros(1, 4))
    with pytest.raises(ValueError, match=r"\(B, n\)"):
        sign_errors(torch.zeros(3), torch.zeros(3), torch.zeros(3))


def test_outside_brackets_the_clamp(corridor):
    """Leaving the box worth −2 (fail) is a lower bound of the clamped and the margin values on a box too small
    for the horizon; where the edge never entered, all three agree."""
    _, sc = corridor
    x = np.round(np.arange(-1.5, 1.5001, 0.05), 10)
    grid = OracleGrid(sc, [x, x], [[0.0, 0.09, 0.1, 1.0]])
    values = {out: solve_oracle(sc, grid, horizon=12, outside=out, progress=False) for out in ("fail", "clamp",
                                                                                                "margin")}
    nodes = grid.states()
    lo, mid, hi = (values[k](nodes) for k in ("fail", "clamp", "margin"))
    assert bool((lo <= mid + 1e-12).all()) and bool((lo <= hi + 1e-12).all()) and bool((lo < hi).any())
    free = values["clamp"].edge_depth(nodes) >= 12
    assert bool(free.any()) and torch.allclose(lo[free], hi[free]) and torch.allclose(mid[free], hi[free])

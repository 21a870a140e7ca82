"""The oracle's physical subgames against a continuous-time HJI solver (hj_reachability, the ``oracle`` extra).

The pursuit game with the drift type fixed (:class:`~toolbox.synthesis.oracle.FixedTypeBound`) is a 2-D game in
(x_e, x_o); its continuous-time counterpart ẋ = (F(x, u) − x) / dt, read from the declaration's lowered steps,
is solved by hj_reachability on the same nodes for the same time T·dt, with the reachable-tube postprocessor
(V = min over time of g). The discrete max–min (ego first, over the candidate sets) and the continuous game
differ by the time step: the tolerance is one step of the relative motion, dt (|u_e| + |u_o|)max = 0.25 m.
Skipped without the extra: ``pip install -e .[oracle]`` (or PYTHONPATH with a target holding hj-reachability and
jax).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

hj = pytest.importorskip("hj_reachability")
jnp = pytest.importorskip("jax.numpy")

from toolbox.synthesis.oracle import FixedTypeBound, OracleGrid, solve_oracle  # noqa: E402
from toolbox.synthesis.sign_errors import unshaped  # noqa: E402

from test_oracle import _games  # noqa: E402


def _continuous_linear_model(sc):
    """ẋ = B u_e + D u_o from the lowered discrete steps, (F − x)/dt, checked to be affine and drift-free."""
    dt = sc.dt_s
    x = torch.tensor([[0.3, -0.2, 0.5, 0.5]], dtype=torch.float64)
    ego = lambda u: (sc.ego_successors(x, torch.tensor([[u]], dtype=torch.float64)) - x[:, :1]) / dt
    opp = lambda u: (sc.opponent_successors(x, torch.tensor([[u]], dtype=torch.float64))[:, :1] - x[:, 1:2]) / dt
    b, d = float(ego(1.0) - ego(0.0)), float(opp(1.0) - opp(0.0))
    assert abs(float(ego(0.0))) < 1e-12 and abs(float(opp(0.0))) < 1e-12
    assert abs(float(ego(-0.7)) + 0.7 * b) < 1e-12 and abs(float(opp(0.4)) - 0.4 * d) < 1e-12
    return b, d


@pytest.mark.parametrize("type_index", [0, 1])
def test_pursuit_subgame_matches_hj_reachability(type_index):
    game = _games().pursuit_game()
    sc = game.scenario()
    T, dt = game.horizon, sc.dt_s
    b, d = _continuous_linear_model(sc)
    low, high = sc.true_type_box(torch.zeros(1, 4, dtype=torch.float64), torch.tensor([type_index]))
    e_lo, e_hi = float(sc.ego_control_low[0]), float(sc.ego_control_high[0])

    class Pursuit(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self):
            super().__init__(control_mode="max", disturbance_mode="min",
                             control_space=hj.sets.Box(jnp.array([e_lo]), jnp.array([e_hi])),
                             disturbance_space=hj.sets.Box(jnp.array([float(low[0, 0])]),
                                                           jnp.array([float(high[0, 0])])))

        def open_loop_dynamics(self, state, time):
            return jnp.zeros(2)

        def control_jacobian(self, state, time):
            return jnp.array([[b], [0.0]])

        def disturbance_jacobian(self, state, time):
            return jnp.array([[0.0], [d]])

    x = np.round(np.arange(-2.6, 2.6001, 0.05), 10)
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(hj.sets.Box(np.array([-2.6, -2.6]),
                                                                               np.array([2.6, 2.6])), (x.size, x.size))
    nodes = torch.as_tensor(np.stack(np.meshgrid(x, x, indexing="ij"), -1).reshape(-1, 2))
    z = torch.cat([nodes, torch.full((nodes.shape[0], 2), 0.5, dtype=torch.float64)], 1)
    g = sc.margin(z).reshape(x.size, x.size).numpy()
    settings = hj.SolverSettings.with_accuracy("high", hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    values = hj.solve(settings, Pursuit(), grid, np.linspace(0.0, -T * dt, T + 1), jnp.array(g), progress_bar=False)
    v_hj = np.asarray(values[-1]).reshape(-1)

    oracle = solve_oracle(sc, OracleGrid(sc, [x, x]), horizon=T, bound=FixedTypeBound(sc, type_index),
                          progress=False)
    v_oracle = unshaped(oracle(z)).numpy()
    # the states of P_0's support whose oracle value the edge never entered, and away from hj's own edge
    keep = ((oracle.edge_depth(z) >= T) & (z[:, 0] - z[:, 1]).abs().le(1.0) & z[:, 1].abs().le(0.5)).numpy()
    assert keep.sum() > 500
    gap = np.abs(v_oracle[keep] - np.maximum(v_hj[keep], -1.0))
    tolerance = dt * (max(abs(e_lo), abs(e_hi)) + max(abs(float(low)), abs(float(high))))
    print(f"type {type_index}: max |V_oracle − V_hj| = {gap.max():.4f} (mean {gap.mean():.4f}) on {keep.sum()} "
          f"nodes; tolerance {tolerance:.3f}")
    assert gap.max() <= tolerance
    sign = (v_oracle[keep] >= 0) != (v_hj[keep] >= 0)
    near = np.abs(v_hj[keep]) < tolerance
    assert not bool((sign & ~near).any())  # the signs differ only within the tolerance of the boundary

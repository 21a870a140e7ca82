"""Opponent-set refinement (toolbox.filters.refinement): the check finds values below every vertex of a box."""

import numpy as np
import pytest
import torch

import toolbox.scenarios as scenarios
from toolbox.filters import FilterStatus, QPFilter, SwitchFilter, worst_successor_value
from toolbox.filters.refinement import refine_worst

F64 = torch.float64
DT = 0.1
LOW, HIGH = -0.5, 0.5


class _BoxBound:
    """One box [−0.5, 0.5]² at every state: its vertices and centre as candidates, and the box itself."""

    def candidates(self, states):
        points = torch.tensor([[LOW, LOW], [LOW, HIGH], [HIGH, LOW], [HIGH, HIGH], [0.0, 0.0]], dtype=states.dtype)
        return points.expand(states.shape[0], 5, 2), torch.ones(states.shape[0], 5, dtype=torch.bool)

    def boxes(self, states):
        B = states.shape[0]
        low = torch.full((B, 1, 2), LOW, dtype=states.dtype)
        return low, -low, torch.ones(B, 1, dtype=torch.bool)

    def contains(self, states, actions):
        return ((actions >= LOW) & (actions <= HIGH)).all(dim=-1)

    def describe(self):
        return "[-0.5, 0.5]^2"


class Planar:
    """z = (p_e, p_o), p' = p + dt u; the ego box [−1, 1]²."""

    state_dim, ego_control_dim = 4, 2
    ego_control_low = torch.tensor([-1.0, -1.0], dtype=F64)
    ego_control_high = torch.tensor([1.0, 1.0], dtype=F64)

    def inferred_bound(self):
        return _BoxBound()

    def successors(self, states, ego_actions, opponent_actions, *, check=True):
        K = opponent_actions.shape[1]
        ego = states[:, None, :2] + DT * ego_actions[:, None, :]
        opponent = states[:, None, 2:] + DT * opponent_actions
        return torch.cat([ego.expand(-1, K, -1), opponent], dim=-1)


def squared_distance(states):
    """V = ‖p_e − p_o‖²: its minimum over the opponent's box is where p_o' comes closest to p_e'."""
    return ((states[:, :2] - states[:, 2:]) ** 2).sum(1)


def brake(states):
    return torch.zeros(states.shape[0], 2, dtype=states.dtype)


# p_e − p_o = (0.02, 0.08): p_o' = p_o + dt u_o is closest to p_e at u_o = (0.2, 0.5), on the edge u_o,2 = 0.5
EDGE_STATE = torch.tensor([[0.02, 0.08, 0.0, 0.0]], dtype=F64)
EDGE_MINIMUM = 0.03 ** 2  # V at (0.2, 0.5); every vertex and the centre give ≥ 0.03² + 0.03² = 0.0018


def test_a_point_on_an_edge_below_every_vertex_is_found():
    u = torch.zeros(1, 2, dtype=F64)
    vertices = worst_successor_value(Planar(), squared_distance, _BoxBound(), EDGE_STATE, u)
    torch.testing.assert_close(vertices, torch.tensor([0.0018], dtype=F64))
    refined = refine_worst(Planar(), squared_distance, _BoxBound(), EDGE_STATE, u, steps=8)
    assert EDGE_MINIMUM <= float(refined.value[0]) < EDGE_MINIMUM + 1e-5  # in the box: never below the true min
    assert float(refined.opponent[0, 1]) == HIGH and LOW < float(refined.opponent[0, 0]) < HIGH  # on the edge
    assert bool(_BoxBound().contains(EDGE_STATE, refined.opponent).all())
    with_refinement = worst_successor_value(Planar(), squared_distance, _BoxBound(), EDGE_STATE, u, refine_steps=8)
    torch.testing.assert_close(with_refinement, refined.value)


@pytest.mark.parametrize("kind", ["switch", "qp"])
def test_refinement_turns_a_kept_action_into_an_intervention(kind):
    """At δ between the edge minimum and the vertices' minimum, the vertex check keeps the task action."""
    u = torch.zeros(1, 2, dtype=F64)
    make = SwitchFilter if kind == "switch" else QPFilter
    vertex = make(Planar(), squared_distance, brake, level=0.0012, refine_steps=0)(EDGE_STATE, u)
    refined = make(Planar(), squared_distance, brake, level=0.0012, refine_steps=4)(EDGE_STATE, u)
    assert vertex.status.tolist() == [FilterStatus.TASK]
    assert refined.intervened.tolist() == [True] and refined.status.tolist() != [FilterStatus.TASK]
    if kind == "switch":
        assert refined.status.tolist() == [FilterStatus.FALLBACK] and float(refined.value[0]) < 0.0012


def test_refinement_never_raises_the_value_and_zero_steps_is_the_vertex_check():
    rng = np.random.default_rng(0)
    p_o = rng.uniform(-1, 1, (200, 2))
    z = torch.tensor(np.column_stack([p_o + rng.uniform(-0.1, 0.1, (200, 2)), p_o]), dtype=F64)
    u = torch.tensor(rng.uniform(-1, 1, (200, 2)), dtype=F64)
    vertices = worst_successor_value(Planar(), squared_distance, _BoxBound(), z, u)
    refined = worst_successor_value(Planar(), squared_distance, _BoxBound(), z, u, refine_steps=6)
    assert (refined <= vertices).all() and (refined < vertices - 1e-6).sum() >= 20
    # the true minimum over the box: p_o' = p_o + dt u_o closest to p_e'
    target = ((z[:, :2] + DT * u - z[:, 2:]) / DT).clamp(LOW, HIGH)
    exact = ((z[:, :2] + DT * u - z[:, 2:] - DT * target) ** 2).sum(1)
    assert (refined >= exact - 1e-12).all()
    zero = refine_worst(Planar(), squared_distance, _BoxBound(), z, u, steps=0).value
    vertex_only = worst_successor_value(Planar(), squared_distance, _BoxBound(), z, u)
    assert (zero >= vertex_only - 1e-15).all()  # the 4 vertices, without the centre


def test_bad_refine_steps_and_bounds_without_boxes_raise():
    class NoBoxes(_BoxBound):
        boxes = None

    with pytest.raises(ValueError, match="refine_steps"):
        SwitchFilter(Planar(), squared_distance, brake, refine_steps=-1)
    with pytest.raises(ValueError, match="refine_steps"):
        SwitchFilter(Planar(), squared_distance, brake, refine_steps=1.5)
    f = SwitchFilter(Planar(), squared_distance, brake, bound=NoBoxes(), refine_steps=2)
    with pytest.raises(ValueError, match="union of boxes"):
        f(EDGE_STATE, torch.zeros(1, 2, dtype=F64))
    assert "refine_steps=2" in f.describe() and f.with_level(0.3).refine_steps == 2


# ---- the 18-D scenario ----------------------------------------------------------------------------------
def test_vehicle_pedestrian_edge_point_below_every_vertex_changes_the_switch_decision():
    """Shipped networks: at some P_0 states the minimum over a type box is on its edge, below every candidate
    (the largest gap of 2000 states, seed 0, was 0.026 with the first release's networks, 0.0099 with the second's
    and is 0.0049 with the third's)."""
    sc = scenarios.get("vehicle_pedestrian")
    states = sc.sample_initial_states(2000, 0).states
    task = sc.task_policy(states)
    bound = sc.inferred_bound()
    vertices = worst_successor_value(sc, sc.value, bound, states, task)
    refined_all = refine_worst(sc, sc.value, bound, states, task, steps=4)
    assert (refined_all.value >= vertices).logical_not().sum() >= 50  # lower values exist on many states
    i = int((vertices - refined_all.value).argmax())
    z, u = states[i:i + 1], task[i:i + 1]
    refined = refine_worst(sc, sc.value, bound, z, u, steps=4)
    assert bool(bound.contains(z, refined.opponent).all())
    fraction = refined.fraction[0]
    assert bool(((fraction == 0) | (fraction == 1)).any()) and bool(((fraction > 0) & (fraction < 1)).any())  # edge
    assert float(refined.value[0]) < float(vertices[i]) - 0.002
    level = 0.5 * (float(vertices[i]) + float(refined.value[0]))
    vertex_filter = SwitchFilter(sc, sc.value, sc.fallback, level=level)
    refined_filter = SwitchFilter(sc, sc.value, sc.fallback, level=level, refine_steps=4)
    assert vertex_filter(z, u).status.tolist() == [FilterStatus.TASK]
    assert refined_filter(z, u).status.tolist() == [FilterStatus.FALLBACK]
    assert refined_filter(z[0], u[0]).status.item() == FilterStatus.FALLBACK  # the one-state call agrees


def test_the_differentiable_qp_filter_uses_the_refined_opponent_action():
    """With refinement, u_o* of the linearisation is the refined point: the differentiable path gives the
    filter's actions, and its gradient w.r.t. u_task exists."""
    rng = np.random.default_rng(3)
    z = EDGE_STATE.repeat(6, 1) + torch.tensor(rng.uniform(-0.01, 0.01, (6, 4)), dtype=F64)
    u = torch.tensor(rng.uniform(-0.3, 0.3, (6, 2)), dtype=F64)
    f = QPFilter(Planar(), squared_distance, brake, level=0.0012, refine_steps=4)
    out = f(z, u)
    projected = out.status == FilterStatus.PROJECTED
    assert projected.sum() >= 2
    vertex_only = QPFilter(Planar(), squared_distance, brake, level=0.0012)(z, u)
    assert (vertex_only.status[projected] == FilterStatus.TASK).all()  # only refinement finds these
    u_ = u.clone().requires_grad_()
    actions = f.differentiable(z, u_)
    torch.testing.assert_close(actions.detach(), out.actions, atol=1e-12, rtol=0)
    (gradient,) = torch.autograd.grad(actions.sum(), u_)
    assert torch.isfinite(gradient).all()

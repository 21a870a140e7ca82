"""Tests of the QP safety filter: backends agree, constraints hold, fallback paths, fast path, gradients."""

import math

import numpy as np
import pytest
import torch

from toolbox.filters import QP, FilterStatus, QPFilter, QPSolverSettings, QPStatus, solve_projection_exact
from toolbox.filters.qp_solvers import SMALL_BATCH_ROWS, solve_projection_small
from toolbox.scenarios.corridor import CorridorScenario

F64 = torch.float64
DT = 0.1


@pytest.fixture(scope="module")
def corridor() -> CorridorScenario:
    return CorridorScenario(dtype=F64)


# ---- a planar stand-in: 2-D ego control, so that projections have a direction --------------------------
class _VertexBound:
    """The 4 vertices and the centre of [−0.5, 0.5]² at every state."""

    def candidates(self, states):
        points = torch.tensor([[-0.5, -0.5], [-0.5, 0.5], [0.5, -0.5], [0.5, 0.5], [0.0, 0.0]], dtype=states.dtype)
        B = states.shape[0]
        return points.expand(B, 5, 2), torch.ones(B, 5, dtype=torch.bool)

    def describe(self):
        return "vertices of [-0.5, 0.5]^2"


class Planar:
    """z = (p_e, p_o) in R⁴, p_e' = p_e + dt u_e, p_o' = p_o + dt u_o; |u_e| ≤ 1 per axis. Smooth in u."""

    state_dim, ego_control_dim = 4, 2
    ego_control_low = torch.tensor([-1.0, -1.0], dtype=F64)
    ego_control_high = torch.tensor([1.0, 1.0], dtype=F64)

    def inferred_bound(self):
        return _VertexBound()

    def successors(self, states, ego_actions, opponent_actions, *, check=True):
        K = opponent_actions.shape[1]
        ego = states[:, None, :2] + DT * ego_actions[:, None, :]
        opponent = states[:, None, 2:] + DT * opponent_actions
        return torch.cat([ego.expand(-1, K, -1), opponent], dim=-1)


def keep_away(states, radius=0.5):
    """V = ‖p_e − p_o‖² − r²: convex in u, so a linearised step is conservative."""
    return ((states[:, :2] - states[:, 2:]) ** 2).sum(1) - radius ** 2


def stay_close(states):
    """V = 1 − ‖p_e − p_o‖²: concave in u, so a linearised step overshoots the true constraint."""
    return 1.0 - ((states[:, :2] - states[:, 2:]) ** 2).sum(1)


def away_from_opponent(states):
    d = states[:, :2] - states[:, 2:]
    return d / d.norm(dim=1, keepdim=True).clamp(min=1e-9)


def planar_states(rng, n, distance=(0.3, 0.8)):
    p_o = rng.uniform(-2, 2, (n, 2))
    angle = rng.uniform(0, 2 * np.pi, n)
    d = rng.uniform(*distance, n)
    p_e = p_o + d[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    return torch.tensor(np.column_stack([p_e, p_o]), dtype=F64)


# ---- corridor helpers ---------------------------------------------------------------------------
def corridor_states(rng, n, gap=(-1.2, 1.2)):
    x_o = rng.uniform(-3, 3, n)
    r = rng.uniform(*gap, n)
    b = rng.uniform(0, 0.3, n)
    return torch.tensor(np.column_stack([x_o + r, x_o, 1 - b, b]), dtype=F64)


def corridor_worst_speed(states, threshold=0.1):
    """Largest |u_o| among the plausible candidates: 2 if rogue is plausible, else 0.5."""
    return torch.where(states[:, 3] >= threshold, 2.0, 0.5).to(F64)


def test_backends_agree_on_a_batch(corridor):
    rng = np.random.default_rng(0)
    z = corridor_states(rng, 60, gap=(-1.0, 1.0))
    u = torch.tensor(rng.uniform(-1, 1, (60, 1)), dtype=F64)
    outs = {b: QPFilter(corridor, corridor.value, corridor.fallback, level=0.1,
                        solver=QPSolverSettings(backend=b))(z, u) for b in ("exact", "osqp", "cvxpy")}
    status = outs["exact"].status
    for s in (FilterStatus.TASK, FilterStatus.PROJECTED, FilterStatus.QP_INFEASIBLE):
        assert (status == s).sum() >= 5, s.name
    for b in ("osqp", "cvxpy"):
        assert torch.equal(outs[b].status, status)
        torch.testing.assert_close(outs[b].actions, outs["exact"].actions, atol=1e-6, rtol=0)
        torch.testing.assert_close(outs[b].value, outs["exact"].value, atol=1e-6, rtol=0)


def test_backends_agree_on_a_planar_batch():
    rng = np.random.default_rng(1)
    z = planar_states(rng, 40, distance=(0.4, 0.7))
    u = torch.tensor(rng.uniform(-1, 1, (40, 2)), dtype=F64)
    outs = [QPFilter(Planar(), keep_away, away_from_opponent, solver=QPSolverSettings(backend=b))(z, u)
            for b in ("exact", "osqp", "cvxpy")]
    assert (outs[0].status == FilterStatus.PROJECTED).sum() >= 10
    for other in outs[1:]:
        assert torch.equal(other.status, outs[0].status)
        torch.testing.assert_close(other.actions, outs[0].actions, atol=1e-6, rtol=0)


def test_projection_satisfies_linearised_constraint_and_box():
    rng = np.random.default_rng(2)
    z = planar_states(rng, 50, distance=(0.4, 0.7))
    u = torch.tensor(rng.uniform(-1.5, 1.5, (50, 2)), dtype=F64)  # some task actions outside the box
    f = QPFilter(Planar(), keep_away, away_from_opponent)
    out = f(z, u)
    problem = f.projection_problem(z, u)
    assert torch.equal(problem.rows, out.intervened.nonzero()[:, 0])
    projected = out.status[problem.rows] == FilterStatus.PROJECTED
    assert projected.sum() >= 10
    u_star = out.actions[problem.rows][projected]
    slack = (problem.a[projected] * u_star).sum(1) - problem.c[projected]
    assert (slack >= -1e-12).all()
    assert (u_star >= -1.0).all() and (u_star <= 1.0).all()
    assert (out.value[out.status == FilterStatus.PROJECTED] >= 0.0).all()  # the true check passed
    kept = (out.status == FilterStatus.TASK) | (out.status == FilterStatus.TASK_CLIPPED)
    assert (out.status == FilterStatus.TASK_CLIPPED).sum() >= 3  # kept task actions outside the box: clipped
    assert torch.equal(out.actions[kept], u[kept].clamp(-1.0, 1.0)) and not out.intervened[kept].any()


def test_only_rows_that_need_projection_reach_the_solver(corridor, monkeypatch):
    import toolbox.filters.qp as qp_module

    sizes = []
    solve = qp_module.solve_projection
    monkeypatch.setattr(qp_module, "solve_projection", lambda u_ref, *rest: sizes.append(len(u_ref)) or
                        solve(u_ref, *rest))
    z = corridor_states(np.random.default_rng(8), 40, gap=(-1.0, 1.0))
    u = torch.ones(40, 1, dtype=F64)
    out = QPFilter(corridor, corridor.value, corridor.fallback, level=0.1,
                   solver=QPSolverSettings(backend="osqp"))(z, u)
    assert sizes == [int((out.status != FilterStatus.TASK).sum())] and 0 < sizes[0] < 40


def test_task_action_kept_exactly_when_it_passes_the_check(corridor):
    rng = np.random.default_rng(3)
    z = corridor_states(rng, 200)
    u = torch.tensor(rng.uniform(-1, 1, (200, 1)), dtype=F64)
    worst = 1.0 - (z[:, 0] - z[:, 1] + DT * u[:, 0]).abs() - DT * corridor_worst_speed(z)
    ok = (worst - 0.1).abs() > 1e-9
    out = QPFilter(corridor, corridor.value, corridor.fallback, level=0.1)(z[ok], u[ok])
    keep = worst[ok] >= 0.1
    assert torch.equal(out.status == FilterStatus.TASK, keep)
    assert torch.equal(out.actions[keep], u[ok][keep])
    torch.testing.assert_close(out.value[keep], worst[ok][keep])


def test_linear_value_one_projection_lands_on_the_true_boundary(corridor):
    """V = 1 − |r| is linear in u on each side of r' = 0: u* is the closed-form largest safe action."""
    rng = np.random.default_rng(4)
    level = 0.1
    z = corridor_states(rng, 300, gap=(0.5, 0.9))
    u = torch.ones(300, 1, dtype=F64)
    out = QPFilter(corridor, corridor.value, corridor.fallback, level=level)(z, u)
    projected = out.status == FilterStatus.PROJECTED
    assert projected.sum() >= 50
    assert not (out.status == FilterStatus.QP_REJECTED).any()
    r = z[:, 0] - z[:, 1]
    u_closed = ((1.0 - level - DT * corridor_worst_speed(z)) - r) / DT  # 1 − |r + dt u| − dt c_max = δ
    torch.testing.assert_close(out.actions[projected, 0], u_closed[projected], atol=1e-9, rtol=0)
    assert (out.value[projected] >= level).all() and (out.value[projected] <= level + 1e-9).all()


def test_infeasible_qp_falls_back_and_is_counted(corridor):
    # |r| = 1.1: even u = −1 leaves 1 − |1.1 − 0.1| − 0.05 < 0
    z = torch.tensor([[1.1, 0.0, 0.95, 0.05], [-1.1, 0.0, 0.95, 0.05], [0.2, 0.0, 0.95, 0.05]], dtype=F64)
    u = torch.tensor([[1.0], [0.3], [0.0]], dtype=F64)
    out = QPFilter(corridor, corridor.value, corridor.fallback, level=0.0)(z, u)
    assert out.status.tolist() == [FilterStatus.QP_INFEASIBLE, FilterStatus.QP_INFEASIBLE, FilterStatus.TASK]
    torch.testing.assert_close(out.actions[:2], corridor.fallback(z[:2]))
    assert out.n_solver_failures == 2
    assert out.intervened.tolist() == [True, True, False]


def test_rejected_projection_falls_back_and_relinearisation_recovers():
    """V concave in u: the linearised step overshoots by dt²‖u* − ū‖², above a margin of 1e-3."""
    z = torch.tensor([[0.9, 0.0, 0.0, 0.0], [0.0, 0.9, 0.0, 0.0]], dtype=F64)
    u = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=F64)
    fallback = lambda s: -away_from_opponent(s)  # noqa: E731
    once = QPFilter(Planar(), stay_close, fallback, level=0.0, margin=1e-3, relinearisations=0)(z, u)
    assert (once.status == FilterStatus.QP_REJECTED).all()
    assert once.n_solver_failures == 2
    torch.testing.assert_close(once.actions, fallback(z))
    assert (once.value < 0).all()  # the value at the rejected u*
    again = QPFilter(Planar(), stay_close, fallback, level=0.0, margin=1e-3, relinearisations=3)(z, u)
    assert (again.status == FilterStatus.PROJECTED).all()
    assert (again.value >= 0).all() and (again.value < 1e-3).all()


def test_nan_value_is_an_intervention(corridor):
    value = lambda s: torch.where(s[:, 0] > 2.0, math.nan, corridor.value(s))  # noqa: E731
    z = torch.tensor([[3.0, 2.9, 0.95, 0.05], [0.0, 0.0, 0.95, 0.05]], dtype=F64)
    u = torch.ones(2, 1, dtype=F64)
    out = QPFilter(corridor, value, corridor.fallback)(z, u)
    assert out.status.tolist() == [FilterStatus.NAN_VALUE, FilterStatus.TASK]
    assert out.intervened.tolist() == [True, False]
    assert math.isnan(out.value[0])
    torch.testing.assert_close(out.actions[0], corridor.fallback(z[:1])[0])


@pytest.mark.parametrize(
    "states, actions, match",
    [
        (torch.tensor([[math.nan, 0.0, 0.9, 0.1]], dtype=F64), torch.ones(1, 1, dtype=F64), "states"),
        (torch.zeros(1, 3, dtype=F64), torch.ones(1, 1, dtype=F64), "states"),
        (torch.tensor([[0.0, 0.0, 0.9, 0.1]], dtype=F64), torch.ones(2, 1, dtype=F64), "task_actions"),
        (torch.tensor([[0.0, 0.0, 0.9, 0.1]], dtype=F64), torch.ones(1, 2, dtype=F64), "task_actions"),
        (torch.tensor([[0.0, 0.0, 0.9, 0.1]], dtype=F64), torch.tensor([[math.inf]], dtype=F64), "task_actions"),
    ],
)
def test_bad_inputs_raise(corridor, states, actions, match):
    with pytest.raises(ValueError, match=match):
        QPFilter(corridor, corridor.value, corridor.fallback)(states, actions)


def test_bad_settings_raise(corridor):
    with pytest.raises(ValueError, match="level"):
        QPFilter(corridor, corridor.value, corridor.fallback, level=math.inf)
    with pytest.raises(ValueError, match="relinearisations"):
        QPFilter(corridor, corridor.value, corridor.fallback, relinearisations=-1)
    with pytest.raises(ValueError, match="solver"):
        QPFilter(corridor, corridor.value, corridor.fallback, solver="osqp")
    with pytest.raises(ValueError, match="margin"):
        QPFilter(corridor, corridor.value, corridor.fallback, margin=-1.0)
    f = QPFilter(corridor, corridor.value, corridor.fallback, solver=QPSolverSettings(backend="osqp"))
    with pytest.raises(ValueError, match="exact"):
        f.differentiable(torch.zeros(1, 4, dtype=F64) + torch.tensor([0, 0, 0.9, 0.1], dtype=F64),
                         torch.ones(1, 1, dtype=F64))


def test_with_level_describe_and_alias(corridor):
    f = QP(corridor, corridor.value, corridor.fallback, level=0.1, relinearisations=2)
    g = f.with_level(0.3)
    assert QP is QPFilter and isinstance(g, QPFilter)
    assert g.level == 0.3 and g.relinearisations == 2 and g.bound is f.bound
    assert "QP filter (exact)" in f.describe() and "δ=0.1" in f.describe()


# ---- the small-batch fast path ------------------------------------------------------------------
def _random_instances(rng, B, m):
    u_ref = torch.tensor(rng.normal(0.0, 1.5, (B, m)), dtype=F64)
    a = torch.tensor(rng.normal(size=(B, m)), dtype=F64)
    a[torch.tensor(rng.random((B, m)) < 0.1)] = 0.0
    lo = torch.tensor(-rng.uniform(0.5, 1.5, m), dtype=F64)
    hi = torch.tensor(rng.uniform(0.5, 1.5, m), dtype=F64)
    phi_0 = (a * torch.clamp(u_ref, lo, hi)).sum(1)
    phi_max = torch.where(a > 0, a * hi, a * lo).sum(1)
    c = phi_0 + torch.tensor(rng.uniform(-0.5, 1.5, B), dtype=F64) * (phi_max - phi_0)
    return u_ref, a, c, lo, hi


@pytest.mark.parametrize("m", [1, 2, 3])
def test_small_batch_closed_form_matches_batched_solver(m):
    inputs = _random_instances(np.random.default_rng(10 + m), 300, m)
    small, batched = solve_projection_small(*inputs), solve_projection_exact(*inputs)
    assert torch.equal(small.status, batched.status)
    assert (small.status == QPStatus.INFEASIBLE).sum() >= 10 and (small.status == QPStatus.OPTIMAL).sum() >= 100
    torch.testing.assert_close(small.u, batched.u, atol=1e-12, rtol=0)
    torch.testing.assert_close(small.multiplier, batched.multiplier, atol=1e-9, rtol=1e-9, equal_nan=True)
    torch.testing.assert_close(small.residual, batched.residual, atol=1e-12, rtol=0)


def test_small_batch_closed_form_infinite_bounds_and_nan():
    u_ref = torch.tensor([[0.3, -2.0], [math.nan, 0.0], [0.5, 0.5]], dtype=F64)
    a = torch.tensor([[1.0, 1.0], [1.0, 0.0], [-1.0, 2.0]], dtype=F64)
    c = torch.tensor([2.5, 0.0, 0.0], dtype=F64)
    lo = torch.tensor([-math.inf, -1.0], dtype=F64)
    hi = torch.tensor([math.inf, 1.0], dtype=F64)
    small, batched = solve_projection_small(u_ref, a, c, lo, hi), solve_projection_exact(u_ref, a, c, lo, hi)
    assert torch.equal(small.status, batched.status)
    assert small.status[1] == QPStatus.NAN_INPUT
    torch.testing.assert_close(small.u, batched.u, atol=1e-12, rtol=0, equal_nan=True)


def test_filter_fast_path_matches_batched_path():
    rng = np.random.default_rng(5)
    z = planar_states(rng, 4, distance=(0.45, 0.55))
    u = torch.tensor(rng.uniform(-1, 1, (4, 2)), dtype=F64)
    f = QPFilter(Planar(), keep_away, away_from_opponent)
    repeats = SMALL_BATCH_ROWS // 4 + 2  # enough rows to leave the fast path
    small = f(z, u)
    assert (small.status == FilterStatus.PROJECTED).sum() >= 2
    large = f(z.repeat(repeats, 1), u.repeat(repeats, 1))
    torch.testing.assert_close(large.actions, small.actions.repeat(repeats, 1), atol=1e-12, rtol=0)
    assert torch.equal(large.status, small.status.repeat(repeats))


# ---- differentiability --------------------------------------------------------------------------
def _gradcheck_batch():
    """States and task actions at which every projection is strictly active and strictly inside the box."""
    z = torch.tensor([[0.55, 0.0, 0.0, 0.0], [0.0, -0.45, 0.0, 0.1], [1.0, 1.0, 1.4, 1.4], [3.0, 0.0, 0.0, 0.0]],
                     dtype=F64)
    u = torch.tensor([[-0.6, 0.3], [0.2, 0.4], [0.7, 0.5], [0.1, -0.2]], dtype=F64)
    return z, u


def test_differentiable_matches_filter_and_statuses():
    z, u = _gradcheck_batch()
    f = QPFilter(Planar(), keep_away, away_from_opponent)
    out = f(z, u)
    assert out.status.tolist() == [FilterStatus.PROJECTED] * 3 + [FilterStatus.TASK]
    problem = f.projection_problem(z, u)
    interior = (out.actions[problem.rows].abs() < 1.0 - 1e-3).all()
    assert interior
    torch.testing.assert_close(f.differentiable(z, u), out.actions, atol=1e-12, rtol=0)


def test_gradcheck_wrt_task_actions_and_states():
    z, u = _gradcheck_batch()
    f = QPFilter(Planar(), keep_away, away_from_opponent, relinearisations=0)
    assert torch.autograd.gradcheck(lambda u_, z_: f.differentiable(z_, u_), (u.requires_grad_(), z.requires_grad_()),
                                    eps=1e-6, atol=1e-7)


def test_gradcheck_wrt_value_parameter_and_relinearised_filter():
    z, u = _gradcheck_batch()

    def filtered(radius, u_):
        value = lambda s: keep_away(s, radius)  # noqa: E731
        return QPFilter(Planar(), value, away_from_opponent, relinearisations=1).differentiable(z, u_)

    radius = torch.tensor(0.5, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(filtered, (radius, u.requires_grad_()), eps=1e-6, atol=1e-7)


def test_kept_rows_pass_gradients_through(corridor):
    z = torch.tensor([[0.0, 0.0, 0.95, 0.05], [0.8, 0.0, 0.95, 0.05]], dtype=F64)
    u = torch.tensor([[0.5], [0.9]], dtype=F64, requires_grad=True)
    actions = QPFilter(corridor, corridor.value, corridor.fallback, level=0.1).differentiable(z, u)
    (grad,) = torch.autograd.grad(actions.sum(), u)
    # kept: identity; projected onto a fixed 1-D boundary: u* does not depend on u_task
    torch.testing.assert_close(grad, torch.tensor([[1.0], [0.0]], dtype=F64))


def test_make_filter_builds_the_qp_filter():
    from toolbox.filters import make_filter

    class PlanarWithNetworks(Planar):
        value = physical_value = staticmethod(keep_away)
        fallback = physical_fallback = staticmethod(away_from_opponent)

        def full_bound(self):
            return _VertexBound()

    f = make_filter(PlanarWithNetworks(), "qp", level=0.2)
    assert isinstance(f, QPFilter) and f.level == 0.2 and f.value is keep_away
    assert f.solver.backend == "exact" and f.relinearisations == 2  # the measured default (docs/reliability.md)


# ---- gradients through the candidate set (issue 11) -----------------------------------------------
class _DriftingBound:
    """The vertices and centre of [−0.5, 0.5]² + 0.3 p_o: candidates that move with the opponent's position."""

    def candidates(self, states):
        points = torch.tensor([[-0.5, -0.5], [-0.5, 0.5], [0.5, -0.5], [0.5, 0.5], [0.0, 0.0]], dtype=states.dtype)
        moved = points[None] + 0.3 * states[:, None, 2:]
        return moved, torch.ones(states.shape[0], 5, dtype=torch.bool)

    def describe(self):
        return "vertices of [-0.5, 0.5]^2 + 0.3 p_o"


def test_gradcheck_wrt_states_through_state_dependent_candidates():
    """∂u*/∂p_o includes the candidates' dependence on p_o (they were built from states.detach() before)."""
    z, u = _gradcheck_batch()
    f = QPFilter(Planar(), keep_away, away_from_opponent, bound=_DriftingBound())
    out = f(z, u)
    assert (out.status == FilterStatus.PROJECTED).sum() >= 2
    assert torch.autograd.gradcheck(lambda u_, z_: f.differentiable(z_, u_), (u.requires_grad_(), z.requires_grad_()),
                                    eps=1e-6, atol=1e-7)


def test_gradcheck_on_the_vehicle_pedestrian_scenario_in_float64():
    """∂u*/∂z (incl. the opponent position x_H, y_H) and ∂u*/∂u_task of the shipped networks, float64."""
    from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian

    from toolbox.filters import worst_successor_value

    sc = VehiclePedestrian(dtype=F64)
    pool = sc.sample_initial_states(400, 3).states
    tasks = sc.task_policy(pool)
    worst = worst_successor_value(sc, sc.value, sc.inferred_bound(), pool, tasks)
    low, high = sc.ego_control_low.to(F64), sc.ego_control_high.to(F64)
    margin = 0.05 * (high - low)
    for i in range(pool.shape[0]):  # the first state the QP projects strictly inside the box, away from switches
        states, task = pool[i:i + 1], tasks[i:i + 1]
        f = QPFilter(sc, sc.value, sc.fallback, level=float(worst[i]) + 0.02, online=False)
        out = f(states, task)
        if out.status.tolist() == [FilterStatus.PROJECTED] and bool(
                ((out.actions > low + margin) & (out.actions < high - margin)).all()):
            break
    else:
        pytest.fail("no state of the pool is projected strictly inside the control box")
    z, u = states.clone().requires_grad_(), task.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda u_, z_: f.differentiable(z_, u_), (u, z), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_relinearisation_and_float64_linearisation_are_options():
    from toolbox.filters import make_filter

    class PlanarWithNetworks(Planar):
        value = physical_value = staticmethod(keep_away)
        fallback = physical_fallback = staticmethod(away_from_opponent)

        def full_bound(self):
            return _VertexBound()

    f = make_filter(PlanarWithNetworks(), "qp", relinearisations=3, float64_linearisation=True, refine_steps=0)
    assert f.relinearisations == 3 and f.float64_linearisation and f.refine_steps == 0
    assert "relinearisations=3" in f.describe() and "float64" in f.describe()
    g = f.with_level(0.1)
    assert g.relinearisations == 3 and g.float64_linearisation
    with pytest.raises(ValueError, match="refine_steps"):
        QPFilter(Planar(), keep_away, away_from_opponent, refine_steps=-1)


def test_float64_linearisation_of_a_float32_filter_matches_a_float64_linearisation():
    """float32 states, linearisation in float64: a and c are those of the float64 filter, rounded."""
    rng = np.random.default_rng(11)
    z64 = planar_states(rng, 30, distance=(0.4, 0.7))
    u64 = torch.tensor(rng.uniform(-1, 1, (30, 2)), dtype=F64)
    z32, u32 = z64.float(), u64.float()

    class Planar32(Planar):
        ego_control_low = torch.tensor([-1.0, -1.0])
        ego_control_high = torch.tensor([1.0, 1.0])

    seen = []

    def value(s):
        seen.append(s.dtype)
        return keep_away(s)

    f32 = QPFilter(Planar32(), value, away_from_opponent, float64_linearisation=True, margin=1e-3)
    p32 = f32.projection_problem(z32, u32)
    assert torch.float64 in seen and torch.float32 in seen
    assert p32.a.dtype == torch.float32
    p64 = QPFilter(Planar(), keep_away, away_from_opponent, margin=1e-3).projection_problem(z32.double(),
                                                                                          u32.double())
    assert torch.equal(p32.rows, p64.rows) and p32.rows.numel() >= 5
    torch.testing.assert_close(p32.a, p64.a.float(), atol=0, rtol=0)
    torch.testing.assert_close(p32.c, p64.c.float(), atol=0, rtol=0)

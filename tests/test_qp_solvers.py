"""Tests of the projection-QP solvers: exact vs OSQP vs cvxpy, KKT, gradients, errors."""

import math

import numpy as np
import pytest
import torch

from toolbox.filters.qp_solvers import (
    QPSolution,
    QPSolverSettings,
    QPStatus,
    project,
    solve_projection,
    solve_projection_cvxpy,
    solve_projection_exact,
    solve_projection_osqp,
)

F64 = torch.float64


def _box_max(a, lo, hi):
    """max over the box of a·u (−c gives φ(∞))."""
    return torch.where(a > 0, a * hi, torch.where(a < 0, a * lo, 0.0)).sum(-1)


def random_instances(rng: np.random.Generator, B: int, m: int, *, infinite_hi: float = 0.0):
    """Random instances mixing inactive, active and infeasible halfspaces with active box bounds.

    Margins keep each instance ≥ 0.05 away from the feasible / infeasible switch.
    """
    u_ref = rng.normal(0.0, 1.5, (B, m))
    a = rng.normal(size=(B, m))
    a[rng.random((B, m)) < 0.05] = 0.0
    lo = -rng.uniform(0.5, 1.5, (B, m))
    hi = rng.uniform(0.5, 1.5, (B, m))
    hi[rng.random((B, m)) < infinite_hi] = np.inf
    u_ref, a, lo, hi = (torch.tensor(v, dtype=F64) for v in (u_ref, a, lo, hi))
    phi_0 = (a * torch.clamp(u_ref, lo, hi)).sum(1)
    phi_max = _box_max(a, lo, hi)
    kind = torch.tensor(rng.integers(0, 3, B))  # 0 inactive, 1 active, 2 infeasible
    gap = phi_max - phi_0
    kind = torch.where((kind == 1) & (gap < 0.1), 0, kind)
    kind = torch.where((kind == 2) & ~torch.isfinite(phi_max), 1, kind)
    finite_gap = torch.where(torch.isfinite(gap), gap, 2.0)
    U = torch.tensor(rng.uniform(0.05, 0.95, B), dtype=F64)
    c = torch.where(kind == 0, phi_0 - U, phi_0 + U * finite_gap)
    c = torch.where(kind == 2, phi_max + U, c)
    return u_ref, a, c, lo, hi


def _unique_multiplier(solution, u_ref, a, c, lo, hi):
    """(B,) where λ is unique: the halfspace is slack, or some coordinate is strictly free."""
    slack = (a * solution.u).sum(1) - c > 1e-6
    free = ((solution.u > lo + 1e-6) & (solution.u < hi - 1e-6) & (a.abs() > 1e-6)).any(1)
    return (solution.status == QPStatus.OPTIMAL) & (slack | free)


def _categories(solution, u_ref, lo, hi):
    optimal = solution.status == QPStatus.OPTIMAL
    active = optimal & (solution.multiplier > 1e-6)
    box_active = ((solution.u <= lo + 1e-9) | (solution.u >= hi - 1e-9)).any(1)
    outside = ((u_ref < lo) | (u_ref > hi)).any(1)
    return {
        "inactive, interior": optimal & ~active & ~outside,
        "inactive, box active": optimal & ~active & outside,
        "active, box inactive": active & ~box_active,
        "active, box active": active & box_active,
        "infeasible": solution.status == QPStatus.INFEASIBLE,
    }


def _assert_agree(reference: QPSolution, other: QPSolution, inputs, atol=1e-6):
    assert torch.equal(other.status, reference.status)
    assert other.n_failures == 0
    torch.testing.assert_close(other.u, reference.u, atol=atol, rtol=0.0)
    unique = _unique_multiplier(reference, *inputs)
    torch.testing.assert_close(other.multiplier[unique], reference.multiplier[unique], atol=1e-5, rtol=1e-5)
    infeasible = reference.status == QPStatus.INFEASIBLE
    assert torch.isnan(other.multiplier[infeasible]).all()


@pytest.fixture(scope="module")
def agreement_instances():
    rng = np.random.default_rng(20240611)
    return [random_instances(rng, 240, 2), random_instances(rng, 60, 3)]


def test_instances_cover_every_case(agreement_instances):
    for inputs in agreement_instances[:1]:
        solution = solve_projection_exact(*inputs)
        for name, mask in _categories(solution, inputs[0], inputs[3], inputs[4]).items():
            assert mask.sum() >= 10, name


@pytest.mark.parametrize("backend", ["osqp", "cvxpy"])
def test_backends_agree_with_exact(agreement_instances, backend):
    solver = {"osqp": solve_projection_osqp, "cvxpy": solve_projection_cvxpy}[backend]
    for inputs in agreement_instances:
        exact = solve_projection_exact(*inputs)
        other = solver(*inputs)
        assert other.backend == backend
        _assert_agree(exact, other, inputs)
        assert (other.residual[other.status == QPStatus.OPTIMAL] < 1e-7).all()


def test_backends_agree_with_infinite_bounds():
    inputs = random_instances(np.random.default_rng(3), 40, 2, infinite_hi=0.4)
    lo = inputs[3].clone()
    lo[::5, 0] = -math.inf
    inputs = (*inputs[:3], lo, inputs[4])
    exact = solve_projection_exact(*inputs)
    _assert_agree(exact, solve_projection_osqp(*inputs), inputs)
    _assert_agree(exact, solve_projection_cvxpy(*inputs), inputs)


def test_dispatch_matches_direct_calls(agreement_instances):
    inputs = tuple(t[:20] for t in agreement_instances[0])
    exact = solve_projection_exact(*inputs)
    for backend in ("exact", "osqp", "cvxpy"):
        solution = solve_projection(*inputs, QPSolverSettings(backend=backend))
        assert solution.backend == backend
        _assert_agree(exact, solution, inputs)


def test_exact_satisfies_kkt():
    u_ref, a, c, lo, hi = random_instances(np.random.default_rng(1), 4000, 2)
    solution = solve_projection_exact(u_ref, a, c, lo, hi)
    optimal = solution.status == QPStatus.OPTIMAL
    assert solution.n_failures == 0
    u, lam = solution.u[optimal], solution.multiplier[optimal]
    a_o, c_o, r_o, lo_o, hi_o = a[optimal], c[optimal], u_ref[optimal], lo[optimal], hi[optimal]
    slack = (a_o * u).sum(1) - c_o
    assert (slack >= -1e-12).all() and (u >= lo_o).all() and (u <= hi_o).all()  # primal feasibility
    assert (lam >= 0).all()  # dual feasibility
    gradient = u - r_o - lam.unsqueeze(1) * a_o  # ∇(½‖u − u_ref‖² − λ(a·u − c))
    projected = u - torch.clamp(u - gradient, lo_o, hi_o)  # stationarity projected on the box
    assert projected.abs().max() < 1e-12
    assert (lam * slack).abs().max() < 1e-12  # complementary slackness
    assert (solution.residual[optimal] < 1e-12).all()

    infeasible = solution.status == QPStatus.INFEASIBLE
    assert (_box_max(a[infeasible], lo[infeasible], hi[infeasible]) < c[infeasible]).all()
    box_max_point = torch.where(a > 0, hi, torch.where(a < 0, lo, torch.clamp(u_ref, lo, hi)))
    assert torch.equal(solution.u[infeasible], box_max_point[infeasible])


def test_exact_batched_equals_looped():
    inputs = random_instances(np.random.default_rng(2), 50, 3)
    batched = solve_projection_exact(*inputs)
    for b in range(50):
        single = solve_projection_exact(*(t[b : b + 1] for t in inputs))
        assert torch.equal(single.status, batched.status[b : b + 1])
        torch.testing.assert_close(single.u, batched.u[b : b + 1], atol=1e-15, rtol=0.0)


def test_exact_analytic_cases():
    inf = math.inf
    # no box: u = u_ref + max(0, (c − a·u_ref)/‖a‖²) a
    u_ref = torch.tensor([[0.0, 0.0], [2.0, 1.0]], dtype=F64)
    a = torch.tensor([[1.0, 1.0], [0.0, 2.0]], dtype=F64)
    c = torch.tensor([1.0, 0.0], dtype=F64)
    lo, hi = torch.full((2,), -inf, dtype=F64), torch.full((2,), inf, dtype=F64)
    solution = solve_projection_exact(u_ref, a, c, lo, hi)
    torch.testing.assert_close(solution.u, torch.tensor([[0.5, 0.5], [2.0, 1.0]], dtype=F64))
    torch.testing.assert_close(solution.multiplier, torch.tensor([0.5, 0.0], dtype=F64))
    # a = 0: feasible iff 0 >= c, and then u = clip(u_ref)
    u_ref = torch.tensor([[3.0, 0.2], [3.0, 0.2]], dtype=F64)
    a = torch.zeros(2, 2, dtype=F64)
    c = torch.tensor([-1.0, 1.0], dtype=F64)
    lo, hi = -torch.ones(2, dtype=F64), torch.ones(2, dtype=F64)
    solution = solve_projection_exact(u_ref, a, c, lo, hi)
    assert solution.status.tolist() == [QPStatus.OPTIMAL, QPStatus.INFEASIBLE]
    torch.testing.assert_close(solution.u, torch.tensor([[1.0, 0.2], [1.0, 0.2]], dtype=F64))
    # halfspace through the corner of a degenerate box lo = hi, and an empty batch
    point = torch.tensor([[0.5, -0.5]], dtype=F64)
    one = torch.ones(1, 2, dtype=F64)
    solution = solve_projection_exact(torch.zeros(1, 2, dtype=F64), one, torch.zeros(1, dtype=F64), point, point)
    assert solution.status.tolist() == [QPStatus.OPTIMAL]
    torch.testing.assert_close(solution.u, point)
    empty = solve_projection_exact(torch.zeros(0, 2), torch.zeros(0, 2), torch.zeros(0), -torch.ones(2), torch.ones(2))
    assert empty.u.shape == (0, 2) and empty.status.shape == (0,)


def _margins(solution, u_ref, a, c, lo, hi):
    """(B,) distance of each instance from an active-set switch."""
    u, lam = solution.u, solution.multiplier
    infeasible = solution.status == QPStatus.INFEASIBLE
    lam = torch.where(infeasible, 0.0, lam)
    unclipped = u_ref + lam.unsqueeze(1) * a
    at_bound = (u <= lo) | (u >= hi)
    coordinate = torch.where(at_bound, torch.maximum(lo - unclipped, unclipped - hi), torch.minimum(u - lo, hi - u))
    coordinate = torch.where(infeasible.unsqueeze(1), a.abs(), coordinate)
    halfspace = torch.where(lam > 0, lam, (a * u).sum(1) - c)
    halfspace = torch.where(infeasible, c - _box_max(a, lo, hi), halfspace)
    return torch.minimum(coordinate.amin(1), halfspace)


def _gradcheck_instances():
    inputs = random_instances(np.random.default_rng(7), 400, 2)
    solution = solve_projection_exact(*inputs)
    keep = torch.zeros(400, dtype=torch.bool)
    for mask in _categories(solution, inputs[0], inputs[3], inputs[4]).values():
        away = mask & (_margins(solution, *inputs) > 1e-3)
        keep[torch.nonzero(away).squeeze(1)[:5]] = True
    inputs = tuple(t[keep] for t in inputs)
    margins = _margins(solve_projection_exact(*inputs), *inputs)
    assert (margins > 1e-3).all() and len(margins) == 25
    return inputs


def test_gradcheck_u_ref_a_c():
    u_ref, a, c, lo, hi = (t.clone().requires_grad_(i < 3) for i, t in enumerate(_gradcheck_instances()))
    assert torch.autograd.gradcheck(lambda r, n, o: project(r, n, o, lo, hi).u, (u_ref, a, c), eps=1e-6, atol=1e-7)


def test_gradcheck_bounds():
    u_ref, a, c, lo, hi = _gradcheck_instances()
    lo, hi = lo.clone().requires_grad_(), hi.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda l, h: project(u_ref, a, c, l, h).u, (lo, hi), eps=1e-6, atol=1e-7)
    shared_lo = torch.full((2,), -0.8, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda l: project(u_ref[:8], a[:8], c[:8], l, hi[:8]).u, (shared_lo,), eps=1e-6)


def test_gradients_of_infeasible_instances_vanish_for_a_and_c():
    u_ref = torch.tensor([[0.3, 5.0]], dtype=F64, requires_grad=True)
    a = torch.tensor([[1.0, 0.0]], dtype=F64, requires_grad=True)
    c = torch.tensor([2.0], dtype=F64, requires_grad=True)
    lo, hi = -torch.ones(2, dtype=F64), torch.ones(2, dtype=F64, requires_grad=True)
    solution = project(u_ref, a, c, lo, hi)
    assert solution.status.item() == QPStatus.INFEASIBLE
    solution.u.sum().backward()
    assert (a.grad == 0).all() and (c.grad == 0).all() and (u_ref.grad == 0).all()
    assert hi.grad.tolist() == [1.0, 1.0]


def test_exact_backend_of_dispatch_is_differentiable():
    inputs = [t.clone() for t in _gradcheck_instances()]
    u_ref = inputs[0].requires_grad_()
    solve_projection(u_ref, *inputs[1:]).u.sum().backward()
    assert u_ref.grad is not None and torch.isfinite(u_ref.grad).all()


@pytest.mark.parametrize("backend", ["exact", "osqp", "cvxpy"])
def test_nan_inputs_give_nan_input_status(backend):
    u_ref, a, c, lo, hi = random_instances(np.random.default_rng(4), 8, 2)
    clean = solve_projection_exact(u_ref, a, c, lo, hi)
    u_ref, a, c, lo = u_ref.clone(), a.clone(), c.clone(), lo.clone()
    u_ref[1, 0], a[2, 1], c[3], lo[4, 0], u_ref[5, 1] = math.nan, math.nan, math.nan, math.nan, math.inf
    solution = solve_projection(u_ref, a, c, lo, hi, QPSolverSettings(backend=backend))
    bad = torch.tensor([0, 1, 1, 1, 1, 1, 0, 0], dtype=torch.bool)
    assert (solution.status[bad] == QPStatus.NAN_INPUT).all()
    assert torch.isnan(solution.u[bad]).all() and torch.isnan(solution.residual[bad]).all()
    assert solution.n_failures == 5
    assert torch.equal(solution.status[~bad], clean.status[~bad])
    torch.testing.assert_close(solution.u[~bad], clean.u[~bad], atol=1e-6, rtol=0.0)


def test_nan_rows_get_zero_gradients():
    u_ref, a, c, lo, hi = (t.clone() for t in random_instances(np.random.default_rng(5), 4, 2))
    a[1, 0] = math.nan
    u_ref.requires_grad_()
    solution = project(u_ref, a, c, lo, hi)
    solution.u[[0, 2, 3]].sum().backward()
    assert (u_ref.grad[1] == 0).all() and torch.isfinite(u_ref.grad).all()


def test_float32():
    inputs = random_instances(np.random.default_rng(6), 300, 2)
    reference = solve_projection_exact(*inputs)
    away = _margins(reference, *inputs) > 1e-3
    single = solve_projection_exact(*(t.float() for t in inputs))
    assert single.u.dtype == torch.float32 and single.multiplier.dtype == torch.float32
    assert torch.equal(single.status[away], reference.status[away])
    assert single.n_failures == 0
    torch.testing.assert_close(single.u.double(), reference.u, atol=1e-5, rtol=0.0)
    osqp_single = solve_projection_osqp(*(t[:10].float() for t in inputs))
    assert osqp_single.u.dtype == torch.float32
    r = inputs[0][:10].float().requires_grad_()
    project(r, *(t[:10].float() for t in inputs[1:])).u.sum().backward()
    assert r.grad.dtype == torch.float32


def _valid_inputs():
    return torch.zeros(3, 2), torch.ones(3, 2), torch.zeros(3), -torch.ones(2), torch.ones(2)


@pytest.mark.parametrize(
    "index, bad_value, message",
    [
        (0, torch.zeros(3), "u_ref must have shape"),
        (0, torch.zeros(3, 2, dtype=torch.int64), "u_ref must be a floating-point"),
        (1, torch.ones(3, 3), r"a must have shape \(B, m\)"),
        (2, torch.zeros(3, 1), r"c must have shape \(B,\)"),
        (3, -torch.ones(3), r"lo must have shape \(m,\)"),
        (4, torch.ones(2, 2), r"hi must have shape \(m,\)"),
        (3, torch.tensor([2.0, 0.0]), "lo must be <= hi"),
        (3, torch.tensor([math.inf, 0.0]), "lo must be < \\+inf"),
        (4, torch.tensor([-math.inf, 1.0]), "hi must be > -inf"),
        (2, "text", "c must be a tensor or array"),
    ],
)
@pytest.mark.parametrize("solver", [solve_projection_exact, project, solve_projection_osqp, solve_projection_cvxpy])
def test_bad_inputs_raise_naming_the_argument(index, bad_value, message, solver):
    inputs = list(_valid_inputs())
    inputs[index] = bad_value
    with pytest.raises(ValueError, match=message):
        solver(*inputs)


@pytest.mark.parametrize(
    "field, value",
    [("backend", "gurobi"), ("tolerance", 0.0), ("tolerance", math.nan), ("max_iter", 0), ("residual_tol", -1.0)],
)
def test_settings_are_validated(field, value):
    with pytest.raises(ValueError, match=field):
        QPSolverSettings(**{field: value})
    with pytest.raises(ValueError, match="settings"):
        solve_projection(*_valid_inputs(), settings="osqp")

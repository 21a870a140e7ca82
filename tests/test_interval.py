"""The interval twins: sound bounds of every supported operation and of the scenario's Functions, by dense
sampling inside random boxes, and bounds that shrink to the point value as the box shrinks."""

from __future__ import annotations

import re

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox.symbolic import codegen
from toolbox.symbolic.codegen import interval_operations, supported_operations
from toolbox.symbolic.lowering import lower

STRUCTURAL = {"OP_INPUT", "OP_OUTPUT", "OP_CONST", "OP_ASSIGN"}
ROUNDING = 1e-12  # float64: relative slack for rounding in the bounds

X, Y = ca.SX.sym("x"), ca.SX.sym("y")
# name: (expression in x and y, range of box centres for x, for y). Ranges cross the singularities on
# purpose (sqrt of negatives, division by 0, tan's poles, atan2's cut): there the bounds must be NaN or hold.
CASES: dict[str, tuple[ca.SX, tuple[float, float], tuple[float, float]]] = {
    "OP_ADD": (X + Y, (-3, 3), (-3, 3)),
    "OP_SUB": (X - Y, (-3, 3), (-3, 3)),
    "OP_MUL": (X * Y, (-3, 3), (-3, 3)),
    "OP_DIV": (X / Y, (-3, 3), (-3, 3)),
    "OP_NEG": (-X, (-3, 3), (0, 0)),
    "OP_TWICE": (2 * X, (-3, 3), (0, 0)),
    "OP_SQ": (X**2, (-3, 3), (0, 0)),
    "OP_INV": (1 / X, (-3, 3), (0, 0)),
    "OP_POW": (X**Y, (-1, 3), (-3, 3)),
    "OP_CONSTPOW": (ca.vertcat(ca.constpow(X, 2.5), ca.constpow(X, 3), ca.constpow(X, -2), ca.constpow(X, -1.5),
                               ca.constpow(X, 4), ca.constpow(X, 0)), (-2, 3), (0, 0)),
    "OP_SQRT": (ca.sqrt(X), (-1, 4), (0, 0)),
    "OP_EXP": (ca.exp(X), (-3, 3), (0, 0)),
    "OP_LOG": (ca.log(X), (-1, 4), (0, 0)),
    "OP_EXPM1": (ca.expm1(X), (-3, 3), (0, 0)),
    "OP_LOG1P": (ca.log1p(X), (-2, 3), (0, 0)),
    "OP_SIN": (ca.sin(X), (-10, 10), (0, 0)),
    "OP_COS": (ca.cos(X), (-10, 10), (0, 0)),
    "OP_TAN": (ca.tan(X), (-5, 5), (0, 0)),
    "OP_ASIN": (ca.asin(X), (-1.5, 1.5), (0, 0)),
    "OP_ACOS": (ca.acos(X), (-1.5, 1.5), (0, 0)),
    "OP_ATAN": (ca.atan(X), (-5, 5), (0, 0)),
    "OP_SINH": (ca.sinh(X), (-3, 3), (0, 0)),
    "OP_COSH": (ca.cosh(X), (-3, 3), (0, 0)),
    "OP_TANH": (ca.tanh(X), (-3, 3), (0, 0)),
    "OP_ASINH": (ca.asinh(X), (-3, 3), (0, 0)),
    "OP_ACOSH": (ca.acosh(X), (0, 4), (0, 0)),
    "OP_ATANH": (ca.atanh(X), (-1.5, 1.5), (0, 0)),
    "OP_ERF": (ca.erf(X), (-3, 3), (0, 0)),
    "OP_ERFINV": (ca.erfinv(X), (-1.2, 1.2), (0, 0)),
    "OP_FLOOR": (ca.floor(X), (-3, 3), (0, 0)),
    "OP_CEIL": (ca.ceil(X), (-3, 3), (0, 0)),
    "OP_SIGN": (ca.sign(X), (-2, 2), (0, 0)),
    "OP_FABS": (ca.fabs(X), (-3, 3), (0, 0)),
    "OP_ATAN2": (ca.atan2(Y, X), (-3, 3), (-3, 3)),
    "OP_HYPOT": (ca.hypot(X, Y), (-3, 3), (-3, 3)),
    "OP_FMIN": (ca.fmin(X, Y), (-3, 3), (-3, 3)),
    "OP_FMAX": (ca.fmax(X, Y), (-3, 3), (-3, 3)),
    "OP_FMOD": (ca.fmod(X, Y), (-6, 6), (-3, 3)),
    "OP_COPYSIGN": (ca.copysign(X, Y), (-3, 3), (-3, 3)),
    "OP_REMAINDER": (ca.remainder(X, Y), (-6, 6), (-3, 3)),
    "OP_LT": (X < Y, (-2, 2), (-2, 2)),
    "OP_LE": (X <= Y, (-2, 2), (-2, 2)),
    "OP_EQ": (ca.vertcat(X == Y, ca.floor(X) == ca.floor(Y)), (-2, 2), (-2, 2)),
    "OP_NE": (ca.vertcat(X != Y, ca.floor(X) != ca.floor(Y)), (-2, 2), (-2, 2)),
    "OP_NOT": (ca.logic_not(ca.floor(X)), (-2, 2), (0, 0)),
    "OP_AND": (ca.logic_and(ca.floor(X), ca.floor(Y)), (-2, 2), (-2, 2)),
    "OP_OR": (ca.logic_or(ca.floor(X), ca.floor(Y)), (-2, 2), (-2, 2)),
    "OP_IF_ELSE_ZERO": (ca.if_else(X < Y, ca.exp(X), Y - 1.0), (-2, 2), (-2, 2)),
}


def operations_of(function: ca.Function) -> set[str]:
    return {codegen.OPERATION_NAMES[function.instruction_id(k)] for k in range(function.n_instructions())}


def case_function(name: str) -> ca.Function:
    expression = CASES[name][0]
    return ca.Function(name.lower(), [X, Y], [expression], ["x", "y"], ["out"])


def random_boxes(n: int, centre_range, rng: np.random.Generator, *, half_width=None) -> tuple[np.ndarray, ...]:
    low, high = centre_range
    centre = rng.uniform(low, high, size=n)
    if half_width is None:
        half_width = 10.0 ** rng.uniform(-3, 0.3, size=n)
        half_width[: n // 10] = 0.0  # degenerate boxes too
    return centre - half_width, centre + half_width


def dense_points(lo: np.ndarray, hi: np.ndarray, per_box: int, rng: np.random.Generator) -> np.ndarray:
    """(n, per_box) points of each box: both ends, the centre, and uniform draws."""
    u = rng.uniform(size=(lo.shape[0], per_box))
    u[:, 0], u[:, 1], u[:, 2] = 0.0, 1.0, 0.5
    return lo[:, None] + u * (hi - lo)[:, None]


def assert_sound(twin, boxes: list[tuple[torch.Tensor, torch.Tensor]], points: list[torch.Tensor]) -> int:
    """Every non-NaN sampled value lies in its box's bounds; a box with a NaN sample has NaN bounds.

    boxes: per input (n, d) lo and hi; points: per input (n, S, d) samples inside the boxes.
    Returns the number of (box, output entry) pairs with finite bounds.
    """
    lo, hi = twin.interval(*boxes)
    values = twin(*points)  # (n, S, n_out)
    lo, hi = lo[:, None, :], hi[:, None, :]
    nan_bound = torch.isnan(lo) | torch.isnan(hi)
    slack = ROUNDING * (1.0 + values.abs())
    finite = ~torch.isnan(values)
    violated = finite & ~nan_bound & ((values < lo - slack) | (values > hi + slack))
    assert not violated.any(), (
        f"{int(violated.sum())} sampled values outside the bounds, e.g. value {values[violated][:3].tolist()}")
    box_has_nan = (~finite).any(dim=1, keepdim=True)
    assert not (box_has_nan & ~nan_bound).any(), "a box reaching a NaN of the function has a bound"
    return int((~nan_bound[:, 0]).sum())


def test_every_supported_operation_has_an_interval_rule_and_a_case_here():
    operations = supported_operations() - STRUCTURAL
    assert operations <= interval_operations(), f"no interval rule: {sorted(operations - interval_operations())}"
    assert operations == set(CASES), f"untested: {sorted(operations - set(CASES))}; stale: {set(CASES) - operations}"


@pytest.mark.parametrize("name", sorted(CASES))
def test_each_operation_is_sound_on_random_boxes(name):
    twin = lower(case_function(name))
    assert name in operations_of(twin.function), f"the case for {name} does not use it"
    rng = np.random.default_rng(abs(hash(name)) % 2**32)
    _, x_range, y_range = CASES[name]
    n, per_box = 400, 96
    x_lo, x_hi = random_boxes(n, x_range, rng)
    y_lo, y_hi = random_boxes(n, y_range, rng)
    xs, ys = dense_points(x_lo, x_hi, per_box, rng), dense_points(y_lo, y_hi, per_box, rng)
    if name in ("OP_EQ", "OP_NE"):  # ties, and degenerate boxes on top of each other
        ys[: n // 4], y_lo[: n // 4], y_hi[: n // 4] = xs[: n // 4], x_lo[: n // 4], x_hi[: n // 4]
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))[..., None]  # noqa: E731
    boxes = [(t(x_lo), t(x_hi)), (t(y_lo), t(y_hi))]
    bounded = assert_sound(twin, boxes, [t(xs), t(ys)])
    assert bounded >= n // 4, f"{name}: only {bounded} of {n} boxes got a bound"


@pytest.mark.parametrize("name", sorted(CASES))
def test_bounds_shrink_to_the_point_value(name):
    twin = lower(case_function(name))
    rng = np.random.default_rng(7)
    _, x_range, y_range = CASES[name]
    n = 200
    x, y = rng.uniform(*x_range, size=n), rng.uniform(*y_range, size=n)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))[..., None]  # noqa: E731
    value = twin(t(x), t(y))
    defined = torch.isfinite(value).all(dim=-1)
    widths = []
    for radius in (1e-2, 1e-4, 1e-6, 1e-8):
        lo, hi = twin.interval((t(x - radius), t(x + radius)), (t(y - radius), t(y + radius)))
        bounded = defined & torch.isfinite(lo).all(-1) & torch.isfinite(hi).all(-1)
        widths.append(float((hi - lo)[bounded].max()) if bounded.any() else 0.0)
        if radius == 1e-8:
            assert int(bounded.sum()) >= 0.9 * int(defined.sum()), f"{name}: small boxes lost their bound"
            gap = torch.maximum((value - lo).abs(), (hi - value).abs())[bounded]
            assert bool((gap <= 1e-4 * (1.0 + value[bounded].abs())).all()), f"{name}: bounds far from the value"
    assert widths[-1] <= 1e-4 * widths[0] + 1e-12, f"{name}: widths {widths} do not shrink"
    zero_width = twin.interval((t(x), t(x)), (t(y), t(y)))
    both = defined & torch.isfinite(zero_width[0]).all(-1)
    torch.testing.assert_close(zero_width[0][both], value[both], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(zero_width[1][both], value[both], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("name", sorted(n for n in CASES if CASES[n][2] != (0, 0)))
def test_each_binary_operation_is_sound_with_an_exact_operand(name):
    """x declared exact (a point per box), y a box: mixed point/interval code paths."""
    twin = lower(case_function(name))
    rng = np.random.default_rng(abs(hash(name + "exact")) % 2**32)
    _, x_range, y_range = CASES[name]
    n, per_box = 300, 64
    x = rng.uniform(*x_range, size=n)
    y_lo, y_hi = random_boxes(n, y_range, rng)
    ys = dense_points(y_lo, y_hi, per_box, rng)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a))[..., None]  # noqa: E731
    xs = t(np.repeat(x[:, None], per_box, axis=1))
    assert_sound(twin, [t(x), (t(y_lo), t(y_hi))], [xs, t(ys)])
    exact_boxes = [(t(x), t(x)), (t(y_lo), t(y_hi))]
    lo, hi = twin.interval(*exact_boxes, exact={"x": [0]})
    lo_box, hi_box = twin.interval(*exact_boxes)
    both = torch.isfinite(lo_box) & torch.isfinite(lo)
    torch.testing.assert_close(lo[both], lo_box[both], rtol=1e-12, atol=1e-12)  # a point is a degenerate box
    torch.testing.assert_close(hi[both], hi_box[both], rtol=1e-12, atol=1e-12)


def test_products_and_quotients_by_constants_and_exact_entries():
    x = ca.SX.sym("x", 3)
    f = ca.Function("scaled", [x], [ca.vertcat(-3 * x[0], x[0] * -0.5, x[1] / -2.5, x[1] / 4, 0 * x[0],
                                                ca.sin(x[2]) * x[0], ca.sin(x[2]) > 0.5, ca.exp(x[2]) * x[1])])
    twin = lower(f)
    rng = np.random.default_rng(1)
    centre = torch.from_numpy(rng.uniform(-2, 2, size=(200, 3)))
    radius = torch.from_numpy(rng.uniform(0, 1, size=(200, 3)))
    radius[:, 2] = 0.0
    lo, hi = centre - radius, centre + radius
    points = lo[:, None] + torch.from_numpy(rng.uniform(size=(200, 500, 3))) * (hi - lo)[:, None]
    assert_sound(twin, [(lo, hi)], [points])
    with_exact = twin.interval((lo, hi), exact={"i0": [2]})
    values = twin(points)
    assert ((values >= with_exact[0][:, None] - 1e-12) & (values <= with_exact[1][:, None] + 1e-12)).all()
    assert re.search(r"\bp\d+ = ", twin._interval_program((frozenset({2}),)).source)  # the point path
    with pytest.raises(ValueError, match="declared exact"):
        twin.interval((lo, hi), exact={"i0": [0]})


def test_a_composite_function_is_sound_and_nan_where_the_box_reaches_a_nan():
    x = ca.SX.sym("x", 2)
    f = ca.Function("composite", [x], [ca.vertcat(ca.sqrt(x[0]) * ca.sin(x[1]) + ca.fmin(x[0], x[1]) ** 2,
                                                  ca.log(1 + x[0] ** 2) / (2 + ca.cos(x[1])))])
    twin = lower(f)
    lo = torch.tensor([[0.1, -1.0], [-0.5, 0.0]], dtype=torch.float64)
    hi = torch.tensor([[2.0, 3.0], [0.5, 1.0]], dtype=torch.float64)
    out_lo, out_hi = twin.interval((lo, hi))
    assert torch.isnan(out_lo[1, 0]) and torch.isnan(out_hi[1, 0])  # sqrt of [-0.5, 0.5]
    assert torch.isfinite(out_lo[1, 1])  # the other output of that box stays bounded
    rng = np.random.default_rng(0)
    u = torch.from_numpy(rng.uniform(size=(2, 5000, 2)))
    points = lo[:, None] + u * (hi - lo)[:, None]
    assert_sound(twin, [(lo, hi)], [points])


def test_bad_boxes_are_rejected():
    twin = lower(case_function("OP_ADD"))
    one = torch.ones(3, 1, dtype=torch.float64)
    with pytest.raises(ValueError, match="lo > hi"):
        twin.interval((one, one - 1), one)
    with pytest.raises(ValueError, match="pair"):
        twin.interval((one, one, one), one)
    with pytest.raises(TypeError, match="missing"):
        twin.interval(one)


@pytest.fixture(scope="module")
def scenario():
    from toolbox import scenarios

    return scenarios.get("vehicle_pedestrian", dtype=torch.float64)


@pytest.mark.parametrize("which", ["opponent_step", "ego_step", "margin", "features", "joint_step"])
def test_the_scenario_twins_are_sound_on_state_boxes(scenario, which):
    """F's parts, the margin and the belief features over boxes around states of P_0, by dense sampling."""
    rng = np.random.default_rng(3)
    n, per_box = 64, 256
    states = scenario.sample_initial_states(n, rng).states
    radius = torch.from_numpy(10.0 ** rng.uniform(-3, 0, size=(n, 1))) * torch.tensor(
        [1.0, 0.5, 0.5, 0.05, 0.02, 0.5, 0.5] + [0.02] * 11, dtype=torch.float64)
    lo, hi = states - radius, states + radius
    lo[:, 7:], hi[:, 7:] = lo[:, 7:].clamp(min=1e-6), hi[:, 7:].clamp(max=1.0)
    u = torch.from_numpy(rng.uniform(size=(n, per_box, 18)))
    points = lo[:, None] + u * (hi - lo)[:, None]
    ego_action = scenario.task_policy(states)
    uo_lo = scenario.opponent_control_low.expand(n, 2) + torch.from_numpy(rng.uniform(0, 0.5, size=(n, 2)))
    uo_hi = uo_lo + torch.from_numpy(rng.uniform(0, 4, size=(n, 2)))
    uo_points = uo_lo[:, None] + torch.from_numpy(rng.uniform(size=(n, per_box, 2))) * (uo_hi - uo_lo)[:, None]
    if which == "opponent_step":
        twin, boxes, samples = scenario._opponent_step, [(lo, hi), (uo_lo, uo_hi)], [points, uo_points]
    elif which == "ego_step":
        twin = scenario._ego_step
        boxes, samples = [(lo, hi), (ego_action, ego_action)], [points, ego_action[:, None].expand(n, per_box, 2)]
    elif which == "joint_step":
        twin = scenario._joint_step
        boxes = [(lo, hi), (ego_action, ego_action), (uo_lo, uo_hi)]
        samples = [points, ego_action[:, None].expand(n, per_box, 2), uo_points]
    elif which == "margin":
        twin, boxes, samples = scenario._margin, [(lo, hi)], [points]
    else:
        twin, boxes, samples = scenario.feature_function("belief_features").twin, [(lo, hi)], [points]
    bounds = twin.interval(*boxes)
    values = twin(*samples)
    if not isinstance(values, tuple):
        bounds, values = (bounds,), (values,)
    for (b_lo, b_hi), v in zip(bounds, values):
        assert torch.isfinite(b_lo).all() and torch.isfinite(b_hi).all()
        slack = 1e-9 * (1.0 + v.abs())
        assert (v >= b_lo[:, None] - slack).all() and (v <= b_hi[:, None] + slack).all()

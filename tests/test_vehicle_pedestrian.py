"""The 18-D vehicle–pedestrian scenario (shared/scenario-vehicle-pedestrian.md): every torch twin agrees with
CasADi's own evaluation, the factored step agrees with the joint step F, and the spec's facts hold."""

from __future__ import annotations

import itertools
import math

import casadi as ca
import numpy as np
import pytest
import scipy.stats
import torch

from toolbox.rollout import NominalOpponent, rollout
from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian
from toolbox.scenarios.vehicle_pedestrian_model import build_value_features

F64 = torch.float64
VALUE_RTOL = 1e-12
VALUE_ATOL = 1e-14
JACOBIAN_TOL = 1e-10

# spec §3, typed out again here so that the checks below do not read them from toolbox
CLASS_LOW = np.array([[-0.75, -2.0], [-0.75, -8.0]])  # U_ped, U_seg lower corners (m/s)
CLASS_HIGH = np.array([[0.75, 2.0], [0.75, 0.0]])
GOALS = np.array([(65, 0), (75, 0), (85, 0), (95, 0), (105, 0), (60, 11.5), (75, 17), (90, 22.5), (105, 22.5)], float)
GAIN = np.array([-0.4, -0.4])  # K (1/s)
HALF_WIDTH = np.array([0.2, 3.0])  # ε (m/s)
D_LOW, D_HIGH = np.array([-0.75, -8.0]), np.array([0.75, 2.0])
THRESHOLDS = (0.2, 0.05)  # ε_class, ε_goal
FLOOR = 1e-6


@pytest.fixture(scope="module")
def sc() -> VehiclePedestrian:
    return VehiclePedestrian(dtype=F64)


# ---- independent numpy forms of the spec ----------------------------------------------------------
def spec_nominal(human_xy: np.ndarray) -> np.ndarray:
    """n_ck = clip(K ⊙ (p_H − g_k), U_c): (B, 2) -> (B, 18, 2), joint types class-major."""
    raw = GAIN * (human_xy[:, None, :] - GOALS[None])  # (B, 9, 2)
    return np.concatenate([np.clip(raw, CLASS_LOW[c], CLASS_HIGH[c]) for c in range(2)], axis=1)


def spec_type_boxes(human_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """U_ck = [n_ck − ε, n_ck + ε] ∩ U_c: (B, 2) -> low, high (B, 18, 2)."""
    n = spec_nominal(human_xy)
    class_low, class_high = np.repeat(CLASS_LOW, 9, axis=0), np.repeat(CLASS_HIGH, 9, axis=0)
    return np.maximum(n - HALF_WIDTH, class_low), np.minimum(n + HALF_WIDTH, class_high)


def spec_plausible(beliefs: np.ndarray, thresholds=THRESHOLDS) -> np.ndarray:
    """(B, 11) -> (B, 18): b(c) ≥ ε_class and b(k) ≥ ε_goal."""
    return ((beliefs[:, :2, None] >= thresholds[0]) & (beliefs[:, None, 2:] >= thresholds[1])).reshape(-1, 18)


def box_points(low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The 4 vertices and the centre of each box: (..., 2) -> (..., 5, 2)."""
    vertices = [np.stack([(high if i else low)[..., 0], (high if j else low)[..., 1]], -1)
                for i, j in itertools.product((0, 1), repeat=2)]
    return np.stack(vertices + [0.5 * (low + high)], axis=-2)


# ---- batches --------------------------------------------------------------------------------------
def random_beliefs(rng: np.random.Generator, n: int, sharpness: float = 8.0) -> np.ndarray:
    def family(k):
        e = np.exp(rng.uniform(0.0, sharpness, (n, k)))
        return e / e.sum(1, keepdims=True)

    return np.column_stack([family(2), family(9)])


def random_batch(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """States beyond P_0 (off road, any heading), controls beyond their boxes, random types and thresholds."""
    z = np.column_stack([
        rng.uniform(-10, 120, n), rng.uniform(-2, 24, n), rng.uniform(0, 20, n), rng.uniform(-math.pi, math.pi, n),
        rng.uniform(-0.35, 0.35, n), rng.uniform(50, 115, n), rng.uniform(-5, 28, n), random_beliefs(rng, n)])
    thresholds = np.where(rng.uniform(size=(n, 1)) < 0.5, np.array(THRESHOLDS), rng.uniform(0, 0.6, (n, 2)))
    return {"z": z, "u_e": rng.uniform(-10, 10, (n, 2)), "u_o": rng.uniform(-10, 4, (n, 2)),
            "thresholds": thresholds, "onehot": np.eye(18)[rng.integers(0, 18, n)]}


def limit_batch(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """At the clipping limits: v ∈ {0, 20}, δ = ±0.35, ψ at and near ±π, controls on and beyond their boxes,
    beliefs at the 1e-6 floor, humans on goals, opponent actions at the vertices of D and of type boxes."""
    batch = random_batch(rng, n)
    z = batch["z"]
    z[:, 2] = rng.choice([0.0, 20.0], n)
    z[:, 4] = rng.choice([-0.35, 0.35], n)
    z[:, 3] = rng.choice([-math.pi, math.pi - 1e-12, math.pi - 0.02, -math.pi + 0.02, 1.5707, -1.5707, 0.0], n)
    on_goal = rng.uniform(size=n) < 0.3
    z[on_goal, 5:7] = GOALS[rng.integers(0, 9, int(on_goal.sum()))]
    floored_class = np.where(rng.uniform(size=(n, 1)) < 0.5, [FLOOR, 1 - FLOOR], [1 - FLOOR, FLOOR])
    floored_goal = np.full((n, 9), FLOOR)
    floored_goal[np.arange(n), rng.integers(0, 9, n)] = 1 - 8 * FLOOR
    at_floor = rng.uniform(size=n) < 0.7
    z[at_floor, 7:9], z[at_floor, 9:18] = floored_class[at_floor], floored_goal[at_floor]
    batch["u_e"] = np.column_stack([rng.choice([-6.0, 4.0, -50.0, 50.0], n), rng.choice([-2.5, 2.5, -9.0, 9.0], n)])
    d_vertices = box_points(D_LOW, D_HIGH)[:4]
    low, high = spec_type_boxes(z[:, 5:7])
    t = rng.integers(0, 18, n)
    type_vertices = box_points(low[np.arange(n), t], high[np.arange(n), t])[np.arange(n), rng.integers(0, 4, n)]
    beyond = d_vertices[rng.integers(0, 4, n)] * rng.choice([1.0, 3.0], (n, 1))
    pick = rng.integers(0, 3, n)[:, None]
    batch["u_o"] = np.where(pick == 0, type_vertices, np.where(pick == 1, d_vertices[rng.integers(0, 4, n)], beyond))
    batch["onehot"] = np.eye(18)[t]
    return batch


BATCHES = {"random": random_batch, "limits": limit_batch}


# ---- CasADi's own evaluation ----------------------------------------------------------------------
def casadi_evaluate(f: ca.Function, *flat_inputs: np.ndarray) -> list[np.ndarray]:
    """f.map(B) on inputs (B, rows * cols) column-major; outputs likewise."""
    batch = flat_inputs[0].shape[0]
    args = [np.asarray(x, dtype=float).reshape(batch * f.size2_in(i), f.size1_in(i)).T
            for i, x in enumerate(flat_inputs)]
    outputs = f.map(batch)(*args)
    outputs = outputs if isinstance(outputs, tuple) else (outputs,)
    return [np.asarray(ca.DM(y).full()).T.reshape(batch, -1) for y in outputs]


def _features(sc, name):
    return build_value_features(sc.parameters, physical_only=(name == "physical_features"))


# name → (CasADi Function, its torch twin, the batch keys it takes)
TWINS = {
    "joint_step F": (lambda sc: sc.system.joint_step(), lambda sc: sc._joint_step, ("z", "u_e", "u_o")),
    "ego_step": (lambda sc: sc.system.ego_step(), lambda sc: sc._ego_step, ("z", "u_e")),
    "opponent_step": (lambda sc: sc.system.opponent_step(), lambda sc: sc._opponent_step, ("z", "u_o")),
    "margin": (lambda sc: sc.margin_function, lambda sc: sc._margin, ("z",)),
    "task_policy": (lambda sc: sc.task_policy_function, lambda sc: sc._task, ("z",)),
    "belief_update": (lambda sc: sc.system.hypotheses.belief_update(), lambda sc: sc._belief_update,
                      ("b", "x", "u_o")),
    "inferred_bound candidates": (lambda sc: sc.system.hypotheses.inferred_bound(), lambda sc: sc._candidates,
                                  ("b", "x", "thresholds")),
    "inferred_bound membership": (lambda sc: sc.system.hypotheses.inferred_bound_contains(),
                                  lambda sc: sc._contains, ("b", "x", "u_o", "thresholds")),
    "type_box": (lambda sc: sc.system.hypotheses.type_box, lambda sc: sc._type_box, ("x",)),
    "true_type_box": (lambda sc: sc.system.hypotheses.true_type_box(), lambda sc: sc._true_box, ("x", "onehot")),
    "project_to_true_type": (lambda sc: sc.system.hypotheses.project_to_true_type(), lambda sc: sc._project,
                             ("x", "onehot", "u_o")),
    "belief_features": (lambda sc: _features(sc, "belief_features"),
                        lambda sc: sc.feature_function("belief_features").twin, ("z",)),
    "physical_features": (lambda sc: _features(sc, "physical_features"),
                          lambda sc: sc.feature_function("physical_features").twin, ("z",)),
}


def _inputs(batch: dict[str, np.ndarray], keys) -> list[np.ndarray]:
    views = {**batch, "x": batch["z"][:, :7], "b": batch["z"][:, 7:]}
    return [np.ascontiguousarray(views[k]) for k in keys]


@pytest.mark.parametrize("batch_kind", BATCHES)
@pytest.mark.parametrize("name", TWINS)
def test_twin_equals_casadi(sc, name, batch_kind):
    function_of, twin_of, keys = TWINS[name]
    f, twin = function_of(sc), twin_of(sc)
    inputs = _inputs(BATCHES[batch_kind](np.random.default_rng(1), 400), keys)
    got = twin(*(torch.from_numpy(x) for x in inputs), as_dict=True)
    for output, expected in zip(f.name_out(), casadi_evaluate(f, *inputs)):
        assert np.isfinite(expected).all()
        np.testing.assert_allclose(got[output].numpy(), expected, rtol=VALUE_RTOL, atol=VALUE_ATOL,
                                   err_msg=f"output {output!r} of {name}")


@pytest.mark.parametrize("batch_kind", BATCHES)
def test_public_methods_equal_casadi(sc, batch_kind):
    """The scenario's methods reshape the twins' outputs without changing a value."""
    batch = BATCHES[batch_kind](np.random.default_rng(2), 300)
    z, u_e, u_o = (torch.from_numpy(batch[k]) for k in ("z", "u_e", "u_o"))
    h = sc.system.hypotheses
    x, b = batch["z"][:, :7], batch["z"][:, 7:]
    thresholds = np.tile(THRESHOLDS, (len(x), 1))
    (expected_next,) = casadi_evaluate(sc.system.joint_step(), batch["z"], batch["u_e"], batch["u_o"])
    np.testing.assert_allclose(sc.step(z, u_e, u_o).numpy(), expected_next, rtol=VALUE_RTOL, atol=VALUE_ATOL)
    parts = sc.margin_parts(z)
    for name, expected in zip(sc.margin_function.name_out(), casadi_evaluate(sc.margin_function, batch["z"])):
        np.testing.assert_allclose(parts[name].numpy(), expected[:, 0], rtol=VALUE_RTOL, atol=VALUE_ATOL)
    np.testing.assert_allclose(sc.margin(z).numpy(), parts["g"].numpy(), rtol=0, atol=0)
    (expected_task,) = casadi_evaluate(sc.task_policy_function, batch["z"])
    np.testing.assert_allclose(sc.task_policy(z).numpy(), expected_task, rtol=VALUE_RTOL, atol=VALUE_ATOL)
    low, high = casadi_evaluate(h.type_box, x)  # (B, 36): an 18 × 2 matrix, column-major
    got_low, got_high = sc.type_boxes(z)
    np.testing.assert_array_equal(got_low.numpy(), low.reshape(-1, 2, 18).transpose(0, 2, 1))
    np.testing.assert_array_equal(got_high.numpy(), high.reshape(-1, 2, 18).transpose(0, 2, 1))
    candidates, mask = casadi_evaluate(h.inferred_bound(), b, x, thresholds)
    got_candidates, got_mask = sc.opponent_candidates(z, compact=False)
    np.testing.assert_array_equal(got_candidates.numpy(), candidates.reshape(-1, 2, 90).transpose(0, 2, 1))
    np.testing.assert_array_equal(got_mask.numpy(), mask > 0.5)
    (inside,) = casadi_evaluate(h.inferred_bound_contains(), b, x, batch["u_o"], thresholds)
    np.testing.assert_array_equal(sc.in_inferred_bound(z, u_o).numpy(), inside[:, 0] > 0.5)
    types = torch.from_numpy(batch["onehot"].argmax(1))
    true_low, true_high = casadi_evaluate(h.true_type_box(), x, batch["onehot"])
    got_true_low, got_true_high = sc.true_type_box(z, types)
    np.testing.assert_array_equal(got_true_low.numpy(), true_low)
    np.testing.assert_array_equal(got_true_high.numpy(), true_high)
    (projected,) = casadi_evaluate(h.project_to_true_type(), x, batch["onehot"], batch["u_o"])
    np.testing.assert_array_equal(sc.project_to_true_type(z, types, u_o).numpy(), projected)


@pytest.mark.parametrize("batch_kind", BATCHES)
def test_factored_step_equals_joint_step(sc, batch_kind):
    rng = np.random.default_rng(3)
    batch = BATCHES[batch_kind](rng, 200)
    z, u_e = torch.from_numpy(batch["z"]), torch.from_numpy(batch["u_e"])
    B, K, I = z.shape[0], 7, 3
    candidates = sc.opponent_candidates(z, compact=False)[0][:, :K - 1]  # vertices and centres, valid or not
    u_o = torch.cat([torch.from_numpy(batch["u_o"])[:, None], candidates], 1)
    u_e_grid = torch.cat([u_e[:, None], torch.from_numpy(rng.uniform(-10, 10, (B, I - 1, 2)))], 1)
    expected = sc.step(z[:, None].expand(B, K, 18).reshape(-1, 18), u_e[:, None].expand(B, K, 2).reshape(-1, 2),
                       u_o.reshape(-1, 2)).reshape(B, K, 18)
    np.testing.assert_allclose(sc.successors(z, u_e, u_o).numpy(), expected.numpy(), rtol=VALUE_RTOL, atol=VALUE_ATOL)
    expected_grid = sc.step(z[:, None, None].expand(B, I, K, 18).reshape(-1, 18),
                            u_e_grid[:, :, None].expand(B, I, K, 2).reshape(-1, 2),
                            u_o[:, None].expand(B, I, K, 2).reshape(-1, 2)).reshape(B, I, K, 18)
    np.testing.assert_allclose(sc.successors_grid(z, u_e_grid, u_o).numpy(), expected_grid.numpy(),
                               rtol=VALUE_RTOL, atol=VALUE_ATOL)


@pytest.mark.parametrize("batch_kind", BATCHES)
def test_jacobians_of_F_equal_casadi(sc, batch_kind):
    """∂F/∂z and ∂F/∂u_e by autograd through the twin equal casadi.jacobian (ties split as CasADi does)."""
    batch = BATCHES[batch_kind](np.random.default_rng(4), 120)
    f = sc.system.joint_step()
    z_sym, ue_sym, uo_sym = f.sx_in()
    (z_next,) = f.call([z_sym, ue_sym, uo_sym])
    jacobians = ca.Function("jacobians", [z_sym, ue_sym, uo_sym],
                            [ca.jacobian(z_next, z_sym), ca.jacobian(z_next, ue_sym)])
    expected_dz, expected_due = casadi_evaluate(jacobians, batch["z"], batch["u_e"], batch["u_o"])
    B = batch["z"].shape[0]
    expected_dz = expected_dz.reshape(B, 18, 18).transpose(0, 2, 1)  # column-major (18 × 18) → [out, in]
    expected_due = expected_due.reshape(B, 2, 18).transpose(0, 2, 1)
    z = torch.from_numpy(batch["z"]).requires_grad_(True)
    u_e = torch.from_numpy(batch["u_e"]).requires_grad_(True)
    out = sc._joint_step(z, u_e, torch.from_numpy(batch["u_o"]))
    rows = [torch.autograd.grad(out[:, j].sum(), (z, u_e), retain_graph=True) for j in range(18)]  # samples independent
    got_dz = torch.stack([r[0] for r in rows], 1).numpy()
    got_due = torch.stack([r[1] for r in rows], 1).numpy()
    np.testing.assert_allclose(got_dz, expected_dz, rtol=JACOBIAN_TOL, atol=JACOBIAN_TOL)
    np.testing.assert_allclose(got_due, expected_due, rtol=JACOBIAN_TOL, atol=JACOBIAN_TOL)


# ---- spec facts -----------------------------------------------------------------------------------
def test_type_boxes_are_nonempty_inside_their_class_box_and_contain_the_nominal_action(sc):
    rng = np.random.default_rng(5)
    human = np.vstack([np.column_stack([rng.uniform(-50, 200, 2000), rng.uniform(-50, 80, 2000)]), GOALS])
    z = np.zeros((len(human), 18))
    z[:, 5:7], z[:, 7:9], z[:, 9:] = human, 0.5, 1 / 9
    low, high = (t.numpy() for t in sc.type_boxes(torch.from_numpy(z)))
    spec_low, spec_high = spec_type_boxes(human)
    np.testing.assert_allclose(low, spec_low, rtol=VALUE_RTOL, atol=VALUE_ATOL)
    np.testing.assert_allclose(high, spec_high, rtol=VALUE_RTOL, atol=VALUE_ATOL)
    class_low, class_high = np.repeat(CLASS_LOW, 9, 0), np.repeat(CLASS_HIGH, 9, 0)
    assert (high - low >= np.minimum(HALF_WIDTH, class_high - class_low) - 1e-12).all()  # never empty
    assert ((low >= class_low) & (high <= class_high)).all()
    nominal = spec_nominal(human)
    assert ((low <= nominal) & (nominal <= high)).all()
    assert ((D_LOW <= low) & (high <= D_HIGH)).all()  # class boxes lie in D


def test_belief_stays_on_the_simplex_with_floor(sc):
    rng = np.random.default_rng(6)
    batch = limit_batch(rng, 300)
    z = torch.from_numpy(batch["z"])
    d_vertices = torch.from_numpy(box_points(D_LOW, D_HIGH)[:4])
    lowest = torch.full((2,), 1.0, dtype=F64)
    for _ in range(100):
        u_o = d_vertices[torch.from_numpy(rng.integers(0, 4, len(z)))]
        z = sc.step(z, torch.from_numpy(rng.uniform(-10, 10, (len(z), 2))), u_o)
        for f, family in enumerate((z[:, 7:9], z[:, 9:18])):
            np.testing.assert_allclose(family.sum(1).numpy(), 1.0, rtol=0, atol=1e-13)
            n_members = family.shape[1]
            assert float(family.min()) >= FLOOR / (1 + n_members * FLOOR) * (1 - 1e-12)  # floor, then renormalised
            lowest[f] = min(lowest[f], float(family.min()))
    assert (lowest < 1.001 * FLOOR).all()  # the floor was active, not just unreached


def _state(x=20.0, y=4.0, psi=0.0, human=(500.0, 500.0), v=10.0, delta=0.0) -> list[float]:
    return [x, y, v, psi, delta, *human, 0.5, 0.5] + [1 / 9] * 9


def _corners(x, y, psi):
    c, s = math.cos(psi), math.sin(psi)
    return [(x + bx * c - by * s, y + bx * s + by * c) for bx in (0.0, 4.5) for by in (-0.9, 0.9)]


def _left_edge(x):
    return 5 + min(max(6.5 + 11 * (x - 60) / 30, 6.5), 17.5)


@pytest.mark.parametrize("state, part, expected", [
    (_state(y=4.0), "g_road", 3.1),  # centred in the lane: right edge 4 − 0.9; left 11.5 − 4.9 = 6.6
    (_state(y=1.0), "g", 0.1),  # g = min(g_road, g_col, g_yaw): the road binds
    (_state(y=4.0), "g", 1.5707),  # ... or the yaw term
    (_state(y=5.75), "g_road", 4.85),  # centred on the 11.5 m road
    (_state(x=70.0, y=10.0), "g_road", 5 + 6.5 + 11 * 10 / 30 - 10.9),  # widening part: the rear-left corner binds
    (_state(x=100.0, y=20.0), "g_road", 22.5 - 20.9),  # past x = 90 the road is 22.5 m wide
    (_state(x=20.0, y=1.0, psi=0.3), "g_road", min(min(cy, _left_edge(cx) - cy) for cx, cy in _corners(20, 1, 0.3))),
    (_state(human=(20.0 + 2.25 + 3.0, 4.0 + 4.0)), "g_col", 2.0),  # distance 5 from the footprint centre
    (_state(psi=0.5, human=(20.0 + 2.25 * math.cos(0.5), 4.0 + 2.25 * math.sin(0.5) - 1.0)), "g_col", -2.0),
    (_state(psi=0.5, human=(20.0 + 2.25 * math.cos(0.5), 4.0 + 2.25 * math.sin(0.5) - 1.0)), "g", -2.0),
    (_state(psi=1.0), "g_yaw", 0.5707),
    (_state(psi=-1.0), "g_yaw", 0.5707),
    (_state(psi=1.5707), "g", 0.0),
])
def test_margin_parts_match_hand_computed_cases(sc, state, part, expected):
    got = float(sc.margin_parts(torch.tensor([state], dtype=F64))[part][0])
    assert got == pytest.approx(expected, rel=1e-12, abs=1e-12)


def test_task_policy_drives_the_car_to_the_lane_and_reference_speed(sc):
    starts = [_state(x=0.0, y=y, v=v, psi=psi, delta=delta)
              for y, v, psi, delta in itertools.product((1.0, 4.0, 7.0, 9.0), (5.0, 13.0, 19.0), (-0.3, 0.0, 0.3),
                                                        (-0.2, 0.2))]
    z = torch.tensor(starts, dtype=F64)
    no_push = torch.zeros(len(z), 2, dtype=F64)  # the human stands still, far away
    speed_error = [(z[:, 2] - 15).abs()]
    for _ in range(sc.horizon):
        z = sc.step(z, sc.task_policy(z), no_push)
        speed_error.append((z[:, 2] - 15).abs())
    speed_error = torch.stack(speed_error, 1)
    assert bool((speed_error[:, 1:] <= speed_error[:, :-1] + 1e-12).all())  # a = v_ref − v: monotone approach
    assert float(speed_error[:, -1].max()) < 0.01
    assert float((z[:, 1] - 4).abs().max()) < 0.01
    assert float(z[:, 3].abs().max()) < 0.01


def test_task_completion_at_x_110(sc):
    z = torch.tensor([_state(x=x) for x in (0.0, 109.999, 110.0, 130.0)], dtype=F64)
    assert sc.task_completed(z).tolist() == [False, False, True, True]


def test_initial_states_are_safe_and_in_the_spec_ranges(sc):
    init = sc.sample_initial_states(5000, np.random.default_rng(7))
    z = init.states.numpy()
    assert z.shape == (5000, 18) and init.n_drawn >= 5000 and init.true_types.shape == (5000,)
    assert (sc.margin(init.states).numpy() >= 0).all()
    ranges = [(0, 100), (0, 10), (13, 18), (-0.5, 0.5), (-0.35, 0.35), (75, 95), (0, 22.5)]
    for i, (lo, hi) in enumerate(ranges):
        assert lo <= z[:, i].min() and z[:, i].max() <= hi, f"z[{i}]"
        assert z[:, i].max() - z[:, i].min() > 0.9 * (hi - lo), f"z[{i}] does not fill its range"
    for family in (z[:, 7:9], z[:, 9:18]):  # softmax of logits ~ U[0, 5]
        np.testing.assert_allclose(family.sum(1), 1.0, rtol=0, atol=1e-12)
        assert (family.max(1) / family.min(1)).max() <= math.exp(5) * (1 + 1e-12)
    assert 0 <= init.true_types.min() and init.true_types.max() < 18


def test_true_type_is_distributed_as_the_initial_belief(sc):
    """Chi-square over the 18 joint types with E_θ = Σ_i b_i(c) b_i(k), plus calibration by deciles of b(seg)."""
    init = sc.sample_initial_states(20000, np.random.default_rng(8))
    b = init.states.numpy()[:, 7:]
    theta = init.true_types.numpy()
    expected = (b[:, :2, None] * b[:, None, 2:]).reshape(-1, 18).sum(0)
    observed = np.bincount(theta, minlength=18)
    statistic = ((observed - expected) ** 2 / expected).sum()
    assert scipy.stats.chi2.sf(statistic, df=17) > 1e-3
    is_seg = theta // 9 == 1
    edges = np.quantile(b[:, 1], np.linspace(0, 1, 11))
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (b[:, 1] >= lo) & (b[:, 1] <= hi)
        p = b[inside, 1]
        assert abs(is_seg[inside].sum() - p.sum()) <= 4 * math.sqrt((p * (1 - p)).sum())


def test_a_smaller_sample_is_a_prefix_of_a_larger_one(sc):
    small = sc.sample_initial_states(10, np.random.default_rng(9))
    large = sc.sample_initial_states(5000, np.random.default_rng(9))  # more than one draw block
    assert torch.equal(small.states, large.states[:10])
    assert torch.equal(small.true_types, large.true_types[:10])


def test_nominal_opponent_inference_failure_rate_is_about_7_percent(sc):
    init = sc.sample_initial_states(3000, np.random.default_rng(10))
    result = rollout(sc, None, NominalOpponent(sc), init)
    assert 0.04 <= result.inference_failure_rate <= 0.11


# ---- the Inference Hypothesis ---------------------------------------------------------------------
def test_membership_hand_case(sc):
    """Human at (85, 10); plausible: (ped, g1), (ped, g9). (seg, g1) is implausible (b(seg) = 0.1 < 0.2)."""
    goal_belief = [0.6] + [0.1 / 7] * 7 + [0.3]
    z = torch.tensor([[20.0, 4.0, 15.0, 0.0, 0.0, 85.0, 10.0, 0.9, 0.1, *goal_belief]] * 3, dtype=F64)
    # U_ped,g1 = [-0.75, -0.55] × [-2, 1];  U_seg,g1 = [-0.75, -0.55] × [-7, -1];  U_ped,g9 = [0.55, 0.75] × [-1, 2]
    actions = torch.tensor([[-0.65, -0.5], [0.65, 1.5], [-0.65, -5.0]], dtype=F64)
    assert sc.in_inferred_bound(z, actions).tolist() == [True, True, False]
    assert sc.in_inferred_bound(z, actions, thresholds=(0.05, 0.05)).tolist() == [True, True, True]


def test_membership_matches_brute_force(sc):
    """True inside a plausible box; False inside implausible boxes only (numpy from the spec)."""
    rng = np.random.default_rng(11)
    n = 600
    z = random_batch(rng, n)["z"]
    low, high = spec_type_boxes(z[:, 5:7])
    plausible = spec_plausible(z[:, 7:])
    t = rng.integers(0, 18, n)
    points = rng.uniform(0.001, 0.999, (n, 2)) * (high[np.arange(n), t] - low[np.arange(n), t]) + low[np.arange(n), t]
    inside_box = ((low <= points[:, None]) & (points[:, None] <= high)).all(-1)  # (n, 18)
    expected = (inside_box & plausible).any(1)
    in_plausible = plausible[np.arange(n), t]
    assert in_plausible.sum() > 50 and (~expected).sum() > 50  # both cases are exercised
    got = sc.in_inferred_bound(torch.from_numpy(z), torch.from_numpy(points)).numpy()
    np.testing.assert_array_equal(got, expected)
    assert got[in_plausible].all()


def test_compacted_candidates_are_the_deduplicated_vertices_and_centres_of_plausible_boxes(sc):
    rng = np.random.default_rng(12)
    n = 300
    z = random_batch(rng, n)["z"]
    z[: n // 3, 5:7] = GOALS[rng.integers(0, 9, n // 3)]  # many boxes clip alike: duplicates
    candidates, mask = sc.opponent_candidates(torch.from_numpy(z))
    candidates, mask = candidates.numpy(), mask.numpy()
    low, high = spec_type_boxes(z[:, 5:7])
    points = box_points(low, high)  # (n, 18, 5, 2)
    plausible = spec_plausible(z[:, 7:])
    assert mask.shape[1] == max(len(np.unique(points[i][plausible[i]].reshape(-1, 2), axis=0)) for i in range(n))
    for i in range(n):
        expected = np.unique(points[i][plausible[i]].reshape(-1, 2), axis=0)  # sorted, de-duplicated
        got = candidates[i][mask[i]]
        assert mask[i, : len(got)].all(), "valid candidates come first"
        assert len(np.unique(got, axis=0)) == len(got), "no duplicates"
        np.testing.assert_allclose(got[np.lexsort(got.T[::-1])], expected, rtol=0, atol=1e-12)

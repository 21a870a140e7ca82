"""`toolbox.networks.to_casadi`: the exported CasADi Functions equal the torch networks in float64."""

from __future__ import annotations

import copy

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.networks import MLP, NetworkSpec, build_network, mlp_to_casadi, to_casadi
from toolbox.symbolic.adapters import SingleOutput

TOLERANCE = 1e-10
N_STATES = 10_000


@pytest.fixture(scope="module")
def vehicle_pedestrian():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def vp_states(vehicle_pedestrian):
    """10^4 states: half from P_0, half from the training distribution (wider beliefs), with θ*."""
    sc = vehicle_pedestrian
    initial = sc.sample_initial_states(N_STATES // 2, 0)
    wide = sc.draw_training_states(N_STATES // 2, np.random.default_rng(1)).to(torch.float64)
    types = torch.cat([initial.true_types.long(),
                       torch.as_tensor(np.random.default_rng(2).integers(0, sc.system.hypotheses.n_types,
                                                                         N_STATES // 2))])
    return torch.cat([initial.states.to(torch.float64), wide]), types


def _casadi_rows(function: ca.Function, *inputs: np.ndarray) -> np.ndarray:
    """The Function on every row of the inputs (rows, ·), through one mapped call."""
    mapped = function.map(inputs[0].shape[0])
    out = mapped(*[np.atleast_2d(np.asarray(x, dtype=np.float64).T) if x.ndim > 1 else x[None, :]
                   for x in inputs])
    return np.asarray(out).T


def _torch64(network, states: torch.Tensor, types: torch.Tensor | None) -> np.ndarray:
    net64 = copy.deepcopy(network).to(torch.float64)
    with torch.no_grad():
        out = net64(states) if types is None else net64(states, types)
    return out.numpy().reshape(states.shape[0], -1)


@pytest.mark.parametrize("name, output", [("value", "V"), ("fallback", "u_e"), ("inference_score", "h_L"),
                                          ("adversary", "u_o")])
def test_vehicle_pedestrian_networks_equal_torch(vehicle_pedestrian, vp_states, name, output):
    network = getattr(vehicle_pedestrian, name)
    states, types = vp_states
    function = to_casadi(network)
    assert function.name_out() == [output]
    assert function.name_in()[0] == "z" and function.size1_in(0) == vehicle_pedestrian.state_dim
    opponent = name == "adversary"
    expected = _torch64(network, states, types if opponent else None)
    inputs = (states.numpy(), types.double().numpy()) if opponent else (states.numpy(),)
    got = _casadi_rows(function, *inputs)
    assert got.shape == expected.shape
    assert np.isfinite(expected).all()
    assert np.abs(got - expected).max() <= TOLERANCE


def test_head_and_mlp_alone_equal_torch(vehicle_pedestrian, vp_states):
    states = vp_states[0][:2000]
    value = copy.deepcopy(vehicle_pedestrian.value).to(torch.float64)
    fallback = copy.deepcopy(vehicle_pedestrian.fallback).to(torch.float64)
    with torch.no_grad():
        phi = vehicle_pedestrian.value.features(states)
        head = to_casadi(value, features=False)
        assert head.name_in() == ["features"] and head.name_out() == ["V"]
        assert np.abs(_casadi_rows(head, phi.numpy())[:, 0] - value.head(phi).numpy()).max() <= TOLERANCE
        mlp = mlp_to_casadi(fallback.body)
        raw = fallback.body(fallback.features(states))
        assert np.abs(_casadi_rows(mlp, fallback.features(states).numpy()) - raw.numpy()).max() <= TOLERANCE
        policy_head = to_casadi(fallback, features=False)
        assert np.abs(_casadi_rows(policy_head, fallback.features(states).numpy())
                      - fallback.squash(raw).numpy()).max() <= TOLERANCE


def test_a_perturbed_weight_is_detected(vehicle_pedestrian, vp_states):
    """The comparison can fail: one weight moved by 1e-6 moves V by far more than the tolerance."""
    states = vp_states[0][:2000]
    value = copy.deepcopy(vehicle_pedestrian.value)
    function = to_casadi(value)
    with torch.no_grad():
        value.body.output_layer.weight[0, 3] += 1e-6
    gap = np.abs(_casadi_rows(function, states.numpy())[:, 0] - _torch64(value, states, None)[:, 0]).max()
    assert gap > 1e3 * TOLERANCE


def test_exported_function_differentiates_and_propagates_nan(vehicle_pedestrian, vp_states):
    value = to_casadi(vehicle_pedestrian.value)
    z = vp_states[0][0].numpy()
    gradient = np.asarray(value.jacobian()(z, 0)).ravel()
    step = 1e-6 * np.eye(z.size)
    central = np.array([(float(value(z + e)) - float(value(z - e))) / 2e-6 for e in step])
    assert np.allclose(gradient, central, atol=1e-5)
    broken = z.copy()
    broken[0] = np.nan
    assert np.isnan(float(value(broken)))


def test_adversary_refuses_an_invalid_type_with_nan(vehicle_pedestrian, vp_states):
    adversary = to_casadi(vehicle_pedestrian.adversary)
    z = vp_states[0][0].numpy()
    n_types = vehicle_pedestrian.adversary.spec.n_types
    assert np.isfinite(np.asarray(adversary(z, n_types - 1))).all()
    for bad in (-1, n_types, 0.5):
        assert np.isnan(np.asarray(adversary(z, bad))).all()


def test_bad_inputs_raise_with_a_clear_message(vehicle_pedestrian):
    with pytest.raises(ValueError, match="dtype"):
        to_casadi(vehicle_pedestrian.value, dtype="float32")
    with pytest.raises(TypeError, match="cannot export a Linear"):
        to_casadi(torch.nn.Linear(2, 1))
    with pytest.raises(TypeError, match="must be a toolbox.networks.MLP"):
        mlp_to_casadi(torch.nn.Linear(2, 1))  # type: ignore[arg-type]
    spec = NetworkSpec(kind="value", features="torch", input_dim=3, output_dim=1, width=8, depth=1)
    torch_features = build_network(spec, lambda states: states[..., :3] * 2.0)
    with pytest.raises(ValueError, match="not a lowered CasADi Function"):
        to_casadi(torch_features)
    wrong = build_network(NetworkSpec(kind="value", features="belief_features", input_dim=7, output_dim=1,
                                      width=8, depth=1), vehicle_pedestrian.feature_function("belief_features"))
    with pytest.raises(ValueError, match="returns 43 features, the network's MLP reads 7"):
        to_casadi(wrong)
    with pytest.raises(ValueError, match="unsupported|cannot export a layer"):
        bad = MLP(2, 1, 4, 1)
        bad.layers[1] = torch.nn.Sigmoid()
        mlp_to_casadi(bad)


# ---- the corridor: closed forms, and networks built on its state -----------------------------------
@pytest.fixture(scope="module")
def corridor():
    return scenarios.get("corridor")


@pytest.fixture(scope="module")
def corridor_states(corridor):
    initial = corridor.sample_initial_states(N_STATES, 0)
    return initial.states.to(torch.float64), initial.true_types.long()


@pytest.mark.parametrize("name", ["value", "fallback", "inference_score", "adversary"])
def test_corridor_closed_forms_equal_torch(corridor, corridor_states, name):
    """The corridor's V, π^shield, h_L and pusher are closed forms (LoweredModule), not MLPs: the export
    is their own CasADi Function, still equal to the torch module."""
    module = getattr(corridor, name)
    states, types = corridor_states
    function = to_casadi(module)
    assert function.name_in() == ["z"]
    with torch.no_grad():
        expected = (module(states, types) if name == "adversary" else module(states)).numpy()
    got = _casadi_rows(function, states.numpy())
    assert np.abs(got.reshape(expected.shape) - expected).max() <= TOLERANCE


@pytest.fixture(scope="module")
def corridor_features(corridor):
    """A lowered feature map of the corridor's state: (r, |r|, b(rogue), x_e)."""
    z = ca.SX.sym("z", 4)
    r = z[0] - z[1]
    function = ca.Function("corridor_features", [z], [ca.vertcat(r, ca.fabs(r), z[3], z[0])], ["z"], ["features"])
    return SingleOutput(corridor.lower(function))


@pytest.mark.parametrize("kind, activation, extra", [
    ("value", "relu", {}), ("score", "tanh", {}),
    ("policy", "silu", {"action_low": (-1.0,), "action_high": (1.0,)}),
    ("opponent_policy", "tanh", {"action_low": (-2.0,), "action_high": (2.0,), "n_types": 2}),
])
def test_fresh_networks_on_corridor_features_equal_torch(corridor, corridor_states, corridor_features, kind,
                                                         activation, extra):
    torch.manual_seed(0)
    input_dim = 4 + extra.get("n_types", 0)
    spec = NetworkSpec(kind=kind, features="corridor_features", input_dim=input_dim,
                       output_dim=1, width=32, depth=2, activation=activation, **extra)
    network = build_network(spec, corridor_features).eval()
    states, types = corridor_states
    opponent = kind == "opponent_policy"
    expected = _torch64(network, states, types if opponent else None)
    function = to_casadi(network)
    inputs = (states.numpy(), types.double().numpy()) if opponent else (states.numpy(),)
    assert np.abs(_casadi_rows(function, *inputs) - expected).max() <= TOLERANCE


# ---- the switch decision as one CasADi Function (its VM; the compiled code: tests/test_codegen.py) ------------
def _decide(functions):
    def run(states, task_actions):
        mapped = functions.decision.map(states.shape[0])
        u, status, worst = mapped(states.to(torch.float64).numpy().T, task_actions.to(torch.float64).numpy().T)
        return np.asarray(u).T, np.asarray(status).ravel().astype(np.int64), np.asarray(worst).ravel()
    return run


@pytest.mark.parametrize("name, n, dtype", [("vehicle_pedestrian", 200, torch.float32),
                                            ("vehicle_pedestrian", 200, torch.float64),
                                            ("corridor", 2000, torch.float32),
                                            ("corridor", 2000, torch.float64)])
def test_casadi_switch_decides_as_the_certified_filter(name, n, dtype):
    from test_codegen import _check, _gap, _inputs, agreement

    from toolbox.deploy.casadi_filter import casadi_switch
    from toolbox.filters import make_filter

    certified = make_filter(scenarios.get(name), "switch", level=0.1)
    functions = casadi_switch(certified)  # built from the certified (float32) filter
    reference = certified if dtype == torch.float32 else make_filter(scenarios.get(name, dtype=dtype), "switch",
                                                                      level=0.1)
    states, task_actions = _inputs(reference.scenario, n, seed=7)
    counts = agreement(_decide(functions), reference, states, task_actions, fallback_gap=_gap(reference))
    _check(counts)
    assert counts["statuses"][0] > 0 and counts["statuses"][1] > 0  # kept and fallback rows both compared


def test_the_linearised_constraint_equals_torch_autograd(vehicle_pedestrian, vp_states):
    from toolbox.deploy.casadi_filter import casadi_switch
    from toolbox.filters import make_filter

    functions = casadi_switch(make_filter(vehicle_pedestrian, "switch", level=0.1))
    sc64 = scenarios.get("vehicle_pedestrian", dtype=torch.float64)
    value64 = sc64.value
    states = vp_states[0][:20]
    u = sc64.task_policy(states)
    candidates, mask = sc64.inferred_bound().candidates(states)
    for row in range(states.shape[0]):
        u_o = candidates[row, int(mask[row].nonzero()[0, 0])]
        u_row = u[row].clone().requires_grad_(True)
        v = value64(sc64.step(states[row][None], u_row[None], u_o[None]))[0]
        (gradient,) = torch.autograd.grad(v, u_row)
        v_c, g_c = functions.constraint(states[row].numpy(), u_row.detach().numpy(), u_o.numpy())
        assert abs(float(v_c) - float(v.detach())) <= TOLERANCE
        assert np.abs(np.asarray(g_c).ravel() - gradient.numpy()).max() <= 1e-8
        a, c = functions.halfspace(states[row].numpy(), u_row.detach().numpy(), u_o.numpy(), 0.1)
        expected_c = 0.1 - float(v.detach()) + float(gradient @ u_row.detach())
        assert abs(float(c) - expected_c) <= 1e-8 and np.allclose(np.asarray(a).ravel(), gradient.numpy())


def test_ego_candidates_function_is_checked_against_torch(vehicle_pedestrian):
    from toolbox.deploy.casadi_filter import ego_candidates_function

    good = ego_candidates_function(vehicle_pedestrian)
    assert good.size_out(0) == (2, 12)
    z = ca.SX.sym("z", 18)
    wrong = ca.Function("wrong", [z], [ca.DM.zeros(2, 12) + z[0]])
    with pytest.raises(ValueError, match="differs from the scenario's torch E"):
        ego_candidates_function(vehicle_pedestrian, wrong)
    with pytest.raises(ValueError, match=r"z \(18\) -> \(2 × 12\)"):
        ego_candidates_function(vehicle_pedestrian, ca.Function("short", [z], [ca.DM.zeros(2, 3)]))


# ---- interval extensions (the exported early exit) ---------------------------------------------------------------
def test_interval_extension_holds_the_point_values(vehicle_pedestrian, vp_states):
    from toolbox.deploy.casadi_intervals import interval_function

    features = vehicle_pedestrian.value.casadi_features
    bounds = interval_function(features)
    rng = np.random.default_rng(8)
    for z in vp_states[0][:100].numpy():
        width = rng.uniform(0.0, 0.05, size=z.size)
        lo, hi = (np.asarray(b).ravel() for b in bounds(z - width, z + width))
        points = (z - width) + 2 * width * rng.uniform(size=(64, z.size))
        values = np.asarray(features.map(64)(points.T)).T
        assert np.isfinite(lo).all() and (values >= lo[None] - 1e-12).all() and (values <= hi[None] + 1e-12).all()
        point_lo, point_hi = (np.asarray(b).ravel() for b in bounds(z, z))
        assert np.array_equal(point_lo, point_hi)
        assert np.allclose(point_lo, np.asarray(features(z)).ravel(), rtol=0, atol=1e-12)


def test_interval_rules_give_no_bound_at_poles_and_nan():
    from toolbox.deploy.casadi_intervals import UnsupportedOperation, interval_function

    x, y = ca.SX.sym("x"), ca.SX.sym("y")
    quotient = interval_function(ca.Function("q", [x, y], [x / y]))
    assert np.isnan(float(quotient(1, 2, -1, 1)[0]))  # the divisor's box holds 0
    assert [float(b) for b in quotient(1, 2, 1, 2)] == [0.5, 2.0]
    root = interval_function(ca.Function("r", [x], [ca.sqrt(x)]))
    assert np.isnan(float(root(-1, 4)[0]))
    smallest = interval_function(ca.Function("m", [x, y], [ca.fmin(x, y)]))
    assert np.isnan(float(smallest(np.nan, 1, 0, 1)[0]))  # fmin would swallow the NaN
    with pytest.raises(UnsupportedOperation, match="OP_ATAN2"):
        interval_function(ca.Function("a", [x, y], [ca.atan2(x, y)]))


@pytest.mark.parametrize("name", ["vehicle_pedestrian", "corridor"])
def test_the_early_exit_bound_is_below_the_enumerated_worst_case(name):
    from toolbox.deploy.casadi_filter import lower_bound_function, casadi_switch
    from toolbox.filters import make_filter

    sc = scenarios.get(name)
    flt = make_filter(sc, "switch", level=0.1)
    functions = casadi_switch(flt, early_exit=False)
    lower_bound = lower_bound_function(sc, flt.value, functions.n_candidates)
    states = sc.sample_initial_states(200, 9).states
    task = sc.task_policy(states)
    certified = 0
    for z, u in zip(states.to(torch.float64).numpy(), task.to(torch.float64).numpy()):
        candidates, keep = functions.candidates(z)
        lower, worst = float(lower_bound(z, u, candidates, keep)), float(functions.worst_case(z, u)[0])
        assert not lower > worst + 1e-9
        certified += lower >= 0.1 + 1e-4 * 1.1
    assert certified > 50  # the bound does decide states (61 % and 74 % of P_0 when measured)


def test_nan_values_fail_closed_as_in_the_certified_filter():
    """A V that is NaN outside |r| ≤ 1 (sqrt(1 − |r|)) on the corridor: the NAN_VALUE status, and the exact
    fallback never choosing a NaN candidate (π_net where all are NaN), exactly as the torch filter."""
    from test_codegen import _check, _gap, _inputs, agreement

    from toolbox.deploy.casadi_filter import casadi_switch
    from toolbox.filters import FilterStatus, make_filter
    from toolbox.symbolic.adapters import LoweredModule

    class SqrtValue(LoweredModule):
        def forward(self, states):
            return self._evaluate(states)[..., 0]

    z = ca.SX.sym("z", 4)
    value = SqrtValue(ca.Function("sqrt_value", [z], [ca.sqrt(1 - ca.fabs(z[0] - z[1]))], ["z"], ["V"]),
                      "sqrt(1 - |r|)")
    sc = scenarios.get("corridor")
    flt = make_filter(sc, "switch", level=0.1, value=value)
    functions = casadi_switch(flt)
    states, task_actions = _inputs(sc, 2000, seed=11)
    states = states.clone()
    states[:, 0] = states[:, 1] + 1.5 * (states[:, 0] - states[:, 1])  # |r| up to 1.5: NaN successors
    counts = agreement(_decide(functions), flt, states, task_actions, fallback_gap=_gap(flt))
    _check(counts)
    assert counts["statuses"][FilterStatus.NAN_VALUE] > 0 and counts["statuses"][FilterStatus.TASK] > 0

"""The torch twin of a CasADi SX Function agrees with CasADi's own evaluation, values and derivatives."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox.symbolic import codegen
from toolbox.symbolic.codegen import supported_operations
from toolbox.symbolic.lowering import TorchFunction, lower, lower_cached

VALUE_RTOL = 1e-12
VALUE_ATOL = 1e-14
JACOBIAN_TOL = 1e-10


def casadi_evaluate(f: ca.Function, *flat_inputs: np.ndarray) -> list[np.ndarray]:
    """CasADi's own batched evaluation: inputs (B, rows * cols) column-major → outputs likewise."""
    batch = flat_inputs[0].shape[0]
    args = [np.asarray(x, dtype=float).reshape(batch * f.size2_in(i), f.size1_in(i)).T
            for i, x in enumerate(flat_inputs)]
    outputs = f.map(batch)(*args)
    outputs = outputs if isinstance(outputs, tuple) else (outputs,)
    return [np.asarray(ca.DM(y).full()).T.reshape(batch, -1) for y in outputs]


def assert_twin_matches(f: ca.Function, *flat_inputs: np.ndarray, rtol=VALUE_RTOL, atol=VALUE_ATOL) -> None:
    twin = lower(f)
    outputs = twin(*(torch.from_numpy(x) for x in flat_inputs), as_dict=True)
    for name, expected in zip(f.name_out(), casadi_evaluate(f, *flat_inputs)):
        np.testing.assert_allclose(outputs[name].numpy(), expected, rtol=rtol, atol=atol, equal_nan=True,
                                   err_msg=f"output {name!r} of {f.name()!r}")


def casadi_jacobians(f: ca.Function, *flat_inputs: np.ndarray) -> list[list[np.ndarray]]:
    """[output][input] → (B, numel_out, numel_in) from casadi.jacobian of the output expressions."""
    symbols = f.sx_in()
    expressions = f.call(symbols)
    blocks = [ca.jacobian(y, x) for y in expressions for x in symbols]
    values = casadi_evaluate(ca.Function("jacobians", symbols, blocks), *flat_inputs)
    batch, n_in = flat_inputs[0].shape[0], f.n_in()
    return [[values[o * n_in + i].reshape(batch, f.numel_in(i), f.numel_out(o)).transpose(0, 2, 1)
             for i in range(n_in)] for o in range(f.n_out())]


def twin_jacobians_by_sum(twin: TorchFunction, *inputs: torch.Tensor) -> list[list[torch.Tensor]]:
    """Batched Jacobians without vmap: row j is the gradient of Σ_b y[b, j], as samples are independent."""
    inputs = [x.detach().clone().requires_grad_(True) for x in inputs]
    outputs = twin(*inputs, as_dict=True)
    jacobians = []
    for y in outputs.values():
        rows = [torch.autograd.grad(y[:, j].sum(), inputs, retain_graph=True, allow_unused=True)
                for j in range(y.shape[-1])]
        jacobians.append([torch.stack([torch.zeros_like(x) if r[i] is None else r[i] for r in rows], dim=1)
                          for i, x in enumerate(inputs)])
    return jacobians


def every_operation_function() -> ca.Function:
    """Elementwise expressions that together use every supported operation; x, y ∈ (-0.9, 0.9), p > 0.5."""
    x, y, p = ca.SX.sym("x", 3), ca.SX.sym("y", 3), ca.SX.sym("p", 3)
    outputs = {
        "arithmetic": ca.vertcat(x + y, x - y, x * y, x / p, -x, 2 * x, x**2, 1 / p, x**3),
        "powers": ca.vertcat(p**y, ca.constpow(p, 2.5), p**-1.5, ca.sqrt(p)),
        "transcendental": ca.vertcat(
            ca.exp(x), ca.log(p), ca.expm1(x), ca.log1p(p), ca.sin(x), ca.cos(x), ca.tan(x), ca.asin(x),
            ca.acos(x), ca.atan(x), ca.sinh(x), ca.cosh(x), ca.tanh(x), ca.asinh(x), ca.acosh(1 + p),
            ca.atanh(x), ca.erf(x), ca.erfinv(x)),
        "piecewise": ca.vertcat(
            ca.floor(3 * x), ca.ceil(3 * x), ca.fabs(x), ca.sign(x), ca.atan2(x, y), ca.hypot(x, y),
            ca.fmin(x, y), ca.fmax(x, y), ca.fmod(3 * x, p), ca.copysign(p, x), ca.remainder(5 * x, p),
            ca.if_else(x < y, x * p, y - p)),
        "logic": ca.vertcat(
            x < y, x <= y, x == y, x != y, ca.logic_not(ca.floor(2 * x)), ca.logic_and(x < 0, y),
            ca.logic_or(ca.floor(2 * x), y > 0.5), (x < y) * p),
    }
    return ca.Function("every_operation", [x, y, p], list(outputs.values()), ["x", "y", "p"], list(outputs))


def every_operation_inputs(batch: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.9, 0.9, size=(batch, 3))
    y = rng.uniform(-0.9, 0.9, size=(batch, 3))
    y[::2, 0] = x[::2, 0]  # ties for comparisons, fmin and fmax
    p = rng.uniform(0.5, 3.0, size=(batch, 3))
    return x, y, p


BICYCLE_WHEELBASE_M = 2.9
BICYCLE_DT_S = 0.1
BICYCLE_SPEED_LIMITS_MPS = (0.0, 20.0)
BICYCLE_STEERING_LIMIT_RAD = 0.35


def bicycle_rk4_function() -> ca.Function:
    """One RK4 step of the kinematic bicycle (x, y, v, ψ, δ) under (a, ω), clipped and ψ wrapped to [-π, π)."""
    state, control = ca.SX.sym("state", 5), ca.SX.sym("control", 2)

    def field(s, u):
        return ca.vertcat(s[2] * ca.cos(s[3]), s[2] * ca.sin(s[3]), u[0],
                          s[2] * ca.tan(s[4]) / BICYCLE_WHEELBASE_M, u[1])  # ẋ, ẏ, v̇, ψ̇, δ̇

    h = BICYCLE_DT_S
    k1 = field(state, control)
    k2 = field(state + h / 2 * k1, control)
    k3 = field(state + h / 2 * k2, control)
    k4 = field(state + h * k3, control)
    s = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    speed = ca.fmin(ca.fmax(s[2], BICYCLE_SPEED_LIMITS_MPS[0]), BICYCLE_SPEED_LIMITS_MPS[1])
    steering = ca.fmin(ca.fmax(s[4], -BICYCLE_STEERING_LIMIT_RAD), BICYCLE_STEERING_LIMIT_RAD)
    heading = s[3] - 2 * math.pi * ca.floor((s[3] + math.pi) / (2 * math.pi))
    next_state = ca.vertcat(s[0], s[1], speed, heading, steering)
    return ca.Function("bicycle_rk4", [state, control], [next_state], ["state", "control"], ["next_state"])


def bicycle_inputs(batch: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random states and controls, with rows that land exactly on the speed and steering limits."""
    rng = np.random.default_rng(seed)
    states = np.column_stack([rng.normal(0, 10, batch), rng.normal(0, 10, batch), rng.uniform(-1, 21, batch),
                              rng.uniform(-8, 8, batch), rng.uniform(-0.5, 0.5, batch)])
    controls = np.column_stack([rng.normal(0, 3, batch), rng.normal(0, 1, batch)])
    states[:4, 2], states[:4, 4], controls[:4] = 0.0, BICYCLE_STEERING_LIMIT_RAD, 0.0  # at rest, on the limits
    states[4:8, 2], states[4:8, 4], controls[4:8] = 20.0, -BICYCLE_STEERING_LIMIT_RAD, 0.0
    return states, controls


def softmax_function() -> ca.Function:
    z = ca.SX.sym("logits", 4)
    log_normalizer = ca.logsumexp(z)
    return ca.Function("softmax", [z], [ca.exp(z - log_normalizer), log_normalizer], ["logits"],
                       ["probabilities", "log_sum_exp"])


def test_the_op_table_covers_every_operation_it_claims():
    lowered = lower(every_operation_function()).function
    used = {codegen.OPERATION_NAMES[lowered.instruction_id(k)] for k in range(lowered.n_instructions())}
    assert supported_operations() - {"OP_ASSIGN"} <= used  # OP_ASSIGN: test_assign_copies_register_values


def test_every_operation_matches_casadi():
    assert_twin_matches(every_operation_function(), *every_operation_inputs(batch=64, seed=0))


def test_every_operation_jacobian_matches_casadi():
    f = every_operation_function()
    inputs = every_operation_inputs(batch=16, seed=1)
    twin_jacobians = twin_jacobians_by_sum(lower(f), *(torch.from_numpy(x) for x in inputs))
    for o, name in enumerate(f.name_out()):
        for i, expected in enumerate(casadi_jacobians(f, *inputs)[o]):
            np.testing.assert_allclose(twin_jacobians[o][i].numpy(), expected, rtol=JACOBIAN_TOL,
                                       atol=JACOBIAN_TOL, err_msg=f"d {name} / d {f.name_in(i)}")


def test_clipping_matches_casadi_at_and_beyond_the_limits():
    x = ca.SX.sym("x")
    f = ca.Function("clip", [x], [ca.fmin(ca.fmax(x, -1.0), 2.0)], ["x"], ["clipped"])
    values = np.array([[-3.0], [-1.0 - 1e-15], [-1.0], [-1.0 + 1e-15], [0.0], [2.0 - 1e-15], [2.0], [2.0 + 1e-15],
                       [5.0], [math.inf], [-math.inf]])
    assert_twin_matches(f, values)
    gradients = twin_jacobians_by_sum(lower(f), torch.from_numpy(values))[0][0]
    np.testing.assert_array_equal(gradients.numpy(), casadi_jacobians(f, values)[0][0])
    assert gradients[2, 0, 0] == 0.5 and gradients[6, 0, 0] == 0.5  # CasADi splits the subgradient at ties


@pytest.mark.parametrize(("x", "y"), [(5.0, 2.0), (3.0, 2.0), (-5.0, 2.0), (-3.0, 2.0), (7.5, 2.0), (-7.5, 2.0),
                                      (1e10 + 0.5, 1.0), (0.1, 0.3), (-0.0, 2.0), (7.0, -2.0), (1.0, math.inf)])
def test_fmod_and_remainder_follow_c_at_ties_and_signs(x, y):
    a, b = ca.SX.sym("a"), ca.SX.sym("b")
    f = ca.Function("mods", [a, b], [ca.fmod(a, b), ca.remainder(a, b)], ["a", "b"], ["fmod", "remainder"])
    fmod, remainder = lower(f)(torch.tensor([x], dtype=torch.float64), torch.tensor([y], dtype=torch.float64))
    assert fmod.item() == math.fmod(x, y) and math.copysign(1, fmod.item()) == math.copysign(1, math.fmod(x, y))
    assert remainder.item() == math.remainder(x, y)


def test_bicycle_rk4_matches_casadi_including_rows_on_the_limits():
    states, controls = bicycle_inputs(batch=256, seed=2)
    assert_twin_matches(bicycle_rk4_function(), states, controls)
    next_states = lower(bicycle_rk4_function())(torch.from_numpy(states), torch.from_numpy(controls))
    assert next_states[:8, 2].tolist() == [0.0] * 4 + [20.0] * 4
    assert torch.all(next_states[:, 3] >= -math.pi) and torch.all(next_states[:, 3] < math.pi)


def test_bicycle_jacobian_of_one_sample_matches_casadi():
    f = bicycle_rk4_function()
    states, controls = bicycle_inputs(batch=12, seed=3)
    expected = casadi_jacobians(f, states, controls)[0]
    twin = lower(f)
    for b in range(states.shape[0]):  # the first eight rows sit on a clipping limit
        sample = (torch.from_numpy(states[b]), torch.from_numpy(controls[b]))
        jacobian = torch.autograd.functional.jacobian(twin, sample)
        for i in range(2):
            np.testing.assert_allclose(jacobian[i].numpy(), expected[i][b], rtol=JACOBIAN_TOL, atol=JACOBIAN_TOL)


def test_bicycle_batched_jacobian_matches_casadi():
    f = bicycle_rk4_function()
    states, controls = bicycle_inputs(batch=64, seed=4)
    jacobians = twin_jacobians_by_sum(lower(f), torch.from_numpy(states), torch.from_numpy(controls))[0]
    for i, expected in enumerate(casadi_jacobians(f, states, controls)[0]):
        np.testing.assert_allclose(jacobians[i].numpy(), expected, rtol=JACOBIAN_TOL, atol=JACOBIAN_TOL)


def test_softmax_and_log_sum_exp_match_casadi():
    logits = np.random.default_rng(5).normal(0, 5, size=(64, 4))
    assert_twin_matches(softmax_function(), logits)
    probabilities, _ = lower(softmax_function())(torch.from_numpy(logits))
    torch.testing.assert_close(probabilities.sum(-1), torch.ones(64, dtype=torch.float64), rtol=0, atol=1e-14)


def test_float32_twin_is_close_to_float64():
    twin = lower(bicycle_rk4_function())
    states, controls = (torch.from_numpy(a) for a in bicycle_inputs(batch=128, seed=6))
    single = twin(states.float(), controls.float())
    assert single.dtype == torch.float32
    torch.testing.assert_close(single.double(), twin(states, controls), rtol=1e-5, atol=1e-5)
    logits = torch.from_numpy(np.random.default_rng(7).normal(size=(32, 4)))
    for y32, y64 in zip(lower(softmax_function())(logits.float()), lower(softmax_function())(logits)):
        torch.testing.assert_close(y32.double(), y64, rtol=1e-5, atol=1e-6)


def test_batch_dimensions_broadcast_like_torch():
    twin = lower(bicycle_rk4_function())
    states, controls = bicycle_inputs(batch=12, seed=8)
    states_grid = torch.from_numpy(states[:3]).reshape(3, 1, 5)
    controls_grid = torch.from_numpy(controls[3:7]).reshape(1, 4, 2)
    next_states = twin(states_grid, controls_grid)
    assert next_states.shape == (3, 4, 5)
    pairs_s = np.repeat(states[:3], 4, axis=0)
    pairs_u = np.tile(controls[3:7], (3, 1))
    (expected,) = casadi_evaluate(bicycle_rk4_function(), pairs_s, pairs_u)
    np.testing.assert_allclose(next_states.reshape(12, 5).numpy(), expected, rtol=VALUE_RTOL, atol=VALUE_ATOL)
    with pytest.raises(ValueError, match="do not broadcast"):
        twin(torch.zeros(3, 5, dtype=torch.float64), torch.zeros(4, 2, dtype=torch.float64))


def test_unbatched_and_chained_calls():
    twin = lower(bicycle_rk4_function())
    states, controls = (torch.from_numpy(a) for a in bicycle_inputs(batch=6, seed=9))
    batched = twin(states, controls)
    assert twin(states[2], controls[2]).shape == (5,)
    torch.testing.assert_close(twin(states[2], controls[2]), batched[2], rtol=0, atol=0)
    torch.testing.assert_close(twin(batched, controls), twin(batched.contiguous(), controls), rtol=0, atol=0)


def test_names_keywords_dicts_and_several_outputs():
    twin = lower(softmax_function())
    assert (twin.name, twin.n_in, twin.n_out) == ("softmax", 1, 2)
    assert twin.name_in == ("logits",) and twin.name_out == ("probabilities", "log_sum_exp")
    logits = torch.from_numpy(np.random.default_rng(10).normal(size=(8, 4)))
    probabilities, log_sum_exp = twin(logits)
    assert probabilities.shape == (8, 4) and log_sum_exp.shape == (8, 1)  # a scalar output is (..., 1)
    by_name = twin(logits=logits, as_dict=True)
    assert list(by_name) == ["probabilities", "log_sum_exp"]
    torch.testing.assert_close(by_name["log_sum_exp"], torch.logsumexp(logits, -1, keepdim=True))
    bicycle = lower(bicycle_rk4_function())
    states, controls = (torch.from_numpy(a) for a in bicycle_inputs(batch=4, seed=11))
    torch.testing.assert_close(bicycle(control=controls, state=states), bicycle(states, controls), rtol=0, atol=0)
    torch.testing.assert_close(bicycle(states, control=controls), bicycle(states, controls), rtol=0, atol=0)


def test_matrix_inputs_and_outputs_are_column_major():
    a, b = ca.SX.sym("a", 2, 3), ca.SX.sym("b", 3)
    f = ca.Function("matrices", [a, b], [ca.mtimes(a, b), a.T, ca.sum1(ca.sum2(a))], ["a", "b"],
                    ["product", "transpose", "total"])
    rng = np.random.default_rng(12)
    matrices, vectors = rng.normal(size=(5, 2, 3)), rng.normal(size=(5, 3))
    flat = matrices.transpose(0, 2, 1).reshape(5, 6)  # column-major, as CasADi stores a 2×3
    assert_twin_matches(f, flat, vectors)
    twin = lower(f)
    for y_flat, y_matrix in zip(twin(torch.from_numpy(flat), torch.from_numpy(vectors)),
                                twin(torch.from_numpy(matrices), torch.from_numpy(vectors))):
        torch.testing.assert_close(y_flat, y_matrix, rtol=0, atol=0)
    product, transpose, total = lower(f, matrix_outputs=True)(torch.from_numpy(matrices), torch.from_numpy(vectors))
    assert (product.shape, transpose.shape, total.shape) == ((5, 2, 1), (5, 3, 2), (5, 1, 1))
    np.testing.assert_allclose(product.numpy(), matrices @ vectors[..., None], rtol=1e-14)
    np.testing.assert_array_equal(transpose.numpy(), matrices.transpose(0, 2, 1))
    np.testing.assert_allclose(transpose[3].numpy(), ca.DM(f(matrices[3], vectors[3])[1]).full(), rtol=0)


def test_sparse_inputs_and_outputs():
    x = ca.SX.sym("x", 3)
    d = ca.SX.sym("d", ca.Sparsity.diag(3))
    f = ca.Function("sparse", [x, d], [ca.diag(x), ca.sum1(ca.sum2(d))], ["x", "d"], ["diagonal", "trace"])
    rng = np.random.default_rng(13)
    xs, ds = rng.normal(size=(4, 3)), rng.normal(size=(4, 9))
    diagonal, trace = lower(f)(torch.from_numpy(xs), torch.from_numpy(ds))
    np.testing.assert_array_equal(diagonal.numpy().reshape(4, 3, 3), np.stack([np.diag(r) for r in xs]))
    np.testing.assert_allclose(trace[:, 0].numpy(), ds[:, [0, 4, 8]].sum(-1), rtol=1e-14)  # off-diagonal ignored


def test_constant_outputs_take_the_batch_shape():
    x = ca.SX.sym("x")
    f = ca.Function("constants", [x], [ca.vertcat(x, 3.0, 0.0), ca.SX(2, 1)], ["x"], ["mixed", "zeros"])
    mixed, zeros = lower(f)(torch.ones(2, 3, 1, dtype=torch.float64))
    assert mixed.shape == (2, 3, 3) and zeros.shape == (2, 3, 2)
    assert mixed[..., 1].eq(3.0).all() and mixed[..., 2].eq(0.0).all() and zeros.eq(0.0).all()
    assert lower(f)(0.5)[0].tolist() == [0.5, 3.0, 0.0]  # a scalar input also takes a Python number


def test_assign_copies_register_values():
    x = ca.SX.sym("x")
    template = ca.Function("assign", [x], [x])
    instructions = [  # w1 := w0; w0 := sin(w0); w0 += w1 → sin(x) + x; then w2 := 2, w3 := w2, w2 := w2 + w3
        (ca.OP_INPUT, [0, 0], [0], 0.0), (ca.OP_ASSIGN, [0], [1], 0.0), (ca.OP_SIN, [0], [0], 0.0),
        (ca.OP_ADD, [0, 1], [0], 0.0), (ca.OP_CONST, [], [2], 2.0), (ca.OP_ASSIGN, [2], [3], 0.0),
        (ca.OP_ADD, [2, 3], [2], 0.0), (ca.OP_MUL, [0, 2], [0], 0.0), (ca.OP_OUTPUT, [0], [0, 0], 0.0)]

    class WithAssign:  # the instruction interface of ca.Function, with a hand-written algorithm
        def __getattr__(self, name):
            return getattr(template, name)

        def n_instructions(self):
            return len(instructions)

        def instruction_id(self, k):
            return instructions[k][0]

        def instruction_input(self, k):
            return instructions[k][1]

        def instruction_output(self, k):
            return instructions[k][2]

        def instruction_constant(self, k):
            return instructions[k][3]

    program = codegen.PointProgramWriter(WithAssign()).write()
    namespace = {"torch": torch}
    exec(program.source, namespace)
    constants = tuple(torch.tensor(c, dtype=torch.float64) for c in program.constants)
    x_values = torch.tensor([[0.3], [-1.2]], dtype=torch.float64)
    (y,) = namespace["_program"](constants, torch.float64, (2,), x_values)
    torch.testing.assert_close(y[0], 4.0 * (torch.sin(x_values[:, 0]) + x_values[:, 0]), rtol=0, atol=0)


def test_mx_functions_are_expanded():
    state, control = ca.MX.sym("state", 5), ca.MX.sym("control", 2)
    sx = bicycle_rk4_function()
    mx = ca.Function("bicycle_mx", [state, control], [sx(state, control)], ["state", "control"], ["next_state"])
    states, controls = bicycle_inputs(batch=16, seed=14)
    assert lower(mx).function.is_a("SXFunction")
    assert_twin_matches(mx, states, controls)


def test_unsupported_operation_is_named_at_lowering_time(monkeypatch):
    x = ca.SX.sym("x")
    inner = ca.Function("inner", [x], [ca.cos(x)], {"never_inline": True})
    with pytest.raises(NotImplementedError, match=r"OP_CALL in function 'outer'"):
        lower(ca.Function("outer", [x], [inner(x) * 2]))
    monkeypatch.delitem(codegen.OPERATION_TEMPLATES, "OP_SIN")
    with pytest.raises(NotImplementedError, match=r"unsupported CasADi operation OP_SIN in function 'sine'"):
        lower(ca.Function("sine", [x], [ca.sin(x) + 1]))


def test_bad_inputs_raise_naming_the_argument():
    twin = lower(bicycle_rk4_function())
    states, controls = torch.zeros(3, 5, dtype=torch.float64), torch.zeros(3, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"input 'control' of 'bicycle_rk4' expects last dimension 2"):
        twin(states, torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"input 'state'.*expects last dimension 5"):
        twin(torch.zeros(5, dtype=torch.float64).reshape(5, 1), controls)
    with pytest.raises(ValueError, match=r"input 'control'.*torch.float32"):
        twin(states, controls.float())
    with pytest.raises(ValueError, match=r"input 'state'.*floating"):
        twin(states.long(), controls)
    with pytest.raises(TypeError, match=r"missing inputs \['control'\]"):
        twin(states)
    with pytest.raises(TypeError, match=r"no input named 'u'"):
        twin(states, u=controls)
    with pytest.raises(TypeError, match=r"input 'state' of 'bicycle_rk4' given twice"):
        twin(states, controls, state=states)
    with pytest.raises(TypeError, match="expects a casadi.Function"):
        lower("not a function")


def test_lower_cached_returns_one_lowering_per_function():
    f = bicycle_rk4_function()
    twin = lower_cached(f)
    assert lower_cached(f) is twin and lower_cached(ca.Function(f)) is twin
    assert lower_cached(f, matrix_outputs=True) is not twin
    assert lower_cached(bicycle_rk4_function()) is not twin
    assert "torch.tan(" in twin.source and twin.source.startswith("def _program(")

"""Interval extensions as CasADi Functions, for the switch decision's certified early exit in generated code.

:func:`interval_function` turns an SX Function f into a Function of boxes: ``(lo_0, hi_0, lo_1, hi_1, …) ->
(lo_out_0, hi_out_0, …)``, by walking f's instructions and applying one interval rule per operation. The
rules have the property of :mod:`toolbox.symbolic.intervals` (the torch interval mode): wherever the point
operation is not NaN on the box, its value lies in [lo, hi]; where the box reaches a NaN of the operation or
a pole, the bounds are NaN ("no bound"), and NaN bounds propagate (comparisons, min and max would swallow
them, so their rules are guarded). A NaN bound never certifies anything, because ``NaN >= δ`` is false.

:func:`mlp_interval_expression` is interval bound propagation through an MLP's dense layers, in centre–radius
form (``W c + b``, ``|W| r``), for ReLU and tanh networks.

An operation without a rule raises :class:`UnsupportedOperation`; the decision then enumerates every state.
"""

from __future__ import annotations


import casadi as ca
import torch
from torch import nn

__all__ = ["UnsupportedOperation", "interval_function", "mlp_interval_expression"]

_NAN = float("nan")


class UnsupportedOperation(ValueError):
    """An SX operation (or a layer) without an interval rule."""


def _isnan(x):
    return 1 - ca.logic_or(x <= 0, x > 0)  # x != x is simplified away by CasADi


def _guard(bounds: list[tuple], lo, hi):
    """(lo, hi), or NaN where an operand bound is NaN (for rules built from min, max or comparisons)."""
    total = ca.SX(0)
    for a, b in bounds:
        total = total + a + b  # NaN if a bound is NaN (or +inf meets −inf: no bound, conservatively)
    bad = _isnan(total)
    return ca.if_else(bad, _NAN, lo), ca.if_else(bad, _NAN, hi)


def _min(*xs):
    out = xs[0]
    for x in xs[1:]:
        out = ca.fmin(out, x)
    return out


def _max(*xs):
    out = xs[0]
    for x in xs[1:]:
        out = ca.fmax(out, x)
    return out


def _truth(lo, hi):
    """(certainly nonzero, possibly nonzero) of an interval, as CasADi reads a float as a truth value."""
    certainly = ca.logic_or(lo > 0, hi < 0)
    possibly = ca.logic_not(ca.logic_and(lo == 0, hi == 0))
    return certainly, possibly


def _add(x, y):
    return x[0] + y[0], x[1] + y[1]


def _sub(x, y):
    return x[0] - y[1], x[1] - y[0]


def _mul(x, y):
    p = (x[0] * y[0], x[0] * y[1], x[1] * y[0], x[1] * y[1])
    return _guard([x, y], _min(*p), _max(*p))  # 0 · inf is NaN, and so no bound


def _div(x, y):
    p = (x[0] / y[0], x[0] / y[1], x[1] / y[0], x[1] / y[1])
    lo, hi = _guard([x, y], _min(*p), _max(*p))
    pole = ca.logic_and(y[0] <= 0, y[1] >= 0)  # the divisor's box holds 0
    return ca.if_else(pole, _NAN, lo), ca.if_else(pole, _NAN, hi)


def _neg(x):
    return -x[1], -x[0]


def _twice(x):
    return 2 * x[0], 2 * x[1]


def _sq(x):
    lo = ca.if_else(x[0] >= 0, x[0] * x[0], ca.if_else(x[1] <= 0, x[1] * x[1], 0))
    return _guard([x], lo, _max(x[0] * x[0], x[1] * x[1]))


def _sqrt(x):
    negative = x[0] < 0
    return ca.if_else(negative, _NAN, ca.sqrt(x[0])), ca.if_else(negative, _NAN, ca.sqrt(x[1]))


def _fabs(x):
    lo = ca.if_else(x[0] >= 0, x[0], ca.if_else(x[1] <= 0, -x[1], 0))
    return _guard([x], lo, _max(-x[0], x[1]))


def _monotone(function):
    return lambda x: (function(x[0]), function(x[1]))


def _periodic(function):
    """sin, cos: exact on a point box (the ego part of a successor box is a point), else [−1, 1]."""
    def rule(x):
        point = x[0] == x[1]
        return _guard([x], ca.if_else(point, function(x[0]), -1), ca.if_else(point, function(x[0]), 1))
    return rule


def _fmin(x, y):
    return _guard([x, y], ca.fmin(x[0], y[0]), ca.fmin(x[1], y[1]))


def _fmax(x, y):
    return _guard([x, y], ca.fmax(x[0], y[0]), ca.fmax(x[1], y[1]))


def _le(x, y):
    return _guard([x, y], x[1] <= y[0], x[0] <= y[1])


def _lt(x, y):
    return _guard([x, y], x[1] < y[0], x[0] < y[1])


def _and(x, y):
    (cx, px), (cy, py) = _truth(*x), _truth(*y)
    return _guard([x, y], ca.logic_and(cx, cy), ca.logic_and(px, py))


def _or(x, y):
    (cx, px), (cy, py) = _truth(*x), _truth(*y)
    return _guard([x, y], ca.logic_or(cx, cy), ca.logic_or(px, py))


def _not(x):
    certainly, possibly = _truth(*x)
    return _guard([x], ca.logic_not(possibly), ca.logic_not(certainly))


def _if_else_zero(c, x):
    """c ? x : 0."""
    certainly, possibly = _truth(*c)
    lo = ca.if_else(certainly, x[0], ca.if_else(possibly, ca.fmin(x[0], 0), 0))
    hi = ca.if_else(certainly, x[1], ca.if_else(possibly, ca.fmax(x[1], 0), 0))
    return _guard([c, x], lo, hi)


_RULES = {
    ca.OP_ADD: _add, ca.OP_SUB: _sub, ca.OP_MUL: _mul, ca.OP_DIV: _div, ca.OP_NEG: _neg, ca.OP_TWICE: _twice,
    ca.OP_SQ: _sq, ca.OP_SQRT: _sqrt, ca.OP_FABS: _fabs, ca.OP_EXP: _monotone(ca.exp), ca.OP_TANH: _monotone(ca.tanh),
    ca.OP_SIN: _periodic(ca.sin), ca.OP_COS: _periodic(ca.cos), ca.OP_FMIN: _fmin, ca.OP_FMAX: _fmax,
    ca.OP_LE: _le, ca.OP_LT: _lt, ca.OP_AND: _and, ca.OP_OR: _or, ca.OP_NOT: _not, ca.OP_IF_ELSE_ZERO: _if_else_zero,
}
_NAMES = {getattr(ca, name): name for name in dir(ca) if name.startswith("OP_")}


def interval_function(function: ca.Function, name: str | None = None) -> ca.Function:
    """The interval extension of ``function`` (an SX Function, or one that expands to SX), dense inputs only.

    Args:
        function: f, inputs x_0, x_1, … (dense).
        name: of the result (default ``<f>_interval``).

    Returns:
        ``(x_0_lo, x_0_hi, x_1_lo, x_1_hi, …) -> (y_0_lo, y_0_hi, …)``, every output dense.

    Raises:
        UnsupportedOperation: an operation without a rule, or a sparse input.
    """
    f = function if function.is_a("SXFunction") else function.expand()
    lows, highs = [], []
    for i in range(f.n_in()):
        if not f.sparsity_in(i).is_dense():
            raise UnsupportedOperation(f"input {f.name_in(i)} of {f.name()} is sparse")
        lows.append(ca.SX.sym(f.name_in(i) + "_lo", f.size_in(i)))
        highs.append(ca.SX.sym(f.name_in(i) + "_hi", f.size_in(i)))
    out_lo = [[ca.SX(0)] * f.nnz_out(i) for i in range(f.n_out())]
    out_hi = [[ca.SX(0)] * f.nnz_out(i) for i in range(f.n_out())]
    work: dict[int, tuple] = {}
    for k in range(f.n_instructions()):
        op, args, result = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            i, j = args
            work[result[0]] = (ca.vec(lows[i])[j], ca.vec(highs[i])[j])
        elif op == ca.OP_OUTPUT:
            i, j = result
            out_lo[i][j], out_hi[i][j] = work[args[0]]
        elif op == ca.OP_CONST:
            value = f.instruction_constant(k)
            work[result[0]] = (ca.SX(value), ca.SX(value))
        elif op in _RULES:
            work[result[0]] = _RULES[op](*[work[a] for a in args])
        else:
            raise UnsupportedOperation(f"no interval rule for {_NAMES.get(op, op)} in {f.name()}")
    outputs = []
    names = []
    for i in range(f.n_out()):
        sparsity = f.sparsity_out(i)
        lo, hi = ca.SX(sparsity, ca.vertcat(*out_lo[i])), ca.SX(sparsity, ca.vertcat(*out_hi[i]))
        outputs += [ca.densify(lo), ca.densify(hi)]
        names += [f.name_out(i) + "_lo", f.name_out(i) + "_hi"]
    inputs = [x for pair in zip(lows, highs) for x in pair]
    input_names = [n for i in range(f.n_in()) for n in (f.name_in(i) + "_lo", f.name_in(i) + "_hi")]
    return ca.Function(name or f.name() + "_interval", inputs, outputs, input_names, names, {"cse": True})


def _dm(tensor: torch.Tensor) -> ca.DM:
    array = tensor.detach().to(device="cpu", dtype=torch.float64).numpy()
    return ca.DM(array.reshape(array.shape[0], -1))


def mlp_interval_expression(mlp, lo: ca.MX, hi: ca.MX) -> tuple[ca.MX, ca.MX]:
    """Bounds of an MLP's output over the box [lo, hi] (columns), by interval bound propagation.

    Args:
        mlp: a :class:`~toolbox.networks.MLP` of Linear, ReLU and Tanh layers.
        lo: lower corner (input_dim × 1).
        hi: upper corner.

    Raises:
        UnsupportedOperation: another layer.
    """
    for layer in mlp.layers:
        if isinstance(layer, nn.Linear):
            centre, radius = 0.5 * (lo + hi), 0.5 * (hi - lo)
            centre = ca.mtimes(_dm(layer.weight), centre) + _dm(layer.bias)  # W c + b
            radius = ca.mtimes(_dm(layer.weight.abs()), radius)              # |W| r
            lo, hi = centre - radius, centre + radius
        elif isinstance(layer, nn.ReLU):
            lo, hi = lo * (lo > 0), hi * (hi > 0)  # monotone; NaN stays NaN
        elif isinstance(layer, nn.Tanh):
            lo, hi = ca.tanh(lo), ca.tanh(hi)
        else:
            raise UnsupportedOperation(f"no interval rule for layer {type(layer).__name__}")
    return lo, hi



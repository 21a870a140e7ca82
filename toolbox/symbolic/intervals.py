"""Interval extensions of the CasADi SX operations that :mod:`toolbox.symbolic.lowering` translates.

Each rule maps the bounds of its operands, ``(lo0, hi0[, lo1, hi1])`` (torch tensors that broadcast),
to ``(lo, hi)`` with the property the lowering's interval mode relies on:

    for every point of the operand box at which the point operation is not NaN, its value lies in
    ``[lo, hi]``; and where the box reaches a point at which the operation is NaN, or unbounded
    (a pole, a division by an interval holding 0), ``lo`` and ``hi`` are NaN: "no bound".

A NaN bound therefore never certifies anything (``NaN >= δ`` is False), and every NaN the point program
can produce inside a box shows up as a NaN bound: decisions taken on ``lo >= δ`` agree with the point
evaluation wherever the bound is not NaN. Bounds are computed in the operands' floating dtype with
ordinary rounding, so they are sound up to a few units in the last place per operation; consumers that
compare a bound with a threshold keep a margin (see :mod:`toolbox.filters.early_exit`).

Booleans (comparisons and logic) are intervals inside {0, 1}: ``lo = 1`` where the predicate certainly
holds on the whole box, ``hi = 1`` where it may hold somewhere. CasADi reads a float as true iff it is
nonzero, and so do these rules.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

__all__ = ["INTERVAL_RULES", "interval_rule"]

Bounds = tuple[torch.Tensor, torch.Tensor]

_NAN = float("nan")
_TWO_PI = 2.0 * math.pi


def _no_bound_where(condition: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> Bounds:
    """NaN bounds where ``condition`` (the box reaches a NaN or a pole of the operation)."""
    return torch.where(condition, _NAN, lo), torch.where(condition, _NAN, hi)


def _nan_in(*bounds: torch.Tensor) -> torch.Tensor:
    out = torch.isnan(bounds[0])
    for b in bounds[1:]:
        out = out | torch.isnan(b)
    return out


def _hull(*values: torch.Tensor) -> Bounds:
    """Smallest interval holding all values (NaN if any is NaN)."""
    lo = hi = values[0]
    for v in values[1:]:
        lo, hi = torch.minimum(lo, v), torch.maximum(hi, v)
    return lo, hi


def _increasing(f: Callable[[torch.Tensor], torch.Tensor]) -> Callable[..., Bounds]:
    def rule(lo: torch.Tensor, hi: torch.Tensor) -> Bounds:
        return f(lo), f(hi)
    return rule


def _increasing_on(f: Callable[[torch.Tensor], torch.Tensor], low: float, high: float, *,
                   open_low: bool = False, open_high: bool = False) -> Callable[..., Bounds]:
    """A function increasing on its domain [low, high]; outside (or at an open end) it is NaN or a pole."""
    def rule(lo: torch.Tensor, hi: torch.Tensor) -> Bounds:
        outside = (lo <= low if open_low else lo < low) | (hi >= high if open_high else hi > high)
        return _no_bound_where(outside, f(lo), f(hi))
    return rule


def _decreasing_on(f: Callable[[torch.Tensor], torch.Tensor], low: float, high: float) -> Callable[..., Bounds]:
    def rule(lo: torch.Tensor, hi: torch.Tensor) -> Bounds:
        return _no_bound_where((lo < low) | (hi > high), f(hi), f(lo))
    return rule


def _even(f: Callable[[torch.Tensor], torch.Tensor]) -> Callable[..., Bounds]:
    """An even function increasing in |x| (x², |x|, cosh)."""
    def rule(lo: torch.Tensor, hi: torch.Tensor) -> Bounds:
        f_lo, f_hi = f(lo), f(hi)
        straddles = (lo < 0) & (hi > 0)
        low = torch.where(straddles, f(torch.zeros_like(lo)), torch.minimum(f_lo, f_hi))
        return _no_bound_where(_nan_in(lo, hi), low, torch.maximum(f_lo, f_hi))
    return rule


def _add(a, b, c, d) -> Bounds:
    return a + c, b + d


def _sub(a, b, c, d) -> Bounds:
    return a - d, b - c


def _mul(a, b, c, d) -> Bounds:
    return _hull(a * c, a * d, b * c, b * d)


def _inverse(c, d) -> Bounds:
    """1 / [c, d]: no bound when the interval holds 0 (a pole)."""
    holds_zero = (c <= 0) & (d >= 0)
    return _no_bound_where(holds_zero | _nan_in(c, d), 1.0 / d, 1.0 / c)


def _div(a, b, c, d) -> Bounds:
    inv_lo, inv_hi = _inverse(c, d)
    return _mul(a, b, inv_lo, inv_hi)


def _neg(a, b) -> Bounds:
    return -b, -a


def _twice(a, b) -> Bounds:
    return a + a, b + b


def _is_integer(x: torch.Tensor) -> torch.Tensor:
    return torch.isfinite(x) & (torch.floor(x) == x)


def _pow(a, b, c, d) -> Bounds:
    """x ** y as C ``pow``: negative x only with an integer exponent; 0 ** negative is a pole."""
    degenerate = c == d
    y = c
    # (i) a fixed integer exponent n: monotone on each sign of x
    integer = degenerate & _is_integer(y)
    n = torch.where(integer, y, torch.zeros_like(y))
    p_lo, p_hi = a ** n, b ** n
    straddles = (a < 0) & (b > 0)
    touches_zero = (a <= 0) & (b >= 0)
    even = torch.remainder(n, 2) == 0
    int_lo = torch.where(straddles & even & (n > 0), torch.zeros_like(p_lo), torch.minimum(p_lo, p_hi))
    int_hi = torch.maximum(p_lo, p_hi)
    int_pole = touches_zero & (n < 0)
    # (ii) a fixed non-integer exponent: x ≥ 0, monotone in x
    q_lo, q_hi = a.clamp(min=0) ** y, b.clamp(min=0) ** y
    frac_lo, frac_hi = torch.minimum(q_lo, q_hi), torch.maximum(q_lo, q_hi)
    frac_bad = (a < 0) | ((a <= 0) & (y < 0))
    # (iii) a varying exponent: x > 0, x ** y = exp(y log x)
    log_lo, log_hi = torch.log(a.clamp(min=0)), torch.log(b.clamp(min=0))
    e_lo, e_hi = _mul(log_lo, log_hi, c, d)
    var_lo, var_hi = torch.exp(e_lo), torch.exp(e_hi)
    var_bad = a <= 0
    lo = torch.where(integer, int_lo, torch.where(degenerate, frac_lo, var_lo))
    hi = torch.where(integer, int_hi, torch.where(degenerate, frac_hi, var_hi))
    bad = torch.where(integer, int_pole, torch.where(degenerate, frac_bad, var_bad))
    return _no_bound_where(bad | _nan_in(a, b, c, d), lo, hi)


def _sin(a, b) -> Bounds:
    """sin over [a, b]: the endpoints, plus ±1 where the interval holds a crest or a trough."""
    s_a, s_b = torch.sin(a), torch.sin(b)
    lo, hi = torch.minimum(s_a, s_b), torch.maximum(s_a, s_b)
    crest = torch.ceil((a - 0.5 * math.pi) / _TWO_PI) * _TWO_PI + 0.5 * math.pi <= b
    trough = torch.ceil((a + 0.5 * math.pi) / _TWO_PI) * _TWO_PI - 0.5 * math.pi <= b
    wide = (b - a) >= _TWO_PI
    lo = torch.where(trough | wide, -1.0, lo)
    hi = torch.where(crest | wide, 1.0, hi)
    return _no_bound_where(_nan_in(a, b) | torch.isinf(a) | torch.isinf(b), lo, hi)


def _cos(a, b) -> Bounds:
    c_a, c_b = torch.cos(a), torch.cos(b)
    lo, hi = torch.minimum(c_a, c_b), torch.maximum(c_a, c_b)
    crest = torch.ceil(a / _TWO_PI) * _TWO_PI <= b
    trough = torch.ceil((a - math.pi) / _TWO_PI) * _TWO_PI + math.pi <= b
    wide = (b - a) >= _TWO_PI
    lo = torch.where(trough | wide, -1.0, lo)
    hi = torch.where(crest | wide, 1.0, hi)
    return _no_bound_where(_nan_in(a, b) | torch.isinf(a) | torch.isinf(b), lo, hi)


def _tan(a, b) -> Bounds:
    """tan is increasing between poles; an interval that holds (or nearly holds) a pole has no bound."""
    branch_a = torch.floor((a + 0.5 * math.pi) / math.pi)
    branch_b = torch.floor((b + 0.5 * math.pi) / math.pi)
    t_a, t_b = torch.tan(a), torch.tan(b)
    crosses = (branch_a != branch_b) | (t_a > t_b)  # the second test catches a pole hidden by rounding
    return _no_bound_where(crosses | _nan_in(a, b), t_a, t_b)


def _atan2(a, b, c, d) -> Bounds:
    """atan2(y, x), y ∈ [a, b], x ∈ [c, d]: the corners, unless the box meets the branch cut x < 0, y = 0."""
    lo, hi = _hull(torch.atan2(a, c), torch.atan2(a, d), torch.atan2(b, c), torch.atan2(b, d))
    cut = (c < 0) & (a <= 0) & (b >= 0)
    lo = torch.where(cut, -math.pi, lo)
    hi = torch.where(cut, math.pi, hi)
    return _no_bound_where(_nan_in(a, b, c, d), lo, hi)


def _magnitude(lo, hi) -> Bounds:
    """Bounds of |x|."""
    abs_lo, abs_hi = torch.abs(lo), torch.abs(hi)
    straddles = (lo < 0) & (hi > 0)
    return (torch.where(straddles, torch.zeros_like(lo), torch.minimum(abs_lo, abs_hi)),
            torch.maximum(abs_lo, abs_hi))


def _hypot(a, b, c, d) -> Bounds:
    x_lo, x_hi = _magnitude(a, b)
    y_lo, y_hi = _magnitude(c, d)
    return _no_bound_where(_nan_in(a, b, c, d), torch.hypot(x_lo, y_lo), torch.hypot(x_hi, y_hi))


def _fmin(a, b, c, d) -> Bounds:
    return torch.minimum(a, c), torch.minimum(b, d)


def _fmax(a, b, c, d) -> Bounds:
    return torch.maximum(a, c), torch.maximum(b, d)


def _fabs(a, b) -> Bounds:
    lo, hi = _magnitude(a, b)
    return _no_bound_where(_nan_in(a, b), lo, hi)


def _quotient_rounded(a, b, c, d, rounding: Callable[[torch.Tensor], torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, constant): n = rounding(x / y), and whether it is one integer over the whole box.

    x / y is monotone in each argument when y keeps one sign, so its extremes are at the corners; they are
    widened by a few ulps so that a quotient rounded onto an integer does not hide a jump of n.
    """
    q_lo, q_hi = _hull(a / c, a / d, b / c, b / d)
    slack = 8.0 * torch.finfo(q_lo.dtype).eps * (1.0 + torch.maximum(q_lo.abs(), q_hi.abs()))
    n_lo, n_hi = rounding(q_lo - slack), rounding(q_hi + slack)
    return n_lo, n_lo == n_hi


def _fmod(a, b, c, d) -> Bounds:
    """C fmod(x, y) = x − trunc(x / y) y: exact form where trunc(x / y) is one integer on the box; else
    the sign of x, |fmod| < |y| and |fmod| ≤ |x|. y may not reach 0."""
    _, y_max = _magnitude(c, d)
    lo = torch.where(a >= 0, torch.zeros_like(a), torch.maximum(a, -y_max))
    hi = torch.where(b <= 0, torch.zeros_like(b), torch.minimum(b, y_max))
    n, constant = _quotient_rounded(a, b, c, d, torch.trunc)
    ny_lo, ny_hi = _mul(n, n, c, d)
    lo = torch.where(constant, torch.maximum(lo, a - ny_hi), lo)
    hi = torch.where(constant, torch.minimum(hi, b - ny_lo), hi)
    return _no_bound_where(((c <= 0) & (d >= 0)) | _nan_in(a, b, c, d) | torch.isinf(a) | torch.isinf(b), lo, hi)


def _remainder(a, b, c, d) -> Bounds:
    """C remainder(x, y) = x − rint(x / y) y: exact form where rint(x / y) is one integer on the box; else
    |r| ≤ |y| / 2 and |r| ≤ |x|. y may not reach 0."""
    _, y_max = _magnitude(c, d)
    _, x_max = _magnitude(a, b)
    r = torch.minimum(0.5 * y_max, x_max)  # the sign of r is not that of x: symmetric bounds
    n, constant = _quotient_rounded(a, b, c, d, torch.round)  # torch.round: half to even, as rint
    ny_lo, ny_hi = _mul(n, n, c, d)
    lo = torch.where(constant, torch.maximum(-r, a - ny_hi), -r)
    hi = torch.where(constant, torch.minimum(r, b - ny_lo), r)
    return _no_bound_where(((c <= 0) & (d >= 0)) | _nan_in(a, b, c, d) | torch.isinf(a) | torch.isinf(b), lo, hi)


def _copysign(a, b, c, d) -> Bounds:
    """|x| with the sign of y (the sign bit: -0.0 is negative)."""
    m_lo, m_hi = _magnitude(a, b)
    positive = c > 0
    negative = d < 0
    lo = torch.where(positive, m_lo, torch.where(negative, -m_hi, -m_hi))
    hi = torch.where(positive, m_hi, torch.where(negative, -m_lo, m_hi))
    return _no_bound_where(_nan_in(a, b, c, d), lo, hi)


def _boolean(certainly: torch.Tensor, possibly: torch.Tensor, like: torch.Tensor) -> Bounds:
    one, zero = torch.ones_like(like), torch.zeros_like(like)
    return torch.where(certainly, one, zero), torch.where(possibly, one, zero)


def _broadcast_like(*tensors: torch.Tensor) -> torch.Tensor:
    """A float tensor of the broadcast shape of the operands (for the 0/1 results)."""
    out = tensors[0]
    for t in tensors[1:]:
        out = out + 0 * t
    return out


def _lt(a, b, c, d) -> Bounds:
    # certainly x < y: b < c; certainly not: a >= d (False on NaN, so NaN gives [0, 1])
    return _boolean(b < c, ~(a >= d), _broadcast_like(a, c))


def _le(a, b, c, d) -> Bounds:
    return _boolean(b <= c, ~(a > d), _broadcast_like(a, c))


def _eq(a, b, c, d) -> Bounds:
    certainly = (a == b) & (c == d) & (a == c)
    certainly_not = (b < c) | (d < a)
    return _boolean(certainly, ~certainly_not, _broadcast_like(a, c))


def _ne(a, b, c, d) -> Bounds:
    certainly = (b < c) | (d < a)
    certainly_not = (a == b) & (c == d) & (a == c)
    return _boolean(certainly, ~certainly_not, _broadcast_like(a, c))


def _truth(lo, hi) -> tuple[torch.Tensor, torch.Tensor]:
    """(certainly nonzero, possibly nonzero) of x ∈ [lo, hi]; NaN (nonzero as a point) is possibly nonzero."""
    certainly = (lo > 0) | (hi < 0)
    possibly = ~((lo == 0) & (hi == 0))
    return certainly, possibly


def _not(a, b) -> Bounds:
    certainly, possibly = _truth(a, b)
    return _boolean(~possibly, ~certainly, a)


def _and(a, b, c, d) -> Bounds:
    t0, p0 = _truth(a, b)
    t1, p1 = _truth(c, d)
    return _boolean(t0 & t1, p0 & p1, _broadcast_like(a, c))


def _or(a, b, c, d) -> Bounds:
    t0, p0 = _truth(a, b)
    t1, p1 = _truth(c, d)
    return _boolean(t0 | t1, p0 | p1, _broadcast_like(a, c))


def _if_else_zero(a, b, c, d) -> Bounds:
    """c ? x : 0: x where the condition certainly holds, 0 where it certainly fails, their hull otherwise."""
    certainly, possibly = _truth(a, b)
    zero = torch.zeros_like(_broadcast_like(a, c))
    lo = torch.where(certainly, c, torch.where(possibly, torch.minimum(c, zero), zero))
    hi = torch.where(certainly, d, torch.where(possibly, torch.maximum(d, zero), zero))
    return lo, hi


def _sign(a, b) -> Bounds:
    return torch.sign(a), torch.sign(b)


def _erfinv_rule(erfinv: Callable[[torch.Tensor], torch.Tensor]) -> Callable[..., Bounds]:
    def rule(a, b) -> Bounds:
        # CasADi's erfinv is ±inf at ±1 (a bound only away from ±1) and NaN outside [-1, 1]
        return _no_bound_where((a <= -1) | (b >= 1), erfinv(a), erfinv(b))
    return rule


def _sq(a, b) -> Bounds:
    return _even(lambda x: x * x)(a, b)


INTERVAL_RULES: dict[str, Callable[..., Bounds]] = {
    "OP_ADD": _add,
    "OP_SUB": _sub,
    "OP_MUL": _mul,
    "OP_DIV": _div,
    "OP_NEG": _neg,
    "OP_TWICE": _twice,
    "OP_SQ": _sq,
    "OP_INV": _inverse,
    "OP_POW": _pow,
    "OP_CONSTPOW": _pow,
    "OP_SQRT": _increasing_on(torch.sqrt, 0.0, math.inf),
    "OP_EXP": _increasing(torch.exp),
    "OP_LOG": _increasing_on(torch.log, 0.0, math.inf),
    "OP_EXPM1": _increasing(torch.expm1),
    "OP_LOG1P": _increasing_on(torch.log1p, -1.0, math.inf),
    "OP_SIN": _sin,
    "OP_COS": _cos,
    "OP_TAN": _tan,
    "OP_ASIN": _increasing_on(torch.asin, -1.0, 1.0),
    "OP_ACOS": _decreasing_on(torch.acos, -1.0, 1.0),
    "OP_ATAN": _increasing(torch.atan),
    "OP_SINH": _increasing(torch.sinh),
    "OP_COSH": _even(torch.cosh),
    "OP_TANH": _increasing(torch.tanh),
    "OP_ASINH": _increasing(torch.asinh),
    "OP_ACOSH": _increasing_on(torch.acosh, 1.0, math.inf),
    "OP_ATANH": _increasing_on(torch.atanh, -1.0, 1.0, open_low=True, open_high=True),
    "OP_ERF": _increasing(torch.erf),
    "OP_FLOOR": _increasing(torch.floor),
    "OP_CEIL": _increasing(torch.ceil),
    "OP_SIGN": _sign,
    "OP_FABS": _fabs,
    "OP_ATAN2": _atan2,
    "OP_HYPOT": _hypot,
    "OP_FMIN": _fmin,
    "OP_FMAX": _fmax,
    "OP_FMOD": _fmod,
    "OP_COPYSIGN": _copysign,
    "OP_REMAINDER": _remainder,
    "OP_LT": _lt,
    "OP_LE": _le,
    "OP_EQ": _eq,
    "OP_NE": _ne,
    "OP_NOT": _not,
    "OP_AND": _and,
    "OP_OR": _or,
    "OP_IF_ELSE_ZERO": _if_else_zero,
}
"""Interval rule of every operation with a torch template, keyed by CasADi ``OP_*`` name (OP_ERFINV is
added by the lowering, which owns CasADi's erfinv approximation)."""


def interval_rule(name: str, *, erfinv: Callable[[torch.Tensor], torch.Tensor] | None = None) -> Callable[..., Bounds]:
    """The interval rule of operation ``name``; KeyError if it has none."""
    if name == "OP_ERFINV":
        if erfinv is None:
            raise KeyError("OP_ERFINV needs the lowering's erfinv")
        return _erfinv_rule(erfinv)
    return INTERVAL_RULES[name]

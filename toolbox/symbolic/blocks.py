"""CasADi building blocks shared by every symbolic model: integrators, boxes, angles, likelihoods.

Everything here returns CasADi SX expressions; numeric forms are derived by
:func:`toolbox.symbolic.lowering.lower`.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import casadi as ca

__all__ = [
    "clip",
    "wrap_angle",
    "rk4_step",
    "box_contains",
    "gaussian_log_likelihood",
    "log_softmax",
    "softmax",
]


def clip(x: ca.SX, low, high) -> ca.SX:
    """Elementwise ``min(max(x, low), high)``."""
    return ca.fmin(ca.fmax(x, low), high)


def wrap_angle(angle: ca.SX) -> ca.SX:
    """Wrap an angle to [-π, π)."""
    two_pi = 2.0 * math.pi
    return angle - two_pi * ca.floor((angle + math.pi) / two_pi)


def rk4_step(
    vector_field: Callable[[ca.SX, ca.SX], ca.SX], x: ca.SX, u: ca.SX, dt_s: float
) -> ca.SX:
    """One classical Runge–Kutta step of ẋ = vector_field(x, u), u held constant over dt_s."""
    k1 = vector_field(x, u)
    k2 = vector_field(x + 0.5 * dt_s * k1, u)
    k3 = vector_field(x + 0.5 * dt_s * k2, u)
    k4 = vector_field(x + dt_s * k3, u)
    return x + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def box_contains(u: ca.SX, low: ca.SX, high: ca.SX, tolerance: float = 1e-9) -> ca.SX:
    """1 if ``low - tol <= u <= high + tol`` in every coordinate, else 0 (u, low, high: column vectors)."""
    inside: Any = 1  # an SX once a coordinate is tested
    for i in range(u.shape[0]):
        inside = ca.logic_and(inside, ca.logic_and(u[i] >= low[i] - tolerance, u[i] <= high[i] + tolerance))
    return inside


def gaussian_log_likelihood(u: ca.SX, mean: ca.SX, sigma: float) -> ca.SX:
    """log N(u; mean, σ² I) for column vectors u, mean."""
    m = u.shape[0]
    d = u - mean
    return -0.5 * ca.sumsqr(d) / sigma**2 - m * math.log(sigma) - 0.5 * m * math.log(2.0 * math.pi)


def log_softmax(logits: ca.SX) -> ca.SX:
    """Numerically stable log-softmax of a column vector."""
    peak = ca.mmax(logits)
    shifted = logits - peak
    return shifted - ca.log(ca.sum1(ca.exp(shifted)))


def softmax(logits: ca.SX) -> ca.SX:
    """Numerically stable softmax of a column vector."""
    return ca.exp(log_softmax(logits))

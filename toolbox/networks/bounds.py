"""Interval bound propagation (IBP) through the MLPs: bounds of a network's output over a box of inputs.

:func:`mlp_interval` pushes a box through an ``nn.Sequential`` of ``Linear`` layers and elementwise
activations (ReLU, tanh, SiLU) in centre–radius form: a linear layer maps the centre by ``W c + b`` and
the radius by ``|W| r``; a monotone activation maps the ends; SiLU, which dips to its minimum
≈ −0.2785 at x ≈ −1.2785, takes that minimum where the box holds it. :func:`network_interval` composes
the feature Function's interval twin (:meth:`toolbox.symbolic.lowering.TorchFunction.interval`) with IBP,
giving bounds of V(z) over a box of states.

Bounds are sound in exact arithmetic; computed in floating point they can be off by rounding (the
centre–radius sums are ordered differently from the point evaluation), so a decision that compares a
bound with a threshold keeps a margin.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

__all__ = ["mlp_interval", "mlp_linear_bounds", "mlp_lower_bound_cascade", "network_interval", "supports_interval"]

_SILU_ARGMIN = -1.2784645427610738  # the minimiser of x · sigmoid(x): x = -1 - W(e^-1)
_SILU_MIN = _SILU_ARGMIN * (1.0 / (1.0 + 2.718281828459045 ** (-_SILU_ARGMIN)))


def _activation_interval(layer: nn.Module, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if isinstance(layer, (nn.ReLU, nn.Tanh, nn.Sigmoid)):
        return layer(lo), layer(hi)
    if isinstance(layer, nn.SiLU):
        f_lo, f_hi = layer(lo), layer(hi)
        holds_min = (lo <= _SILU_ARGMIN) & (hi >= _SILU_ARGMIN)
        low = torch.where(holds_min, torch.full_like(lo, _SILU_MIN), torch.minimum(f_lo, f_hi))
        return low, torch.maximum(f_lo, f_hi)
    raise TypeError(f"no interval rule for layer {type(layer).__name__}; expected Linear, ReLU, Tanh, Sigmoid or SiLU")


def mlp_interval(layers: nn.Module, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of ``layers(x)`` over the boxes ``lo <= x <= hi``.

    Args:
        layers: an ``nn.Sequential`` (or a module with one, ``.layers``) of Linear layers and
            elementwise activations.
        lo: (..., d_in) lower corners, the layers' dtype.
        hi: (..., d_in) upper corners.

    Returns:
        (lo, hi), each (..., d_out). NaN in a corner gives NaN bounds.

    Raises:
        ValueError: lo and hi differ in shape, or lo > hi somewhere.
        TypeError: a layer without an interval rule.
    """
    if lo.shape != hi.shape:
        raise ValueError(f"lo and hi must have one shape, got {tuple(lo.shape)} and {tuple(hi.shape)}")
    if bool((lo > hi).any()):
        raise ValueError("lo > hi somewhere; a box needs lo <= hi")
    sequence = getattr(layers, "layers", layers)
    modules = list(sequence) if isinstance(sequence, nn.Sequential) else [sequence]
    for layer in modules:
        if isinstance(layer, nn.Linear):
            centre, radius = 0.5 * (lo + hi), 0.5 * (hi - lo)
            centre = nn.functional.linear(centre, layer.weight, layer.bias)
            radius = nn.functional.linear(radius, layer.weight.abs())
            lo, hi = centre - radius, centre + radius
        else:
            lo, hi = _activation_interval(layer, lo, hi)
    return lo, hi


def _modules(layers: nn.Module) -> list[nn.Module]:
    sequence = getattr(layers, "layers", layers)
    return list(sequence) if isinstance(sequence, nn.Sequential) else [sequence]


def mlp_linear_bounds(layers: nn.Module, lo: torch.Tensor, hi: torch.Tensor, *, lower_only: bool = False
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of a scalar-output ReLU MLP over boxes by linear relaxation (CROWN with IBP pre-activation bounds).

    The pre-activation bounds of every hidden layer come from IBP; then, from the output back to the
    input, each ReLU with bounds l < 0 < u is replaced by linear bounds (above: the chord
    u (z − l) / (u − l); below: z or 0, whichever is closer to it, as CROWN), chosen per neuron by
    the sign of its coefficient. The result is a linear function of the input, bounded exactly over the box.
    For a scalar output the backward pass carries one coefficient vector per state: about the cost of
    two forward passes. Intersected with IBP, so never looser than :func:`mlp_interval`.

    Args:
        layers: Linear / ReLU layers (a ``nn.Sequential`` or a module with ``.layers``), output size 1.
        lo: (..., d_in) lower corners.
        hi: (..., d_in) upper corners.
        lower_only: skip the backward pass of the upper bound (then hi is IBP's).

    Returns:
        (lo, hi), each (..., 1).

    Raises:
        TypeError: a layer other than Linear or ReLU, or an output size other than 1.
    """
    modules = _relu_modules(layers)
    if lo.shape != hi.shape or bool((lo > hi).any()):
        raise ValueError("lo and hi must have one shape and lo <= hi")
    ibp_lo, ibp_hi, pre = _ibp_with_preactivations(modules, lo, hi)
    lower = torch.maximum(ibp_lo, _linear_lower(modules, lo, hi, pre, 1.0)[..., None])
    if lower_only:
        return lower, ibp_hi
    return lower, torch.minimum(ibp_hi, -_linear_lower(modules, lo, hi, pre, -1.0)[..., None])


class _ReluLayers(NamedTuple):
    """A ReLU MLP's layers: the Linear and ReLU layers before the output, and the (scalar) output layer."""

    hidden: list[nn.Linear | nn.ReLU]
    output: nn.Linear


def _relu_modules(layers: nn.Module) -> _ReluLayers:
    modules = _modules(layers)
    hidden, output = [m for m in modules[:-1] if isinstance(m, (nn.Linear, nn.ReLU))], modules[-1]
    if len(hidden) != len(modules) - 1 or not isinstance(output, nn.Linear):
        raise TypeError("mlp_linear_bounds needs Linear and ReLU layers ending in a Linear layer")
    if output.out_features != 1:
        raise TypeError(f"mlp_linear_bounds needs a scalar output, got {output.out_features}")
    return _ReluLayers(hidden, output)


def _ibp_with_preactivations(modules: _ReluLayers, lo: torch.Tensor, hi: torch.Tensor):
    """IBP's output bounds and the pre-activation bounds of every ReLU, in one pass."""
    pre: list[tuple[torch.Tensor, torch.Tensor]] = []
    for layer in [*modules.hidden, modules.output]:
        if isinstance(layer, nn.ReLU):
            pre.append((lo, hi))
            lo, hi = layer(lo), layer(hi)
        else:
            centre = nn.functional.linear(0.5 * (lo + hi), layer.weight, layer.bias)
            radius = nn.functional.linear(0.5 * (hi - lo), layer.weight.abs())
            lo, hi = centre - radius, centre + radius
    return lo, hi, pre


def _linear_lower(modules: _ReluLayers, lo: torch.Tensor, hi: torch.Tensor,
                  pre: list[tuple[torch.Tensor, torch.Tensor]], sign: float) -> torch.Tensor:
    """The backward pass: a lower bound (...,) of sign · y over the box, from linear ReLU relaxations."""
    coefficient = sign * modules.output.weight[0].expand(*lo.shape[:-1], -1)  # (..., width)
    constant = sign * modules.output.bias[0] * torch.ones(lo.shape[:-1], dtype=lo.dtype, device=lo.device)
    relu_index = len(pre)
    for layer in reversed(modules.hidden):
        if isinstance(layer, nn.ReLU):
            relu_index -= 1
            l, u = pre[relu_index]
            # upper line h <= chord · z + intercept: the chord of [l, u] (slope 1 if l >= 0, 0 if u <= 0)
            u_pos, l_neg = u.clamp(min=0), l.clamp(max=0)
            chord = u_pos / (u_pos - l_neg).clamp(min=torch.finfo(l.dtype).tiny)
            intercept = -chord * l_neg
            # lower line h >= slope · z: 1 if active, 0 if inactive, CROWN's choice (u > -l) if unstable
            lower_slope = (u + l > 0).to(l.dtype)
            constant = constant + (coefficient.clamp(max=0) * intercept).sum(-1)
            coefficient = coefficient * torch.where(coefficient >= 0, lower_slope, chord)
        else:
            constant = constant + coefficient @ layer.bias
            coefficient = coefficient @ layer.weight
    centre, radius = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return constant + (coefficient * centre).sum(-1) - (coefficient.abs() * radius).sum(-1)


def mlp_lower_bound_cascade(layers: nn.Module, lo: torch.Tensor, hi: torch.Tensor, threshold: float
                            ) -> tuple[torch.Tensor, torch.Tensor]:
    """IBP on every row, then the linear lower bound of :func:`mlp_linear_bounds` only on the rows whose IBP
    lower bound is below ``threshold`` (or NaN), reusing IBP's pre-activation bounds. (lo, hi), (..., 1)
    with hi from IBP; lo is sound everywhere and equals :func:`mlp_linear_bounds`' on the refined rows."""
    modules = _relu_modules(layers)
    if lo.shape != hi.shape or bool((lo > hi).any()):
        raise ValueError("lo and hi must have one shape and lo <= hi")
    flat_lo, flat_hi = lo.reshape(-1, lo.shape[-1]), hi.reshape(-1, hi.shape[-1])
    out_lo, out_hi, pre = _ibp_with_preactivations(modules, flat_lo, flat_hi)
    rows = (~(out_lo[:, 0] >= threshold)).nonzero(as_tuple=True)[0]
    if rows.numel():
        refined = _linear_lower(modules, flat_lo[rows], flat_hi[rows], [(l[rows], u[rows]) for l, u in pre], 1.0)
        out_lo = out_lo.clone()
        out_lo[rows, 0] = torch.maximum(out_lo[rows, 0], refined)
    return out_lo.reshape(*lo.shape[:-1], 1), out_hi.reshape(*hi.shape[:-1], 1)


def supports_interval(network) -> bool:
    """Whether :func:`network_interval` can bound ``network``: a feature network (V, h_L) whose feature
    Function has an interval twin."""
    features = getattr(network, "feature_map", None)
    return hasattr(network, "body") and callable(getattr(features, "interval", None))


def _feature_interval(features, lo: torch.Tensor, hi: torch.Tensor, points) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of a feature function over the boxes [lo, hi]: a scenario's single-output wrapper
    (``interval(lo, hi, exact=...)``) or a lowered one-input Function (a user's own features, whose
    ``interval`` takes one ``(lo, hi)`` pair per input and returns one pair per output)."""
    names = getattr(features, "name_in", None)
    if names is None:
        return features.interval(lo, hi, exact=points) if points else features.interval(lo, hi)
    if len(names) != 1:
        raise TypeError(f"feature Function {getattr(features, 'name', '?')!r} must take one input (the state), "
                        f"got {list(names)}")
    out = features.interval((lo, hi), exact={names[0]: list(points)} if points else None)
    return out if isinstance(out[0], torch.Tensor) else out[0]


def network_interval(network, states_lo: torch.Tensor, states_hi: torch.Tensor, *, method: str = "ibp",
                     lower_only: bool = False, exact: bool = True, refine_below: float | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Bounds of a scalar feature network (a ValueNetwork or ScoreNetwork) over boxes of states.

    Args:
        network: a network with ``body`` (the MLP) and a feature function with ``interval``.
        states_lo: (..., n) lower corners of the state boxes.
        states_hi: (..., n) upper corners.
        method: "ibp" (:func:`mlp_interval`) or "crown" (:func:`mlp_linear_bounds`, ReLU networks).
        lower_only: with "crown", tighten only the lower bound (the upper one is IBP's).
        exact: evaluate the features of the state entries that are points on every row (lo = hi) as
            points (faster, and tighter).
        refine_below: with "crown" and ``lower_only``, run the linear bounds only on the rows whose IBP
            lower bound is below this value (:func:`mlp_lower_bound_cascade`), for threshold tests.

    Returns:
        (lo, hi), each (...), in the states' dtype: the features' interval twin, then the MLP's bounds.

    Raises:
        TypeError: the network's features have no interval twin.
        ValueError: an unknown ``method``.
    """
    if method not in ("ibp", "crown"):
        raise ValueError(f"method must be 'ibp' or 'crown', got {method!r}")
    if not supports_interval(network):
        raise TypeError(f"{type(network).__name__} has no interval bounds: its features need an interval twin")
    points: list[int] = []
    if exact and states_lo.ndim >= 1 and states_lo.numel():
        points = (states_lo == states_hi).reshape(-1, states_lo.shape[-1]).all(dim=0).nonzero()[:, 0].tolist()
    f_lo, f_hi = _feature_interval(network.feature_map, states_lo, states_hi, points)
    dtype = network.body.layers[0].weight.dtype
    f_lo, f_hi = f_lo.to(dtype), f_hi.to(dtype)
    if method == "crown" and refine_below is not None and lower_only:
        lo, hi = mlp_lower_bound_cascade(network.body, f_lo, f_hi, refine_below)
    elif method == "crown":
        lo, hi = mlp_linear_bounds(network.body, f_lo, f_hi, lower_only=lower_only)
    else:
        lo, hi = mlp_interval(network.body, f_lo, f_hi)
    return lo[..., 0].to(states_lo.dtype), hi[..., 0].to(states_lo.dtype)

"""The one adapter from a lowered CasADi Function to what the layers above call: a tensor, a module.

A :class:`~toolbox.symbolic.lowering.TorchFunction` returns a tensor for one output and a tuple for
several. :func:`outputs` and :func:`first_output` normalise that; :class:`SingleOutput` is a lowered
Function of the state called for its only output (the scenarios' feature maps); :class:`LoweredModule`
is the same as a parameter-free ``torch.nn.Module`` (closed-form "networks").
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import torch
from torch import nn

from toolbox.symbolic.lowering import TorchFunction, lower

__all__ = ["outputs", "first_output", "SingleOutput", "LoweredModule", "casadi_function"]


def outputs(result: Any) -> tuple[torch.Tensor, ...]:
    """A twin's result as a tuple of tensors (one output gives a 1-tuple)."""
    return tuple(result) if isinstance(result, (tuple, list)) else (result,)


def first_output(result: Any) -> torch.Tensor:
    """A twin's first (for a single-output Function: only) output."""
    return result[0] if isinstance(result, (tuple, list)) else result


class SingleOutput:
    """Calls a lowered Function of one input (the state) and returns its only output.

    Attributes:
        twin: the :class:`~toolbox.symbolic.lowering.TorchFunction`.
    """

    def __init__(self, twin: TorchFunction) -> None:
        if not isinstance(twin, TorchFunction):
            raise TypeError(f"twin must be a lowered Function (TorchFunction), got {type(twin).__name__}")
        self.twin = twin

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        return first_output(self.twin(states))

    def interval(self, lo: torch.Tensor, hi: torch.Tensor, exact=()) -> tuple[torch.Tensor, torch.Tensor]:
        """Bounds of the only output over the boxes [lo, hi] (the twin's interval mode); ``exact``: the
        entries where lo = hi on every row."""
        out = self.twin.interval((lo, hi), exact={self.twin.name_in[0]: exact})
        return out if isinstance(out[0], torch.Tensor) else out[0]


def casadi_function(features: Any) -> ca.Function | None:
    """The CasADi Function behind a lowered callable: a :class:`~toolbox.symbolic.lowering.TorchFunction`, or
    a :class:`SingleOutput` of one; None for anything else (e.g. a feature map written in torch)."""
    twin = features.twin if isinstance(features, SingleOutput) else features
    return twin.function if isinstance(twin, TorchFunction) else None


class LoweredModule(nn.Module):
    """A CasADi Function of the state as a parameter-free, autograd-differentiable module.

    Subclasses define ``forward`` from :meth:`_evaluate` (the Function's only output, as lowered).

    Args:
        function: the CasADi Function, one output.
        description: what :meth:`describe` returns (it enters the network hash of a parameter-free module).
    """

    def __init__(self, function: ca.Function, description: str) -> None:
        super().__init__()
        self.function = function
        self._twin = SingleOutput(lower(function))
        self._description = description

    def _evaluate(self, states: torch.Tensor) -> torch.Tensor:
        return self._twin(states)

    def describe(self) -> str:
        return self._description

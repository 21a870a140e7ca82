"""The numerics backends of the filters' decision kernel (:mod:`toolbox.filters.kernel`).

A filter decides from three quantities at its states z, for actions u it checks:

    worst(z, u)        = min over the bound's valid candidates u_o^k of V(F(z, u, u_o^k)), and its argmin
    (v, ∇_u v)(z, ū)   = V(F(z, ū, u_o*)) and its slope in u, at the worst candidate u_o* (the QP's constraint)
    π^shield(z)        the fallback action

A backend computes them; the kernel turns them into decisions, the same code for every backend. A call
binds the backend to its states (:class:`NumericsBackend`, the interface), so that what does not depend on u
(the bound's candidates, the opponent and belief part of F) is computed once per call.

Two backends:

* :class:`BatchedTorchBackend` (``"torch-batched"``): the lowered torch twins of F and of V's features, on
  any batch; what verification certifies. It also runs the certified early exit
  (:mod:`toolbox.filters.early_exit`), opponent-set refinement (:mod:`toolbox.filters.refinement`), a
  float64 linearisation and the differentiable QP.
* :class:`toolbox.filters.online.OnlineCasadiBackend` (``"casadi-online"``): one state, evaluated by
  CasADi's virtual machine in float64, then V's MLP in torch; the fast path of one-state calls.

Which backend a filter's one-state calls run on, and so which numerics, is
:func:`toolbox.filters.online.single_state_numerics`; a batch call's is :func:`batched_numerics`.
"""

from __future__ import annotations

import abc
import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from toolbox.filters.early_exit import MIN_ROWS, early_exit_rows, supports_early_exit
from toolbox.filters.refinement import check_refine_steps, refine_worst
from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.bounds import OpponentBound

__all__ = ["BATCHED_BACKEND", "ONLINE_BACKEND", "TorchArrays", "NumpyArrays", "WorstCase", "NumericsBackend",
           "BatchedTorchBackend", "batched_numerics", "successor_value_table", "enumerate_worst", "float64_copy"]

BATCHED_BACKEND = "torch-batched"
"""The numerics of every batch call (and so of every certificate): the lowered torch twins and the networks."""
ONLINE_BACKEND = "casadi-online"
"""The numerics of a one-state call on the fast path: CasADi (float64) for F, φ and the margin, then the MLP."""


def batched_numerics(scenario) -> tuple[str, str]:
    """(backend, dtype) of a filter's batch path: ``("torch-batched", "float32")`` for a float32 scenario."""
    return BATCHED_BACKEND, str(getattr(scenario, "dtype", torch.float32)).replace("torch.", "")


class TorchArrays:
    """The array operations of the decision kernels, on torch tensors (the batched backend's arrays).

    Beside these, the kernels index (``x[rows]``, ``x[rows] = values``, ``rows[mask]``) and compare with the
    operators numpy and torch share.
    """

    name = "torch"

    @staticmethod
    def array(x: torch.Tensor) -> torch.Tensor:
        """A tensor of the filter's call as this namespace's array (itself)."""
        return x

    @staticmethod
    def tensor(x: torch.Tensor) -> torch.Tensor:
        """An array of this namespace as a tensor (itself)."""
        return x

    @staticmethod
    def rows_where(mask: torch.Tensor) -> torch.Tensor:
        """The ascending indices of the True rows of a (B,) mask."""
        return mask.nonzero(as_tuple=True)[0]

    @staticmethod
    def statuses(rules, otherwise: int, like: torch.Tensor) -> torch.Tensor:
        """(B,) int8 codes: per row, the status of the first rule ``(mask (B,), status)`` whose mask holds there
        (a None mask never holds), else ``otherwise``; B and the device are those of ``like``."""
        codes = torch.full((like.shape[0],), int(otherwise), dtype=torch.int8, device=like.device)
        for mask, status in reversed(rules):
            if mask is not None:
                codes.masked_fill_(mask, int(status))
        return codes

    @staticmethod
    def copy(x: torch.Tensor) -> torch.Tensor:
        """A copy that keeps x's autograd graph (:meth:`detach` first to drop it)."""
        return x.clone()

    @staticmethod
    def detach(x: torch.Tensor) -> torch.Tensor:
        return x.detach() if x.requires_grad else x

    @staticmethod
    def cast(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return x.to(like.dtype)

    where = staticmethod(torch.where)
    clamp = staticmethod(torch.clamp)


class NumpyArrays:
    """The same operations on numpy arrays: the one-state backend's, where a numpy operation on a one-row array
    costs a fraction of a torch operation. Inputs come in as tensors (:meth:`array`) and the kernel's results
    go out as tensors (:meth:`tensor`), so the filters' outputs are the same type on both backends."""

    name = "numpy"

    @staticmethod
    def array(x: torch.Tensor) -> np.ndarray:
        return x.detach().numpy()

    @staticmethod
    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x))

    rows_where = staticmethod(np.flatnonzero)

    @staticmethod
    def statuses(rules, otherwise: int, like: np.ndarray) -> np.ndarray:
        codes = np.full(like.shape[0], int(otherwise), dtype=np.int8)
        for mask, status in reversed(rules):
            if mask is not None:
                codes[mask] = int(status)
        return codes

    @staticmethod
    def copy(x: np.ndarray) -> np.ndarray:
        return x.copy()

    @staticmethod
    def detach(x: np.ndarray) -> np.ndarray:
        return x

    @staticmethod
    def cast(x: np.ndarray, like: np.ndarray) -> np.ndarray:
        return x.astype(like.dtype, copy=False)

    where = staticmethod(np.where)
    clamp = staticmethod(np.clip)


_BOOL_DTYPES = (torch.bool, np.dtype(bool))


@dataclass(frozen=True, eq=False)
class WorstCase:
    """The worst case over the bound's candidates at R checked (state, action) rows.

    Attributes:
        value: (R,) min over the valid candidates of V(F(z, u, u_o^k)); NaN where one of them is NaN
            (always: a backend sets it), +inf where none is valid; on ``certified`` rows the certified
            lower bound (≤ the min).
        argmin: (R,) the minimising candidate's index among the bound's K candidates.
        nan: (R,) bool, some V was NaN.
        empty: (R,) bool, no valid candidate.
        certified: (R,) bool, decided by the early exit's lower bound without enumeration; None when the
            early exit did not run.
        refinement: where refinement found the minimum inside a box, or None when it did not run:
            (refined (R,) bool, box (R,) long, fraction (R, m_o) = (u_o − low) / (high − low) in that box).
    """

    value: torch.Tensor
    argmin: torch.Tensor
    nan: torch.Tensor
    empty: torch.Tensor
    certified: torch.Tensor | None = None
    refinement: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    def passes(self, level: float) -> torch.Tensor:
        """(R,) bool: the check V ≥ δ holds (False on NaN rows, whose value is NaN, and on empty rows)."""
        return (self.value >= level) & ~self.empty

    def select(self, index) -> "WorstCase":
        """The rows ``index``: an integer index or a bool mask, of the same array type as the fields (itself for a
        mask that holds on every row)."""
        if index.dtype in _BOOL_DTYPES and bool(index.all()):
            return self
        pick = lambda x: x[index]  # noqa: E731
        return WorstCase(value=pick(self.value), argmin=pick(self.argmin), nan=pick(self.nan), empty=pick(self.empty),
                         certified=None if self.certified is None else pick(self.certified),
                         refinement=None if self.refinement is None else tuple(map(pick, self.refinement)))


class NumericsBackend(abc.ABC):
    """The interface of a numerics backend, bound to the states of one filter call.

    Its results are arrays of ``arrays`` (:class:`TorchArrays` or :class:`NumpyArrays`), the namespace the
    kernels then compute in; row indices passed to it are of that namespace too.

    Attributes:
        states: (B, n) the call's states.
        backend: the numerics' name, e.g. ``"torch-batched"``.
        dtype: the numerics' float type, e.g. ``"float32"``.
        arrays: the array namespace of its results.
    """

    states: torch.Tensor
    backend: str
    dtype: str
    arrays: Any = TorchArrays  # TorchArrays or NumpyArrays: the same static methods

    @abc.abstractmethod
    def worst(self, rows: torch.Tensor | None, actions: torch.Tensor, *, level: float) -> WorstCase:
        """The worst case over the bound's candidates at ``states[rows]`` (all rows for None) and ``actions``
        (R, m_e), not differentiated. ``level`` is δ: a backend may decide rows that clear it by a certified
        bound (``certified``) or refine only the rows that pass it."""

    @abc.abstractmethod
    def value_and_gradient(self, rows: torch.Tensor, actions: torch.Tensor, worst: WorstCase, *,
                           differentiable: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """V(F(z, u, u_o*)) (R,), ∇_u V(F(z, u, u_o*)) (R, m_e) and u as used (R, m_e), at ``states[rows]``
        and ``actions``, where u_o* is the worst candidate ``worst`` (of the same R rows) found.

        The three are in the backend's linearisation dtype; with ``differentiable`` they keep the
        autograd graph to z, u and V's parameters (``create_graph``)."""

    @abc.abstractmethod
    def fallback(self, rows: torch.Tensor) -> torch.Tensor:
        """π^shield at ``states[rows]``, (R, m_e)."""


def successor_value_table(scenario, value, bound, states, ego_actions, *, candidates=None, mask=None
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """V(F(z, u_e, u_o^k)) for the bound's valid candidates, evaluated as one flat batch of the valid pairs.

    Args:
        scenario: the system whose F is evaluated.
        value: V, (P, n) -> (P,).
        bound: the opponent set.
        states: (B, n).
        ego_actions: (B, m_e).
        candidates: (B, K, m_o) the bound's candidates at ``states``, if already computed (else computed here).
        mask: (B, K) their mask, with ``candidates``.

    Returns:
        (table (B, K) with +inf where candidate k is invalid, candidates (B, K, m_o), mask (B, K),
        has_nan (B,): some valid candidate's V is NaN).
    """
    if candidates is None or mask is None:
        candidates, mask = bound.candidates(states)
    B, K = mask.shape
    rows, cols = mask.nonzero(as_tuple=True)
    successors = scenario.successors(states[rows], ego_actions[rows], candidates[rows, cols][:, None, :],
                                     check=False)[:, 0]
    v = value(successors)
    table = torch.full((B, K), float("inf"), dtype=v.dtype, device=v.device)
    table[rows, cols] = v
    has_nan = torch.zeros(B, dtype=torch.bool, device=v.device)
    has_nan[rows[torch.isnan(v)]] = True
    return table, candidates, mask, has_nan


def enumerate_worst(scenario, value, bound, states: torch.Tensor, ego_actions: torch.Tensor, *,
                    candidates: torch.Tensor | None = None, mask: torch.Tensor | None = None) -> WorstCase:
    """The worst case over the bound's valid candidates, by enumeration: the one place it is computed from the
    table of :func:`successor_value_table` (the filters, the early exit's remainder, ``worst_successor_value``)."""
    table, candidates, mask, nan = successor_value_table(scenario, value, bound, states, ego_actions,
                                                         candidates=candidates, mask=mask)
    worst, argmin = torch.nan_to_num(table, nan=-math.inf, posinf=math.inf).min(dim=1)
    return WorstCase(value=torch.where(nan, math.nan, worst), argmin=argmin, nan=nan, empty=~mask.any(dim=1))


class BatchedTorchBackend(NumericsBackend):
    """The batched torch backend: the lowered twins of F and of V's features, on any batch.

    Args:
        scenario: the system whose F is evaluated.
        value: V, a callable (P, n) -> (P,); differentiable by autograd for :meth:`value_and_gradient`.
        bound: the opponent set.
        fallback: π^shield, a callable (R, n) -> (R, m_e).
        states: (B, n) the call's states.
        early_exit: decide rows whose certified lower bound clears δ without enumerating them
            (:mod:`toolbox.filters.early_exit`; only where V supports it, and on calls of at least
            :data:`~toolbox.filters.early_exit.MIN_ROWS` rows, where it pays).
        refine_steps: opponent-set refinement on the rows the vertex check passes (0: none).
        value64: V in float64 for the linearisation (``float64_linearisation``), or None.
        differentiable: the bound's candidates keep their graph to z, for u_o* in :meth:`value_and_gradient`.
    """

    backend = BATCHED_BACKEND

    def __init__(self, scenario: InteractionScenario, value, bound: OpponentBound, fallback, states: torch.Tensor, *,
                 early_exit: bool = False, refine_steps: int = 0, value64=None, differentiable: bool = False) -> None:
        self.scenario, self.value, self.bound, self._fallback = scenario, value, bound, fallback
        self.states = states
        self.dtype = batched_numerics(scenario)[1]
        self.early_exit = bool(early_exit) and supports_early_exit(scenario, value)
        self.refine_steps = check_refine_steps(refine_steps)
        self.value64 = value64
        self.differentiable = bool(differentiable)
        self._all: tuple[torch.Tensor, torch.Tensor] | None = None

    def _candidates(self, rows: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The bound's candidates and mask at ``states[rows]``; computed once for all rows when first needed
        for all of them, else for the rows asked (the early exit enumerates only the rows it leaves)."""
        if rows is None or self._all is not None:
            if self._all is None:  # with the graph to z when differentiable, even if asked under no_grad
                with torch.set_grad_enabled(self.differentiable):
                    self._all = self.bound.candidates(self.states if self.differentiable else self.states.detach())
            return self._all if rows is None else (self._all[0][rows], self._all[1][rows])
        return self.bound.candidates(self.states[rows].detach())

    @torch.no_grad()
    def _enumerate(self, rows: torch.Tensor | None, actions: torch.Tensor) -> WorstCase:
        states = (self.states if rows is None else self.states[rows]).detach()
        candidates, mask = self._candidates(rows)
        return enumerate_worst(self.scenario, self.value, self.bound, states, actions.detach(),
                               candidates=candidates.detach(), mask=mask)

    @torch.no_grad()
    def worst(self, rows: torch.Tensor | None, actions: torch.Tensor, *, level: float) -> WorstCase:
        states = (self.states if rows is None else self.states[rows]).detach()
        if self.early_exit and states.shape[0] >= MIN_ROWS:
            certified, lower = early_exit_rows(self.scenario, self.value, self.bound, states, actions.detach(), level)
            rest = (~certified).nonzero(as_tuple=True)[0]
            enumerated = self._enumerate(rest if rows is None else rows[rest], actions[rest])
            value = lower.clone()
            value[rest] = enumerated.value.to(value.dtype)
            argmin = torch.zeros(states.shape[0], dtype=torch.long, device=states.device)
            argmin[rest] = enumerated.argmin
            nan, empty = torch.zeros_like(certified), torch.zeros_like(certified)
            nan[rest], empty[rest] = enumerated.nan, enumerated.empty
            result = WorstCase(value=value, argmin=argmin, nan=nan, empty=empty, certified=certified)
        else:
            result = self._enumerate(rows, actions)
        if self.refine_steps:  # refinement can only lower the value: only enumerated rows that pass the check
            passed = result.passes(level) if result.certified is None else result.passes(level) & ~result.certified
            check = passed.nonzero(as_tuple=True)[0]
            value, nan = result.value.clone(), result.nan.clone()
            refined = torch.zeros_like(nan)
            box = torch.zeros_like(result.argmin)
            fraction = value.new_zeros(value.shape[0], self._candidates(rows)[0].shape[-1])
            if check.numel():
                r = refine_worst(self.scenario, self.value, self.bound, states[check], actions[check].detach(),
                                 steps=self.refine_steps)
                lower = r.value.to(value.dtype) < value[check]
                value[check] = torch.where(lower, r.value.to(value.dtype), value[check])
                nan[check[r.nan]] = True
                refined[check[lower]] = True
                box[check], fraction[check] = r.box, r.fraction.to(fraction.dtype)
            result = WorstCase(value=torch.where(nan, math.nan, value), argmin=result.argmin, nan=nan,
                               empty=result.empty, certified=result.certified, refinement=(refined, box, fraction))
        return result

    def opponent(self, rows: torch.Tensor, worst: WorstCase) -> torch.Tensor:
        """u_o* (R, m_o): the worst candidate, or the refined point, as a function of the candidates and
        (refined rows) of the bound's boxes at ``states[rows]``, so that gradients reach z."""
        candidates, _ = self._candidates(None)
        u_o = candidates[rows, worst.argmin]
        if worst.refinement is not None and bool(worst.refinement[0].any()):
            refined, box, fraction = worst.refinement
            boxes = self.bound.boxes(self.states[rows])
            assert boxes is not None  # refinement ran, so the bound has boxes
            low, high, _ = boxes
            arange = torch.arange(rows.numel(), device=rows.device)
            lo, hi = low[arange, box], high[arange, box]
            u_o = torch.where(refined[:, None], lo + fraction * (hi - lo), u_o)
        return u_o

    def value_and_gradient(self, rows, actions, worst, *, differentiable):
        states, u, u_o = self.states[rows], actions, self.opponent(rows, worst)
        value = self.value
        with torch.enable_grad():
            if self.value64 is not None and states.dtype != torch.float64:
                states, u, u_o = states.double(), u.double(), u_o.double()
                value = self.value64
            if not differentiable:
                states, u_o, u = states.detach(), u_o.detach(), u.detach().requires_grad_(True)
            elif not u.requires_grad:
                u = u.detach().requires_grad_(True)
            successors = self.scenario.successors(states, u, u_o[:, None, :], check=False)[:, 0]
            v = value(successors)
            if not v.requires_grad:
                raise ValueError("value must be differentiable by torch autograd (its output has no graph)")
            (a,) = torch.autograd.grad(v.sum(), u, create_graph=differentiable, allow_unused=True)
        if a is None:  # V does not depend on the ego action
            a = torch.zeros_like(u)
        return v, a, u

    def fallback(self, rows):
        return self._fallback(self.states[rows])


def float64_copy(value, cached: tuple | None) -> tuple:
    """(value, its float64 copy) for a float64 linearisation: a deep copy in float64 if V is a torch module
    (reused from ``cached`` while V is the same object), else V itself."""
    if not isinstance(value, torch.nn.Module):
        return value, value
    if cached is None or cached[0] is not value:
        cached = (value, copy.deepcopy(value).double())
    return cached

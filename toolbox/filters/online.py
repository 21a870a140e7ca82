"""The filters' single-state fast path: CasADi's own numeric evaluation instead of the batched torch twins.

At B = 1 the lowered twins (:mod:`toolbox.symbolic.lowering`) cost ~2 µs of torch overhead per SX
instruction, and one filter call runs thousands of them. Here the same CasADi Functions are evaluated
by CasADi's virtual machine on float64 numpy buffers:

    Û(z) = {u_o^1, …, u_o^K} and its mask                   ``hypotheses.inferred_bound()`` (or D), eq. 5
    y_k(z, u) = (F(z, u, u_o^k); φ(F(z, u, u_o^k)))         F = ``system.joint_step()`` (eq. 3), φ = V's features
    J(z, u, u_o) = ∂φ(F(z, u, u_o))/∂u                       CasADi's Jacobian, at u_o = u_o* only

y is one SX Function of (z, u, u_o), its rows split by their structural dependence on u: the opponent
and belief part (the Bayes update and Û of the successor, ~80 % of it) is evaluated once per state, the
ego part once per ego action checked. Both are folded over the distinct valid candidates by
``Function.map`` (C++ loop; median k ≈ 20 of K = 90), which is ~3× faster than one SX graph over
all K columns (54k instructions per state whatever the mask).

Only the MLP part of V = MLP ∘ φ runs in torch, on the k rows φ(y_k); the QP's slope is
∇_u V(F(z, ū, u_o*)) = Jᵀ ∂MLP/∂φ, torch autograd chained with J. The twins compute in the
scenario's dtype and CasADi in float64, so the two paths agree to that dtype's rounding.

This module is the CasADi numerics backend of the filters' decision kernel (:mod:`toolbox.filters.kernel`):
:class:`OnlineSuccessors` computes the worst case, the value and slope at the worst candidate and
π^shield for one state, and the kernel decides from them exactly as it does from the batched torch
backend (:class:`~toolbox.filters.numerics.BatchedSuccessors`). The filters take it by themselves for one
CPU row (:class:`LazyOnlineEvaluator`, :func:`~toolbox.filters.kernel.bind_successors`) when V is a
:class:`~toolbox.networks.ValueNetwork` over a lowered CasADi feature Function (``V.casadi_features``) and
the bound is the scenario's :class:`~toolbox.scenarios.InferredBound` or :class:`~toolbox.scenarios.FullBound`;
otherwise they keep the batched backend.
"""

from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass

import casadi as ca
import numpy as np
import torch

from toolbox.filters.numerics import (BATCHED_BACKEND, ONLINE_BACKEND, NumpyArrays, Successors, WorstCase,
                                      batched_numerics)
from toolbox.networks.modules import PolicyNetwork, ValueNetwork
from toolbox.scenarios.base import FullBound, InferredBound, InteractionScenario, box_vertices_and_centre

__all__ = ["OnlineEvaluator", "OnlineSuccessors", "SuccessorSet", "OnlinePolicy", "LazyOnlineEvaluator",
           "SuccessorFunctions", "successor_functions", "unsupported_reason", "single_state_numerics",
           "BATCHED_BACKEND", "ONLINE_BACKEND", "batched_numerics"]


# ----------------------------------------------------------------------------- the CasADi Functions


@dataclass(frozen=True, eq=False)
class SuccessorFunctions:
    """The fast path's CasADi Functions for one scenario, feature Function and kind of bound.

    For one candidate u_o, y(z, u_e, u_o) = (F(z, u_e, u_o); φ(F(z, u_e, u_o))) (n + d); its rows are split
    into those that depend on u_e (``ego_rows``) and the rest (``opponent_rows``).

    Attributes:
        candidates: (z, thresholds) -> (candidates (K × m_o), mask (K)): the bound's candidate set.
        opponent_part: (z, u_o) -> y[opponent_rows].
        ego_part: (z, u_e, u_o) -> y[ego_rows].
        feature_jacobian: (z, u_e, u_o) -> (φ(F(z, u_e, u_o)) (d), its Jacobian w.r.t. u_e (d × m_e)).
        opponent_rows: rows of y that do not depend on u_e.
        ego_rows: rows of y that do.
    """

    candidates: ca.Function
    opponent_part: ca.Function
    ego_part: ca.Function
    feature_jacobian: ca.Function
    opponent_rows: np.ndarray
    ego_rows: np.ndarray

    def mapped(self, k: int) -> tuple[ca.Function, ca.Function]:
        """The opponent and ego parts over k candidates (m_o × k), z (and u_e) shared; (rows × k) out."""
        return (self.opponent_part.map(f"{self.opponent_part.name()}_{k}", "serial", k, [0], []),
                self.ego_part.map(f"{self.ego_part.name()}_{k}", "serial", k, [0, 1], []))


def _feature_function(network) -> ca.Function | None:
    """The CasADi Function behind a network's features (its public ``casadi_features``), or None."""
    return getattr(network, "casadi_features", None)


def _build_successor_functions(scenario: InteractionScenario, features: ca.Function, full_box: bool
                               ) -> SuccessorFunctions:
    system, h = scenario.system, scenario.system.hypotheses
    n, n_p = system.state_dim, system.physical_dim
    z = ca.SX.sym("z", n)
    u = ca.SX.sym("u_e", system.ego.control_dim)
    u_o = ca.SX.sym("u_o", system.opponent.control_dim)
    eps = ca.SX.sym("thresholds", len(h.thresholds))
    if full_box:  # D: its vertices and centre at every state
        low, high = (torch.tensor(b, dtype=torch.float64) for b in (system.opponent.control_low,
                                                                      system.opponent.control_high))
        points = box_vertices_and_centre(low, high).numpy()  # FullBound's points, in its order
        candidates, mask = ca.SX(ca.DM(points)), ca.SX(ca.DM.ones(points.shape[0]))
    else:  # Û(z), paper eq. 5
        candidates, mask = h.inferred_bound().call([z[n_p:], z[:n_p], eps])
    (z_next,) = system.joint_step().call([z, u, u_o])  # F(z, u_e, u_o), eq. 3
    (phi,) = features.call([z_next])
    y = ca.vertcat(z_next, phi)
    ego_rows = np.unique(np.asarray(ca.jacobian_sparsity(y, u).row(), dtype=np.int64))
    opponent_rows = np.setdiff1d(np.arange(y.shape[0]), ego_rows)
    options = {"cse": True}
    return SuccessorFunctions(
        candidates=ca.Function("online_candidates", [z, eps], [ca.densify(candidates), ca.densify(mask)],
                               ["z", "thresholds"], ["candidates", "mask"], options),
        opponent_part=ca.Function("online_opponent_part", [z, u_o], [y[opponent_rows.tolist()]],
                                  ["z", "u_o"], ["rows"], options),
        ego_part=ca.Function("online_ego_part", [z, u, u_o], [y[ego_rows.tolist()]],
                             ["z", "u_e", "u_o"], ["rows"], options),
        feature_jacobian=ca.Function("online_feature_jacobian", [z, u, u_o],
                                     [phi, ca.densify(ca.jacobian(phi, u))],
                                     ["z", "u_e", "u_o"], ["features", "jacobian"], options),
        opponent_rows=opponent_rows,
        ego_rows=ego_rows,
    )


_CACHE: "weakref.WeakKeyDictionary[InteractionScenario, dict]" = weakref.WeakKeyDictionary()
_CACHE_LOCK = threading.Lock()


def successor_functions(scenario: InteractionScenario, features: ca.Function, *, full_box: bool
                        ) -> SuccessorFunctions:
    """The fast path's CasADi Functions, built once per (scenario, feature Function, kind of bound).

    The thresholds are an input, so every InferredBound of a scenario shares one build.
    """
    key = (features.__hash__(), bool(full_box))  # CasADi object identity
    with _CACHE_LOCK:
        entry = _CACHE.setdefault(scenario, {}).get(key)
    if entry is None or entry[0] is not features:
        entry = (features, _build_successor_functions(scenario, features, full_box))
        with _CACHE_LOCK:
            _CACHE[scenario][key] = entry
    return entry[1]


class _NumericFunction:
    """A CasADi Function evaluated in place on preallocated float64 buffers (``Function.buffer``).

    Outputs are dense, flattened column-major, and copied out of the buffers.
    """

    def __init__(self, function: ca.Function) -> None:
        self._buffer, self._evaluate = function.buffer()
        self._inputs = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self._outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        # CasADi's bundled stubs declare set_arg / set_res for its own buffer type, not a memoryview
        for i, array in enumerate(self._inputs):
            self._buffer.set_arg(i, memoryview(array))  # type: ignore[arg-type, call-arg]
        for i, array in enumerate(self._outputs):
            self._buffer.set_res(i, memoryview(array))  # type: ignore[arg-type, call-arg]
        self._lock = threading.Lock()

    def __call__(self, *inputs) -> list[np.ndarray]:
        with self._lock:
            for array, value in zip(self._inputs, inputs):
                array[:] = value
            self._evaluate()
            return [array.copy() for array in self._outputs]


def _as_float64(x) -> np.ndarray:
    return np.asarray(x.detach().numpy() if isinstance(x, torch.Tensor) else x, dtype=np.float64)


def _distinct_rows(rows: np.ndarray) -> np.ndarray:
    """Indices (ascending) of the first occurrence of each distinct row of a (k, m) array."""
    order = np.lexsort(rows.T[::-1])  # stable: equal rows keep their order
    ordered = rows[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)
    return np.sort(order[first])


_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


# ----------------------------------------------------------------------------- support


def unsupported_reason(scenario, value, bound) -> str | None:
    """Why the fast path cannot serve (scenario, V, bound), or None if it can."""
    if not isinstance(scenario, InteractionScenario):
        return f"the scenario is a {type(scenario).__name__}, not an InteractionScenario"
    if not isinstance(value, ValueNetwork):
        return f"V is a {type(value).__name__}, not a toolbox.networks.ValueNetwork"
    features = _feature_function(value)
    if features is None:
        return "V's features are not a lowered CasADi Function"
    if features.n_in() != 1 or features.numel_in(0) != scenario.state_dim:
        return f"V's feature Function must take one input of size {scenario.state_dim}"
    if features.numel_out(0) != value.spec.input_dim:
        return f"V's feature Function returns {features.numel_out(0)} features, its MLP takes {value.spec.input_dim}"
    if not isinstance(bound, (InferredBound, FullBound)) or bound.scenario is not scenario:
        return "the bound is not the scenario's InferredBound or FullBound"
    return None


def single_state_numerics(safety_filter) -> tuple[str, str]:
    """(backend, dtype) a one-state call of ``safety_filter`` runs on: the CasADi fast path
    (``("casadi-online", "float64")``) when the filter has ``online`` set, does not refine the opponent set
    (refinement runs on the batch path only, as :func:`~toolbox.filters.kernel.bind_successors` decides) and
    the fast path serves its scenario, V and bound; else the batch path's (see :func:`batched_numerics`)."""
    scenario = getattr(safety_filter, "scenario", None)
    if getattr(safety_filter, "online", False) and not getattr(safety_filter, "refine_steps", 0) and unsupported_reason(
            scenario, getattr(safety_filter, "value", None), getattr(safety_filter, "bound", None)) is None:
        return ONLINE_BACKEND, "float64"
    return batched_numerics(scenario)


# ----------------------------------------------------------------------------- the evaluators


class OnlinePolicy:
    """π(z) of a :class:`~toolbox.networks.PolicyNetwork` for a few rows: φ by CasADi, the MLP in torch.

    Gradients reach the policy's parameters, not the states.

    Raises:
        ValueError: if ``policy`` is not a PolicyNetwork over a lowered CasADi feature Function.
    """

    def __init__(self, policy) -> None:
        features = _feature_function(policy)
        if type(policy) is not PolicyNetwork or features is None:
            raise ValueError(f"OnlinePolicy needs a PolicyNetwork over a CasADi feature Function, got "
                             f"{type(policy).__name__}")
        self.policy = policy
        self._features = _NumericFunction(features)

    @staticmethod
    def supports(policy) -> bool:
        return type(policy) is PolicyNetwork and _feature_function(policy) is not None

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """(B, n) -> (B, m_e); one CasADi call per row."""
        rows = [self._features(_as_float64(z))[0] for z in states]
        phi = torch.as_tensor(np.stack(rows) if rows else np.zeros((0, self.policy.spec.input_dim)),
                              dtype=self.policy.low.dtype)
        return self.policy.squash(self.policy.body.few_rows(phi)).to(states.dtype)  # as forward()


class OnlineEvaluator:
    """V(F(z, u, u_o^k)) over the bound's candidates and ∇_u V(F(z, u, u_o)), one state at a time.

    Args:
        scenario: the interaction scenario whose F the filters use.
        value: V, a :class:`~toolbox.networks.ValueNetwork` over a lowered CasADi feature Function.
        bound: the scenario's :class:`~toolbox.scenarios.InferredBound` or :class:`~toolbox.scenarios.FullBound`.
        fallback: π^shield, served by :class:`OnlinePolicy` when it is a PolicyNetwork over CasADi
            features and called as is otherwise; None leaves :meth:`fallback` unavailable.

    Raises:
        ValueError: if (scenario, value, bound) is not supported (:func:`unsupported_reason`).

    Example:
        >>> evaluator = OnlineEvaluator(sc, value, sc.inferred_bound())   # doctest: +SKIP
        >>> worst, k = evaluator.at(z).worst_case(u)                      # doctest: +SKIP
    """

    def __init__(self, scenario: InteractionScenario, value: ValueNetwork, bound, *, fallback=None) -> None:
        reason = unsupported_reason(scenario, value, bound)
        if reason is not None:
            raise ValueError(f"no online evaluator: {reason}")
        self.scenario, self.value, self.bound = scenario, value, bound
        features = _feature_function(value)
        assert features is not None  # unsupported_reason checked it
        self.functions = successor_functions(scenario, features, full_box=isinstance(bound, FullBound))
        self._candidates = _NumericFunction(self.functions.candidates)
        self._jacobian = _NumericFunction(self.functions.feature_jacobian)
        self._mapped: dict[int, tuple[_NumericFunction, _NumericFunction]] = {}
        self._mapped_lock = threading.Lock()
        thresholds = bound.thresholds if isinstance(bound, InferredBound) else scenario.default_thresholds
        # the batched path compares beliefs with thresholds in the scenario's dtype
        self._thresholds = torch.tensor(thresholds, dtype=scenario.dtype).to(torch.float64).numpy()
        self.n_candidates = self.functions.candidates.size1_out(0)
        self._mlp_dtype = value.body.dtype  # V's weights' dtype (the evaluator is rebuilt if V is replaced)
        self._policy = None
        if fallback is not None:
            self._policy = OnlinePolicy(fallback) if OnlinePolicy.supports(fallback) else fallback

    def at(self, state) -> "SuccessorSet":
        """The successors of one state z (n,), with the part of F and φ that does not depend on u evaluated."""
        return SuccessorSet(self, _as_float64(state))

    def bind(self, states: torch.Tensor) -> "OnlineSuccessors":
        """This backend bound to one state (1, n), for the decision kernel (:mod:`toolbox.filters.kernel`)."""
        return OnlineSuccessors(self, states)

    def fallback(self, states: torch.Tensor) -> torch.Tensor:
        """π^shield(z) (B, m_e)."""
        if self._policy is None:
            raise ValueError("this OnlineEvaluator was built without a fallback")
        return self._policy(states)

    def _parts(self, k: int) -> tuple[_NumericFunction, _NumericFunction]:
        """The opponent and ego parts mapped over k candidates (built on first use of each k)."""
        if k not in self._mapped:
            with self._mapped_lock:
                opponent, ego = self.functions.mapped(k)
                self._mapped[k] = (_NumericFunction(opponent), _NumericFunction(ego))
        return self._mapped[k]

    def _mlp(self, phi: np.ndarray, *, requires_grad: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(input, output) of V's MLP on feature rows (P, d) -> (P,), cast to its dtype as ValueNetwork does."""
        dtype = self._mlp_dtype
        numpy_dtype = _NUMPY_DTYPES.get(dtype)
        x = torch.from_numpy(phi).to(dtype) if numpy_dtype is None else torch.from_numpy(phi.astype(numpy_dtype))
        x.requires_grad_(requires_grad)
        return x, self.value.body.few_rows(x)[:, 0]


class SuccessorSet:
    """The successors F(z, ·, u_o^k) over the valid candidates of one state z (made by :meth:`OnlineEvaluator.at`).

    Attributes:
        candidates: (K, m_o) the bound's candidates u_o^k at z, float64, not compacted.
        mask: (K,) bool, the valid ones.
        valid: (k,) indices of the distinct valid candidates (duplicates do not change the min over the
            set); :meth:`successors` is over these, in this order.
    """

    def __init__(self, evaluator: OnlineEvaluator, z: np.ndarray) -> None:
        self._evaluator, self._z = evaluator, z
        candidates, mask = evaluator._candidates(z, evaluator._thresholds)
        self.candidates = candidates.reshape(-1, evaluator.n_candidates).T  # column-major K × m_o
        self.mask = mask > 0.5
        valid = np.flatnonzero(self.mask)
        self.valid = valid[_distinct_rows(self.candidates[valid])]
        fs, k = evaluator.functions, self.valid.size
        self._y = np.empty((k, fs.opponent_rows.size + fs.ego_rows.size))  # row j: (F; φ) at candidate valid[j]
        if k:
            self._opponent_part, self._ego_part = evaluator._parts(k)
            self._valid_candidates = self.candidates[self.valid].ravel()  # (m_o × k) column-major
            (rows,) = self._opponent_part(z, self._valid_candidates)
            self._y[:, fs.opponent_rows] = rows.reshape(k, -1)

    def successors(self, u) -> tuple[np.ndarray, np.ndarray]:
        """(k, n) successors F(z, u, u_o^j) and (k, d) their features φ, float64, over the valid candidates."""
        if self.valid.size:
            (rows,) = self._ego_part(self._z, _as_float64(u), self._valid_candidates)
            self._y[:, self._evaluator.functions.ego_rows] = rows.reshape(self.valid.size, -1)
        n = self._z.size
        return self._y[:, :n].copy(), self._y[:, n:].copy()

    def worst_case(self, u) -> tuple[float, int]:
        """min over valid k of V(F(z, u, u_o^k)), and its argmin k; NaN if some V is NaN, +inf if no k is valid."""
        if self.valid.size == 0:
            return float("inf"), 0
        _, phi = self.successors(u)
        with torch.no_grad():
            v = self._evaluator._mlp(phi)[1].numpy()
        nan = np.isnan(v)
        j = int(np.argmin(np.where(nan, -np.inf, v)))
        return (float("nan") if nan.any() else float(v[j])), int(self.valid[j])

    def value_and_gradient(self, u, k: int) -> tuple[float, np.ndarray]:
        """V(F(z, u, u_o^k)) and ∇_u V(F(z, u, u_o^k)) = Jᵀ ∂MLP/∂φ (m_e,)."""
        phi, jacobian = self._evaluator._jacobian(self._z, _as_float64(u), self.candidates[k])
        with torch.enable_grad():
            x, v = self._evaluator._mlp(phi[None], requires_grad=True)
            (dv_dphi,) = torch.autograd.grad(v[0], x)
        m_e = jacobian.size // phi.size
        return float(v[0].detach()), jacobian.reshape(m_e, phi.size) @ dv_dphi.numpy()[0].astype(np.float64)


class OnlineSuccessors(Successors):
    """The CasADi backend of the decision kernel (:mod:`toolbox.filters.numerics`), bound to one state.

    F, φ and their Jacobian are evaluated by CasADi in float64, V's MLP in torch; the results are numpy
    arrays of the states' dtype (:class:`~toolbox.filters.numerics.NumpyArrays`), so that the kernel's
    arithmetic is the batched backend's, in the same dtype, without torch's per-operation overhead.

    Args:
        evaluator: the :class:`OnlineEvaluator` of the filter's scenario, V, bound and π^shield.
        states: (1, n) the call's state.
    """

    backend = ONLINE_BACKEND
    dtype = "float64"
    arrays = NumpyArrays

    def __init__(self, evaluator: OnlineEvaluator, states: torch.Tensor) -> None:
        if states.ndim != 2 or states.shape[0] != 1:
            raise ValueError(f"OnlineSuccessors takes one state (1, n), got {tuple(states.shape)}")
        self.states = states
        self._evaluator = evaluator
        self._set = evaluator.at(states[0])
        self._dtype = _NUMPY_DTYPES.get(states.dtype, np.float64)

    def worst(self, rows, actions, *, level):
        """The kernel's worst case at the state's one row (``rows`` None or one index; ``level`` unused:
        this backend enumerates every call)."""
        if actions.shape[0] == 0:
            none = np.zeros(0, dtype=bool)
            return WorstCase(value=np.zeros(0, dtype=self._dtype), argmin=np.zeros(0, dtype=np.int64), nan=none,
                             empty=none)
        value, k = self._set.worst_case(actions[0])  # NaN if one V is NaN, +inf if no candidate is valid
        return WorstCase(value=np.array([value], dtype=self._dtype), argmin=np.array([k]),
                         nan=np.array([math.isnan(value)]), empty=np.array([self._set.valid.size == 0]))

    def value_and_gradient(self, rows, actions, worst, *, differentiable):
        if differentiable:
            raise ValueError("the CasADi backend is not differentiable; differentiable calls take the batched one")
        v, gradient = self._set.value_and_gradient(actions[0], int(worst.argmin[0]))
        return np.array([v], dtype=actions.dtype), gradient.astype(actions.dtype)[None], actions

    def fallback(self, rows):
        return self._evaluator.fallback(self.states[torch.as_tensor(rows)]).detach().numpy()


class LazyOnlineEvaluator:
    """A filter's slot for its :class:`OnlineEvaluator`: built on first single-row use, rebuilt if the
    scenario, V, π^shield or the bound is replaced; pickles empty (the numeric buffers do not pickle)."""

    def __init__(self) -> None:
        self._built_for: tuple = ()
        self._evaluator: OnlineEvaluator | None = None

    def __reduce__(self):
        return (LazyOnlineEvaluator, ())

    def get(self, scenario, value, bound, fallback, states: torch.Tensor, task_actions: torch.Tensor, *,
            enabled: bool = True) -> OnlineEvaluator | None:
        """The evaluator for one CPU row without autograd history, or None (disabled, a batch, or unsupported V)."""
        if (not enabled or states.ndim != 2 or states.shape[0] != 1 or states.device.type != "cpu"
                or states.requires_grad or task_actions.requires_grad):
            return None
        objects = (scenario, value, bound, fallback)
        if len(self._built_for) != 4 or any(a is not b for a, b in zip(objects, self._built_for)):
            supported = unsupported_reason(scenario, value, bound) is None
            self._evaluator = OnlineEvaluator(scenario, value, bound, fallback=fallback) if supported else None
            self._built_for = objects
        return self._evaluator

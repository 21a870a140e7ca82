"""The one-state CasADi backend of the filters' decision kernel: CasADi's own evaluation instead of the torch twins.

At B = 1 the lowered twins (:mod:`toolbox.symbolic.lowering`) cost ~2 µs of torch overhead per SX
instruction, and one filter call runs thousands of them. Here the same CasADi Functions are evaluated
by CasADi's virtual machine on float64 numpy buffers:

    Û(z) = {u_o^1, …, u_o^K} and its mask                   ``hypotheses.inferred_bound()`` (or D), eq. 5
    y_k(z, u) = (F(z, u, u_o^k); φ(F(z, u, u_o^k)))         F = ``system.joint_step()`` (eq. 3), φ = V's features

both read the scenario's declared information view of z (``scenario.information_view``, composed here
symbolically as the batched twins compose it; none: z itself).
    J(z, u, u_o) = ∂φ(F(z, u, u_o))/∂u                       CasADi's Jacobian, at u_o = u_o* only

y is one SX Function of (z, u, u_o), its rows split by their structural dependence on u: the opponent
and belief part (the Bayes update and Û of the successor, ~80 % of it) is evaluated once per state, the
ego part once per ego action checked. Both are folded over the distinct valid candidates by
``Function.map`` (C++ loop; median k ≈ 20 of K = 90), which is ~3× faster than one SX graph over
all K columns (54k instructions per state whatever the mask).

Only the MLP part of V = MLP ∘ φ runs in torch, on the k rows φ(y_k); the QP's slope is
∇_u V(F(z, ū, u_o*)) = Jᵀ ∂MLP/∂φ, torch autograd chained with J. The twins compute in the
scenario's dtype and CasADi in float64, so the two backends agree to that dtype's rounding.

Three objects:

* :class:`OnlineFunctions`: the CasADi Functions of one (scenario, feature Function, kind of bound), with
  their float64 buffers; built once and shared (:func:`online_functions`).
* :class:`OnlineCasadiBackend` (``"casadi-online"``): the backend bound to one state, for the kernel
  (:mod:`toolbox.filters.kernel`), which decides from it exactly as from the batched torch backend
  (:class:`~toolbox.filters.numerics.BatchedTorchBackend`).
* :class:`OnlineBackendCache`: a filter's slot that prepares the backend for the filter's scenario, V, bound
  and π^shield on its first one-state call (:func:`~toolbox.filters.kernel.bind_backend`).

The backend serves a call when V is a :class:`~toolbox.networks.ValueNetwork` over a lowered CasADi feature
Function (``V.casadi_features``) and the bound is the scenario's :class:`~toolbox.scenarios.InferredBound` or
:class:`~toolbox.scenarios.FullBound` (:func:`unsupported_reason`); otherwise the filters keep the batched one.
"""

from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass

import casadi as ca
import numpy as np
import torch

from toolbox.filters.numerics import ONLINE_BACKEND, NumericsBackend, NumpyArrays, WorstCase, batched_numerics
from toolbox.networks.modules import PolicyNetwork, ValueNetwork
from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.bounds import FullBound, InferredBound
from toolbox.symbolic.boxes import box_vertices_and_centre

__all__ = ["OnlineFunctions", "online_functions", "OnlinePolicy", "OnlineCasadiBackend", "OnlineBackendCache",
           "unsupported_reason", "single_state_numerics"]


# ----------------------------------------------------------------------------- the CasADi Functions


class _BufferedFunction:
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


class OnlineFunctions:
    """The one-state backend's CasADi Functions for one scenario, feature Function and kind of bound.

    For one candidate u_o, y(z, u_e, u_o) = (F(z, u_e, u_o); φ(F(z, u_e, u_o))) (n + d); its rows are split
    into those that depend on u_e (``ego_rows``) and the rest (``opponent_rows``). Each Function is
    evaluated on float64 buffers of its own (thread-safe, one call at a time).

    Attributes:
        candidates: (z, thresholds) -> (candidates (K × m_o), mask (K)): the bound's candidate set.
        opponent_part: (z, u_o) -> y[opponent_rows].
        ego_part: (z, u_e, u_o) -> y[ego_rows].
        feature_jacobian: (z, u_e, u_o) -> (φ(F(z, u_e, u_o)) (d), its Jacobian w.r.t. u_e (d × m_e)).
        opponent_rows: rows of y that do not depend on u_e.
        ego_rows: rows of y that do.
        n_candidates: K.
    """

    def __init__(self, candidates: ca.Function, opponent_part: ca.Function, ego_part: ca.Function,
                 feature_jacobian: ca.Function, opponent_rows: np.ndarray, ego_rows: np.ndarray) -> None:
        self.candidates, self.opponent_part, self.ego_part = candidates, opponent_part, ego_part
        self.feature_jacobian, self.opponent_rows, self.ego_rows = feature_jacobian, opponent_rows, ego_rows
        self.n_candidates = candidates.size1_out(0)
        self.evaluate_candidates = _BufferedFunction(candidates)
        self.evaluate_feature_jacobian = _BufferedFunction(feature_jacobian)
        self._mapped: dict[int, tuple[_BufferedFunction, _BufferedFunction]] = {}
        self._mapped_lock = threading.Lock()

    def mapped(self, k: int) -> tuple[_BufferedFunction, _BufferedFunction]:
        """The opponent and ego parts over k candidates (m_o × k), z (and u_e) shared, (rows × k) out; built on
        first use of each k."""
        if k not in self._mapped:
            with self._mapped_lock:
                opponent = self.opponent_part.map(f"{self.opponent_part.name()}_{k}", "serial", k, [0], [])
                ego = self.ego_part.map(f"{self.ego_part.name()}_{k}", "serial", k, [0, 1], [])
                self._mapped[k] = (_BufferedFunction(opponent), _BufferedFunction(ego))
        return self._mapped[k]


def _build_online_functions(scenario: InteractionScenario, features: ca.Function, full_box: bool) -> OnlineFunctions:
    system, h = scenario.system, scenario.system.hypotheses
    n, n_p = system.state_dim, system.physical_dim
    z = ca.SX.sym("z", n)
    u = ca.SX.sym("u_e", system.ego.control_dim)
    u_o = ca.SX.sym("u_o", system.opponent.control_dim)
    eps = ca.SX.sym("thresholds", len(h.thresholds))
    # what F and Û read: the scenario's declared information view of z, composed symbolically (none: z itself)
    view = scenario.declared_view
    z_view = z if view is None else view.call([z])[0]
    if full_box:  # D: its vertices and centre at every state
        low, high = (torch.tensor(b, dtype=torch.float64) for b in (system.opponent.control_low,
                                                                      system.opponent.control_high))
        points = box_vertices_and_centre(low, high).numpy()  # FullBound's points, in its order
        candidates, mask = ca.SX(ca.DM(points)), ca.SX(ca.DM.ones(points.shape[0]))
    else:  # Û(z), paper eq. 5
        candidates, mask = h.inferred_bound().call([z_view[n_p:n_p + h.belief_dim], z_view[:n_p], eps])
    (z_next,) = system.joint_step().call([z_view, u, u_o])  # F(view(z), u_e, u_o), eq. 3
    (phi,) = features.call([z_next])
    y = ca.vertcat(z_next, phi)
    ego_rows = np.unique(np.asarray(ca.jacobian_sparsity(y, u).row(), dtype=np.int64))
    opponent_rows = np.setdiff1d(np.arange(y.shape[0]), ego_rows)
    options = {"cse": True}
    return OnlineFunctions(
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


def online_functions(scenario: InteractionScenario, features: ca.Function, *, full_box: bool) -> OnlineFunctions:
    """The one-state backend's CasADi Functions, built once per (scenario, feature Function, kind of bound).

    The thresholds are an input, so every InferredBound of a scenario shares one build.
    """
    key = (features.__hash__(), bool(full_box))  # CasADi object identity
    with _CACHE_LOCK:
        entry = _CACHE.setdefault(scenario, {}).get(key)
    if entry is None or entry[0] is not features:
        entry = (features, _build_online_functions(scenario, features, full_box))
        with _CACHE_LOCK:
            _CACHE[scenario][key] = entry
    return entry[1]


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
    """Why the one-state CasADi backend cannot serve (scenario, V, bound), or None if it can."""
    if not isinstance(scenario, InteractionScenario):
        return f"the scenario is a {type(scenario).__name__}, not an InteractionScenario"
    if not isinstance(value, ValueNetwork):
        return f"V is a {type(value).__name__}, not a toolbox.networks.ValueNetwork"
    features = value.casadi_features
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
    """(backend, dtype) a one-state call of ``safety_filter`` runs on: the CasADi backend
    (``("casadi-online", "float64")``) when the filter has ``online`` set, does not refine the opponent set
    (refinement runs on the batched backend only, as :func:`~toolbox.filters.kernel.bind_backend` decides) and
    the backend serves its scenario, V and bound; else the batched backend's (see
    :func:`~toolbox.filters.numerics.batched_numerics`)."""
    scenario = getattr(safety_filter, "scenario", None)
    if getattr(safety_filter, "online", False) and not getattr(safety_filter, "refine_steps", 0) and unsupported_reason(
            scenario, getattr(safety_filter, "value", None), getattr(safety_filter, "bound", None)) is None:
        return ONLINE_BACKEND, "float64"
    return batched_numerics(scenario)


# ----------------------------------------------------------------------------- π^shield and the backend


class OnlinePolicy:
    """π(z) of a :class:`~toolbox.networks.PolicyNetwork` for a few rows: φ by CasADi, the MLP in torch.

    Gradients reach the policy's parameters, not the states.

    Raises:
        ValueError: if ``policy`` is not a PolicyNetwork over a lowered CasADi feature Function.
    """

    def __init__(self, policy) -> None:
        if not self.supports(policy):
            raise ValueError(f"OnlinePolicy needs a PolicyNetwork over a CasADi feature Function, got "
                             f"{type(policy).__name__}")
        self.policy = policy
        self._features = _BufferedFunction(policy.casadi_features)

    @staticmethod
    def supports(policy) -> bool:
        return type(policy) is PolicyNetwork and policy.casadi_features is not None

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """(B, n) -> (B, m_e); one CasADi call per row."""
        rows = [self._features(_as_float64(z))[0] for z in states]
        phi = torch.as_tensor(np.stack(rows) if rows else np.zeros((0, self.policy.spec.input_dim)),
                              dtype=self.policy.low.dtype)
        return self.policy.squash(self.policy.body.few_rows(phi)).to(states.dtype)  # as forward()


@dataclass(frozen=True, eq=False)
class _Prepared:
    """What the backend needs of one filter: its scenario's Functions, the bound's thresholds, V and π^shield."""

    functions: OnlineFunctions
    thresholds: np.ndarray
    value: ValueNetwork
    mlp_dtype: torch.dtype  # V's weights' dtype (a replaced V is prepared again)
    fallback: object  # OnlinePolicy, a callable, or None


def _prepare(scenario, value, bound, fallback) -> _Prepared:
    reason = unsupported_reason(scenario, value, bound)
    if reason is not None:
        raise ValueError(f"no one-state CasADi backend: {reason}")
    thresholds = bound.thresholds if isinstance(bound, InferredBound) else scenario.default_thresholds
    policy = None if fallback is None else OnlinePolicy(fallback) if OnlinePolicy.supports(fallback) else fallback
    return _Prepared(functions=online_functions(scenario, value.casadi_features, full_box=isinstance(bound, FullBound)),
                     # the batched backend compares beliefs with thresholds in the scenario's dtype
                     thresholds=torch.tensor(thresholds, dtype=scenario.dtype).to(torch.float64).numpy(),
                     value=value, mlp_dtype=value.body.dtype, fallback=policy)


class OnlineCasadiBackend(NumericsBackend):
    """The CasADi backend of the decision kernel, bound to one state z.

    Binding evaluates the bound's candidates at z and the part of F and φ that does not depend on u; each
    check then evaluates the ego part and V's MLP on the distinct valid candidates. F, φ and their Jacobian
    are evaluated by CasADi in float64, V's MLP in torch; the kernel's arrays are numpy arrays of the states'
    dtype (:class:`~toolbox.filters.numerics.NumpyArrays`), so that its arithmetic is the batched backend's,
    in the same dtype, without torch's per-operation overhead.

    Made by :class:`OnlineBackendCache` for a filter's calls, or by :meth:`at` directly.

    Attributes:
        candidates: (K, m_o) the bound's candidates u_o^k at z, float64, not compacted.
        mask: (K,) bool, the valid ones.
        valid: (k,) indices of the distinct valid candidates (duplicates do not change the min over the
            set); :meth:`successors` is over these, in this order.
    """

    backend = ONLINE_BACKEND
    dtype = "float64"
    arrays = NumpyArrays

    def __init__(self, prepared: _Prepared, states: torch.Tensor) -> None:
        if states.ndim != 2 or states.shape[0] != 1:
            raise ValueError(f"OnlineCasadiBackend takes one state (1, n), got {tuple(states.shape)}")
        self.states = states
        self._prepared, fs = prepared, prepared.functions
        self._z = z = _as_float64(states[0])
        self._dtype = _NUMPY_DTYPES.get(states.dtype, np.float64)
        candidates, mask = fs.evaluate_candidates(z, prepared.thresholds)
        self.candidates = candidates.reshape(-1, fs.n_candidates).T  # column-major K × m_o
        self.mask = mask > 0.5
        valid = np.flatnonzero(self.mask)
        self.valid = valid[_distinct_rows(self.candidates[valid])]
        k = self.valid.size
        self._y = np.empty((k, fs.opponent_rows.size + fs.ego_rows.size))  # row j: (F; φ) at candidate valid[j]
        if k:
            opponent_part, self._ego_part = fs.mapped(k)
            self._valid_candidates = self.candidates[self.valid].ravel()  # (m_o × k) column-major
            (rows,) = opponent_part(z, self._valid_candidates)
            self._y[:, fs.opponent_rows] = rows.reshape(k, -1)

    @classmethod
    def at(cls, scenario, value, bound, states: torch.Tensor, *, fallback=None) -> "OnlineCasadiBackend":
        """The backend of (scenario, V, bound, π^shield) bound to one state (1, n) or (n,).

        Raises:
            ValueError: if the backend does not serve (scenario, V, bound) (:func:`unsupported_reason`).
        """
        return cls(_prepare(scenario, value, bound, fallback), states if states.ndim == 2 else states[None])

    # ---- the successors at z, in float64 ----------------------------------------------------------------------
    def successors(self, u) -> tuple[np.ndarray, np.ndarray]:
        """(k, n) successors F(z, u, u_o^j) and (k, d) their features φ, float64, over the valid candidates."""
        if self.valid.size:
            (rows,) = self._ego_part(self._z, _as_float64(u), self._valid_candidates)
            self._y[:, self._prepared.functions.ego_rows] = rows.reshape(self.valid.size, -1)
        n = self._z.size
        return self._y[:, :n].copy(), self._y[:, n:].copy()

    def worst_case(self, u) -> tuple[float, int]:
        """min over valid k of V(F(z, u, u_o^k)), and its argmin k; NaN if some V is NaN, +inf if no k is valid."""
        if self.valid.size == 0:
            return float("inf"), 0
        _, phi = self.successors(u)
        with torch.no_grad():
            v = self._mlp(phi)[1].numpy()
        nan = np.isnan(v)
        j = int(np.argmin(np.where(nan, -np.inf, v)))
        return (float("nan") if nan.any() else float(v[j])), int(self.valid[j])

    def value_and_slope(self, u, k: int) -> tuple[float, np.ndarray]:
        """V(F(z, u, u_o^k)) and ∇_u V(F(z, u, u_o^k)) = Jᵀ ∂MLP/∂φ (m_e,)."""
        phi, jacobian = self._prepared.functions.evaluate_feature_jacobian(self._z, _as_float64(u), self.candidates[k])
        with torch.enable_grad():
            x, v = self._mlp(phi[None], requires_grad=True)
            (dv_dphi,) = torch.autograd.grad(v[0], x)
        m_e = jacobian.size // phi.size
        return float(v[0].detach()), jacobian.reshape(m_e, phi.size) @ dv_dphi.numpy()[0].astype(np.float64)

    def _mlp(self, phi: np.ndarray, *, requires_grad: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(input, output) of V's MLP on feature rows (P, d) -> (P,), cast to its dtype as ValueNetwork does."""
        dtype = self._prepared.mlp_dtype
        numpy_dtype = _NUMPY_DTYPES.get(dtype)
        x = torch.from_numpy(phi).to(dtype) if numpy_dtype is None else torch.from_numpy(phi.astype(numpy_dtype))
        x.requires_grad_(requires_grad)
        return x, self._prepared.value.body.few_rows(x)[:, 0]

    # ---- the kernel's interface -------------------------------------------------------------------------------
    def worst(self, rows, actions, *, level):
        """The kernel's worst case at the state's one row (``rows`` None or one index; ``level`` unused:
        this backend enumerates every call)."""
        if actions.shape[0] == 0:
            none = np.zeros(0, dtype=bool)
            return WorstCase(value=np.zeros(0, dtype=self._dtype), argmin=np.zeros(0, dtype=np.int64), nan=none,
                             empty=none)
        value, k = self.worst_case(actions[0])  # NaN if one V is NaN, +inf if no candidate is valid
        return WorstCase(value=np.array([value], dtype=self._dtype), argmin=np.array([k]),
                         nan=np.array([math.isnan(value)]), empty=np.array([self.valid.size == 0]))

    def value_and_gradient(self, rows, actions, worst, *, differentiable):
        if differentiable:
            raise ValueError("the CasADi backend is not differentiable; differentiable calls take the batched one")
        v, gradient = self.value_and_slope(actions[0], int(worst.argmin[0]))
        return np.array([v], dtype=actions.dtype), gradient.astype(actions.dtype)[None], actions

    def fallback(self, rows):
        policy = self._prepared.fallback
        if policy is None:
            raise ValueError("this OnlineCasadiBackend was made without a fallback")
        return policy(self.states[torch.as_tensor(rows)]).detach().numpy()


class OnlineBackendCache:
    """A filter's slot for its one-state CasADi backend: prepared on the first one-state call, prepared again if
    the scenario, V, π^shield or the bound is replaced; pickles empty (the numeric buffers do not pickle)."""

    def __init__(self) -> None:
        self._prepared_for: tuple = ()
        self._prepared: _Prepared | None = None

    def __reduce__(self):
        return (OnlineBackendCache, ())

    def bind(self, scenario, value, bound, fallback, states: torch.Tensor, task_actions: torch.Tensor, *,
             enabled: bool = True) -> OnlineCasadiBackend | None:
        """The backend bound to ``states`` if they are one CPU row without autograd history, else None (also when
        disabled, or when the backend does not serve the scenario, V and bound)."""
        if (not enabled or states.ndim != 2 or states.shape[0] != 1 or states.device.type != "cpu"
                or states.requires_grad or task_actions.requires_grad):
            return None
        objects = (scenario, value, bound, fallback)
        if len(self._prepared_for) != 4 or any(a is not b for a, b in zip(objects, self._prepared_for)):
            supported = unsupported_reason(scenario, value, bound) is None
            self._prepared = _prepare(scenario, value, bound, fallback) if supported else None
            self._prepared_for = objects
        return None if self._prepared is None else OnlineCasadiBackend(self._prepared, states)

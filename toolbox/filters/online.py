"""The filters' single-state fast path: CasADi's own numeric evaluation instead of the batched torch twins.

At B = 1 the lowered twins (:mod:`toolbox.symbolic.lowering`) cost ~2 µs of torch overhead per SX
instruction, and one filter call runs thousands of them. Here the same CasADi Functions are evaluated
by CasADi's virtual machine on float64 numpy buffers, all K opponent candidates of the bound in one call:

    Z(z, u) = [F(z, u, u_o^1), …, F(z, u, u_o^K)]                  (n × K), and the bound's mask (K)
    Φ(z, u) = [φ(Z_1), …, φ(Z_K)]                                   (d × K), φ = V's feature Function
    J(z, u, u_o) = ∂φ(F(z, u, u_o))/∂u                              (d × m_e), at u_o = u_o* only

Only the MLP part of V = MLP ∘ φ runs in torch, on the valid columns of Φ; the QP's slope is
∇_u V(F(z, ū, u_o*)) = Jᵀ ∂MLP/∂φ, torch autograd chained with CasADi's Jacobian. The twins compute in
the scenario's dtype and CasADi in float64, so the two paths agree to that dtype's rounding.

The filters use this path by themselves for one CPU row (:class:`LazyOnlineEvaluator`), when V is a
:class:`~toolbox.networks.ValueNetwork` over a CasADi feature Function and the bound is the scenario's
:class:`~toolbox.scenarios.InferredBound` or :class:`~toolbox.scenarios.FullBound`; otherwise they
keep the batched path.
"""

from __future__ import annotations

import itertools
import threading
import weakref
from dataclasses import dataclass

import casadi as ca
import numpy as np
import torch

from toolbox.networks.modules import PolicyNetwork, ValueNetwork
from toolbox.scenarios.base import FullBound, InferredBound, InteractionScenario
from toolbox.symbolic.lowering import TorchFunction

__all__ = ["OnlineEvaluator", "OnlinePolicy", "LazyOnlineEvaluator", "SuccessorFunctions", "successor_functions",
           "unsupported_reason"]


# ----------------------------------------------------------------------------- the symbolic part


@dataclass(frozen=True, eq=False)
class SuccessorFunctions:
    """The CasADi Functions of the fast path, for one scenario, feature Function and kind of bound.

    Attributes:
        successors: (z, u_e, thresholds) -> (z_next (n × K), features (d × K), mask (K)): F and φ at
            every candidate u_o^k of the bound, the loop over k folded into one SX Function.
        candidates: (z, thresholds) -> (candidates (K × m_o), mask (K)): the bound's candidate set.
        feature_jacobian: (z, u_e, u_o) -> (features (d), jacobian (d × m_e)): φ(F(z, u_e, u_o)), ∂/∂u_e.
    """

    successors: ca.Function
    candidates: ca.Function
    feature_jacobian: ca.Function


def _feature_function(network) -> ca.Function | None:
    """The CasADi Function behind a network's features, if they are a lowered twin (possibly wrapped)."""
    features = getattr(network, "_features", None)  # _FeatureNetwork keeps its feature callable here
    twin = features if isinstance(features, TorchFunction) else getattr(features, "twin", None)
    return twin.function if isinstance(twin, TorchFunction) else None


def _box_points(low, high) -> np.ndarray:
    """The 2^m vertices (in FullBound's order) and the centre of a box, (2^m + 1, m)."""
    low, high = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    points = [np.where(corner, high, low) for corner in itertools.product((False, True), repeat=low.size)]
    return np.stack(points + [0.5 * (low + high)])


def _build_successor_functions(scenario: InteractionScenario, features: ca.Function, full_box: bool
                               ) -> SuccessorFunctions:
    system, h = scenario.system, scenario.system.hypotheses
    n, n_p = system.state_dim, system.physical_dim
    z = ca.SX.sym("z", n)
    u = ca.SX.sym("u_e", system.ego.control_dim)
    u_o = ca.SX.sym("u_o", system.opponent.control_dim)
    eps = ca.SX.sym("thresholds", len(h.thresholds))
    if full_box:  # D: its vertices and centre at every state
        points = _box_points(system.opponent.control_low, system.opponent.control_high)
        candidates, mask = ca.SX(ca.DM(points)), ca.SX(ca.DM.ones(points.shape[0]))
    else:  # Û(z), paper eq. 5
        candidates, mask = h.inferred_bound().call([z[n_p:], z[:n_p], eps])
    K = candidates.shape[0]
    F = system.joint_step()
    (z_next,) = F.map(K).call([z, u, candidates.T])  # column k: F(z, u, u_o^k), paper eq. 3
    (phi,) = features.map(K).call([z_next])  # column k: φ(F(z, u, u_o^k))
    (phi_one,) = features.call([F.call([z, u, u_o])[0]])
    options = {"cse": True}
    return SuccessorFunctions(
        successors=ca.Function("online_successors", [z, u, eps], [z_next, phi, ca.densify(mask)],
                               ["z", "u_e", "thresholds"], ["z_next", "features", "mask"], options),
        candidates=ca.Function("online_candidates", [z, eps], [ca.densify(candidates), ca.densify(mask)],
                               ["z", "thresholds"], ["candidates", "mask"], options),
        feature_jacobian=ca.Function("online_feature_jacobian", [z, u, u_o],
                                     [phi_one, ca.densify(ca.jacobian(phi_one, u))],
                                     ["z", "u_e", "u_o"], ["features", "jacobian"], options),
    )


_CACHE: "weakref.WeakKeyDictionary[InteractionScenario, dict]" = weakref.WeakKeyDictionary()
_CACHE_LOCK = threading.Lock()


def successor_functions(scenario: InteractionScenario, features: ca.Function, *, full_box: bool
                        ) -> SuccessorFunctions:
    """The fast path's CasADi Functions, built once per (scenario, feature Function, kind of bound).

    Building takes about a second (the SX graph of K successors and their features); thresholds are
    an input, so every InferredBound of a scenario shares one build.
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

    Outputs are dense and flattened column-major; the returned arrays are overwritten by the next call.
    """

    def __init__(self, function: ca.Function) -> None:
        self._buffer, self._evaluate = function.buffer()
        self._inputs = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
        self._outputs = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
        for i, array in enumerate(self._inputs):
            self._buffer.set_arg(i, memoryview(array))
        for i, array in enumerate(self._outputs):
            self._buffer.set_res(i, memoryview(array))
        self._lock = threading.Lock()

    def __call__(self, *inputs) -> list[np.ndarray]:
        with self._lock:
            for array, value in zip(self._inputs, inputs):
                array[:] = value
            self._evaluate()
            return [array.copy() for array in self._outputs]


def _as_float64(row: torch.Tensor) -> np.ndarray:
    return row.detach().to(torch.float64).numpy()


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


# ----------------------------------------------------------------------------- the evaluators


class OnlinePolicy:
    """π(z) of a :class:`~toolbox.networks.PolicyNetwork` for a few rows: φ by CasADi, the MLP in torch.

    Gradients reach the policy's parameters, not the states.

    Raises:
        ValueError: if ``policy`` is not a PolicyNetwork over a CasADi feature Function.
    """

    def __init__(self, policy) -> None:
        features = _feature_function(policy)
        if type(policy) is not PolicyNetwork or features is None:
            raise ValueError(f"OnlinePolicy needs a PolicyNetwork over a CasADi feature Function, got "
                             f"{type(policy).__name__}")
        self.policy = policy
        self._features = _NumericFunction(features)

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        """(B, n) -> (B, m_e), B small (one CasADi call per row)."""
        rows = [self._features(_as_float64(z))[0] for z in states]
        phi = torch.as_tensor(np.stack(rows) if rows else np.zeros((0, self.policy.spec.input_dim)),
                              dtype=self.policy.low.dtype)
        return self.policy.squash(self.policy.body(phi)).to(states.dtype)  # as PolicyNetwork.forward


class OnlineEvaluator:
    """min_k V(F(z, u, u_o^k)) and ∇_u V(F(z, u, u_o*)) one state at a time, via CasADi's evaluation.

    Args:
        scenario: the interaction scenario whose F the filters use.
        value: V, a :class:`~toolbox.networks.ValueNetwork` over a lowered CasADi feature Function.
        bound: the scenario's :class:`~toolbox.scenarios.InferredBound` or :class:`~toolbox.scenarios.FullBound`.
        fallback: π^shield; served by :class:`OnlinePolicy` when it is a PolicyNetwork over CasADi
            features, else called as is. None: :meth:`fallback` is unavailable.

    Raises:
        ValueError: if (scenario, value, bound) is not supported (:func:`unsupported_reason`).
    """

    def __init__(self, scenario: InteractionScenario, value: ValueNetwork, bound, *, fallback=None) -> None:
        reason = unsupported_reason(scenario, value, bound)
        if reason is not None:
            raise ValueError(f"no online evaluator: {reason}")
        self.scenario, self.value, self.bound = scenario, value, bound
        features = _feature_function(value)
        functions = successor_functions(scenario, features, full_box=isinstance(bound, FullBound))
        self.functions = functions
        self._successors = _NumericFunction(functions.successors)
        self._candidates = _NumericFunction(functions.candidates)
        self._jacobian = _NumericFunction(functions.feature_jacobian)
        thresholds = bound.thresholds if isinstance(bound, InferredBound) else scenario.default_thresholds
        # the batched path compares beliefs with thresholds rounded to the scenario's dtype
        self._thresholds = torch.tensor(thresholds, dtype=scenario.dtype).to(torch.float64).numpy()
        self._K = functions.candidates.size1_out(0)
        self._d = features.numel_out(0)
        self._n_state, self._m_e = scenario.state_dim, scenario.ego_control_dim
        self._m_o = scenario.opponent_control_dim
        self._policy = None
        if fallback is not None:
            self._policy = OnlinePolicy(fallback) if _online_policy_supported(fallback) else fallback

    # ---- one state, numpy ---------------------------------------------------------------------
    def successors(self, z: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K, n) successors F(z, u, u_o^k), (K, d) their features and (K,) bool mask, float64."""
        z_next, phi, mask = self._successors(z, u, self._thresholds)
        return z_next.reshape(self._K, self._n_state), phi.reshape(self._K, self._d), mask > 0.5

    def candidate_set(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, m_o) candidates u_o^k and (K,) bool mask of the valid ones, float64 (not compacted)."""
        candidates, mask = self._candidates(z, self._thresholds)
        return candidates.reshape(self._m_o, self._K).T, mask > 0.5  # column-major K × m_o

    def worst_case(self, z: np.ndarray, u: np.ndarray) -> tuple[float, int]:
        """min over valid k of V(F(z, u, u_o^k)) and its argmin k (NaN if some V is NaN; +inf if no k is valid)."""
        _, phi, mask = self.successors(z, u)
        valid = np.flatnonzero(mask)
        if valid.size == 0:
            return float("inf"), 0
        weight = self.value.body.layers[0].weight
        with torch.no_grad():
            v = self.value.body(torch.from_numpy(phi[valid]).to(weight.dtype))[:, 0].numpy()
        nan = np.isnan(v)
        k = int(np.argmin(np.where(nan, -np.inf, v)))
        return (float("nan") if nan.any() else float(v[k])), int(valid[k])

    def value_and_gradient(self, z: np.ndarray, u: np.ndarray, u_o: np.ndarray) -> tuple[float, np.ndarray]:
        """V(F(z, u, u_o)) and ∇_u V(F(z, u, u_o)) = (∂φ/∂u)ᵀ ∂MLP/∂φ (m_e,)."""
        phi, jacobian = self._jacobian(z, u, u_o)
        weight = self.value.body.layers[0].weight
        with torch.enable_grad():
            x = torch.from_numpy(phi[None]).to(weight.dtype).requires_grad_(True)
            v = self.value.body(x)[0, 0]
            (dv_dphi,) = torch.autograd.grad(v, x)
        gradient = jacobian.reshape(self._m_e, self._d) @ dv_dphi[0].to(torch.float64).numpy()  # Jᵀ ∂V/∂φ
        return float(v.detach()), gradient

    # ---- the filters' primitives: torch rows in, torch rows out (a loop over the few rows) ---------
    def candidates(self, states: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K, m_o) candidates and (B, K) mask, as :meth:`OpponentBound.candidates` (not compacted)."""
        pairs = [self.candidate_set(_as_float64(z)) for z in states]
        candidates = np.stack([c for c, _ in pairs]) if pairs else np.zeros((0, self._K, self._m_o))
        mask = np.stack([m for _, m in pairs]) if pairs else np.zeros((0, self._K), dtype=bool)
        return torch.as_tensor(candidates, dtype=states.dtype), torch.as_tensor(mask)

    def worst(self, states: torch.Tensor, actions: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B,) min_k V(F(z, u, u_o^k)), (B,) argmin k into :meth:`candidates`, (B,) NaN flags."""
        results = [self.worst_case(_as_float64(z), _as_float64(u)) for z, u in zip(states, actions)]
        worst = torch.tensor([w for w, _ in results], dtype=self.value.body.layers[0].weight.dtype)
        argmin = torch.tensor([k for _, k in results], dtype=torch.int64)
        return worst.to(states.dtype), argmin, torch.isnan(worst)

    def values_and_gradients(self, states: torch.Tensor, actions: torch.Tensor, opponent_actions: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,) V(F(z, u, u_o)) and (B, m_e) ∇_u V(F(z, u, u_o)), detached, in the states' dtype."""
        results = [self.value_and_gradient(_as_float64(z), _as_float64(u), _as_float64(o))
                   for z, u, o in zip(states, actions, opponent_actions)]
        v = torch.tensor([r[0] for r in results], dtype=states.dtype)
        a = torch.as_tensor(np.stack([r[1] for r in results]) if results else np.zeros((0, self._m_e)),
                            dtype=states.dtype)
        return v, a

    def fallback(self, states: torch.Tensor) -> torch.Tensor:
        """π^shield(z) (B, m_e)."""
        if self._policy is None:
            raise ValueError("this OnlineEvaluator was built without a fallback")
        return self._policy(states)


def _online_policy_supported(policy) -> bool:
    return type(policy) is PolicyNetwork and _feature_function(policy) is not None


class LazyOnlineEvaluator:
    """A filter's slot for its :class:`OnlineEvaluator`: built on first single-row use, rebuilt if V,
    π^shield or the bound is replaced; pickles empty (the numeric buffers do not pickle)."""

    def __init__(self) -> None:
        self._built_for: tuple = ()
        self._evaluator: OnlineEvaluator | None = None

    def __reduce__(self):
        return (LazyOnlineEvaluator, ())

    def get(self, scenario, value, bound, fallback, states: torch.Tensor, task_actions: torch.Tensor
            ) -> OnlineEvaluator | None:
        """The evaluator for one CPU row without autograd history, or None (a batch, or unsupported V)."""
        if (states.ndim != 2 or states.shape[0] != 1 or states.device.type != "cpu"
                or states.requires_grad or task_actions.requires_grad):
            return None
        objects = (scenario, value, bound, fallback)
        if len(self._built_for) != 4 or any(a is not b for a, b in zip(objects, self._built_for)):
            supported = unsupported_reason(scenario, value, bound) is None
            self._evaluator = OnlineEvaluator(scenario, value, bound, fallback=fallback) if supported else None
            self._built_for = objects
        return self._evaluator

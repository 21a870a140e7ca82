"""The certified switch decision and its exact fallback as one CasADi Function of (z, u_task).

Built once, symbolically, from the scenario's own CasADi Functions and the exported networks
(:func:`toolbox.networks.to_casadi`):

    Û(z) = {u_o^1, …, u_o^K}, valid mask                    ``system.hypotheses.inferred_bound()`` (eq. 5), or D
    u    = clip(u_task) to the ego control box               as :func:`toolbox.filters.kernel.clip_to_box`
    w(u) = min over the distinct valid u_o^k of V(F(z, u, u_o^k))   F = ``system.joint_step()`` (eq. 3)
    keep u where w(u) ≥ δ, else π^shield(z)                  :func:`toolbox.filters.kernel.switch_decision`
    π^shield(z) = argmax over E(z) ∪ {π_net(z)} of w(·)      :class:`toolbox.filters.MaxMinFallback`

with the kernel's status codes (:class:`toolbox.filters.FilterStatus`: TASK, FALLBACK, NAN_VALUE,
EMPTY_BOUND, TASK_CLIPPED) and the fallback's fail-closed rules (a NaN candidate is never chosen; an empty
bound or all-NaN candidates apply π_net). Each V(F(z, u, u_o^k)) is a short-circuit conditional
(``Function.if_else``): only the distinct valid candidates are evaluated, and π^shield only where the check
fails, numerically and in generated C code alike.

The Function computes in float64. The certified filter (``verify``'s numerics, ``Certificate.backend``)
runs the batched torch twins in the scenario's dtype (float32 for the shipped scenarios), so the two
decide alike except where the worst case lies within that dtype's rounding of δ, or where two fallback
candidates tie to rounding (``tests/test_codegen.py`` and ``tests/test_export_casadi.py`` count both).

Only scenarios whose certified numerics are the CasADi ``joint_step`` and bound are served: a scenario
class that overrides the successors or the candidates in torch (the noisy-sensor scenario predicts its
successors from an estimate) is refused (:func:`unsupported_reason`).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import torch

from toolbox.deploy.casadi_intervals import UnsupportedOperation, interval_function, mlp_interval_expression
from toolbox.dynamics.joint import BeliefStepBounds
from toolbox.filters import FilterStatus, MaxMinFallback, SwitchFilter
from toolbox.filters.early_exit import DEFAULT_RTOL
from toolbox.filters.fallback import FallbackChoice
from toolbox.networks import ValueNetwork, to_casadi
from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.bounds import FullBound, InferredBound
from toolbox.scenarios.capabilities import CustomEgoCandidates, supports
from toolbox.symbolic.adapters import LoweredModule
from toolbox.symbolic.boxes import box_vertices_and_centre

__all__ = ["SwitchFunctions", "casadi_switch", "ego_candidates_function", "lower_bound_function", "unsupported_reason",
           "TORCH_NUMERICS_METHODS"]

TORCH_NUMERICS_METHODS = ("step", "successors", "successors_grid", "ego_successors", "opponent_successors",
                          "opponent_candidates", "in_inferred_bound", "type_boxes", "plausible_types")
"""The scenario methods the certified filter computes F and Û(z) through; a scenario class that overrides
any of them computes something else than its CasADi ``joint_step`` and ``inferred_bound``, and is refused."""

_NAN = float("nan")


@dataclass(frozen=True, eq=False)
class SwitchFunctions:
    """The switch filter as CasADi Functions (made by :func:`casadi_switch`).

    Attributes:
        decision: (z (n), u_task (m_e)) -> (u (m_e), status, worst): the filtered action, the
            :class:`~toolbox.filters.FilterStatus` code (as a float) and the worst case the decision used
            (min over Û's valid candidates of V(F(z, clip(u_task), u_o)); NaN if one is NaN, +inf if Û(z) = ∅).
        worst_case: (z, u) -> (worst, nan, empty): the check at an action u (not clipped).
        fallback: z -> (u (m_e), choice, worst, gap): π^shield, its :class:`~toolbox.filters.fallback.FallbackChoice`
            code, the chosen candidate's worst case (NaN on fail-closed rows) and its lead over the best candidate
            with another action (a near-tie, gap ≈ 0, may be broken otherwise by another dtype's rounding; +inf
            for the network fallback or when every candidate is the chosen action).
        candidates: z -> (candidates (m_o × K), keep (K)): Û's candidates and the mask of the distinct valid ones.
        successor_value: (z, u_e, u_o) -> V(F(z, u_e, u_o)).
        constraint: (z, u_e, u_o) -> (V(F(z, u_e, u_o)), ∂V(F(z, u_e, u_o))/∂u_e (1 × m_e)): the QP's
            linearised constraint at a candidate u_o (e.g. the worst one).
        halfspace: (z, u_bar, u_o, offset) -> (a (1 × m_e), c): a·u ≥ c, a = ∇_u V(F(z, ū, u_o)),
            c = offset − V + a·ū (offset = δ + margin), as :func:`toolbox.filters.kernel.linearised_constraint`
            (ū is used as given: the kernel passes its linearisation point).
        level: δ.
        thresholds: the ε_θ of Û as the Function compares them (rounded to the scenario's dtype, as the
            certified filter compares them); () for the full box D.
        n_candidates: K.
        n_ego_candidates: |E(z)| (without π_net).
    """

    decision: ca.Function
    worst_case: ca.Function
    fallback: ca.Function
    candidates: ca.Function
    successor_value: ca.Function
    constraint: ca.Function
    halfspace: ca.Function
    level: float
    thresholds: tuple[float, ...]
    n_candidates: int
    n_ego_candidates: int


# ----------------------------------------------------------------------------- support


def unsupported_reason(safety_filter) -> str | None:
    """Why :func:`casadi_switch` cannot export ``safety_filter``, or None if it can."""
    if type(safety_filter) is not SwitchFilter:
        return f"the filter is a {type(safety_filter).__name__}; only a SwitchFilter is exported"
    scenario = safety_filter.scenario
    if not isinstance(scenario, InteractionScenario):
        return f"the scenario is a {type(scenario).__name__}, not an InteractionScenario"
    overridden = [name for name in TORCH_NUMERICS_METHODS
                  if getattr(type(scenario), name, None) is not getattr(InteractionScenario, name)]
    if overridden:
        return (f"scenario {scenario.name!r} ({type(scenario).__name__}) overrides {', '.join(overridden)} in torch, "
                "so the certified filter does not evaluate its CasADi joint_step and inferred_bound; its CasADi "
                "path would not be the certified one")
    if getattr(scenario, "declared_view", None) is not None:
        return f"scenario {scenario.name!r} declares an information view, which this exporter does not compose yet"
    if safety_filter.refine_steps:
        return f"refine_steps={safety_filter.refine_steps}: opponent-set refinement runs in torch only"
    bound = safety_filter.bound
    if not isinstance(bound, (InferredBound, FullBound)) or bound.scenario is not scenario:
        return "the filter's bound is not its scenario's InferredBound or FullBound"
    fallback = safety_filter.fallback
    if isinstance(fallback, MaxMinFallback):
        if fallback.scenario is not scenario:
            return "the exact fallback is over another scenario"
        if not isinstance(fallback.bound, (InferredBound, FullBound)) or fallback.bound.scenario is not scenario:
            return "the exact fallback's bound is not its scenario's InferredBound or FullBound"
    return None


# ----------------------------------------------------------------------------- E(z)


def _torch_ego_candidates(scenario: InteractionScenario, states: torch.Tensor) -> torch.Tensor:
    from toolbox.filters.maxmin import ego_candidates

    return ego_candidates(scenario, states)


def ego_candidates_function(scenario: InteractionScenario, function: ca.Function | None = None, *,
                            check_states: int = 256, seed: int = 0) -> ca.Function:
    """E(z) of the exact fallback as a CasADi Function ``z (n) -> candidates (m_e × I)``, checked against the
    scenario's torch ``ego_action_candidates`` (or the default grid) on ``check_states`` states of P_0.

    Args:
        scenario: the scenario.
        function: E(z) as a CasADi Function, for a scenario whose ego candidates are declared in torch only;
            None: the scenario's own ``ego_action_candidates_function()`` when it declares torch
            candidates, else the default 3^m_e grid plus the task action.
        check_states: how many P_0 states the Function is compared on.
        seed: of those states.

    Raises:
        ValueError: a scenario with custom torch candidates and no ``function``, or a Function that does not
            equal the torch candidates (to the scenario dtype's rounding).
    """
    n, m_e = scenario.state_dim, scenario.ego_control_dim
    states = scenario.sample_initial_states(check_states, seed).states
    reference = _torch_ego_candidates(scenario, states).to(torch.float64).numpy()  # (B, I, m_e)
    I = reference.shape[1]
    if function is None:
        z = ca.SX.sym("z", n)
        constant = reference[0]  # the state-independent columns, as torch computes them
        if supports(scenario, CustomEgoCandidates):
            declared = getattr(scenario, "ego_action_candidates_function", None)
            if declared is None:
                raise ValueError(f"scenario {scenario.name!r} declares ego_action_candidates in torch only; pass "
                                 f"ego_candidates= a CasADi Function z ({n}) -> ({m_e} × {I}) equal to them, or "
                                 "give the scenario an ego_action_candidates_function()")
            function = declared()
        else:  # maxmin.ego_candidates' default: the 3^m_e grid, then the task action
            (task,) = scenario.task_policy_function.call([z])
            function = ca.Function("ego_candidates", [z], [ca.horzcat(ca.DM(constant[:-1].T), task)], ["z"],
                                   ["candidates"])
    if function.n_in() != 1 or function.numel_in(0) != n or function.size_out(0) != (m_e, I):
        raise ValueError(f"ego_candidates must be a Function z ({n}) -> ({m_e} × {I}), got {function}")
    got = np.asarray(function.map(states.shape[0])(states.to(torch.float64).numpy().T))  # (m_e, I·B)
    got = got.reshape(m_e, I, states.shape[0], order="F").transpose(2, 1, 0)
    tolerance = 1e-12 if scenario.dtype == torch.float64 else 1e-5
    gap = np.abs(got - reference) / (1.0 + np.abs(reference))
    if not np.all(gap <= tolerance):
        raise ValueError(f"ego_candidates differs from the scenario's torch E(z) by {np.nanmax(gap):.3g} "
                         f"(relative, tolerance {tolerance:g}) on {check_states} P_0 states")
    return function


# ----------------------------------------------------------------------------- building blocks


def _bound_candidates(scenario: InteractionScenario, bound, z: ca.SX) -> tuple[ca.SX, ca.SX, tuple[float, ...]]:
    """Û(z)'s (or D's) candidates (m_o × K) and valid mask (K), and the thresholds as compared."""
    system = scenario.system
    if isinstance(bound, FullBound):
        low, high = (torch.as_tensor(np.asarray(b, dtype=np.float64)) for b in
                     (system.opponent.control_low, system.opponent.control_high))
        points = box_vertices_and_centre(low, high).to(scenario.dtype).to(torch.float64).numpy()  # K × m_o
        return ca.SX(ca.DM(points.T)), ca.SX(ca.DM.ones(points.shape[0])), ()
    h = system.hypotheses
    n_p, n_b = system.physical_dim, h.belief_dim
    # the certified filter compares the beliefs with the thresholds in the scenario's dtype
    thresholds = tuple(torch.tensor(bound.thresholds, dtype=scenario.dtype).to(torch.float64).tolist())
    candidates, mask = h.inferred_bound().call([z[n_p:n_p + n_b], z[:n_p], ca.DM(thresholds)])
    K = mask.numel()
    m_o = system.opponent.control_dim
    return ca.reshape(ca.densify(candidates), K, m_o).T, ca.densify(mask), thresholds


def _distinct_valid(candidates: ca.SX, mask: ca.SX) -> ca.SX:
    """(K) 1 where candidate k is valid and no valid j < k equals it (the min over the set is unchanged)."""
    K = mask.numel()
    keep = []
    for k in range(K):
        duplicate = ca.SX(0)
        for j in range(k):
            same = ca.SX(1)
            for r in range(candidates.shape[0]):
                same = ca.logic_and(same, candidates[r, j] == candidates[r, k])
            duplicate = ca.logic_or(duplicate, ca.logic_and(mask[j] > 0.5, same))
        keep.append(ca.logic_and(mask[k] > 0.5, ca.logic_not(duplicate)))
    return ca.vertcat(*keep)


def _isnan(x):
    """1 where x is NaN (x != x would be simplified away): NaN is neither ≤ 0 nor > 0."""
    return 1 - ca.logic_or(x <= 0, x > 0)


def _successor_value_function(scenario: InteractionScenario, value) -> ca.Function:
    """(z, u_e, u_o) -> V(F(z, u_e, u_o)): F and φ as one SX Function, then V's MLP (dense MX layers)."""
    system = scenario.system
    n, m_e, m_o = system.state_dim, system.ego.control_dim, system.opponent.control_dim
    z, u, u_o = ca.SX.sym("z", n), ca.SX.sym("u_e", m_e), ca.SX.sym("u_o", m_o)
    (z_next,) = system.joint_step().call([z, u, u_o])  # F(z, u_e, u_o), eq. 3
    features = getattr(value, "casadi_features", None)
    zm, um, uom = ca.MX.sym("z", n), ca.MX.sym("u_e", m_e), ca.MX.sym("u_o", m_o)
    if features is not None:  # V = MLP ∘ φ: φ ∘ F in SX, the MLP in MX
        (phi,) = features.call([z_next])[:1]
        successor_features = ca.Function("successor_features", [z, u, u_o], [ca.vec(phi)], {"cse": True})
        head = to_casadi(value, features=False, name="value_head")
        (v,) = head.call(successor_features.call([zm, um, uom]))
    else:
        step = ca.Function("successor", [z, u, u_o], [z_next], {"cse": True})
        (v,) = to_casadi(value).call(step.call([zm, um, uom]))
    return ca.Function("successor_value", [zm, um, uom], [v], ["z", "u_e", "u_o"], ["V"], {"cse": True})


def _worst_case_function(successor_value: ca.Function, n: int, m_e: int, m_o: int, K: int) -> ca.Function:
    """(z, u, candidates (m_o × K), keep (K)) -> (worst, nan, empty), each V(F) a short-circuit conditional."""
    skip = ca.Function("skipped_candidate", [ca.MX.sym("z", n), ca.MX.sym("u_e", m_e), ca.MX.sym("u_o", m_o)],
                       [ca.MX(ca.inf)])
    candidate_value = ca.Function.if_else("candidate_value", successor_value, skip)
    z, u = ca.MX.sym("z", n), ca.MX.sym("u", m_e)
    candidates, keep = ca.MX.sym("candidates", m_o, K), ca.MX.sym("keep", K)
    values = ca.vertcat(*[candidate_value(keep[k], z, u, candidates[:, k]) for k in range(K)])  # +inf if skipped
    nan = ca.mmax(_isnan(values))  # a skipped candidate is +inf, never NaN
    empty = 1 - ca.mmax(keep)
    worst = ca.if_else(nan, _NAN, ca.mmin(values))  # mmin ignores NaN (C fmin); +inf if every k is skipped
    return ca.Function("worst_case_given", [z, u, candidates, keep], [worst, nan, empty],
                       ["z", "u", "candidates", "keep"], ["worst", "nan", "empty"])


def _first_argmax(values: list) -> ca.MX:
    """Index of the first maximum of a list of scalars (torch.argmax's tie rule)."""
    best, index = values[0], ca.MX(0)
    for i, v in enumerate(values[1:], start=1):
        better = v > best
        best, index = ca.if_else(better, v, best), ca.if_else(better, i, index)
    return index


def _fallback_function(scenario: InteractionScenario, fallback, worst_given: ca.Function, candidates_fn: ca.Function,
                       ego_candidates: ca.Function | None) -> tuple[ca.Function, int]:
    """π^shield(z) -> (u, choice, worst): the exact max–min (MaxMinFallback) or the network alone."""
    n = scenario.state_dim
    z = ca.MX.sym("z", n)
    if not isinstance(fallback, MaxMinFallback):
        (u,) = to_casadi(fallback).call([z])
        network_choice = float(FallbackChoice.NETWORK)
        return ca.Function("fallback", [z], [u, ca.MX(network_choice), ca.MX(_NAN), ca.MX(ca.inf)],
                           ["z"], ["u", "choice", "worst", "gap"]), 0
    E = ego_candidates_function(scenario, ego_candidates)
    (grid,) = E.call([z])
    (network_action,) = to_casadi(fallback.network).call([z])
    columns = ca.horzcat(grid, network_action)  # E(z) ∪ {π_net(z)}, the network last
    I = columns.shape[1]
    candidates, keep = candidates_fn.call([z])
    mapped = worst_given.map(I, "serial")
    worst, nan, _ = mapped.call([z, columns, candidates, keep])  # (1 × I) each, the candidates shared
    ranked = [ca.if_else(nan[i], -ca.inf, worst[i]) for i in range(I)]
    best = _first_argmax(ranked)
    empty = 1 - ca.mmax(keep)
    all_nan = ca.logic_and(ca.mmin(nan.T), ca.logic_not(empty))
    fail_closed = ca.logic_or(empty, all_nan)
    index = ca.if_else(fail_closed, I - 1, best)
    action, chosen = columns[:, 0], worst[0]
    for i in range(1, I):
        action = ca.if_else(index == i, columns[:, i], action)
        chosen = ca.if_else(index == i, worst[i], chosen)
    choice = ca.if_else(index == I - 1, float(FallbackChoice.NETWORK), float(FallbackChoice.GRID))
    choice = ca.if_else(all_nan, float(FallbackChoice.ALL_NAN), choice)
    choice = ca.if_else(empty, float(FallbackChoice.EMPTY_BOUND), choice)
    chosen = ca.if_else(fail_closed, _NAN, chosen)
    runner_up = ca.MX(-ca.inf)  # the best candidate with another action than the chosen one
    for i in range(I):
        other = ca.mmax(ca.fabs(columns[:, i] - action)) > 0
        runner_up = ca.fmax(runner_up, ca.if_else(other, ranked[i], -ca.inf))
    gap = ca.if_else(fail_closed, _NAN, _ranked_at(ranked, best) - runner_up)
    return ca.Function("fallback", [z], [action, choice, chosen, gap], ["z"], ["u", "choice", "worst", "gap"]), I - 1


def _ranked_at(values: list, index: ca.MX) -> ca.MX:
    """values[index] for a symbolic index."""
    out = values[0]
    for i, v in enumerate(values[1:], start=1):
        out = ca.if_else(index == i, v, out)
    return out


def lower_bound_function(scenario: InteractionScenario, value, K: int) -> ca.Function | None:
    """(z, u, candidates, keep) -> a lower bound of V(F(z, u, u_o)) over the box of the kept candidates (NaN
    where none is kept or there is no bound), as :func:`toolbox.filters.early_exit.successor_value_lower_bound`
    bounds it: the ego part of F a point, the opponent's step by its interval extension, the belief by
    ``belief_step_bounds``, then φ's interval extension and IBP through V's MLP. None if a part has no rule."""
    system = scenario.system
    if not isinstance(system, BeliefStepBounds):
        return None
    try:
        opponent_step = interval_function(system.opponent.step)
        features = getattr(value, "casadi_features", None)
        if isinstance(value, ValueNetwork) and features is not None:
            feature_bounds = interval_function(features)
        elif isinstance(value, LoweredModule):
            value_bounds = interval_function(value.function)
        else:
            return None
        n, n_e, n_p = system.state_dim, system.ego.state_dim, system.physical_dim
        m_e, m_o = system.ego.control_dim, system.opponent.control_dim
        z, u = ca.MX.sym("z", n), ca.MX.sym("u", m_e)
        candidates, keep = ca.MX.sym("candidates", m_o, K), ca.MX.sym("keep", K)
        low = ca.vertcat(*[ca.mmin(ca.if_else(keep.T, candidates[j, :], ca.inf)) for j in range(m_o)])
        high = ca.vertcat(*[ca.mmax(ca.if_else(keep.T, candidates[j, :], -ca.inf)) for j in range(m_o)])
        (ego_next,) = system.ego_step().call([z, u])
        x_o = z[n_e:n_p]
        o_lo, o_hi = opponent_step.call([x_o, x_o, low, high])
        b_lo, b_hi = system.belief_step_bounds().call([z, low, high])
        s_lo, s_hi = ca.vertcat(ego_next, o_lo, b_lo), ca.vertcat(ego_next, o_hi, b_hi)
        if isinstance(value, LoweredModule):
            v_lo = value_bounds.call([s_lo, s_hi])[0]
        else:
            phi_lo, phi_hi = feature_bounds.call([s_lo, s_hi])[:2]
            v_lo = mlp_interval_expression(value.body, phi_lo, phi_hi)[0]
    except UnsupportedOperation:
        return None
    lower = ca.if_else(ca.mmax(keep), v_lo[0], _NAN)
    return ca.Function("successor_value_lower_bound", [z, u, candidates, keep], [lower],
                       ["z", "u", "candidates", "keep"], ["lower"])


def casadi_switch(safety_filter, *, ego_candidates: ca.Function | None = None, early_exit: bool = True
                  ) -> SwitchFunctions:
    """The switch filter ``safety_filter`` (with its exact fallback) as CasADi Functions.

    Args:
        safety_filter: a :class:`~toolbox.filters.SwitchFilter` (e.g. ``make_filter(sc, "switch", level=0.1)``)
            whose V and π^shield export (:func:`toolbox.networks.to_casadi`) and whose scenario computes F
            and Û(z) by its CasADi Functions.
        ego_candidates: E(z) as a CasADi Function, for a scenario whose ``ego_action_candidates`` exist in
            torch only (see :func:`ego_candidates_function`).
        early_exit: in ``decision``, keep u without enumerating Û(z) where a certified lower bound of V over the
            successor box (interval extensions and IBP, :func:`lower_bound_function`) clears
            δ + rtol·(1 + |δ|) (rtol = ``toolbox.filters.early_exit.DEFAULT_RTOL``): the full check keeps u
            there too, so the decisions are those of the enumeration; ``worst`` is then that lower bound, as
            on the certified filter's early-exit rows. Ignored where no bound can be built.

    Returns:
        The :class:`SwitchFunctions`.

    Raises:
        ValueError: a filter this cannot export (:func:`unsupported_reason` says why), or networks that do not
            export (:func:`toolbox.networks.to_casadi`).
    """
    reason = unsupported_reason(safety_filter)
    if reason is not None:
        raise ValueError(f"cannot export the filter as a CasADi Function: {reason}")
    scenario, level = safety_filter.scenario, float(safety_filter.level)
    system = scenario.system
    n, m_e, m_o = system.state_dim, system.ego.control_dim, system.opponent.control_dim

    zs = ca.SX.sym("z", n)
    raw_candidates, mask, thresholds = _bound_candidates(scenario, safety_filter.bound, zs)
    K = mask.numel()
    candidates_fn = ca.Function("candidates", [zs], [raw_candidates, _distinct_valid(raw_candidates, mask)],
                                ["z"], ["candidates", "keep"], {"cse": True})
    successor_value = _successor_value_function(scenario, safety_filter.value)
    worst_given = _worst_case_function(successor_value, n, m_e, m_o, K)

    z, u = ca.MX.sym("z", n), ca.MX.sym("u", m_e)
    candidates, keep = candidates_fn.call([z])
    worst, nan, empty = worst_given.call([z, u, candidates, keep])
    worst_case = ca.Function("worst_case", [z, u], [worst, nan, empty], ["z", "u"], ["worst", "nan", "empty"])

    fallback = safety_filter.fallback
    if isinstance(fallback, MaxMinFallback):  # its own V and bound (make_filter passes the filter's)
        fallback_worst = worst_given
        fallback_candidates = candidates_fn
        if fallback.value is not safety_filter.value or fallback.bound is not safety_filter.bound:
            fs = ca.SX.sym("z", n)
            c, mk, _ = _bound_candidates(scenario, fallback.bound, fs)
            fallback_candidates = ca.Function("fallback_candidates", [fs], [c, _distinct_valid(c, mk)],
                                              ["z"], ["candidates", "keep"], {"cse": True})
            fallback_worst = _worst_case_function(_successor_value_function(scenario, fallback.value), n, m_e,
                                                  m_o, mk.numel())
        shield, n_ego = _fallback_function(scenario, fallback, fallback_worst, fallback_candidates, ego_candidates)
    else:
        shield, n_ego = _fallback_function(scenario, fallback, worst_given, candidates_fn, None)

    u_task = ca.MX.sym("u_task", m_e)
    low, high = (ca.DM(np.asarray(b, dtype=np.float64)) for b in (system.ego.control_low, system.ego.control_high))
    low = ca.DM(torch.tensor(np.asarray(low).ravel(), dtype=scenario.dtype).to(torch.float64).numpy())
    high = ca.DM(torch.tensor(np.asarray(high).ravel(), dtype=scenario.dtype).to(torch.float64).numpy())
    clipped = ca.mmax(ca.logic_or(u_task < low, u_task > high))  # clip_to_box
    checked = ca.fmin(ca.fmax(u_task, low), high)
    lower_bound = lower_bound_function(scenario, safety_filter.value, K) if early_exit else None
    if lower_bound is None:
        worst, nan, empty = worst_given.call([z, checked, candidates, keep])
    else:
        threshold = level + DEFAULT_RTOL * (1.0 + abs(level))
        (lower,) = lower_bound.call([z, checked, candidates, keep])
        args = [ca.MX.sym("z", n), ca.MX.sym("u", m_e), ca.MX.sym("candidates", m_o, K), ca.MX.sym("keep", K),
                ca.MX.sym("lower")]
        by_bound = ca.Function("certified_by_bound", args, [args[4], ca.MX(0), ca.MX(0)])
        enumerated = ca.Function("enumerated", args, worst_given.call(args[:4]))
        check = ca.Function.if_else("early_exit_check", by_bound, enumerated)
        worst, nan, empty = check.call([lower >= threshold, z, checked, candidates, keep, lower])  # NaN: enumerate
    passed = ca.logic_and(worst >= level, ca.logic_not(empty))  # NaN compares False
    shield_call = ca.Function.if_else("shield_if_failed", ca.Function(
        "keep_checked", [z, u], [u]), ca.Function("apply_shield", [z, u], [shield.call([z])[0]]))
    action = shield_call(passed, z, checked)  # π^shield evaluated only where the check fails
    status = ca.if_else(passed, float(FilterStatus.TASK), float(FilterStatus.FALLBACK))
    status = ca.if_else(nan, float(FilterStatus.NAN_VALUE), status)
    status = ca.if_else(empty, float(FilterStatus.EMPTY_BOUND), status)
    status = ca.if_else(ca.logic_and(passed, clipped), float(FilterStatus.TASK_CLIPPED), status)
    decision = ca.Function("switch_decision", [z, u_task], [action, status, worst], ["z", "u_task"],
                           ["u", "status", "worst"])

    ze, ue, uo = ca.MX.sym("z", n), ca.MX.sym("u_e", m_e), ca.MX.sym("u_o", m_o)
    v = successor_value.call([ze, ue, uo])[0]
    gradient = ca.jacobian(v, ue)
    constraint = ca.Function("successor_value_gradient", [ze, ue, uo], [v, gradient], ["z", "u_e", "u_o"],
                             ["V", "dV_du"])
    offset = ca.MX.sym("offset")
    halfspace = ca.Function("linearised_constraint", [ze, ue, uo, offset],
                            [gradient, offset - v + ca.mtimes(gradient, ue)], ["z", "u_bar", "u_o", "offset"],
                            ["a", "c"])
    return SwitchFunctions(decision=decision, worst_case=worst_case, fallback=shield, candidates=candidates_fn,
                           successor_value=successor_value, constraint=constraint, halfspace=halfspace,
                           level=level, thresholds=thresholds, n_candidates=K, n_ego_candidates=n_ego)

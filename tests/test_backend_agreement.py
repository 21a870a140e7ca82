"""Every backend on every shipped scenario computes the same F, the same Û and the same decisions (issue 20).

The backends: the batched torch twins (``successors``, ``successors_grid``, the exact fallback's
``ego_successors`` / ``opponent_successors``, ``opponent_candidates``), the one-state CasADi backend
(:mod:`toolbox.filters.online`), and CasADi's own evaluation of the declared Functions composed with the
scenario's information view, F(view(z), u_e, u_o) and Û(view(z)), built here from the declaration. Values
are compared in float64 (a float64 scenario) to 1e-9; decisions of the deployed (float32 batched) filters
one state at a time against the batch, outside 1e-4 of δ (the band of ``tests/test_numerics.py``).

The interval twins (``successor_box``, ``opponent_successor_interval``) are checked on degenerate boxes (they
must equal the point successors) and on Û's bounding box (they must enclose every candidate's successor); the
exact fallback's max–min table V(F(z, u_e^i, u_o^k)) against V on CasADi's composed F, and its choice against
the argmax of that reference. The two systems declared in ``examples/`` (a user's modules, spelled
``module:attribute``) run through every check as the shipped scenarios do.

The last tests inject a divergence (a view one backend ignores, a perturbed ego step, a perturbed interval twin)
and check that the comparisons fail.
"""

import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.filters import MaxMinFallback, make_filter
from toolbox.filters.maxmin import ego_candidates, minimax_grid
from toolbox.filters.online import OnlineCasadiBackend, online_functions, single_state_numerics
from toolbox.networks import NetworkSpec, PolicyNetwork, ValueNetwork
from toolbox.symbolic.adapters import SingleOutput
from toolbox.symbolic.lowering import lower

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the examples are a user's modules, imported from the repository root
    sys.path.insert(0, str(ROOT))
DECLARED = ("examples.unicycle_crossing:declaration", "examples.drone_landing:declaration")
SHIPPED = ("vehicle_pedestrian", "vehicle_pedestrian_narrow", "vehicle_pedestrian_noisy", "corridor") + DECLARED
WITH_NETWORKS = ("vehicle_pedestrian", "vehicle_pedestrian_narrow", "vehicle_pedestrian_noisy")
N_STATES = 300
N_DECISIONS = 200
TOL = 1e-9  # float64 values
BAND = 1e-4  # around δ, where the float32 batch and the float64 one-state path may decide differently
SEED = 2031


def _float64(name):
    return scenarios.get(name, dtype=torch.float64)


def _states(sc, n=N_STATES, seed=SEED):
    return sc.sample_initial_states(n, np.random.default_rng(seed)).states


def _identity_features(sc) -> ca.Function:
    z = ca.SX.sym("z", sc.state_dim)
    return ca.Function("identity_features", [z], [z], ["z"], ["features"])


def _random_networks(sc, seed: int = 0):
    """A V and π^shield (width 32, depth 2) over a lowered CasADi feature Function, in the scenario's dtype: the
    one-state CasADi backend serves them."""
    torch.manual_seed(seed)
    features = SingleOutput(lower(_identity_features(sc)))
    d = sc.state_dim
    low, high = tuple(sc.ego_control_low.tolist()), tuple(sc.ego_control_high.tolist())
    value = ValueNetwork(NetworkSpec("value", "identity", d, 1, width=32, depth=2), features)
    fallback = PolicyNetwork(NetworkSpec("policy", "identity", d, sc.ego_control_dim, width=32, depth=2,
                                         action_low=low, action_high=high), features)
    return tuple(m.to(sc.dtype).eval().requires_grad_(False) for m in (value, fallback))


def _composed_F(sc) -> ca.Function:
    """F(view(z), u_e, u_o), composed here from the declaration (CasADi's own evaluation)."""
    s = sc.system
    z, u, w = ca.SX.sym("z", s.state_dim), ca.SX.sym("u", s.ego.control_dim), ca.SX.sym("w", s.opponent.control_dim)
    (view,) = sc.information_view.call([z])
    return ca.Function("F_view", [z, u, w], s.joint_step().call([view, u, w]))


def _composed_bound(sc) -> ca.Function:
    """Û(view(z)): candidates (K × m_o, column-major flattened) and mask (K), composed from the declaration."""
    h, n_p = sc.system.hypotheses, sc.physical_dim
    z, eps = ca.SX.sym("z", sc.state_dim), ca.SX.sym("eps", len(h.thresholds))
    (view,) = sc.information_view.call([z])
    cands, mask = h.inferred_bound().call([view[n_p:n_p + h.belief_dim], view[:n_p], eps])
    return ca.Function("bound_view", [z, eps], [ca.vec(ca.densify(cands)), ca.densify(mask)])


def check_successors_agree(sc, states) -> None:
    """Batched successors, successors_grid and the exact fallback's steps vs CasADi's F(view(z), ·, ·), to TOL."""
    B = states.shape[0]
    u_e = sc.task_policy(states)
    cands, _ = sc.opponent_candidates(states, compact=False)  # (B, K, m_o), every candidate (valid or not)
    K = cands.shape[1]
    batched = sc.successors(states, u_e, cands)  # (B, K, n)
    F = _composed_F(sc).map(B * K)
    z = np.repeat(states.numpy(), K, axis=0).T
    reference = F(z, np.repeat(u_e.numpy(), K, axis=0).T, cands.reshape(B * K, -1).numpy().T)  # one output: a DM
    reference = torch.as_tensor(np.asarray(reference).T.reshape(B, K, -1))
    torch.testing.assert_close(batched, reference, rtol=0, atol=TOL)
    grid = sc.successors_grid(states, u_e[:, None, :], cands)[:, 0]
    torch.testing.assert_close(grid, reference, rtol=0, atol=TOL)
    ne = sc.system.ego.state_dim  # the exact fallback's (and value iteration's) two halves of F
    ego = sc.ego_successors(states[:, None, :], u_e[:, None, :])[:, 0]
    opponent = sc.opponent_successors(states[:, None, :].expand(B, K, -1), cands)
    torch.testing.assert_close(ego[:, None, :].expand(B, K, ne), reference[..., :ne], rtol=0, atol=TOL)
    torch.testing.assert_close(opponent, reference[..., ne:], rtol=0, atol=TOL)


def check_bound_agrees(sc, states) -> None:
    """Û's candidates and mask: batched vs the one-state backend's Function vs CasADi's Û(view(z)), at every state."""
    cands, mask = sc.opponent_candidates(states, compact=False)
    K, m = mask.shape[1], sc.opponent_control_dim
    thresholds = np.asarray(sc.default_thresholds, dtype=np.float64)
    one_state = online_functions(sc, _identity_features(sc), full_box=False)
    reference = _composed_bound(sc).map(states.shape[0])
    ref_cands, ref_mask = (np.asarray(a) for a in reference(states.numpy().T, np.tile(thresholds[:, None],
                                                                                      states.shape[0])))
    for i in range(states.shape[0]):
        c1, m1 = one_state.evaluate_candidates(states[i].numpy(), thresholds)
        c1 = torch.as_tensor(c1.reshape(m, K).T)
        c2 = torch.as_tensor(ref_cands[:, i].reshape(m, K).T)
        assert torch.equal(torch.as_tensor(m1 > 0.5), mask[i]), f"Û's mask differs (one state) at state {i}"
        assert torch.equal(torch.as_tensor(ref_mask[:, i] > 0.5), mask[i]), f"Û's mask differs (CasADi) at state {i}"
        torch.testing.assert_close(c1[mask[i]], cands[i][mask[i]], rtol=0, atol=TOL)
        torch.testing.assert_close(c2[mask[i]], cands[i][mask[i]], rtol=0, atol=TOL)


def check_one_state_successors_agree(sc, states) -> None:
    """The one-state backend's F(z, u, u_o^k) over Û's distinct valid candidates vs the batched successors."""
    value, fallback = _random_networks(sc)
    bound = sc.inferred_bound()
    u_e = sc.task_policy(states)
    cands, _ = sc.opponent_candidates(states, compact=False)
    batched = sc.successors(states, u_e, cands)
    for i in range(0, states.shape[0], 7):
        backend = OnlineCasadiBackend.at(sc, value, bound, states[i], fallback=fallback)
        successors, _ = backend.successors(u_e[i].numpy())
        torch.testing.assert_close(torch.as_tensor(successors), batched[i, backend.valid], rtol=0, atol=TOL)


def check_interval_twins_agree(sc, states) -> None:
    """successor_box and opponent_successor_interval: on a point box, the point successor (to TOL); on Û's
    bounding box, an enclosure of every valid candidate's successor. (A sensed system has no successor_box: its
    belief step is not bounded; only the natural interval twin is checked there.)"""
    from toolbox.dynamics.joint import BeliefStepBounds

    boxed = isinstance(sc.system, BeliefStepBounds)
    u_e = sc.task_policy(states)
    cands, mask = sc.opponent_candidates(states, compact=False)
    point = sc.successors(states, u_e, cands)  # (B, K, n)
    ne = sc.system.ego.state_dim
    for k in range(cands.shape[1]):
        if boxed:
            lo, hi = sc.successor_box(states, u_e, cands[:, k], cands[:, k])
            torch.testing.assert_close(lo, point[:, k], rtol=0, atol=TOL)
            torch.testing.assert_close(hi, point[:, k], rtol=0, atol=TOL)
        o_lo, o_hi = sc.opponent_successor_interval(states, cands[:, k], cands[:, k])
        torch.testing.assert_close(o_lo, point[:, k, ne:], rtol=0, atol=TOL)
        torch.testing.assert_close(o_hi, point[:, k, ne:], rtol=0, atol=TOL)
    if not boxed:
        return
    low, high, nonempty = sc.inferred_bounding_box(states)
    lo, hi = sc.successor_box(states[nonempty], u_e[nonempty], low[nonempty], high[nonempty])
    inside = mask[nonempty][..., None]
    p = point[nonempty]
    assert bool(((p >= lo[:, None] - TOL) | ~inside).all()), "successor_box does not enclose a candidate's successor"
    assert bool(((p <= hi[:, None] + TOL) | ~inside).all()), "successor_box does not enclose a candidate's successor"


def check_exact_fallback_agrees(sc, states) -> None:
    """The exact fallback's table V(F(z, u_e^i, u_o^k)) (the torch halves of F) against V on CasADi's F(view(z), ·, ·),
    to TOL, and its choice against the first argmax of the reference worst case (where the top two differ)."""
    value, network = _random_networks(sc)
    bound = sc.inferred_bound()
    candidates = torch.cat([ego_candidates(sc, states), network(states)[:, None]], 1)  # (B, I + 1, m_e)
    grid = minimax_grid(sc, value, bound, states, candidates)
    cands, mask = bound.candidates(states)
    B, I, K = grid.table.shape
    F = _composed_F(sc).map(B * I * K)
    z = states[:, None, None, :].expand(B, I, K, -1).reshape(-1, sc.state_dim).numpy().T
    u = candidates[:, :, None, :].expand(B, I, K, -1).reshape(-1, sc.ego_control_dim).numpy().T
    w = cands[:, None, :, :].expand(B, I, K, -1).reshape(-1, sc.opponent_control_dim).numpy().T
    successors = torch.as_tensor(np.asarray(F(z, u, w)).T).reshape(B, I, K, -1)
    with torch.no_grad():
        reference = value(successors.reshape(-1, sc.state_dim)).reshape(B, I, K)
    valid = mask[:, None, :].expand(B, I, K)
    torch.testing.assert_close(grid.table[valid], reference[valid], rtol=0, atol=TOL)
    worst = torch.where(valid, reference, torch.full_like(reference, float("inf"))).amin(2)  # (B, I)
    top2 = worst.topk(2, dim=1).values
    clear = (top2[:, 0] - top2[:, 1] > 1e-7) & mask.any(1)
    decision = MaxMinFallback(sc, value, bound, network).decide(states)
    assert torch.equal(decision.index[clear], worst.argmax(1)[clear]), "the exact fallback chose another candidate"
    torch.testing.assert_close(decision.actions[clear], candidates[clear, worst.argmax(1)[clear]], rtol=0, atol=0)


@pytest.mark.parametrize("name", SHIPPED)
def test_interval_twins_enclose_and_degenerate_to_the_point_successors(name):
    sc = _float64(name)
    check_interval_twins_agree(sc, _states(sc, 100))


@pytest.mark.parametrize("name", SHIPPED)
def test_exact_fallback_is_the_maxmin_of_casadis_F(name):
    sc = _float64(name)
    check_exact_fallback_agrees(sc, _states(sc, 60))


@pytest.mark.parametrize("name", SHIPPED)
def test_batched_successors_are_casadis_composed_F(name):
    sc = _float64(name)
    check_successors_agree(sc, _states(sc))


@pytest.mark.parametrize("name", SHIPPED)
def test_inferred_bound_batched_equals_one_state(name):
    sc = _float64(name)
    check_bound_agrees(sc, _states(sc))


@pytest.mark.parametrize("name", SHIPPED)
def test_one_state_successors_equal_the_batched_ones(name):
    sc = _float64(name)
    check_one_state_successors_agree(sc, _states(sc))


def _filter(sc, name, kind):
    """The shipped filter at δ = 0.1 where the scenario ships a V of its own for the CasADi backend; else (the
    corridor's V is closed-form torch) random networks over a CasADi feature Function, δ at the median of the
    worst case, so that both decisions occur."""
    if name in WITH_NETWORKS:
        return make_filter(sc, kind, level=0.1)
    value, fallback = _random_networks(sc)
    probe = make_filter(sc, kind, level=0.0, value=value, fallback_network=fallback)
    z = _states(sc, N_DECISIONS, SEED + 1)
    with torch.no_grad():
        level = float(probe.filter(z, sc.task_policy(z)).value.median())
    return make_filter(sc, kind, level=level, value=value, fallback_network=fallback)


@pytest.mark.parametrize("kind", ["switch", "qp"])
@pytest.mark.parametrize("name", SHIPPED)
def test_one_state_and_batched_filters_decide_the_same(name, kind):
    """The deployed filter one state at a time (the CasADi backend, float64) vs the batch (torch, float32): the
    same status wherever the batch's value is more than BAND from δ, the same kept action to 1e-4."""
    sc = scenarios.get(name)
    flt = _filter(sc, name, kind)
    assert single_state_numerics(flt) == ("casadi-online", "float64")  # the one-state call is CasADi's
    z = _states(sc, N_DECISIONS, SEED + 1)
    u = sc.task_policy(z)
    with torch.no_grad():
        batch = flt.filter(z, u)
        single = [flt.filter(z[i], u[i]) for i in range(z.shape[0])]
    status = torch.stack([s.status for s in single])
    outside = (batch.value - flt.level).abs() > BAND
    assert int(outside.sum()) >= 0.95 * N_DECISIONS
    assert len(set(batch.status[outside].tolist())) >= 2 or name in WITH_NETWORKS  # both decisions occur
    assert torch.equal(status[outside], batch.status[outside])
    actions = torch.stack([s.actions for s in single])
    kept = outside & (batch.status == 0)
    torch.testing.assert_close(actions[kept], batch.actions[kept], rtol=0, atol=1e-4)


# ---- the comparisons fail on an injected divergence -------------------------------------------------------


def _fresh_noisy():
    from toolbox.scenarios.vehicle_pedestrian_noisy import VehiclePedestrianNoisy

    return VehiclePedestrianNoisy(dtype=torch.float64)


def test_a_view_the_one_state_path_ignores_is_caught():
    sc = _fresh_noisy()
    sc.declared_view = None  # the one-state backend (built after this) reads z; the batched twins keep the view
    states = _states(sc, 40)
    with pytest.raises(AssertionError):
        check_bound_agrees(sc, states)
    with pytest.raises(AssertionError):
        check_one_state_successors_agree(sc, states)


def test_a_view_the_batched_twins_ignore_is_caught():
    sc = _fresh_noisy()
    sc._view = None  # the batched twins read z; the declaration (and CasADi's composed F) keep the view
    with pytest.raises(AssertionError):
        check_successors_agree(sc, _states(sc, 40))


def _perturbed(name: str, part: str):
    """A fresh float64 scenario whose torch twin of one part of F is lowered from a perturbed Function (the
    declaration, and so CasADi's composed F, keeps the original)."""
    from toolbox.scenarios import DeclaredScenario, get

    sc = DeclaredScenario(get(name).declaration, dtype=torch.float64)
    s = sc.system
    if part == "ego":
        z, u = ca.SX.sym("z", sc.state_dim), ca.SX.sym("u", s.ego.control_dim)
        (x_next,) = s.ego.step.call([z[:s.ego.state_dim], u])
        sc._ego_step = lower(ca.Function("ego_step", [z, u], [x_next * (1 + 1e-6)]))  # F_ego reads z whole
    else:  # the interval twin of the opponent's step
        x, w = ca.SX.sym("x", s.opponent.state_dim), ca.SX.sym("w", s.opponent.control_dim)
        (x_next,) = s.opponent.step.call([x, w])
        sc.successor_box(_states(sc, 1), sc.task_policy(_states(sc, 1)), sc.opponent_control_low[None],
                         sc.opponent_control_high[None])  # lowers the twins
        sc._box_twins = (lower(ca.Function("opponent_step", [x, w], [x_next + 1e-6])), sc._box_twins[1])
    return sc


@pytest.mark.parametrize("name", DECLARED)
def test_a_perturbed_ego_twin_is_caught(name):
    sc = _perturbed(name, "ego")
    states = _states(sc, 40)
    with pytest.raises(AssertionError):
        check_successors_agree(sc, states)
    with pytest.raises(AssertionError):
        check_exact_fallback_agrees(sc, states)


@pytest.mark.parametrize("name", DECLARED)
def test_a_perturbed_interval_twin_is_caught(name):
    sc = _perturbed(name, "opponent")
    with pytest.raises(AssertionError):
        check_interval_twins_agree(sc, _states(sc, 40))

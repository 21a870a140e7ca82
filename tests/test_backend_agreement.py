"""Every backend on every shipped scenario computes the same F, the same Û and the same decisions (issue 20).

The backends: the batched torch twins (``successors``, ``successors_grid``, the exact fallback's
``ego_successors`` / ``opponent_successors``, ``opponent_candidates``), the one-state CasADi backend
(:mod:`toolbox.filters.online`), and CasADi's own evaluation of the declared Functions composed with the
scenario's information view, F(view(z), u_e, u_o) and Û(view(z)), built here from the declaration. Values
are compared in float64 (a float64 scenario) to 1e-9; decisions of the deployed (float32 batched) filters
one state at a time against the batch, outside 1e-4 of δ (the band of ``tests/test_numerics.py``).

The last tests inject a divergence (a view one backend ignores) and check that the comparisons fail.
"""

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.filters import make_filter
from toolbox.filters.online import OnlineCasadiBackend, online_functions, single_state_numerics
from toolbox.networks import NetworkSpec, PolicyNetwork, ValueNetwork
from toolbox.symbolic.adapters import SingleOutput
from toolbox.symbolic.lowering import lower

SHIPPED = ("vehicle_pedestrian", "vehicle_pedestrian_narrow", "vehicle_pedestrian_noisy", "corridor")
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
    if name != "corridor":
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
    assert len(set(batch.status[outside].tolist())) >= 2 or name != "corridor"  # both decisions occur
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

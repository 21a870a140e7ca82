"""The single-state fast path (toolbox.filters.online) against the batched torch path it replaces at B = 1.

Freshly initialised V and π^shield (width 32, depth 2) on the 18-D scenario; the twins run in float32,
CasADi in float64, so numbers agree to float32 rounding and decisions agree except at V within 1e-5 of δ.
"""

import math
import pickle

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.filters import FilterStatus, QPFilter, SwitchFilter, worst_successor_value
from toolbox.filters.online import OnlineBackendCache, OnlineCasadiBackend, OnlinePolicy, unsupported_reason
from toolbox.filters.kernel import linearisation_point
from toolbox.networks import NetworkSpec, PolicyNetwork, ValueNetwork

N_STATES = 50
BOUNDARY = 1e-5  # decisions may differ where a value the filter compares with δ is this close to it
QUANTILES = (0.1, 0.5, 0.9)  # δ at these quantiles of min_k V(F(z, u_task, u_o^k)) over the states


def _networks(sc, seed: int = 0):
    torch.manual_seed(seed)
    features = sc.feature_function("belief_features")
    d = int(features(torch.zeros(1, sc.state_dim, dtype=sc.dtype)).shape[-1])
    low, high = tuple(sc.ego_control_low.tolist()), tuple(sc.ego_control_high.tolist())
    value = ValueNetwork(NetworkSpec("value", "belief_features", d, 1, width=32, depth=2), features)
    fallback = PolicyNetwork(NetworkSpec("policy", "belief_features", d, sc.ego_control_dim, width=32, depth=2,
                                         action_low=low, action_high=high), features)
    return tuple(m.to(sc.dtype).eval().requires_grad_(False) for m in (value, fallback))


@pytest.fixture(scope="module")
def sc():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def networks(sc):
    return _networks(sc)


@pytest.fixture(scope="module")
def batch(sc):
    states = sc.sample_initial_states(N_STATES, 7).states
    return states, sc.task_policy(states)


def _bound(sc, kind: str):
    return sc.inferred_bound() if kind == "inferred" else sc.full_bound()


def _filter(kind: str, sc, value, fallback, level: float, bound):
    if kind == "switch":
        # the batched full check (no early exit), whose value field is the enumerated min
        return SwitchFilter(sc, value, fallback, level=level, bound=bound, early_exit=False)
    return QPFilter(sc, value, fallback, level=level, bound=bound, relinearisations=2 if kind == "qp-relin" else 0)


def _one_by_one(f, states, task):
    outs = [f(states[i:i + 1], task[i:i + 1]) for i in range(states.shape[0])]
    return (torch.cat([o.actions for o in outs]), torch.cat([o.intervened for o in outs]),
            torch.cat([o.value for o in outs]), torch.cat([o.status for o in outs]))


def _assert_paths_agree(f, states, task, worst_at_task, *, value_tol, action_tol, projected_action_tol):
    batched = f(states, task)
    actions, intervened, value, status = _one_by_one(f, states, task)
    near = ((worst_at_task - f.level).abs() <= BOUNDARY) | ((batched.value - f.level).abs() <= BOUNDARY)
    same = status == batched.status
    assert (same | near).all(), f"statuses differ away from δ in rows {(~same & ~near).nonzero()[:, 0].tolist()}"
    assert torch.equal(intervened[same], batched.intervened[same])
    torch.testing.assert_close(value[same], batched.value[same], rtol=0, atol=value_tol)
    projected = same & (batched.status == FilterStatus.PROJECTED)
    rest = same & ~projected
    torch.testing.assert_close(actions[rest], batched.actions[rest], rtol=0, atol=action_tol)
    torch.testing.assert_close(actions[projected], batched.actions[projected], rtol=0, atol=projected_action_tol)
    return batched.status[same]


# ---- the two paths give the same decisions, values and actions ----------------------------------------------
@pytest.mark.parametrize("bound_kind", ["inferred", "full"])
@pytest.mark.parametrize("kind", ["switch", "qp", "qp-relin"])
def test_single_state_path_matches_batched_path(sc, networks, batch, kind, bound_kind):
    value, fallback = networks
    states, task = batch
    bound = _bound(sc, bound_kind)
    with torch.no_grad():
        worst = worst_successor_value(sc, value, bound, states, task)
    seen = set()
    for q in QUANTILES:
        f = _filter(kind, sc, value, fallback, float(worst.quantile(q)), bound)
        # projected actions: u* − u_task ∝ 1/|a_i| on the free coordinates, which amplifies float32
        # rounding of c by up to ~10^4 here; the float64 test below pins them at 1e-6
        status = _assert_paths_agree(f, states, task, worst, value_tol=1e-4, action_tol=1e-4,
                                     projected_action_tol=1e-3)
        seen |= set(status.tolist())
    expected = {FilterStatus.TASK, FilterStatus.FALLBACK} if kind == "switch" else \
        {FilterStatus.TASK, FilterStatus.PROJECTED, FilterStatus.QP_INFEASIBLE}
    assert expected <= seen  # the comparison covered these outcomes


@pytest.mark.parametrize("kind", ["switch", "qp"])
def test_float64_paths_agree_to_rounding(kind):
    sc = scenarios.get("vehicle_pedestrian", dtype=torch.float64)
    value, fallback = _networks(sc)
    states = sc.sample_initial_states(N_STATES, 7).states
    task = sc.task_policy(states)
    bound = sc.inferred_bound()
    with torch.no_grad():
        worst = worst_successor_value(sc, value, bound, states, task)
    for q in QUANTILES:
        f = _filter(kind, sc, value, fallback, float(worst.quantile(q)), bound)
        _assert_paths_agree(f, states, task, worst, value_tol=1e-9, action_tol=1e-9, projected_action_tol=1e-6)


def test_nan_value_gives_the_same_status_on_both_paths(sc, networks, batch):
    value, fallback = _networks(sc)
    value.body.layers[-1].bias.fill_(math.nan)
    states, task = batch[0][:3], batch[1][:3]
    for f in (SwitchFilter(sc, value, fallback), QPFilter(sc, value, fallback)):
        batched = f(states, task)
        _, intervened, v, status = _one_by_one(f, states, task)
        assert (status == FilterStatus.NAN_VALUE).all() and torch.equal(status, batched.status)
        assert intervened.all() and torch.isnan(v).all()


# ---- the CasADi backend's pieces against the torch twins ------------------------------------------------------------
def test_candidates_successors_and_features_match_the_twins(sc, networks, batch):
    value, _ = networks
    states, task = batch
    candidates, mask = sc.opponent_candidates(states, compact=False)
    features = sc.feature_function("belief_features")
    for i in range(10):
        successors = OnlineCasadiBackend.at(sc, value, sc.inferred_bound(), states[i])
        assert np.array_equal(successors.mask, mask[i].numpy())
        np.testing.assert_allclose(successors.candidates, candidates[i].numpy(), rtol=0, atol=1e-5)
        z_next, phi = successors.successors(task[i])
        twin_next = sc.successors(states[i:i + 1], task[i:i + 1], candidates[i:i + 1, successors.valid])[0]
        np.testing.assert_allclose(z_next, twin_next.numpy(), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(phi, features(twin_next).numpy(), rtol=1e-4, atol=1e-4)


def test_gradient_matches_autograd_on_the_torch_twin(sc, networks, batch):
    """∇_u V(F(z, ū, u_o*)): CasADi ∂φ/∂u chained with the MLP's autograd, vs autograd through the twins."""
    value, _ = networks
    states, task = batch
    lo, hi = sc.ego_control_low, sc.ego_control_high
    for i in range(N_STATES):
        successors = OnlineCasadiBackend.at(sc, value, sc.inferred_bound(), states[i])
        _, k = successors.worst_case(task[i])
        u_bar = linearisation_point(task[i:i + 1], lo, hi)[0].numpy()
        v, gradient = successors.value_and_slope(u_bar, k)
        u = torch.tensor(u_bar[None], requires_grad=True)
        u_o = torch.tensor(successors.candidates[k][None, None], dtype=sc.dtype)
        v_twin = value(sc.successors(states[i:i + 1], u, u_o, check=False)[:, 0])
        (g_twin,) = torch.autograd.grad(v_twin.sum(), u)
        g_twin = g_twin[0].double().numpy()
        assert abs(v - float(v_twin.detach())) <= 1e-5
        assert np.linalg.norm(gradient - g_twin) <= 1e-4 * np.linalg.norm(g_twin) + 1e-7, (i, gradient, g_twin)


def test_online_policy_matches_the_network(sc, networks, batch):
    _, fallback = networks
    states = batch[0][:5]
    torch.testing.assert_close(OnlinePolicy(fallback)(states), fallback(states), rtol=0, atol=1e-5)


@pytest.mark.parametrize("name", ["switch", "qp"])
def test_one_kernel_serves_both_backends(sc, networks, batch, monkeypatch, name):
    """A one-state call and a batch call run the same decision function, on the CasADi and the torch backend."""
    import toolbox.filters.qp as qp_module
    import toolbox.filters.switch as switch_module

    value, fallback = networks
    states, task = batch
    module, kernel = (switch_module, "switch_decision") if name == "switch" else (qp_module, "qp_decision")
    original, seen = getattr(module, kernel), []

    def spy(successors, *args, **kwargs):
        seen.append(type(successors).__name__)
        return original(successors, *args, **kwargs)

    monkeypatch.setattr(module, kernel, spy)
    f = (SwitchFilter if name == "switch" else QPFilter)(sc, value, fallback, level=0.1)
    f(states[0], task[0])
    f(states[:3], task[:3])
    assert seen == ["OnlineCasadiBackend", "BatchedTorchBackend"]


# ---- when the fast path is taken ----------------------------------------------------------------------------
def test_single_rows_skip_the_twins_and_batches_use_them(sc, networks, batch, monkeypatch):
    value, fallback = networks
    states, task = batch
    f = QPFilter(sc, value, fallback, level=float(worst_successor_value(sc, value, sc.inferred_bound(),
                                                                        states, task).median()))
    expected = f(states[:4], task[:4])

    def no_twins(*args, **kwargs):
        raise AssertionError("the batched path ran")

    monkeypatch.setattr(sc, "successors", no_twins)
    for flt in (f, SwitchFilter(sc, value, fallback, level=f.level)):
        flt(states[:1], task[:1])
        flt(states[0], task[0])
    with pytest.raises(AssertionError, match="batched path"):
        f(states[:2], task[:2])
    with pytest.raises(AssertionError, match="batched path"):
        QPFilter(sc, value, fallback, online=False)(states[:1], task[:1])
    monkeypatch.undo()
    one = f(states[3], task[3])
    assert one.actions.shape == (sc.ego_control_dim,) and one.status.shape == () and one.value.shape == ()
    torch.testing.assert_close(one.actions, expected.actions[3], rtol=0, atol=1e-3)


def test_unsupported_values_and_bounds_keep_the_batched_path(sc, networks, batch):
    value, fallback = networks
    states, task = batch
    slot = OnlineBackendCache()
    corridor = scenarios.get("corridor")
    assert "ValueNetwork" in unsupported_reason(corridor, corridor.value, corridor.inferred_bound())
    assert "bound" in unsupported_reason(sc, value, corridor.inferred_bound())
    assert unsupported_reason(sc, value, sc.full_bound()) is None
    assert slot.bind(sc, value, sc.inferred_bound(), fallback, states[:2], task[:2]) is None  # a batch
    assert slot.bind(sc, value, sc.inferred_bound(), fallback, states[:1], task[:1], enabled=False) is None
    assert slot.bind(corridor, corridor.value, corridor.inferred_bound(), corridor.fallback,
                    torch.zeros(1, 4, dtype=corridor.dtype), torch.zeros(1, 1, dtype=corridor.dtype)) is None
    with pytest.raises(ValueError, match="no one-state CasADi backend"):
        OnlineCasadiBackend.at(corridor, corridor.value, corridor.inferred_bound(), torch.zeros(1, 4, dtype=corridor.dtype))


def test_filters_pickle_after_an_online_call(sc, networks, batch):
    value, fallback = networks
    states, task = batch
    f = SwitchFilter(sc, value, fallback, level=0.0)
    before = f(states[:1], task[:1])
    clone = pickle.loads(pickle.dumps(f))
    after = clone(states[:1], task[:1])
    assert torch.equal(before.status, after.status) and torch.equal(before.actions, after.actions)
    assert clone.with_level(0.1).online and not SwitchFilter(sc, value, fallback, online=False).with_level(0.1).online

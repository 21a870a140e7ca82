"""Bad inputs raise ValueError with a message naming the argument, at every public entry point.

Every entry point raises a clear ValueError naming the argument.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import toolbox.scenarios as scenarios
from toolbox.rollout import NominalOpponent, rollout
from toolbox.scenarios.base import InitialStates
from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian
from toolbox.symbolic.lowering import lower

F64 = torch.float64
B = 4


@pytest.fixture(scope="module")
def sc() -> VehiclePedestrian:
    return VehiclePedestrian(dtype=F64)


@pytest.fixture(scope="module")
def initial(sc) -> InitialStates:
    return sc.sample_initial_states(B, np.random.default_rng(0))


def _with(states: torch.Tensor, column: int, value: float) -> torch.Tensor:
    out = states.clone()
    out[1, column] = value
    return out


def _zeros(*shape) -> torch.Tensor:
    return torch.zeros(*shape, dtype=F64)


# bad versions of a (B, 18) state batch, and the message each must carry besides the argument's name
BAD_STATES = {
    "too few columns": (lambda z: z[:, :17], "shape"),
    "too many columns": (lambda z: torch.cat([z, z[:, :1]], 1), "shape"),
    "scalar": (lambda z: z[0, 0], "shape"),
    "NaN position": (lambda z: _with(z, 0, math.nan), "NaN"),
    "inf speed": (lambda z: _with(z, 2, math.inf), "inf"),
    "NaN belief": (lambda z: _with(z, 9, math.nan), "NaN"),
    "numpy array": (lambda z: z.numpy(), "torch.Tensor"),
    "integer tensor": (lambda z: z.long(), "floating"),
}
BAD_BELIEFS = {
    "class belief sums to 1.3": (lambda z: _with(z, 7, float(z[1, 7]) + 0.3), "sum to 1"),
    "goal belief sums to 0.5": (lambda z: torch.cat([z[:, :9], 0.5 * z[:, 9:]], 1), "sum to 1"),
    "negative belief": (lambda z: torch.cat([z[:, :7], torch.tensor([[1.5, -0.5]] * B, dtype=F64), z[:, 9:]], 1),
                        "negative"),
}
BAD_CONTROLS = {
    "one column": (lambda u: u[:, :1], "shape"),
    "three columns": (lambda u: torch.cat([u, u[:, :1]], 1), "shape"),
    "NaN": (lambda u: _with(u, 0, math.nan), "NaN"),
    "-inf": (lambda u: _with(u, 1, -math.inf), "inf"),
}



# ---- step, margin, task_policy, check_states ------------------------------------------------------
@pytest.mark.parametrize("case", BAD_STATES)
def test_step_rejects_bad_states(sc, initial, case):
    corrupt, message = BAD_STATES[case]
    with pytest.raises(ValueError, match=rf"(?s)states.*{message}|{message}.*states"):
        sc.step(corrupt(initial.states), _zeros(B, 2), _zeros(B, 2))


@pytest.mark.parametrize("case", BAD_BELIEFS)
def test_step_rejects_beliefs_off_the_simplex(sc, initial, case):
    corrupt, message = BAD_BELIEFS[case]
    with pytest.raises(ValueError, match=rf"states.*{message}"):
        sc.step(corrupt(initial.states), _zeros(B, 2), _zeros(B, 2))


@pytest.mark.parametrize("argument", ["ego_actions", "opponent_actions"])
@pytest.mark.parametrize("case", BAD_CONTROLS)
def test_step_rejects_bad_controls(sc, initial, argument, case):
    corrupt, message = BAD_CONTROLS[case]
    controls = {"ego_actions": _zeros(B, 2), "opponent_actions": _zeros(B, 2)}
    controls[argument] = corrupt(controls[argument])
    with pytest.raises(ValueError, match=rf"{argument}.*{message}"):
        sc.step(initial.states, controls["ego_actions"], controls["opponent_actions"])


def test_step_rejects_controls_of_another_batch_size(sc, initial):
    with pytest.raises(ValueError, match=r"u_e: \(3,\)"):  # named by the CasADi input, u_e = ego_actions
        sc.step(initial.states, _zeros(3, 2), _zeros(B, 2))


@pytest.mark.parametrize("method", ["margin", "margin_parts", "task_policy", "check_states"])
@pytest.mark.parametrize("case", BAD_STATES)
def test_state_functions_reject_bad_states(sc, initial, method, case):
    corrupt, message = BAD_STATES[case]
    with pytest.raises(ValueError, match=rf"(?s)states.*{message}|{message}.*states"):
        getattr(sc, method)(corrupt(initial.states))


@pytest.mark.parametrize("method", [
    "check_states",
    "margin",
    "task_policy",
])
@pytest.mark.parametrize("case", BAD_BELIEFS)
def test_state_functions_reject_beliefs_off_the_simplex(sc, initial, method, case):
    corrupt, message = BAD_BELIEFS[case]
    with pytest.raises(ValueError, match=rf"states.*{message}"):
        getattr(sc, method)(corrupt(initial.states))


def test_check_states_names_the_given_argument(sc, initial):
    with pytest.raises(ValueError, match=r"my_states.*NaN"):
        sc.check_states(_with(initial.states, 3, math.nan), "my_states")


# ---- rollout --------------------------------------------------------------------------------------
BAD_INITIAL_STATES = {k: v for k, v in {**BAD_STATES, **BAD_BELIEFS}.items() if k != "scalar"}


@pytest.mark.parametrize("case", BAD_INITIAL_STATES)
def test_rollout_rejects_bad_initial_states(sc, initial, case):
    corrupt, message = BAD_INITIAL_STATES[case]
    bad = InitialStates(corrupt(initial.states), initial.true_types, initial.n_drawn)
    with pytest.raises(ValueError, match=rf"initial\.states.*{message}"):
        rollout(sc, None, NominalOpponent(sc), bad, horizon=2)


def test_rollout_rejects_true_types_of_the_wrong_shape(sc, initial):
    bad = InitialStates(initial.states, initial.true_types[:3], initial.n_drawn)
    with pytest.raises(ValueError, match=r"initial\.true_types"):
        rollout(sc, None, NominalOpponent(sc), bad, horizon=2)


def test_rollout_rejects_true_types_out_of_range(sc, initial):
    bad = InitialStates(initial.states, initial.true_types + sc.n_types, initial.n_drawn)
    with pytest.raises(ValueError, match=r"initial\.true_types"):
        rollout(sc, None, NominalOpponent(sc), bad, horizon=2)


def test_rollout_rejects_states_of_another_dtype(sc, initial):
    bad = InitialStates(initial.states.float(), initial.true_types, initial.n_drawn)
    with pytest.raises(ValueError, match=r"initial\.states.*float"):
        rollout(sc, None, NominalOpponent(sc), bad, horizon=2)


def test_rollout_rejects_a_nonpositive_horizon(sc, initial):
    with pytest.raises(ValueError, match="horizon"):
        rollout(sc, None, NominalOpponent(sc), initial, horizon=0)


# ---- P_0, the registry, the inferred bound --------------------------------------------------------
@pytest.mark.parametrize("n", [0, -3, 2.5, True, "10"])
def test_sample_initial_states_rejects_a_bad_count(sc, n):
    with pytest.raises(ValueError, match=r"\bn\b"):
        sc.sample_initial_states(n=n, rng=np.random.default_rng(0))


@pytest.mark.parametrize("rng", [None, 0])
def test_sample_initial_states_takes_a_seed_or_names_rng(sc, rng):
    try:
        initial = sc.sample_initial_states(n=3, rng=rng)
    except ValueError as error:
        assert "rng" in str(error)
    else:
        assert len(initial) == 3


def test_get_rejects_an_unknown_scenario():
    with pytest.raises(ValueError, match=r"unknown scenario 'nope'.*vehicle_pedestrian"):
        scenarios.get("nope")


@pytest.mark.parametrize("keywords", [
    {"thresholds": (2.0, 0.1)},
    {"thresholds": (0.2, -0.1)},
    {"thresholds": (math.nan, 0.1)},
    {"thresholds": (0.2,)},
    {"thresholds": (0.2, 0.05, 0.1)},
    {"class_threshold": 1.0},
    {"goal_threshold": -0.5},
])
def test_inferred_bound_rejects_bad_thresholds(sc, keywords):
    with pytest.raises(ValueError, match="thresholds"):
        sc.inferred_bound(**keywords)


def test_candidates_and_membership_reject_bad_thresholds(sc, initial):
    with pytest.raises(ValueError, match="thresholds"):
        sc.opponent_candidates(initial.states, thresholds=(2.0, 0.1))
    with pytest.raises(ValueError, match="thresholds"):
        sc.in_inferred_bound(initial.states, _zeros(B, 2), thresholds=(2.0, 0.1))


# ---- entry points without input checks (found while writing these tests) --------------------------
def test_in_inferred_bound_rejects_a_nan_action(sc, initial):
    with pytest.raises(ValueError, match="opponent_actions"):
        sc.in_inferred_bound(initial.states, _with(_zeros(B, 2), 0, math.nan))


def test_successors_rejects_nan_states(sc, initial):
    with pytest.raises(ValueError, match="states"):
        sc.successors(_with(initial.states, 0, math.nan), _zeros(B, 2), _zeros(B, 3, 2))


def test_successors_rejects_opponent_actions_without_a_candidate_axis(sc, initial):
    with pytest.raises(ValueError, match="opponent_actions"):
        sc.successors(initial.states, _zeros(B, 2), _zeros(B, 2))


# ---- the lowering ---------------------------------------------------------------------------------
@pytest.mark.parametrize("position, shape", [(0, (B, 17)), (1, (B, 1)), (2, (B, 3)), (0, (B, 18, 1))])
def test_lowered_function_rejects_inputs_of_the_wrong_size(sc, position, shape):
    F = lower(sc.system.joint_step())
    inputs = [_zeros(B, 18), _zeros(B, 2), _zeros(B, 2)]
    inputs[position] = _zeros(*shape)
    name = F.name_in[position]
    with pytest.raises(ValueError, match=rf"input '{name}' of 'F' expects last dimension"):
        F(*inputs)


def test_lowered_function_rejects_integer_and_mixed_dtypes(sc):
    F = lower(sc.system.joint_step())
    with pytest.raises(ValueError, match="input 'z' of 'F' must be a floating tensor"):
        F(torch.zeros(B, 18, dtype=torch.int64), _zeros(B, 2), _zeros(B, 2))
    with pytest.raises(ValueError, match="input 'u_o' of 'F' is torch.float32"):
        F(_zeros(B, 18), _zeros(B, 2), torch.zeros(B, 2))


# ---- the filters (issue 11: fail closed) -----------------------------------------------------------
from toolbox.filters import FilterStatus, GameplayFilter, QPFilter, SwitchFilter, VerifiedFilter  # noqa: E402

FILTERS = {"switch": SwitchFilter, "qp": QPFilter, "gameplay": GameplayFilter}


@pytest.fixture(scope="module")
def task(sc, initial) -> torch.Tensor:
    return sc.task_policy(initial.states)


def _make(sc, kind, **options):
    return FILTERS[kind](sc, sc.value, sc.fallback, level=0.0, **options)


def _uniform_goal_beliefs(states: torch.Tensor) -> torch.Tensor:
    """Every goal at 1/9 < 0.2: no goal is plausible at goal_threshold = 0.2, so Û(z) is empty."""
    out = states.clone()
    out[:, 9:] = 1.0 / 9.0
    return out


@pytest.mark.parametrize("single", [False, True])
@pytest.mark.parametrize("kind", FILTERS)
def test_an_empty_opponent_set_falls_back_and_is_counted(sc, initial, task, kind, single):
    z = _uniform_goal_beliefs(initial.states)
    f = _make(sc, kind, bound=sc.inferred_bound(goal_threshold=0.2))
    if single:
        outs = [f(z[i], task[i]) for i in range(B)]
        status = torch.stack([o.status for o in outs])
        actions = torch.stack([o.actions for o in outs])
    else:
        out = f(z, task)
        status, actions = out.status, out.actions
        assert out.n_empty_bounds == B and out.intervened.all() and torch.isinf(out.value).all()
    assert (status == FilterStatus.EMPTY_BOUND).all()
    torch.testing.assert_close(actions, sc.fallback(z))


def test_empty_opponent_sets_on_p0_states_at_goal_threshold_0_2(sc):
    """The issue's case: P_0 states whose every goal belief is below 0.2 (5 of 2000 at seed 0)."""
    z = sc.sample_initial_states(2000, 0).states
    bound = sc.inferred_bound(goal_threshold=0.2)
    empty = ~bound.candidates(z)[1].any(dim=1)
    assert int(empty.sum()) == 5
    z, u = z[empty], sc.task_policy(z[empty])
    for kind in FILTERS:
        out = _make(sc, kind, bound=bound)(z, u)
        assert (out.status == FilterStatus.EMPTY_BOUND).all(), kind
        assert not torch.equal(out.actions, u)


def test_rollouts_count_empty_opponent_sets(sc, initial):
    z = InitialStates(_uniform_goal_beliefs(initial.states), initial.true_types, initial.n_drawn)
    f = _make(sc, "switch", bound=sc.inferred_bound(goal_threshold=0.2))
    result = rollout(sc, f, NominalOpponent(sc), z, horizon=2)
    assert (result.empty_bounds >= 1).all() and (result.empty_bounds <= 2).all()
    assert (result.interventions >= result.empty_bounds).all()  # an empty bound is an intervention


BAD_FILTER_BELIEFS = {
    **BAD_BELIEFS,
    "all beliefs 0": (lambda z: torch.cat([z[:, :7], torch.zeros(B, 11, dtype=F64)], 1), "sum to 1"),
}


@pytest.mark.parametrize("single", [False, True])
@pytest.mark.parametrize("kind", FILTERS)
@pytest.mark.parametrize("case", BAD_FILTER_BELIEFS)
def test_filters_reject_beliefs_off_the_simplex(sc, initial, task, kind, case, single):
    corrupt, message = BAD_FILTER_BELIEFS[case]
    z = corrupt(initial.states)
    with pytest.raises(ValueError, match=rf"states.*{message}"):
        _make(sc, kind)(z[1] if single else z, task[1] if single else task)


@pytest.mark.parametrize("kind", [*FILTERS, "verified"])
def test_an_empty_batch_gives_an_empty_output(sc, kind):
    z, u = _zeros(0, 18), _zeros(0, 2)
    if kind == "verified":
        class Everywhere:
            def contains(self, states):
                return torch.ones(states.shape[0], dtype=torch.bool)

        f = VerifiedFilter(object(), Everywhere(), _make(sc, "switch"))
    else:
        f = _make(sc, kind)
    out = f(z, u)
    assert out.actions.shape == (0, 2) and out.status.shape == (0,) and out.value.shape == (0,)
    assert out.intervened.shape == (0,)


# bad (states, task_actions) pairs: (make the pair from a good batch, what the message must say)
BAD_FILTER_INPUTS = {
    "3-D states": (lambda z, u: (z[:, None, :], u[:, None, :]), r"states must have shape \(batch, 18\) or \(18,\)"),
    "states 17 wide": (lambda z, u: (z[:, :17], u), r"states must have shape \(batch, 18\)"),
    "task_actions 3 wide": (lambda z, u: (z, torch.cat([u, u[:, :1]], 1)), r"task_actions must have shape"),
    "mismatched rows": (lambda z, u: (z, u[:3]), r"task_actions must have 4 rows"),
    "1-D state, 2-D actions": (lambda z, u: (z[0], u), r"task_actions must be 1-D with one state"),
    "float32 actions": (lambda z, u: (z, u.float()), r"task_actions must be torch.float64"),
    "integer actions": (lambda z, u: (z, u.long()), r"task_actions must be a floating-point"),
    "numpy states": (lambda z, u: (z.numpy(), u), r"states must be a torch.Tensor"),
    "NaN state": (lambda z, u: (_with(z, 5, math.nan), u), r"states contains NaN"),
    "inf action": (lambda z, u: (z, _with(u, 0, math.inf)), r"task_actions contains NaN or inf"),
}


@pytest.mark.parametrize("kind", FILTERS)
@pytest.mark.parametrize("case", BAD_FILTER_INPUTS)
def test_filters_reject_bad_inputs_with_a_clear_error(sc, initial, task, kind, case):
    make, message = BAD_FILTER_INPUTS[case]
    with pytest.raises(ValueError, match=message):
        _make(sc, kind)(*make(initial.states, task))


@pytest.mark.parametrize("kind", FILTERS)
@pytest.mark.parametrize("case", ["states 17 wide", "task_actions 3 wide", "NaN state", "inf action",
                                  "float32 actions", "integer actions"])
def test_one_state_and_a_batch_raise_the_same_error(sc, initial, task, kind, case):
    make, _ = BAD_FILTER_INPUTS[case]
    z, u = make(initial.states, task)
    f = _make(sc, kind)
    with pytest.raises(ValueError) as batch_error:
        f(z[1:2], u[1:2])
    with pytest.raises(ValueError) as single_error:
        f(z[1], u[1])
    assert str(single_error.value).split(", got")[0] == str(batch_error.value).split(", got")[0]


@pytest.mark.parametrize("single", [False, True])
@pytest.mark.parametrize("kind", FILTERS)
def test_float64_states_into_a_float32_filter_are_refused_on_both_paths(initial, task, kind, single):
    sc32 = scenarios.get("vehicle_pedestrian")  # float32
    f = FILTERS[kind](sc32, sc32.value, sc32.fallback, level=0.0)
    z, u = initial.states, task
    with pytest.raises(ValueError, match=r"states must be torch.float32 like the scenario, got torch.float64"):
        f(z[0], u[0]) if single else f(z, u)


@pytest.mark.parametrize("single", [False, True])
@pytest.mark.parametrize("kind", FILTERS)
def test_task_actions_outside_the_control_box_are_clipped_and_counted(sc, initial, task, kind, single):
    u = task.clone()
    u[:, 0] = 1e6
    f = _make(sc, kind)
    out = f(initial.states[0], u[0]) if single else f(initial.states, u)
    lo, hi = sc.ego_control_low, sc.ego_control_high
    assert ((out.actions >= lo) & (out.actions <= hi)).all()
    status = out.status.reshape(-1)
    kept = (status == FilterStatus.TASK_CLIPPED)
    assert not bool((status == FilterStatus.TASK).any())  # every row was outside the box
    assert bool(kept.any())  # clip(u_task) passes the check at some of these states
    torch.testing.assert_close(out.actions.reshape(-1, 2)[kept], u.clamp(lo, hi)[:kept.numel()][kept])
    assert out.n_clipped == int(kept.sum()) and not out.intervened.reshape(-1)[kept].any()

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

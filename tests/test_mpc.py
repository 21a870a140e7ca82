"""The MPC filter (toolbox.deploy.mpc): the learned safety constraint inside a CasADi Opti / IPOPT MPC.

Properties pinned: the MPC's split of F into its ego and opponent parts is F; on the corridor its solution is
the closed-form projection onto the constraint over every candidate; on the paper scenario the solution
satisfies V(F(z, u_0*, u_o)) ≥ δ at every valid candidate of Û(z) (the exported CasADi V and the certified
torch check), and constraint generation finds the same u_0* as the NLP posed with every candidate; kept task
actions are the switch filter's; a failed solve and a rejected solution fall back to π^shield and are counted;
``verify`` certifies it bit for bit alike for two shard sizes; bad settings and inputs raise with the name.
"""

from __future__ import annotations

import importlib.util
import pickle
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.conformal import verify
from toolbox.deploy.mpc import MPCDecision, MPCFilter, MPCSettings, make_mpc_filter
from toolbox.filters import FilterStatus, make_filter, worst_successor_value
from toolbox.networks import to_casadi
from toolbox.rollout import rollout
from toolbox.scenarios.corridor import CALM, ROGUE

LEVEL = 0.1
EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "mpc_neural_constraint.py"


@pytest.fixture(scope="module")
def corridor():
    return scenarios.get("corridor")


@pytest.fixture(scope="module")
def vehicle():
    return scenarios.get("vehicle_pedestrian")


@pytest.fixture(scope="module")
def corridor_mpc(corridor):
    return make_mpc_filter(corridor, level=LEVEL)


@pytest.fixture(scope="module")
def vehicle_fallback_states(vehicle):
    """States of a short switch-filter closed loop where the switch falls back and π^shield passes the check
    (where the MPC solves)."""
    switch = make_filter(vehicle, "switch", level=LEVEL)
    initial = vehicle.sample_initial_states(64, 3)
    result = rollout(vehicle, switch, vehicle.adversary, initial, horizon=40, record=True)
    states = result.states[:, :-1].reshape(-1, vehicle.state_dim)
    out = switch.filter(states, vehicle.task_policy(states))
    rows = torch.nonzero(out.status == FilterStatus.FALLBACK)[:, 0]
    worst = worst_successor_value(vehicle, vehicle.value, vehicle.inferred_bound(), states[rows], out.actions[rows])
    states = states[rows[worst >= LEVEL + MPCSettings().margin]]
    assert len(states) >= 12, "the closed loop gave too few states for the MPC to solve"
    return states[:12]


def corridor_projection(sc, states, level):
    """The corridor's MPC solution in closed form: clip(u_task = 1) onto {u : |r + dt(u − u_o)| ≤ c ∀ u_o} ∩ [−1, 1],
    c = 1 − level, over the valid candidates u_o of Û(z) (x_o' = x_o + dt u_o, V = 1 − |x_e' − x_o'|)."""
    dt = sc.parameters.dt_s
    candidates, mask = sc.inferred_bound().candidates(states)
    r = (states[:, 0] - states[:, 1]).double()
    c = 1.0 - level
    u_o = candidates[..., 0].double()
    low = torch.where(mask, u_o + (-c - r[:, None]) / dt, -torch.inf).amax(dim=1)
    high = torch.where(mask, u_o + (c - r[:, None]) / dt, torch.inf).amin(dim=1)
    return torch.clamp(torch.full_like(r, 1.0), low, high).clamp(-1.0, 1.0), low, high


# ---- the model inside the NLP ----------------------------------------------------------------------
@pytest.mark.parametrize("name", ["corridor", "vehicle_pedestrian"])
def test_joint_step_is_its_ego_and_opponent_parts(name):
    """The MPC poses F(z, u_0, u_o) as (ego_step(z, u_0), opponent_step(z, u_o)): that is F."""
    sc = scenarios.get(name)
    system = sc.system
    rng = np.random.default_rng(0)
    states = sc.sample_initial_states(20, 0).states.double().numpy()
    for z in states:
        u = rng.uniform(np.asarray(system.ego.control_low) * 1.2, np.asarray(system.ego.control_high) * 1.2)
        u_o = rng.uniform(np.asarray(system.opponent.control_low) * 1.2, np.asarray(system.opponent.control_high) * 1.2)
        joint = np.asarray(system.joint_step()(z, u, u_o)).ravel()
        split = np.concatenate([np.asarray(system.ego_step()(z, u)).ravel(),
                                np.asarray(system.opponent_step()(z, u_o)).ravel()])
        np.testing.assert_array_equal(joint, split)


def test_corridor_value_exports_as_its_closed_form(corridor):
    """The corridor's V is a closed form; to_casadi returns it, so the MPC constrains the certified V."""
    V = to_casadi(corridor.value)
    states = corridor.sample_initial_states(50, 1).states
    np.testing.assert_allclose(np.asarray(V.map(50)(states.double().numpy().T)).ravel(),
                               corridor.value(states).double().numpy(), atol=1e-6)


# ---- the solution ----------------------------------------------------------------------------------
@pytest.mark.parametrize("initial_active", [1, 100])
def test_corridor_solution_is_the_closed_form_projection(corridor, initial_active):
    mpc = make_mpc_filter(corridor, level=LEVEL, settings=MPCSettings(initial_active=initial_active))
    states = corridor.sample_initial_states(300, 2).states
    task = corridor.task_policy(states)
    decision = mpc.solve(states, task)
    out = decision.output
    projected = out.status == FilterStatus.PROJECTED
    assert int(projected.sum()) >= 10, "too few projected rows to test"
    expected, low, high = corridor_projection(corridor, states, LEVEL + mpc.settings.margin)
    assert bool((low[projected] <= high[projected]).all())  # feasible where the MPC projected
    np.testing.assert_allclose(out.actions[projected, 0].double().numpy(), expected[projected].numpy(), atol=2e-4)
    assert (decision.n_constrained[decision.solved] <= decision.n_candidates[decision.solved]).all()


def test_vehicle_solution_satisfies_every_valid_candidate(vehicle, vehicle_fallback_states):
    mpc = make_mpc_filter(vehicle, level=LEVEL, settings=MPCSettings(initial_active=1))
    states = vehicle_fallback_states
    decision = mpc.solve(states, vehicle.task_policy(states))
    out = decision.output
    assert decision.solved.all() and bool((out.status == FilterStatus.PROJECTED).all()), decision.solver_status
    assert (decision.n_constrained > 1).any()  # constraint generation added candidates to the first NLP
    V = to_casadi(vehicle.value)
    F = vehicle.system.joint_step()
    candidates, mask = vehicle.inferred_bound().candidates(states)
    for i in range(len(states)):
        z, u = states[i].double().numpy(), out.actions[i].double().numpy()
        values = [float(V(F(z, u, c))) for c in candidates[i][mask[i]].double().numpy()]
        assert min(values) >= LEVEL + mpc.settings.margin - 1e-4  # the NLP's constraint, at every candidate
    worst = worst_successor_value(vehicle, vehicle.value, vehicle.inferred_bound(), states, out.actions)
    assert bool((worst >= LEVEL).all()) and torch.equal(worst, out.value)  # the certified check
    task = torch.clamp(vehicle.task_policy(states), vehicle.ego_control_low, vehicle.ego_control_high)
    shield_cost = ((mpc.fallback(states) - task) ** 2).sum(dim=1)
    mpc_cost = ((out.actions - task) ** 2).sum(dim=1)
    assert bool((mpc_cost <= shield_cost + 1e-6).all())  # closer to the task than π^shield, its initial guess


def test_constraint_generation_finds_the_full_problem_solution(vehicle, vehicle_fallback_states):
    states = vehicle_fallback_states[:3]
    task = vehicle.task_policy(states)
    active = make_mpc_filter(vehicle, level=LEVEL).solve(states, task)
    full = make_mpc_filter(vehicle, level=LEVEL, settings=MPCSettings(active_set=False)).solve(states, task)
    assert (full.n_constrained[full.solved] == full.n_candidates[full.solved]).all()
    assert (active.n_constrained[active.solved] < active.n_candidates[active.solved]).any()
    np.testing.assert_allclose(active.output.actions.numpy(), full.output.actions.numpy(), atol=2e-3)


def test_kept_task_actions_are_the_switch_filters(vehicle):
    states = vehicle.sample_initial_states(200, 4).states
    task = vehicle.task_policy(states)
    switch = make_filter(vehicle, "switch", level=LEVEL).filter(states, task)
    decision = make_mpc_filter(vehicle, level=LEVEL).solve(states, task)
    kept = (switch.status == FilterStatus.TASK) | (switch.status == FilterStatus.TASK_CLIPPED)
    assert bool(kept.any()) and not decision.solved[kept.numpy()].any()
    assert torch.equal(decision.output.status[kept], switch.status[kept])
    assert torch.equal(decision.output.actions[kept], switch.actions[kept])
    unsolved = torch.as_tensor(~decision.solved)  # screened rows: π^shield, as the switch filter
    assert torch.equal(decision.output.actions[unsolved], switch.actions[unsolved])


def test_horizon_with_state_tracking_solves(corridor):
    mpc = make_mpc_filter(corridor, level=LEVEL, settings=MPCSettings(horizon=4, state_weight=1.0))
    states = corridor.sample_initial_states(100, 2).states
    decision = mpc.solve(states, corridor.task_policy(states))
    projected = decision.output.status == FilterStatus.PROJECTED
    assert bool(projected.any())
    worst = worst_successor_value(corridor, corridor.value, corridor.inferred_bound(), states[projected],
                                  decision.output.actions[projected])
    assert bool((worst >= LEVEL).all())
    assert "H=4" in mpc.describe()


# ---- failures are counted, never hidden ------------------------------------------------------------
def test_failed_solves_fall_back_to_the_shield_and_are_counted(corridor):
    mpc = make_mpc_filter(corridor, level=LEVEL, settings=MPCSettings(max_iterations=1))
    states = corridor.sample_initial_states(100, 2).states
    task = corridor.task_policy(states)
    decision = mpc.solve(states, task)
    assert decision.n_solves > 0
    solved = torch.as_tensor(decision.solved)
    assert all(s == "Maximum_Iterations_Exceeded" for s, x in zip(decision.solver_status, decision.solved) if x)
    assert bool((decision.output.status[solved] == FilterStatus.QP_INFEASIBLE).all())
    assert decision.output.n_solver_failures == decision.n_solves == decision.n_solver_failures
    assert torch.equal(decision.output.actions[solved], mpc.fallback(states[solved]))
    assert bool(decision.output.intervened[solved].all())
    result = rollout(corridor, mpc, corridor.adversary, corridor.sample_initial_states(8, 5), horizon=5)
    assert int(result.solver_failures.sum()) > 0  # the closed loop (and so verify's certificate) counts them


def test_a_solution_failing_the_certified_check_is_rejected(corridor):
    loose = ca.Function("loose_value", [z := ca.SX.sym("z", 4)], [1.5 - ca.fabs(z[0] - z[1])])  # V + 0.5
    mpc = make_mpc_filter(corridor, level=LEVEL, value_function=loose)
    states = corridor.sample_initial_states(200, 2).states
    decision = mpc.solve(states, corridor.task_policy(states))
    rejected = decision.output.status == FilterStatus.QP_REJECTED
    assert bool(rejected.any())
    assert torch.equal(decision.output.actions[rejected], mpc.fallback(states[rejected]))
    assert decision.output.n_solver_failures == int(rejected.sum()) + int(
        (decision.output.status == FilterStatus.QP_INFEASIBLE).sum())


# ---- certification ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def corridor_verifications(corridor, corridor_mpc):
    return {shard: verify(corridor, corridor_mpc, method="directcp", n_samples=12, confidence=1e-3, seed=0,
                          shard_size=shard, progress=False) for shard in (5, 12)}


def test_verify_is_identical_for_any_shard_size(corridor_verifications):
    a, b = corridor_verifications[5], corridor_verifications[12]
    for field in ("n_failures", "violation", "n_inference_failures", "n_solver_failures", "filter", "value_hash"):
        assert getattr(a.certificate, field) == getattr(b.certificate, field)
    for field in ("safety_score", "completed", "interventions", "solver_failures"):
        assert torch.equal(getattr(a.rollouts, field), getattr(b.rollouts, field))
    assert int(a.rollouts.interventions.sum()) > 0
    assert a.certificate.filter.startswith("MPC filter")


class _CountingMPC(MPCFilter):
    """The MPC filter, counting the NLPs its calls solve."""

    n_solves = 0

    def filter(self, states, task_actions):
        decision = self.solve(states, task_actions)
        self.n_solves += decision.n_solves
        return decision.output


@pytest.mark.slow
def test_verify_on_the_paper_scenario_is_identical_for_any_shard_size(vehicle):
    mpc = make_mpc_filter(vehicle, level=LEVEL)
    counting = _CountingMPC(vehicle, mpc.value, mpc.fallback, level=LEVEL, value_function=mpc.value_function)
    runs = {shard: verify(vehicle, counting, method="directcp", n_samples=16, confidence=1e-3, seed=1,
                          horizon=40, shard_size=shard, progress=False) for shard in (5, 16)}
    assert counting.n_solves > 0  # the closed loop went through the NLP (35 solves over the two runs)
    a, b = runs[5], runs[16]
    assert a.certificate.n_failures == b.certificate.n_failures
    assert a.certificate.n_solver_failures == b.certificate.n_solver_failures
    for field in ("safety_score", "completed", "interventions", "solver_failures", "progress"):
        assert torch.equal(getattr(a.rollouts, field), getattr(b.rollouts, field))


def test_corridor_failures_are_exactly_the_rogue_trials(corridor_verifications):
    """Closed form (toolbox.scenarios.corridor): a calm trial never fails (every applied action keeps the worst
    successor in Ω_δ), a rogue one always does; so k is the number of rogue trials, whatever the filter."""
    v = corridor_verifications[12]
    unsafe = v.rollouts.safety_score < 0
    assert torch.equal(unsafe, v.initial_states.true_types == ROGUE)
    assert bool((v.initial_states.true_types == CALM).any())


# ---- bad input ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("field, value", [("horizon", 0), ("max_iterations", -1), ("penalty", 0.0),
                                          ("margin", float("nan")), ("hessian", "newton"),
                                          ("initial_guess", "zero"), ("screen", 1), ("initial_active", 0)])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        MPCSettings(**{field: value})


def test_bad_inputs_name_the_argument(corridor, corridor_mpc):
    with pytest.raises(ValueError, match="states"):
        corridor_mpc.filter(torch.zeros(3, 5), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="task_actions"):
        corridor_mpc.filter(torch.zeros(3, 4), torch.zeros(2, 1))
    with pytest.raises(ValueError, match="NaN"):
        corridor_mpc.filter(torch.full((1, 4), float("nan")), torch.zeros(1, 1))
    with pytest.raises(ValueError, match="settings"):
        MPCFilter(corridor, corridor.value, corridor.fallback, level=LEVEL, settings={"horizon": 2})
    with pytest.raises(ValueError, match="value_function"):
        MPCFilter(corridor, corridor.value, corridor.fallback, level=LEVEL,
                  value_function=ca.Function("v", [z := ca.SX.sym("z", 3)], [z[0]]))


def test_a_value_casadi_cannot_export_is_refused_with_the_reason(corridor):
    with pytest.raises(ValueError, match="to_casadi cannot export"):
        MPCFilter(corridor, lambda states: 1.0 - (states[:, 0] - states[:, 1]).abs(), corridor.fallback, level=LEVEL)


def test_one_state_call_and_pickle(corridor, corridor_mpc):
    states = corridor.sample_initial_states(40, 2).states
    task = corridor.task_policy(states)
    batch = corridor_mpc.solve(states, task)
    i = int(np.flatnonzero(batch.solved)[0])
    one = corridor_mpc.solve(states[i], task[i])
    assert isinstance(one, MPCDecision) and one.output.actions.shape == (1,) and one.solved[0]
    assert int(one.output.status) == int(batch.output.status[i])
    np.testing.assert_allclose(one.output.actions.numpy(), batch.output.actions[i].numpy(), atol=1e-6)
    copy = pickle.loads(pickle.dumps(corridor_mpc))
    assert torch.equal(copy.filter(states, task).actions, batch.output.actions)


# ---- the example, at smoke size ------------------------------------------------------------------------
def test_example_runs_at_smoke_size():
    spec = importlib.util.spec_from_file_location("mpc_neural_constraint", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules["mpc_neural_constraint"] = module
    spec.loader.exec_module(module)
    results = module.main(n_samples=4, steps=20)
    assert set(results) == {"switch", "mpc"}
    for certificate in results.values():
        assert certificate.n_samples == 4 and certificate.level == LEVEL

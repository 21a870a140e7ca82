"""The hybrid belief (types × tracker): a numpy reference, twins, convergence; the noisy scenario and its sensor."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox.belief import BoxTypeHypotheses, ExtendedKalmanFilter, pack_gaussian, unpack_gaussian
from toolbox.belief.hybrid import HybridTypeBelief
from toolbox.symbolic.lowering import lower

DT = 0.1
VELOCITIES = ((1.0, 0.0), (0.0, -1.0), (-0.5, 0.5))  # nominal velocity of each type
HALF_WIDTH = (0.2, 0.4)
SIGMA = 0.3
Q = np.diag([1e-4, 1e-4, 1e-2, 1e-2])


def _declare() -> HybridTypeBelief:
    """What a user writes: types with boxes over the human's velocity, an EKF over (p, v), the estimate map."""
    x = ca.SX.sym("x", 3)  # (ego position, human p_x, p_y)
    low = ca.vertcat(*[ca.horzcat(vx - HALF_WIDTH[0] + 0.0 * x[1], vy - HALF_WIDTH[1]) for vx, vy in VELOCITIES])
    high = ca.vertcat(*[ca.horzcat(vx + HALF_WIDTH[0] + 0.01 * x[1], vy + HALF_WIDTH[1]) for vx, vy in VELOCITIES])
    hypotheses = BoxTypeHypotheses(family_names=("kind",), member_names=(("a", "b", "c"),),
                                   type_box=ca.Function("box", [x], [low, high]), likelihood_sigma=1.0,
                                   thresholds=(0.05,), belief_floor=1e-6)
    m, u = ca.SX.sym("m", 4), ca.SX.sym("u", 2)
    step = ca.Function("track", [m, u], [ca.vertcat(m[:2] + DT * u, u)])
    sensor = ca.Function("sensor", [m], [m[:2]])
    tracker = ExtendedKalmanFilter(step, sensor, Q, SIGMA**2 * np.eye(2))
    known = ca.SX.sym("x_e", 1)
    estimate = ca.Function("estimate", [known, m], [ca.vertcat(known, m[:2])])
    return HybridTypeBelief(hypotheses, tracker, estimate)


def _reference(b, s, x_e, y):
    """The hybrid update in plain numpy, from its docstring."""
    mean, P = unpack_gaussian(s, 4)
    F = np.zeros((4, 4))
    F[:2, :2] = np.eye(2)
    G = np.vstack([DT * np.eye(2), np.eye(2)])
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    R = SIGMA**2 * np.eye(2)
    log_w, posts, nis = [], [], []
    for vx, vy in VELOCITIES:
        lo = np.array([vx - HALF_WIDTH[0], vy - HALF_WIDTH[1]])
        hi = np.array([vx + HALF_WIDTH[0] + 0.01 * mean[0], vy + HALF_WIDTH[1]])
        n = 0.5 * (lo + hi)
        Sigma = np.diag((hi - lo) ** 2 / 12.0)
        m_pred = np.concatenate([mean[:2] + DT * n, n])
        P_pred = F @ P @ F.T + Q + G @ Sigma @ G.T
        S = H @ P_pred @ H.T + R
        nu = y - H @ m_pred
        K = P_pred @ H.T @ np.linalg.inv(S)
        I_KH = np.eye(4) - K @ H
        posts.append((m_pred + K @ nu, I_KH @ P_pred @ I_KH.T + K @ R @ K.T))
        nis.append(nu @ np.linalg.solve(S, nu))
        log_w.append(np.log(b[len(log_w)]) - 0.5 * (nis[-1] + np.log(np.linalg.det(S)) + 2 * np.log(2 * np.pi)))
    log_w = np.array(log_w)
    w = np.exp(log_w - log_w.max())
    evidence = log_w.max() + np.log(w.sum())
    w /= w.sum()
    b_next = np.maximum(w, 1e-6)
    b_next /= b_next.sum()
    m_mix = sum(wi * m for wi, (m, _) in zip(w, posts))
    P_mix = sum(wi * (P + np.outer(m - m_mix, m - m_mix)) for wi, (m, P) in zip(w, posts))
    return b_next, m_mix, P_mix, min(nis), evidence


def _random_inputs(rng):
    b = rng.dirichlet(np.ones(3))
    A = rng.normal(size=(4, 4))
    s = pack_gaussian(rng.normal(size=4), 0.05 * A @ A.T + 0.01 * np.eye(4))
    return b, s, rng.normal(size=1), rng.normal(size=2)


@pytest.mark.parametrize("seed", range(4))
def test_hybrid_update_equals_numpy_reference_casadi_and_torch(seed):
    belief = _declare()
    update, twin = belief.update(), lower(belief.update())
    b, s, x_e, y = _random_inputs(np.random.default_rng(seed))
    b_ref, m_ref, P_ref, nis_ref, ev_ref = _reference(b, s, x_e, y)
    casadi_out = [np.array(v).ravel() for v in update(b, s, x_e, y)]
    torch_out = [v.numpy().ravel() for v in twin(*(torch.tensor(a) for a in (b, s, x_e, y)))]
    for b_next, s_next, nis, evidence in (casadi_out, torch_out):
        mean, P = unpack_gaussian(s_next, 4)
        np.testing.assert_allclose(b_next, b_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(mean, m_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(P, P_ref, rtol=0, atol=1e-12)
        assert nis[0] == pytest.approx(nis_ref, rel=1e-10)
        assert evidence[0] == pytest.approx(ev_ref, rel=1e-10)


@pytest.mark.parametrize("true_type", range(3))
def test_hybrid_belief_identifies_the_type_from_noisy_positions(true_type):
    """Positions of a human walking type k's nominal velocity, seen through N(0, 0.3²) noise."""
    rng = np.random.default_rng(true_type)
    twin = lower(_declare().update())
    p = np.zeros(2)
    b = torch.full((3,), 1.0 / 3.0, dtype=torch.float64)
    s = torch.tensor(pack_gaussian(np.zeros(4), np.diag([SIGMA**2, SIGMA**2, 1.0, 1.0])))
    velocity = np.array(VELOCITIES[true_type])
    for _ in range(40):
        p = p + DT * velocity
        y = torch.tensor(p + rng.normal(scale=SIGMA, size=2))
        b, s, nis, _ = twin(b, s, torch.zeros(1, dtype=torch.float64), y)
    assert float(b[true_type]) > 0.95
    mean, P = unpack_gaussian(s.numpy(), 4)
    assert np.linalg.norm(mean[:2] - p) < 3 * SIGMA
    assert np.all(np.linalg.eigvalsh(P) > 0)


def test_hybrid_rejects_mismatched_declarations():
    belief = _declare()
    with pytest.raises(ValueError, match="tracker must be a ContinuousFilter"):
        HybridTypeBelief(belief.hypotheses, object(), belief.physical_estimate)
    m = ca.SX.sym("m", 4)
    bad = ca.Function("estimate", [ca.SX.sym("k", 1), m], [m[:2]])
    with pytest.raises(ValueError, match="physical_estimate"):
        HybridTypeBelief(belief.hypotheses, belief.tracker, bad)


# ---- the registered noisy scenario ---------------------------------------------------------------

@pytest.fixture(scope="module")
def noisy():
    from toolbox import scenarios

    return scenarios.get("vehicle_pedestrian_noisy")


def test_noisy_scenario_is_registered_and_its_prior_is_deterministic(noisy):
    from toolbox import scenarios

    assert "vehicle_pedestrian_noisy" in scenarios.names()
    a, b = noisy.sample_initial_states(300, 5), noisy.sample_initial_states(300, 5)
    assert a.states.shape == (300, 34)
    assert torch.equal(a.states, b.states) and torch.equal(a.true_types, b.true_types)
    assert bool((noisy.margin(a.states) >= 0).all())
    _, P = unpack_gaussian(a.states[:, 18:32].double().numpy(), 4)
    assert np.all(np.linalg.eigvalsh(P) > 0)


def test_noisy_joint_step_twin_equals_casadi(noisy):
    init = noisy.sample_initial_states(8, 1)
    z = init.states.double()
    rng = np.random.default_rng(0)
    u_e = rng.uniform(-1, 1, size=(8, 2))
    u_o = np.column_stack([rng.uniform(-0.75, 0.75, 8), rng.uniform(-8, 2, 8), rng.normal(scale=0.3, size=(8, 2))])
    twin = lower(noisy.system.joint_step())(z, torch.tensor(u_e), torch.tensor(u_o)).numpy()
    F = noisy.system.joint_step()
    for i in range(8):
        expected = np.array(F(z[i].numpy(), u_e[i], u_o[i])).ravel()
        np.testing.assert_allclose(twin[i], expected, rtol=1e-12, atol=1e-12)


def test_gaussian_sensor_noise_is_calibrated_and_batch_independent(noisy):
    from toolbox.rollout.opponents import NominalOpponent

    opponent = noisy.sampled_opponent(NominalOpponent(noisy), seed=3)
    z = noisy.sample_initial_states(4000, 2).states
    w = opponent.noise(z).double()
    assert abs(float(w.mean())) < 0.02
    assert float(w.std()) == pytest.approx(noisy.sensor.position_sigma_m, rel=0.05)
    assert abs(float(torch.corrcoef(w.T)[0, 1])) < 0.05
    assert torch.equal(opponent.noise(z[100:200]), w[100:200].to(z.dtype))
    other = noisy.sampled_opponent(NominalOpponent(noisy), seed=4).noise(z)
    assert not torch.equal(other, w.to(z.dtype))
    actions = opponent(z, torch.zeros(4000, dtype=torch.long))
    assert actions.shape == (4000, 4)


def test_noisy_rollout_tracks_the_human(noisy):
    from toolbox.rollout.closed_loop import rollout
    from toolbox.rollout.opponents import NominalOpponent

    init = noisy.sample_initial_states(64, 0)
    result = rollout(noisy, None, noisy.sampled_opponent(NominalOpponent(noisy)), init, horizon=30, record=True)
    z = result.states
    error = (z[:, -1, 18:20] - z[:, -1, 5:7]).norm(dim=-1)
    assert float(error.mean()) < noisy.sensor.position_sigma_m
    assert bool(torch.isfinite(z).all())


def test_cli_takes_a_scenario_for_train_and_simulate(tmp_path):
    from toolbox.cli import build_parser
    from toolbox.synthesis.pipeline import PRESETS, train_all

    args = build_parser().parse_args(["train", "--scenario", "vehicle_pedestrian_noisy", "--preset", "short"])
    assert args.scenario == "vehicle_pedestrian_noisy" and args.preset in PRESETS
    args = build_parser().parse_args(["simulate", "--scenario", "vehicle_pedestrian_noisy"])
    assert args.scenario == "vehicle_pedestrian_noisy"
    with pytest.raises(ValueError, match="unknown scenario"):
        train_all(scenario="no_such_scenario", preset="smoke", stages=("value",), work_dir=tmp_path)


def test_what_the_ego_computes_does_not_read_the_true_human_position(noisy):
    """Successors, Û(z) and the Inference Hypothesis read the estimate p̂_H, never the true p_H."""
    z = noisy.sample_initial_states(32, 4).states
    moved = z.clone()
    moved[:, 5:7] += 0.7
    u_e = noisy.task_policy(z)
    cands, mask = noisy.opponent_candidates(z, compact=False)
    cands_moved, mask_moved = noisy.opponent_candidates(moved, compact=False)
    assert torch.equal(cands, cands_moved) and torch.equal(mask, mask_moved)
    assert torch.equal(noisy.successors(z, u_e, cands), noisy.successors(moved, u_e, cands))
    u = cands[:, 0]
    assert torch.equal(noisy.in_inferred_bound(z, u), noisy.in_inferred_bound(moved, u))
    assert not torch.equal(noisy.step(z, u_e, u), noisy.step(moved, u_e, u))  # the simulator does


def test_shipped_noisy_networks_load_and_evaluate(noisy):
    z = noisy.sample_initial_states(16, 0).states
    for name in ("value", "fallback", "physical_value", "physical_fallback", "inference_score"):
        net = getattr(noisy, name)
        assert net.metadata["scenario"] == "vehicle_pedestrian_noisy"
        assert bool(torch.isfinite(net(z)).all())
    actions = noisy.adversary(z, torch.zeros(16, dtype=torch.long))
    assert actions.shape == (16, 4) and bool(torch.isfinite(actions).all())

"""Tests of the corridor scenario: CasADi twins, the closed-form value, and closed-form p vs simulation."""

import math

import casadi as ca
import numpy as np
import pytest
import torch

import toolbox.scenarios as scenarios
from toolbox.filters.switch import SwitchFilter
from toolbox.rollout import rollout
from toolbox.scenarios.corridor import (
    CALM,
    ROGUE,
    CorridorFallback,
    CorridorInferenceScore,
    CorridorParameters,
    CorridorPusher,
    CorridorScenario,
    CorridorValue,
    build_fallback,
    build_inference_score,
    build_margin,
    build_pusher,
    build_task_policy,
    build_value,
    failure_probability,
    inference_failure_probability,
    region_probability,
)

F64 = torch.float64
N_TRIALS = 20000


@pytest.fixture(scope="module")
def sc64() -> CorridorScenario:
    return CorridorScenario(dtype=F64)


def _random_states(rng: np.random.Generator, n: int) -> torch.Tensor:
    x_o = rng.uniform(-5, 5, n)
    r = rng.uniform(-1.5, 1.5, n)
    b = rng.uniform(0, 1, n)
    return torch.tensor(np.column_stack([x_o + r, x_o, 1 - b, b]), dtype=F64)


def _casadi_rows(function: ca.Function, *columns: np.ndarray) -> np.ndarray:
    """Evaluate a CasADi Function row by row (the reference for every lowered twin)."""
    rows = [np.asarray(function.call([ca.DM(c[i]) for c in columns])[0]).ravel() for i in range(columns[0].shape[0])]
    return np.stack(rows)


# ---- twins -----------------------------------------------------------------------------------------
def test_lowered_dynamics_equal_casadi(sc64):
    rng = np.random.default_rng(0)
    z = _random_states(rng, 64)
    u_e = torch.tensor(rng.uniform(-1.5, 1.5, (64, 1)), dtype=F64)  # outside the boxes too: clipping
    u_o = torch.tensor(rng.uniform(-3.0, 3.0, (64, 1)), dtype=F64)
    expected = _casadi_rows(sc64.system.joint_step(), z.numpy(), u_e.numpy(), u_o.numpy())
    np.testing.assert_allclose(sc64.step(z, u_e, u_o).numpy(), expected, rtol=1e-12, atol=1e-12)
    # the split successor map is the same F
    succ = sc64.successors(z, u_e, u_o[:, None, :])[:, 0]
    np.testing.assert_allclose(succ.numpy(), expected, rtol=1e-12, atol=1e-12)


def test_lowered_closed_forms_equal_casadi(sc64):
    p = sc64.parameters
    z = _random_states(np.random.default_rng(1), 64)
    zn = z.numpy()
    theta = torch.zeros(64, dtype=torch.long)
    pairs = [
        (build_margin(p), sc64.margin(z)[:, None]),
        (build_task_policy(p), sc64.task_policy(z)),
        (build_value(p), sc64.value(z)[:, None]),
        (build_fallback(p), sc64.fallback(z)),
        (build_pusher(p), sc64.adversary(z, theta)),
        (build_inference_score(p, p.class_threshold), sc64.inference_score(z)[:, None]),
    ]
    for function, lowered in pairs:
        np.testing.assert_allclose(lowered.numpy(), _casadi_rows(function, zn), rtol=1e-12, atol=1e-12,
                                   err_msg=function.name())


def test_belief_never_moves(sc64):
    rng = np.random.default_rng(2)
    z = _random_states(rng, 256)
    z[:, 3] = torch.tensor(rng.uniform(1e-3, 0.999, 256), dtype=F64)
    z[:, 2] = 1 - z[:, 3]
    u_o = torch.tensor(rng.uniform(-2, 2, (256, 1)), dtype=F64)
    z_next = sc64.step(z, sc64.task_policy(z), u_o)
    np.testing.assert_allclose(z_next[:, 2:].numpy(), z[:, 2:].numpy(), rtol=0, atol=1e-12)


def test_value_gradient_is_closed_form(sc64):
    z = _random_states(np.random.default_rng(3), 32).requires_grad_(True)
    sc64.value(z).sum().backward()
    s = torch.sign(z[:, 0] - z[:, 1]).detach()
    expected = torch.stack([-s, s, torch.zeros_like(s), torch.zeros_like(s)], dim=1)
    torch.testing.assert_close(z.grad, expected, rtol=0, atol=0)


# ---- the closed-form value -------------------------------------------------------------------------
def _grid_states(r: np.ndarray, b_rogue: float = 0.2) -> torch.Tensor:
    x_o = np.linspace(-4, 4, r.size)
    return torch.tensor(np.column_stack([x_o + r, x_o, np.full_like(r, 1 - b_rogue), np.full_like(r, b_rogue)]),
                        dtype=F64)


def test_value_invariant_against_calm(sc64):
    """From every z ∈ Ω_0, π^shield keeps V' ≥ min(V, 1 − dt(1 + 0.5)) ≥ 0 against every calm action."""
    r = np.concatenate([np.linspace(-1, 1, 2001), [-1e-9, 0.0, 1e-9]])
    z = _grid_states(r)
    u_o = torch.linspace(-0.5, 0.5, 101, dtype=F64).expand(z.shape[0], 101)[..., None]
    v_next = sc64.value(sc64.successors(z, sc64.fallback(z), u_o))  # (B, K)
    floor = torch.clamp(sc64.value(z), max=1 - 0.1 * 1.5)[:, None]
    assert bool((v_next >= floor - 1e-12).all())
    assert bool((v_next >= 0).all())


def test_value_not_invariant_against_rogue(sc64):
    """At |r| = 1 (V = 0) every ego action loses to u_o = −2 sign(r): V' ≤ −dt (2 − 1) < 0."""
    z = _grid_states(np.array([-1.0, 1.0]))
    u_e = torch.linspace(-1, 1, 201, dtype=F64).expand(2, 201)[..., None]
    u_o = sc64.adversary(z, torch.full((2,), ROGUE))[:, None, :]
    v_next = sc64.value(sc64.successors_grid(z, u_e, u_o))[..., 0]  # (2, 201)
    assert bool((v_next <= -0.1 + 1e-12).all())


# ---- closed-form p vs simulation -------------------------------------------------------------------
def _region_sample(sc, level: float, region: str, threshold: float, seed: int):
    """N_TRIALS draws of P_0 restricted to Ω_δ (and {h_L ≥ 0} for JIST), and the acceptance rate."""
    n_raw = int(1.2 * N_TRIALS / sc.region_probability(level, region=region, threshold=threshold)) + 1000
    initial = sc.sample_initial_states(n_raw, np.random.default_rng(seed))
    inside = sc.value(initial.states) >= level
    if region == "jist":
        inside &= CorridorInferenceScore(sc.parameters, threshold=threshold)(initial.states) >= 0
    accepted = initial.subset(inside)
    assert len(accepted) >= N_TRIALS
    return accepted.subset(torch.arange(N_TRIALS)), float(inside.double().mean()), n_raw


def _within(count: int, n: int, p: float, z: float = 4.0) -> bool:
    se = math.sqrt(max(p * (1 - p), 1e-12) / n)
    return abs(count / n - p) <= z * se


@pytest.mark.parametrize("level,region,threshold", [
    (0.0, "directcp", 0.1), (0.3, "directcp", 0.25), (0.0, "jist", 0.1), (0.5, "jist", 0.2),
])
def test_failure_probability_matches_simulation(level, region, threshold):
    sc = scenarios.get("corridor")
    initial, accepted, n_raw = _region_sample(sc, level, region, threshold, seed=11)
    assert _within(round(accepted * n_raw), n_raw, sc.region_probability(level, region=region, threshold=threshold))
    switch = SwitchFilter(sc, sc.value, sc.fallback, level=level, bound=sc.inferred_bound((threshold,)))
    result = rollout(sc, switch, sc.adversary, initial)
    rogue = initial.true_types == ROGUE
    # trial by trial: rogue always fails, calm never; inference fails iff rogue and rogue implausible
    assert torch.equal(result.unsafe, rogue)
    assert torch.equal(result.inference_failed, rogue & (initial.states[:, 3] < threshold))
    p = failure_probability(level, region=region, threshold=threshold)
    assert _within(result.n_failures, N_TRIALS, p), (result.n_failures / N_TRIALS, p)
    p_inf = inference_failure_probability(level, region=region, threshold=threshold)
    n_inf = int(result.inference_failed.sum())
    assert (n_inf == 0) if p_inf == 0 else _within(n_inf, N_TRIALS, p_inf), (n_inf / N_TRIALS, p_inf)


def _own_switch_loop(sc, level: float, initial) -> tuple[torch.Tensor, torch.Tensor]:
    """The closed loop written out: keep u_task iff min_{u_o ∈ Û} V(F(z, u_task, u_o)) ≥ δ, else π^shield."""
    z, theta = initial.states, initial.true_types
    J = sc.margin(z)
    n_fallback = torch.zeros(z.shape[0], dtype=torch.int32)
    for _ in range(sc.horizon):
        u_task = sc.task_policy(z)
        cands, mask = sc.opponent_candidates(z)
        v = sc.value(sc.successors(z, u_task, cands)).masked_fill(~mask, float("inf")).amin(dim=1)
        keep = v >= level
        u_e = torch.where(keep[:, None], u_task, sc.fallback(z))
        u_o = sc.project_to_true_type(z, theta, sc.adversary(z, theta))
        z = sc.step(z, u_e, u_o)
        J = torch.minimum(J, sc.margin(z))
        n_fallback += (~keep).to(torch.int32)
    return J, n_fallback


@pytest.mark.parametrize("level", [0.0, 0.4])
def test_rollout_engine_agrees_with_own_loop(level):
    sc = scenarios.get("corridor")
    initial = sc.sample_initial_states(2000, np.random.default_rng(5))
    initial = initial.subset(sc.value(initial.states) >= level)
    J, n_fallback = _own_switch_loop(sc, level, initial)
    result = rollout(sc, SwitchFilter(sc, sc.value, sc.fallback, level=level), sc.adversary, initial)
    torch.testing.assert_close(result.safety_score, J, rtol=0, atol=0)
    assert torch.equal(result.interventions, n_fallback)
    assert torch.equal(J < 0, initial.true_types == ROGUE)


def test_closed_form_values():
    assert failure_probability(0.2) == pytest.approx(0.2)
    assert failure_probability(0.2, region="jist", threshold=0.1) == pytest.approx(0.25)
    assert inference_failure_probability(0.0, threshold=0.1) == pytest.approx(0.0125)
    assert inference_failure_probability(0.0, threshold=0.5) == pytest.approx(0.2)  # ε > b_max: every rogue
    assert inference_failure_probability(0.0, region="jist") == 0.0
    assert region_probability(0.3, region="jist", threshold=0.1) == pytest.approx(0.7 * 0.75)
    # the shortest horizon for which every rogue trial fails is 11 steps
    assert failure_probability(0.0, parameters=CorridorParameters(horizon_steps=11)) == pytest.approx(0.2)
    with pytest.raises(ValueError, match="horizon_steps >= 11"):
        failure_probability(0.0, parameters=CorridorParameters(horizon_steps=10))


# ---- sampling, completion, registry ----------------------------------------------------------------
def test_initial_states_prefix_and_support():
    sc = scenarios.get("corridor")
    small = sc.sample_initial_states(100, np.random.default_rng(7))
    large = sc.sample_initial_states(5000, np.random.default_rng(7))
    assert torch.equal(small.states, large.states[:100]) and torch.equal(small.true_types, large.true_types[:100])
    z = large.states
    r = z[:, 0] - z[:, 1]
    assert bool((r.abs() <= 1).all()) and bool((z[:, 3] >= 0).all()) and bool((z[:, 3] <= 0.4).all())
    torch.testing.assert_close(z[:, 2] + z[:, 3], torch.ones(5000))
    assert set(large.true_types.tolist()) == {CALM, ROGUE}


def test_task_completed():
    sc = scenarios.get("corridor")
    z = torch.tensor([[0.99, 0.0, 1.0, 0.0], [1.0, 0.5, 1.0, 0.0]])
    assert sc.task_completed(z).tolist() == [False, True]


def test_registry_returns_corridor():
    assert "corridor" in scenarios.names()
    sc = scenarios.get("corridor")
    assert isinstance(sc, CorridorScenario) and sc is scenarios.get("corridor")
    assert (sc.state_dim, sc.physical_dim, sc.n_types, sc.horizon) == (4, 2, 2, 20)
    short = scenarios.get("corridor", parameters=CorridorParameters(horizon_steps=12))
    assert short.horizon == 12
    assert isinstance(sc.value, CorridorValue) and isinstance(sc.fallback, CorridorFallback)
    assert isinstance(sc.adversary, CorridorPusher) and isinstance(sc.inference_score, CorridorInferenceScore)


# ---- bad inputs ------------------------------------------------------------------------------------
def test_bad_inputs_raise():
    sc = scenarios.get("corridor")
    wrong = torch.zeros(5, 3)
    for module in (sc.value, sc.fallback, sc.inference_score):
        with pytest.raises(ValueError, match="states"):
            module(wrong)
    with pytest.raises(ValueError, match="states"):
        sc.adversary(wrong, torch.zeros(5, dtype=torch.long))
    with pytest.raises(ValueError, match="true_types"):
        sc.adversary(torch.zeros(5, 4), torch.zeros(4, dtype=torch.long))
    with pytest.raises(ValueError, match="states"):
        sc.step(wrong, torch.zeros(5, 1), torch.zeros(5, 1))
    with pytest.raises(ValueError, match="n must be"):
        sc.sample_initial_states(0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="level"):
        failure_probability(1.0)
    with pytest.raises(ValueError, match="region"):
        failure_probability(0.0, region="conformal")
    with pytest.raises(ValueError, match="empty"):
        failure_probability(0.0, region="jist", threshold=0.4)
    with pytest.raises(ValueError, match="threshold"):
        inference_failure_probability(0.0, threshold=0.7)
    with pytest.raises(ValueError, match="speeds"):
        CorridorParameters(calm_speed_mps=1.5)
    with pytest.raises(ValueError, match="class_threshold"):
        CorridorParameters(class_threshold=0.7)

"""filterpy as an independent oracle for the belief update f_L (spec §3).

The oracle applies ``filterpy.discrete_bayes.update`` to the joint prior b(c)·b(k) over the 18 joint types,
with Gaussian likelihoods N(u; μ_ck, σ² I) computed here in numpy from the spec's formulas (μ_ck the centre
of U_ck(x)), then marginalises, floors at 1e-6 and renormalises each family.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from filterpy.discrete_bayes import update

from toolbox.scenarios.vehicle_pedestrian_model import VehiclePedestrianParameters, build_system

TOLERANCE = 1e-10
N_CASES = 240

# spec §3, typed out again so that the oracle shares nothing with toolbox
CLASS_LOW = np.array([[-0.75, -2.0], [-0.75, -8.0]])
CLASS_HIGH = np.array([[0.75, 2.0], [0.75, 0.0]])
GOALS = np.array([(65, 0), (75, 0), (85, 0), (95, 0), (105, 0), (60, 11.5), (75, 17), (90, 22.5), (105, 22.5)], float)
GAIN = np.array([-0.4, -0.4])
HALF_WIDTH = np.array([0.2, 3.0])
SIGMA = 16.0 / math.sqrt(2.0)
FLOOR = 1e-6
D_LOW, D_HIGH = np.array([-0.75, -8.0]), np.array([0.75, 2.0])


def type_box_centres(human_xy: np.ndarray) -> np.ndarray:
    """μ_ck = centre of U_ck(x) = [n_ck − ε, n_ck + ε] ∩ U_c, n_ck = clip(K ⊙ (p_H − g_k), U_c).

    (2,) human position -> (2, 9, 2) centres by class and goal.
    """
    centres = np.empty((2, 9, 2))
    for c in range(2):
        for k in range(9):
            nominal = np.clip(GAIN * (human_xy - GOALS[k]), CLASS_LOW[c], CLASS_HIGH[c])
            low = np.maximum(nominal - HALF_WIDTH, CLASS_LOW[c])
            high = np.minimum(nominal + HALF_WIDTH, CLASS_HIGH[c])
            centres[c, k] = 0.5 * (low + high)
    return centres


def gaussian_pdf(u: np.ndarray, mean: np.ndarray, sigma: float) -> np.ndarray:
    """N(u; mean, σ² I) in 2-D, over the last axis of mean."""
    return np.exp(-0.5 * ((u - mean) ** 2).sum(-1) / sigma**2) / (2.0 * math.pi * sigma**2)


def oracle_update(b_class: np.ndarray, b_goal: np.ndarray, human_xy: np.ndarray, u: np.ndarray) -> np.ndarray:
    prior = np.outer(b_class, b_goal).ravel()  # joint types class-major, 18
    likelihood = gaussian_pdf(u, type_box_centres(human_xy), SIGMA).ravel()
    posterior = update(likelihood, prior.copy()).reshape(2, 9)
    families = []
    for marginal in (posterior.sum(1), posterior.sum(0)):
        floored = np.maximum(marginal, FLOOR)
        families.append(floored / floored.sum())
    return np.concatenate(families)


def random_cases(rng: np.random.Generator, n: int):
    """Beliefs from flat to floor-level, humans on and around the road, actions inside and beyond D."""
    def belief(k):
        logits = rng.uniform(0.0, 1.0, (n, k)) * rng.choice([1.0, 5.0, 15.0, 40.0], (n, 1))
        e = np.exp(logits - logits.max(1, keepdims=True))
        floored = np.maximum(e / e.sum(1, keepdims=True), FLOOR)  # a stored belief is never below the floor
        return floored / floored.sum(1, keepdims=True)

    b = np.column_stack([belief(2), belief(9)])
    human = np.column_stack([rng.uniform(50, 115, n), rng.uniform(-5, 28, n)])
    human[: n // 8] = GOALS[rng.integers(0, 9, n // 8)]
    ego = np.column_stack([rng.uniform(0, 110, n), rng.uniform(0, 10, n), rng.uniform(0, 20, n),
                           rng.uniform(-0.5, 0.5, n), rng.uniform(-0.35, 0.35, n)])
    u = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-12, 5, n)])
    return b, np.column_stack([ego, human]), u


@pytest.fixture(scope="module")
def system():
    return build_system(VehiclePedestrianParameters())


def test_belief_update_equals_filterpy_on_the_joint_type(system):
    b, x, u = random_cases(np.random.default_rng(0), N_CASES)
    f_L = system.hypotheses.belief_update()
    inside = ((D_LOW <= u) & (u <= D_HIGH)).all(1)
    assert 50 < inside.sum() < N_CASES - 50  # actions inside and beyond D are both exercised
    for i in range(N_CASES):
        got = np.asarray(f_L(b[i], x[i], u[i])).ravel()
        np.testing.assert_allclose(got, oracle_update(b[i, :2], b[i, 2:], x[i, 5:7], u[i]), rtol=TOLERANCE,
                                   atol=1e-15, err_msg=f"case {i}")


def test_joint_step_updates_the_belief_with_the_clipped_action(system):
    """F's belief part is f_L with y = u_o clipped to D (the human's applied velocity, observed exactly)."""
    b, x, u = random_cases(np.random.default_rng(1), N_CASES)
    z = np.column_stack([x, b])
    u_e = np.zeros((N_CASES, 2))
    z_next = np.asarray(ca.DM(system.joint_step().map(N_CASES)(z.T, u_e.T, u.T)).full()).T
    for i in range(N_CASES):
        expected = oracle_update(b[i, :2], b[i, 2:], x[i, 5:7], np.clip(u[i], D_LOW, D_HIGH))
        np.testing.assert_allclose(z_next[i, 7:], expected, rtol=TOLERANCE, atol=1e-15, err_msg=f"case {i}")

"""filterpy is the oracle: the CasADi KF, EKF and UKF and their torch twins equal filterpy step for step."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import torch
from filterpy.kalman import ExtendedKalmanFilter as FpEKF
from filterpy.kalman import KalmanFilter as FpKF
from filterpy.kalman import MerweScaledSigmaPoints
from filterpy.kalman import UnscentedKalmanFilter as FpUKF

from toolbox.belief import (ExtendedKalmanFilter, KalmanFilter, MerweSigmaPoints, UnscentedKalmanFilter,
                            pack_gaussian, unpack_gaussian)
from toolbox.symbolic.lowering import lower

N_X, N_U, N_Y = 4, 2, 2
TOL = 1e-10
STEPS = 6


def _spd(rng, n, condition):
    """A random SPD matrix with the given condition number, largest eigenvalue 1."""
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (Q * np.logspace(0.0, -np.log10(condition), n)) @ Q.T


class _Model:
    """A random system, once as numpy (for filterpy) and once as CasADi (for the toolbox)."""

    def __init__(self, seed: int, nonlinear: bool) -> None:
        rng = np.random.default_rng(seed)
        self.A = np.eye(N_X) + 0.3 * rng.normal(size=(N_X, N_X)) / np.sqrt(N_X)
        self.B = rng.normal(size=(N_X, N_U))
        self.H = rng.normal(size=(N_Y, N_X))
        self.C = rng.normal(size=(N_X, N_X))
        self.Q = 0.01 * _spd(rng, N_X, 1e3)
        self.R = 0.1 * _spd(rng, N_Y, 1e2)
        self.nonlinear = nonlinear
        self.x0 = rng.normal(size=N_X)
        self.controls = rng.normal(size=(STEPS, N_U))
        self.measurements = rng.normal(size=(STEPS, N_Y))
        x, u = ca.SX.sym("x", N_X), ca.SX.sym("u", N_U)
        f = ca.DM(self.A) @ x + ca.DM(self.B) @ u
        h = ca.DM(self.H) @ x
        if nonlinear:
            f = f + 0.2 * ca.sin(ca.DM(self.C) @ x) + 0.1 * ca.tanh(u[0]) * x
            h = h + 0.1 * ca.vertcat(x[0] * x[1], ca.cos(x[2]))
        self.step = ca.Function("f", [x, u], [f])
        self.observation = ca.Function("h", [x], [h])

    # numpy twins for filterpy, written out independently (the EKF's Jacobians too)
    def f(self, x, u):
        out = self.A @ x + self.B @ u
        if self.nonlinear:
            out = out + 0.2 * np.sin(self.C @ x) + 0.1 * np.tanh(u[0]) * x
        return out

    def F(self, x, u):
        J = self.A.copy()
        if self.nonlinear:
            J = J + 0.2 * np.cos(self.C @ x)[:, None] * self.C + 0.1 * np.tanh(u[0]) * np.eye(N_X)
        return J

    def h(self, x):
        out = self.H @ x
        if self.nonlinear:
            out = out + 0.1 * np.array([x[0] * x[1], np.cos(x[2])])
        return out

    def Hj(self, x):
        J = self.H.copy()
        if self.nonlinear:
            J[0, 0] += 0.1 * x[1]
            J[0, 1] += 0.1 * x[0]
            J[1, 2] -= 0.1 * np.sin(x[2])
        return J


def _initial_covariance(seed: int, condition: float) -> np.ndarray:
    return 2.0 * _spd(np.random.default_rng(seed + 1000), N_X, condition)


def _filterpy_trajectory(kind: str, model: _Model, P0: np.ndarray, sigma: MerweSigmaPoints):
    """(means, covariances) before the first and after each predict+update, by filterpy: (T+1, n), (T+1, n, n)."""
    if kind == "kf":
        fp = FpKF(dim_x=N_X, dim_z=N_Y, dim_u=N_U)
        fp.F, fp.B, fp.H, fp.Q, fp.R = model.A, model.B, model.H, model.Q, model.R
        fp.x, fp.P = model.x0.reshape(-1, 1).copy(), P0.copy()
    elif kind == "ekf":
        class _EKF(FpEKF):
            def predict_x(self, u=0):
                self.x = model.f(self.x.ravel(), u).reshape(-1, 1)

        fp = _EKF(dim_x=N_X, dim_z=N_Y, dim_u=N_U)
        fp.Q, fp.R = model.Q, model.R
        fp.x, fp.P = model.x0.reshape(-1, 1).copy(), P0.copy()
    else:
        points = MerweScaledSigmaPoints(N_X, alpha=sigma.alpha, beta=sigma.beta, kappa=sigma.kappa)
        fp = FpUKF(dim_x=N_X, dim_z=N_Y, dt=1.0, fx=lambda x, dt, u: model.f(x, u), hx=model.h, points=points)
        fp.Q, fp.R = model.Q, model.R
        fp.x, fp.P = model.x0.copy(), P0.copy()
    means, covariances = [model.x0.copy()], [P0.copy()]
    for u, y in zip(model.controls, model.measurements):
        if kind == "kf":
            fp.predict(u=u.reshape(-1, 1))
            fp.update(y.reshape(-1, 1))
        elif kind == "ekf":
            fp.F = model.F(fp.x.ravel(), u)
            fp.predict(u=u)
            fp.update(y.reshape(-1, 1), HJacobian=lambda x: model.Hj(x.ravel()),
                      Hx=lambda x: model.h(x.ravel()).reshape(-1, 1))
        else:
            fp.predict(u=u)
            fp.update(y)
        means.append(np.asarray(fp.x, dtype=np.float64).ravel().copy())
        covariances.append(np.asarray(fp.P, dtype=np.float64).copy())
    return np.array(means), np.array(covariances)


def _toolbox_filter(kind: str, model: _Model, sigma: MerweSigmaPoints):
    if kind == "kf":
        return KalmanFilter(model.step, model.observation, model.Q, model.R)
    if kind == "ekf":
        return ExtendedKalmanFilter(model.step, model.observation, model.Q, model.R)
    return UnscentedKalmanFilter(model.step, model.observation, model.Q, model.R, sigma_points=sigma)


def _assert_close(mean, cov, fp_mean, fp_cov):
    scale = max(1.0, float(np.abs(fp_cov).max()), float(np.abs(fp_mean).max()))
    np.testing.assert_allclose(mean, fp_mean, rtol=0.0, atol=TOL * scale)
    np.testing.assert_allclose(cov, fp_cov, rtol=0.0, atol=TOL * scale)


CASES = [(kind, seed, condition) for kind in ("kf", "ekf", "ukf") for seed in (0, 1, 2)
         for condition in (1.0e1, 1.0e8)]


@pytest.mark.parametrize("kind,seed,condition", CASES)
def test_casadi_filter_equals_filterpy(kind, seed, condition):
    model = _Model(seed, nonlinear=(kind != "kf"))
    sigma = MerweSigmaPoints(alpha=0.5, beta=2.0, kappa=3.0 - N_X)
    P0 = _initial_covariance(seed, condition)
    assert np.linalg.cond(P0) == pytest.approx(condition, rel=1e-3)
    fp_means, fp_covs = _filterpy_trajectory(kind, model, P0, sigma)
    step = _toolbox_filter(kind, model, sigma).step()
    for t, (u, y) in enumerate(zip(model.controls, model.measurements)):
        # one predict+update from filterpy's own state at t (a trajectory of a random, possibly unstable
        # system amplifies the last-digit rounding of either implementation step after step)
        s = np.array(step(pack_gaussian(fp_means[t], fp_covs[t]), u, y)[0]).ravel()
        mean, cov = unpack_gaussian(s, N_X)
        _assert_close(mean, cov, fp_means[t + 1], fp_covs[t + 1])


@pytest.mark.parametrize("kind", ["kf", "ekf", "ukf"])
def test_torch_twin_equals_filterpy_batched(kind):
    """One batched call of the lowered step over many random systems' states equals filterpy per row."""
    model = _Model(7, nonlinear=(kind != "kf"))
    sigma = MerweSigmaPoints(alpha=0.7, beta=2.0, kappa=0.0)
    twin = lower(_toolbox_filter(kind, model, sigma).step())
    conditions = [1e1, 1e4, 1e8]
    P0s = [_initial_covariance(10 + i, c) for i, c in enumerate(conditions)]
    expected = [_filterpy_trajectory(kind, model, P, sigma) for P in P0s]
    for t, (u, y) in enumerate(zip(model.controls, model.measurements)):
        s = torch.tensor(np.stack([pack_gaussian(m[t], c[t]) for m, c in expected]), dtype=torch.float64)
        s, innovation, nis, log_likelihood = twin(s, torch.tensor(u), torch.tensor(y))
        assert s.shape == (len(P0s), 14) and nis.shape == (len(P0s), 1)
        means, covs = unpack_gaussian(s.numpy(), N_X)
        for i in range(len(P0s)):
            _assert_close(means[i], covs[i], expected[i][0][t + 1], expected[i][1][t + 1])


def test_innovation_outputs_equal_filterpy():
    """ν, the NIS (filterpy's mahalanobis²) and the log-likelihood of one EKF update."""
    model = _Model(3, nonlinear=True)
    P0 = _initial_covariance(3, 1e8)
    fp = FpEKF(dim_x=N_X, dim_z=N_Y)
    fp.Q, fp.R, fp.x, fp.P = model.Q, model.R, model.x0.reshape(-1, 1), P0.copy()
    y = model.measurements[0]
    fp.update(y.reshape(-1, 1), HJacobian=lambda x: model.Hj(x.ravel()), Hx=lambda x: model.h(x.ravel()).reshape(-1, 1))
    update = ExtendedKalmanFilter(model.step, model.observation, model.Q, model.R).update()
    s_next, innovation, nis, log_likelihood = (np.array(v).ravel() for v in update(pack_gaussian(model.x0, P0), y))
    np.testing.assert_allclose(innovation, fp.y.ravel(), rtol=0, atol=TOL)
    assert float(nis[0]) == pytest.approx(fp.mahalanobis**2, rel=1e-10)
    assert float(log_likelihood[0]) == pytest.approx(fp.log_likelihood, rel=1e-10)
    mean, cov = unpack_gaussian(s_next, N_X)
    _assert_close(mean, cov, fp.x.ravel(), fp.P)


def test_stored_factor_is_lower_triangular_with_positive_diagonal():
    model = _Model(4, nonlinear=True)
    f = UnscentedKalmanFilter(model.step, model.observation, model.Q, model.R)
    s = np.array(f.step()(pack_gaussian(model.x0, _initial_covariance(4, 1e8)), model.controls[0],
                          model.measurements[0])[0]).ravel()
    diagonal = s[N_X:][[0, 2, 5, 9]]  # row-major lower triangle: L00, L11, L22, L33
    assert np.all(diagonal > 0)


def test_kalman_filter_rejects_a_nonlinear_step():
    model = _Model(0, nonlinear=True)
    with pytest.raises(ValueError, match="must be linear"):
        KalmanFilter(model.step, model.observation, model.Q, model.R)


@pytest.mark.parametrize("argument,value,match", [
    ("process_noise", -np.eye(N_X), "process_noise must be positive semidefinite"),
    ("measurement_noise", np.zeros((N_Y, N_Y)), "measurement_noise must be positive definite"),
    ("measurement_noise", np.eye(3), "measurement_noise must be a finite 2 × 2"),
    ("process_noise", np.triu(np.ones((N_X, N_X))), "process_noise must be symmetric"),
])
def test_bad_noise_matrices_raise(argument, value, match):
    model = _Model(0, nonlinear=True)
    kwargs = {"process_noise": model.Q, "measurement_noise": model.R, argument: value}
    with pytest.raises(ValueError, match=match):
        ExtendedKalmanFilter(model.step, model.observation, **kwargs)


def test_pack_rejects_an_indefinite_covariance():
    with pytest.raises(ValueError, match="positive definite"):
        pack_gaussian(np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]]))


def test_bad_sigma_point_settings_raise():
    with pytest.raises(ValueError, match="alpha"):
        MerweSigmaPoints(alpha=0.0)
    with pytest.raises(ValueError, match="n \\+ kappa"):
        MerweSigmaPoints(kappa=-10.0).weights(4)

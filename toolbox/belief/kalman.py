"""The linear Kalman filter and the extended Kalman filter, declared in CasADi (Jacobians by CasADi's AD).

Both keep s = (μ, tril L), P = L Lᵀ (see :mod:`toolbox.belief.gaussian` for why the Cholesky factor),
and follow filterpy's ``KalmanFilter`` / ``ExtendedKalmanFilter`` equation for equation, including the
Joseph-form covariance update; ``tests/test_kalman_filterpy.py`` holds them to filterpy in float64.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from toolbox.belief.gaussian import ContinuousFilter, GaussianPrediction, GaussianUpdate
from toolbox.symbolic.linalg import as_sx

__all__ = ["KalmanFilter", "ExtendedKalmanFilter"]


class _JacobianFilter(ContinuousFilter):
    """Shared by the KF and the EKF: moments propagated through the Jacobians F = ∂f/∂x and H = ∂h/∂x."""

    def _jacobians(self) -> tuple[ca.Function, ca.Function]:
        """F(x, u) = ∂f/∂x and H(x) = ∂h/∂x as CasADi Functions (automatic differentiation)."""

        def build_F() -> ca.Function:
            x, u = ca.SX.sym("x", self.state_dim), ca.SX.sym("u", self.control_dim)
            return ca.Function("F", [x, u], [ca.jacobian(self.step_function.call([x, u])[0], x)])

        def build_H() -> ca.Function:
            x = ca.SX.sym("x", self.state_dim)
            return ca.Function("H", [x], [ca.jacobian(self.observation_function.call([x])[0], x)])

        return self._cached("F", build_F), self._cached("H", build_H)

    def predict_moments(self, mean, cholesky, u, process_noise) -> GaussianPrediction:
        F_of, _ = self._jacobians()
        (x_pred,) = self.step_function.call([mean, u])  # x⁻ = f(x, u)
        (F,) = F_of.call([mean, u])
        FL = F @ cholesky
        P_pred, L_pred = self._refactor(FL @ FL.T + as_sx(process_noise))  # P⁻ = F P Fᵀ + Q
        return GaussianPrediction(mean=x_pred, covariance=P_pred, cholesky=L_pred)

    def update_moments(self, prediction, y, measurement_noise=None) -> GaussianUpdate:
        _, H_of = self._jacobians()
        R = as_sx(self.measurement_noise if measurement_noise is None else measurement_noise)
        x, P = prediction.mean, prediction.covariance
        (H,) = H_of.call([x])
        (y_pred,) = self.observation_function.call([x])
        innovation = y - y_pred  # ν = y − h(x⁻)
        PHt = P @ H.T
        S = H @ PHt + R  # S = H P⁻ Hᵀ + R
        L_S, nis, log_likelihood = self._innovation_terms(innovation, S)
        K = self._gain(PHt, L_S)  # K = P⁻ Hᵀ S⁻¹
        I_KH = ca.SX.eye(self.state_dim) - K @ H
        P_post, L_post = self._refactor(I_KH @ P @ I_KH.T + K @ R @ K.T)  # Joseph form
        return GaussianUpdate(mean=x + K @ innovation, covariance=P_post, cholesky=L_post, innovation=innovation,
                              innovation_cholesky=L_S, nis=nis, log_likelihood=log_likelihood)


class KalmanFilter(_JacobianFilter):
    """The linear Kalman filter for x' = A x + B u + w, y = H x + v.

    ``step`` and ``observation`` must be linear (checked: constant Jacobians and f(0, 0) = 0,
    h(0) = 0); A, B and H are read off them by CasADi.

    Args:
        step: ``casadi.Function`` (x, u) → A x + B u.
        observation: ``casadi.Function`` x → H x.
        process_noise: Q (n × n), symmetric positive semidefinite.
        measurement_noise: R (m × m), symmetric positive definite.
    """

    kind = "kf"

    def __init__(self, step: ca.Function, observation: ca.Function, process_noise, measurement_noise) -> None:
        super().__init__(step, observation, process_noise, measurement_noise)
        x, u = ca.SX.sym("x", self.state_dim), ca.SX.sym("u", self.control_dim)
        (fx,) = step.call([x, u])
        (hx,) = observation.call([x])
        xu = ca.vertcat(x, u)
        for name, expression, wrt in (("step", fx, xu), ("observation", hx, x)):
            J = ca.jacobian(expression, wrt)
            offset = ca.substitute(expression, wrt, ca.SX.zeros(wrt.shape[0]))
            if ca.depends_on(J, wrt) or not np.allclose(np.array(ca.evalf(offset)), 0.0):
                raise ValueError(f"{name} must be linear for a KalmanFilter (use ExtendedKalmanFilter otherwise)")
        self.A = np.array(ca.evalf(ca.jacobian(fx, x)))
        self.B = np.array(ca.evalf(ca.jacobian(fx, u)))
        self.H = np.array(ca.evalf(ca.jacobian(hx, x)))


class ExtendedKalmanFilter(_JacobianFilter):
    """The extended Kalman filter: the mean through f and h, the covariance through their Jacobians.

    F = ∂f/∂x at (μ, u) and H = ∂h/∂x at μ⁻ come from CasADi's automatic differentiation of the
    declared ``step`` and ``observation``.

    Args:
        step: ``casadi.Function`` (x, u) → x_next.
        observation: ``casadi.Function`` x → y.
        process_noise: Q (n × n), symmetric positive semidefinite.
        measurement_noise: R (m × m), symmetric positive definite.
    """

    kind = "ekf"

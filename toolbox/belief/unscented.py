"""The unscented Kalman filter with Merwe's scaled sigma points, declared in CasADi.

It keeps s = (μ, tril L), P = L Lᵀ (see :mod:`toolbox.belief.gaussian`); the 2n + 1 sigma points are
read straight off the stored factor, χ₀ = μ, χ_k = μ ± √(n + λ) L[:, k]. The equations follow filterpy's
``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints`` (sigma points redrawn from the predicted
Gaussian before the update, P⁺ = P⁻ − K S Kᵀ); ``tests/test_kalman_filterpy.py`` holds them to
filterpy in float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from toolbox.belief.gaussian import ContinuousFilter, GaussianPrediction, GaussianUpdate
from toolbox.symbolic.linalg import as_sx

__all__ = ["MerweSigmaPoints", "UnscentedKalmanFilter"]


@dataclass(frozen=True)
class MerweSigmaPoints:
    """Van der Merwe's scaled sigma points (filterpy's ``MerweScaledSigmaPoints``).

    Attributes:
        alpha: spread of the points around the mean, in (0, 1]; λ = α² (n + κ) − n.
        beta: prior knowledge of the distribution (2 is optimal for a Gaussian).
        kappa: secondary scaling; n + κ must be positive.
    """

    alpha: float = 0.5
    beta: float = 2.0
    kappa: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 < self.alpha <= 1.0):
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not (math.isfinite(self.beta) and math.isfinite(self.kappa)):
            raise ValueError(f"beta and kappa must be finite, got {self.beta}, {self.kappa}")

    def scaling(self, n: int) -> float:
        """λ = α² (n + κ) − n."""
        if n + self.kappa <= 0:
            raise ValueError(f"n + kappa must be positive, got n = {n}, kappa = {self.kappa}")
        return self.alpha**2 * (n + self.kappa) - n

    def weights(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(W_m, W_c), each of length 2n + 1."""
        lam = self.scaling(n)
        Wm = np.full(2 * n + 1, 0.5 / (n + lam))
        Wc = Wm.copy()
        Wm[0] = lam / (n + lam)
        Wc[0] = lam / (n + lam) + (1.0 - self.alpha**2 + self.beta)
        return Wm, Wc

    def points(self, mean: ca.SX, cholesky: ca.SX) -> list[ca.SX]:
        """χ₀ = μ, χ_k = μ + √(n + λ) L[:, k−1], χ_{n+k} = μ − √(n + λ) L[:, k−1]."""
        n = mean.shape[0]
        scale = math.sqrt(n + self.scaling(n))
        columns = [scale * cholesky[:, k] for k in range(n)]
        return [mean] + [mean + c for c in columns] + [mean - c for c in columns]


def _unscented_transform(points: list[ca.SX], Wm: np.ndarray, Wc: np.ndarray, noise: ca.SX
                         ) -> tuple[ca.SX, ca.SX, list[ca.SX]]:
    """(mean, covariance, deviations): mean = Σ W_m χ, cov = Σ W_c (χ − mean)(χ − mean)ᵀ + noise."""
    mean = sum((float(w) * p for w, p in zip(Wm, points)), ca.SX.zeros(points[0].shape[0]))
    deviations = [p - mean for p in points]
    cov = sum((float(w) * (d @ d.T) for w, d in zip(Wc, deviations)), noise)
    return mean, cov, deviations


class UnscentedKalmanFilter(ContinuousFilter):
    """The unscented Kalman filter (additive noise) with Merwe scaled sigma points.

    Args:
        step: ``casadi.Function`` (x, u) → x_next.
        observation: ``casadi.Function`` x → y.
        process_noise: Q (n × n), symmetric positive semidefinite.
        measurement_noise: R (m × m), symmetric positive definite.
        sigma_points: the sigma-point settings (α, β, κ).

    A negative W_c[0] (small α) can make the transformed covariance indefinite; its Cholesky factor
    is then NaN, never a silently wrong covariance.
    """

    kind = "ukf"

    def __init__(self, step: ca.Function, observation: ca.Function, process_noise, measurement_noise,
                 sigma_points: MerweSigmaPoints | None = None) -> None:
        super().__init__(step, observation, process_noise, measurement_noise)
        self.sigma_points = sigma_points or MerweSigmaPoints()
        self.weights_mean, self.weights_covariance = self.sigma_points.weights(self.state_dim)

    def predict_moments(self, mean, cholesky, u, process_noise) -> GaussianPrediction:
        points = [self.step_function.call([p, u])[0] for p in self.sigma_points.points(mean, cholesky)]  # χ_f = f(χ, u)
        x_pred, P, _ = _unscented_transform(points, self.weights_mean, self.weights_covariance,
                                            as_sx(process_noise))
        P_pred, L_pred = self._refactor(P)
        return GaussianPrediction(mean=x_pred, covariance=P_pred, cholesky=L_pred)

    def update_moments(self, prediction, y, measurement_noise=None) -> GaussianUpdate:
        R = as_sx(self.measurement_noise if measurement_noise is None else measurement_noise)
        x, P = prediction.mean, prediction.covariance
        points = self.sigma_points.points(x, prediction.cholesky)  # redrawn from N(x⁻, P⁻), as filterpy
        observed = [self.observation_function.call([p])[0] for p in points]  # χ_h = h(χ)
        y_pred, S, dy = _unscented_transform(observed, self.weights_mean, self.weights_covariance, R)
        Pxy = sum((float(w) * ((p - x) @ d.T) for w, p, d in zip(self.weights_covariance, points, dy)),
                  ca.SX.zeros(self.state_dim, self.measurement_dim))  # P_xy = Σ W_c (χ − x⁻)(χ_h − ŷ)ᵀ
        innovation = y - y_pred
        L_S, nis, log_likelihood = self._innovation_terms(innovation, S)
        K = self._gain(Pxy, L_S)  # K = P_xy S⁻¹
        P_post, L_post = self._refactor(P - K @ S @ K.T)  # P⁺ = P⁻ − K S Kᵀ
        return GaussianUpdate(mean=x + K @ innovation, covariance=P_post, cholesky=L_post, innovation=innovation,
                              innovation_cholesky=L_S, nis=nis, log_likelihood=log_likelihood)

"""The Gaussian information state shared by the continuous filters, and their common interface.

A continuous filter keeps a Gaussian N(μ, P) over the state it estimates. In the information state the
pair is stored as one flat vector

    s = (μ (n), tril(L) (n (n + 1) / 2)),   P = L Lᵀ,

where L is the lower-triangular Cholesky factor of P with a positive diagonal and tril lists its
entries row by row. Why the Cholesky factor rather than P itself: every stored vector with a nonzero
diagonal of L *is* a symmetric positive-definite covariance (no asymmetry or negative eigenvalue can
creep in through float32 rounding, interpolation in a replay buffer or a network's perturbation); it
has exactly n (n + 1) / 2 degrees of freedom; and the filters need L anyway (the UKF's sigma points
are μ ± √(n + λ) L[:, k]; log det P = 2 Σ log L_kk). Each step forms the new P in symmetric (Joseph)
form and refactors it with an explicit Cholesky (:func:`toolbox.symbolic.linalg.cholesky_lower`); a
covariance that stops being positive definite gives NaN, which the rollouts refuse.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from toolbox.symbolic.linalg import cholesky_lower, cholesky_solve, from_tril_entries, solve_lower, symmetrize, \
    tril_entries, tril_size

__all__ = ["ContinuousFilter", "GaussianPrediction", "GaussianUpdate", "pack_gaussian", "unpack_gaussian",
           "gaussian_state_dim"]


def gaussian_state_dim(n: int) -> int:
    """Size of the information state of an n-dimensional Gaussian: n + n (n + 1) / 2."""
    return n + tril_size(n)


def pack_gaussian(mean, covariance) -> np.ndarray:
    """(μ, P) → s = (μ, tril(chol P)) as a float64 vector (batched over leading axes)."""
    mean = np.asarray(mean, dtype=np.float64)
    covariance = np.asarray(covariance, dtype=np.float64)
    n = mean.shape[-1]
    if covariance.shape[-2:] != (n, n) or covariance.shape[:-2] != mean.shape[:-1]:
        raise ValueError(f"covariance must have shape {mean.shape[:-1] + (n, n)} to match mean, "
                         f"got {covariance.shape}")
    try:
        L = np.linalg.cholesky(covariance)
    except np.linalg.LinAlgError as error:
        raise ValueError("covariance must be symmetric positive definite") from error
    rows, cols = np.tril_indices(n)
    return np.concatenate([mean, L[..., rows, cols]], axis=-1)


def unpack_gaussian(state, n: int) -> tuple[np.ndarray, np.ndarray]:
    """s → (μ, P = L Lᵀ), batched over leading axes (the inverse of :func:`pack_gaussian`)."""
    state = np.asarray(state, dtype=np.float64)
    if state.shape[-1] != gaussian_state_dim(n):
        raise ValueError(f"state must have last dimension {gaussian_state_dim(n)} for n = {n}, got {state.shape}")
    L = np.zeros(state.shape[:-1] + (n, n))
    rows, cols = np.tril_indices(n)
    L[..., rows, cols] = state[..., n:]
    return state[..., :n], L @ np.swapaxes(L, -1, -2)


@dataclass(frozen=True)
class GaussianPrediction:
    """A predicted Gaussian in SX: mean (n × 1), covariance P⁻ (n × n) and its Cholesky factor."""

    mean: ca.SX
    covariance: ca.SX
    cholesky: ca.SX


@dataclass(frozen=True)
class GaussianUpdate:
    """A measurement update in SX.

    Attributes:
        mean: posterior mean (n × 1).
        covariance: posterior covariance P⁺ (n × n).
        cholesky: its lower Cholesky factor.
        innovation: ν = y − ŷ (m × 1).
        innovation_cholesky: lower Cholesky factor of the innovation covariance S (m × m).
        nis: normalised innovation squared νᵀ S⁻¹ ν (χ² with m degrees of freedom if the model is right).
        log_likelihood: log N(ν; 0, S).
    """

    mean: ca.SX
    covariance: ca.SX
    cholesky: ca.SX
    innovation: ca.SX
    innovation_cholesky: ca.SX
    nis: ca.SX
    log_likelihood: ca.SX


def _check_square_psd(name: str, matrix, n: int, *, strict: bool) -> np.ndarray:
    a = np.array(matrix, dtype=np.float64)
    if a.shape != (n, n) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite {n} × {n} matrix, got shape {a.shape}")
    if not np.allclose(a, a.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.abs(a).max()))):
        raise ValueError(f"{name} must be symmetric")
    eig = np.linalg.eigvalsh(a) if n else np.zeros(0)
    if (strict and np.any(eig <= 0)) or np.any(eig < -1e-12 * max(1.0, float(np.abs(a).max()))):
        raise ValueError(f"{name} must be positive {'definite' if strict else 'semidefinite'}, "
                         f"smallest eigenvalue {eig.min():.3g}")
    a.setflags(write=False)
    return a


class ContinuousFilter(abc.ABC):
    """A Gaussian filter for x' = f(x, u) + w, y = h(x) + v, w ~ N(0, Q), v ~ N(0, R), declared in CasADi.

    Subclasses say how the moments are propagated (:meth:`predict_moments`, :meth:`update_moments`);
    this base class packs them into the information state s = (μ, tril L) and builds the CasADi
    Functions that :func:`toolbox.symbolic.lowering.lower` turns into batched torch twins:

    * :meth:`predict`: (s, u) → s⁻,
    * :meth:`update`:  (s⁻, y) → (s⁺, ν, nis, log_likelihood),
    * :meth:`step`:    (s, u, y) → (s⁺, ν, nis, log_likelihood), predict then update.

    Args:
        step: ``casadi.Function`` (x, u) → x_next, the system's discrete step f.
        observation: ``casadi.Function`` x → y, the observation model h.
        process_noise: Q, (n × n) symmetric positive semidefinite.
        measurement_noise: R, (m × m) symmetric positive definite.
    """

    kind: str = "filter"

    def __init__(self, step: ca.Function, observation: ca.Function, process_noise, measurement_noise) -> None:
        if not isinstance(step, ca.Function) or step.n_in() != 2 or step.n_out() != 1:
            raise ValueError("step must be a casadi.Function (x, u) -> x_next")
        if not isinstance(observation, ca.Function) or observation.n_in() != 1 or observation.n_out() != 1:
            raise ValueError("observation must be a casadi.Function x -> y")
        n, m = step.size1_in(0), observation.size1_out(0)
        if step.size1_out(0) != n or step.size2_in(0) != 1 or step.size2_in(1) != 1:
            raise ValueError(f"step must map column vectors x ({n}) and u to x_next ({n})")
        if observation.size1_in(0) != n or observation.size2_in(0) != 1 or observation.size2_out(0) != 1:
            raise ValueError(f"observation must map a column vector x ({n}) to a column vector y")
        self.step_function = step
        self.observation_function = observation
        self.state_dim = n
        self.control_dim = step.size1_in(1)
        self.measurement_dim = m
        self.process_noise = _check_square_psd("process_noise", process_noise, n, strict=False)
        self.measurement_noise = _check_square_psd("measurement_noise", measurement_noise, m, strict=True)
        self._functions: dict[str, ca.Function] = {}

    # ---- the information state ------------------------------------------------------------------
    @property
    def information_dim(self) -> int:
        """n + n (n + 1) / 2: the size of s = (μ, tril L)."""
        return gaussian_state_dim(self.state_dim)

    def unpack(self, s: ca.SX) -> tuple[ca.SX, ca.SX]:
        """s → (μ, L) in SX."""
        n = self.state_dim
        return s[:n], from_tril_entries(s[n:], n)

    @staticmethod
    def pack(mean: ca.SX, cholesky: ca.SX) -> ca.SX:
        """(μ, L) → s in SX."""
        return ca.vertcat(mean, tril_entries(cholesky))

    # ---- what subclasses declare ------------------------------------------------------------------
    @abc.abstractmethod
    def predict_moments(self, mean: ca.SX, cholesky: ca.SX, u: ca.SX, process_noise: ca.SX | np.ndarray
                        ) -> GaussianPrediction:
        """The predicted Gaussian of f(x, u) + w for x ~ N(mean, L Lᵀ), w ~ N(0, process_noise)."""

    @abc.abstractmethod
    def update_moments(self, prediction: GaussianPrediction, y: ca.SX,
                       measurement_noise: ca.SX | np.ndarray | None = None) -> GaussianUpdate:
        """Condition the predicted Gaussian on y = h(x) + v, v ~ N(0, R)."""

    # ---- shared pieces ----------------------------------------------------------------------------
    def _innovation_terms(self, innovation: ca.SX, S: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        """(chol S, νᵀ S⁻¹ ν, log N(ν; 0, S)) for the innovation ν and its covariance S."""
        m = self.measurement_dim
        L_S = cholesky_lower(symmetrize(S))
        whitened = solve_lower(L_S, innovation)  # L_S⁻¹ ν
        nis = ca.sumsqr(whitened)
        log_det = 2.0 * sum(ca.log(L_S[i, i]) for i in range(m))
        log_likelihood = -0.5 * (nis + log_det + m * math.log(2.0 * math.pi))
        return L_S, nis, log_likelihood

    def _gain(self, cross_covariance: ca.SX, L_S: ca.SX) -> ca.SX:
        """K = P_xy S⁻¹, through S = L_S L_Sᵀ (K = (S⁻¹ P_xyᵀ)ᵀ, S symmetric)."""
        return cholesky_solve(L_S, cross_covariance.T).T

    # ---- CasADi Functions ---------------------------------------------------------------------------
    def _cached(self, name: str, build) -> ca.Function:
        if name not in self._functions:
            self._functions[name] = build()
        return self._functions[name]

    def _symbols(self) -> tuple[ca.SX, ca.SX, ca.SX]:
        return (ca.SX.sym("s", self.information_dim), ca.SX.sym("u", self.control_dim),
                ca.SX.sym("y", self.measurement_dim))

    def predict(self) -> ca.Function:
        """(s, u) → s⁻: the time update."""

        def build() -> ca.Function:
            s, u, _ = self._symbols()
            mean, L = self.unpack(s)
            p = self.predict_moments(mean, L, u, self.process_noise)
            return ca.Function(f"{self.kind}_predict", [s, u], [self.pack(p.mean, p.cholesky)], ["s", "u"],
                               ["s_pred"])

        return self._cached("predict", build)

    def _prediction_from_state(self, s: ca.SX) -> GaussianPrediction:
        mean, L = self.unpack(s)
        return GaussianPrediction(mean=mean, covariance=L @ L.T, cholesky=L)

    def update(self) -> ca.Function:
        """(s⁻, y) → (s⁺, ν, nis, log_likelihood): the measurement update."""

        def build() -> ca.Function:
            s, _, y = self._symbols()
            r = self.update_moments(self._prediction_from_state(s), y)
            return ca.Function(f"{self.kind}_update", [s, y],
                               [self.pack(r.mean, r.cholesky), r.innovation, r.nis, r.log_likelihood],
                               ["s_pred", "y"], ["s_next", "innovation", "nis", "log_likelihood"])

        return self._cached("update", build)

    def step(self) -> ca.Function:
        """(s, u, y) → (s⁺, ν, nis, log_likelihood): predict with u, then update with y."""

        def build() -> ca.Function:
            s, u, y = self._symbols()
            mean, L = self.unpack(s)
            r = self.update_moments(self.predict_moments(mean, L, u, self.process_noise), y)
            return ca.Function(f"{self.kind}_step", [s, u, y],
                               [self.pack(r.mean, r.cholesky), r.innovation, r.nis, r.log_likelihood],
                               ["s", "u", "y"], ["s_next", "innovation", "nis", "log_likelihood"])

        return self._cached("step", build)

    @staticmethod
    def _refactor(P: ca.SX) -> tuple[ca.SX, ca.SX]:
        """(sym P, chol sym P): the covariance symmetrised, then refactored."""
        P = symmetrize(P)
        return P, cholesky_lower(P)

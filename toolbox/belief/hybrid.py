"""A hybrid belief: discrete hidden types composed with a continuous Gaussian filter over the opponent.

With noisy sensing the ego does not observe u_o; it measures y = h(x_o) + v. The hybrid belief keeps
the type belief b (one probability vector per family, as :class:`BoxTypeHypotheses`) and a Gaussian
N(μ, L Lᵀ) over the opponent's tracked state, and updates them together, once per step (a one-step
generalised pseudo-Bayes, GPB1, mixture):

1. for every joint type θ, the tracker predicts with θ's nominal action n_θ (the centre of U_θ(x̂),
   x̂ the estimated physical state) and θ's box as extra process noise, G Σ_θ Gᵀ with
   Σ_θ = diag((high − low)² / 12) (the variance of a uniform action on the box) and G = ∂f/∂u;
2. each type's likelihood is the Gaussian likelihood of its innovation, ℓ_θ = N(y − ŷ_θ; 0, S_θ);
3. the type posterior is p(θ | y) ∝ b(θ) ℓ_θ; each family stores its marginal, floored and
   renormalised (as the exact-observation update f_L);
4. the Gaussian is the moment-matched mixture Σ_θ p(θ | y) N(μ_θ⁺, P_θ⁺), refactored by Cholesky.

It also returns two confidence signals of the update: the smallest normalised innovation squared over
the types (large when no type explains the measurement) and the log evidence log Σ_θ b(θ) ℓ_θ.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from toolbox.belief.gaussian import ContinuousFilter
from toolbox.belief.hypotheses import BoxTypeHypotheses
from toolbox.symbolic.linalg import cholesky_lower, symmetrize

__all__ = ["HybridTypeBelief", "CONFIDENCE_SIGNALS"]

CONFIDENCE_SIGNALS = ("min_type_nis", "log_evidence")


class HybridTypeBelief:
    """Discrete types × a continuous tracker, declared in CasADi.

    Args:
        hypotheses: the opponent's hidden types; ``hypotheses.type_box`` gives U_θ(x) over the action u
            that the tracker's ``step`` takes (e.g. a velocity).
        tracker: a :class:`~toolbox.belief.gaussian.ContinuousFilter` over the opponent's tracked state
            (any of KF, EKF, UKF); its ``step`` is (s, u) → s' with u the opponent's action, and its
            observation is the sensor model.
        physical_estimate: ``casadi.Function`` (x_known, μ) → x̂, the physical state at which the type
            boxes are evaluated, from the exactly known part (e.g. the ego's state) and the tracked mean.
    """

    def __init__(self, hypotheses: BoxTypeHypotheses, tracker: ContinuousFilter, physical_estimate: ca.Function
                 ) -> None:
        if not isinstance(tracker, ContinuousFilter):
            raise ValueError(f"tracker must be a ContinuousFilter (KF, EKF or UKF), got {type(tracker).__name__}")
        if tracker.control_dim != hypotheses.control_dim:
            raise ValueError(f"the tracker's step takes u of size {tracker.control_dim}, but the type boxes are "
                             f"over actions of size {hypotheses.control_dim}")
        if (not isinstance(physical_estimate, ca.Function) or physical_estimate.n_in() != 2
                or physical_estimate.size1_in(1) != tracker.state_dim
                or physical_estimate.size1_out(0) != hypotheses.physical_dim):
            raise ValueError(f"physical_estimate must be a casadi.Function (x_known, mean ({tracker.state_dim})) "
                             f"-> x ({hypotheses.physical_dim})")
        self.hypotheses = hypotheses
        self.tracker = tracker
        self.physical_estimate = physical_estimate
        self._function: ca.Function | None = None

    @property
    def known_dim(self) -> int:
        return self.physical_estimate.size1_in(0)

    @property
    def type_dim(self) -> int:
        """Size of the type belief b."""
        return self.hypotheses.belief_dim

    @property
    def gaussian_dim(self) -> int:
        """Size of the tracker's information state s = (μ, tril L)."""
        return self.tracker.information_dim

    @property
    def state_dim(self) -> int:
        """Size of the whole hybrid state (b, s, confidence signals)."""
        return self.type_dim + self.gaussian_dim + len(CONFIDENCE_SIGNALS)

    def update(self) -> ca.Function:
        """(b, s, x_known, y) → (b', s', min_type_nis, log_evidence): one step of the hybrid belief."""
        if self._function is None:
            self._function = self._build()
        return self._function

    def _build(self) -> ca.Function:
        h, f = self.hypotheses, self.tracker
        b = ca.SX.sym("b", h.belief_dim)
        s = ca.SX.sym("s", f.information_dim)
        known = ca.SX.sym("x_known", self.known_dim)
        y = ca.SX.sym("y", f.measurement_dim)
        mean, L = f.unpack(s)
        (x_hat,) = self.physical_estimate.call([known, mean])
        low, high = h.type_box(x_hat)
        u = ca.SX.sym("u", f.control_dim)
        G_of = ca.Function("G", [s, u], [ca.jacobian(f.step_function.call([mean, u])[0], u)])
        Q = ca.DM(np.asarray(f.process_noise))
        log_joint: Any = []  # the list, then its vertcat
        updates = []
        for i, log_prior in enumerate(h._log_prior(b)):
            nominal = 0.5 * (low[i, :] + high[i, :]).T  # n_θ, the centre of U_θ(x̂)
            spread = (high[i, :] - low[i, :]).T
            (G,) = G_of.call([s, nominal])
            G_scaled = G @ ca.diag(spread / np.sqrt(12.0))  # G Σ_θ^{1/2}
            prediction = f.predict_moments(mean, L, nominal, Q + G_scaled @ G_scaled.T)
            r = f.update_moments(prediction, y)
            updates.append(r)
            log_joint.append(log_prior + r.log_likelihood)  # log b(θ) + log N(ν_θ; 0, S_θ)
        log_joint = ca.vertcat(*log_joint)
        peak = ca.mmax(log_joint)
        weights = ca.exp(log_joint - peak)
        total = ca.sum1(weights)
        posterior = weights / total  # p(θ | y)
        log_evidence = peak + ca.log(total)
        families, types = [], h.joint_types()
        for fam, n in enumerate(h.family_sizes):
            marginal = ca.vertcat(*[sum(posterior[i] for i, t in enumerate(types) if t[fam] == m) for m in range(n)])
            floored = ca.fmax(marginal, h.belief_floor)
            families.append(floored / ca.sum1(floored))
        mixture_mean = sum((posterior[i] * r.mean for i, r in enumerate(updates)), ca.SX.zeros(f.state_dim))
        mixture_cov = ca.SX.zeros(f.state_dim, f.state_dim)
        for i, r in enumerate(updates):
            d = r.mean - mixture_mean
            mixture_cov = mixture_cov + posterior[i] * (r.covariance + d @ d.T)  # moment matching
        L_next = cholesky_lower(symmetrize(mixture_cov))
        min_nis = ca.mmin(ca.vertcat(*[r.nis for r in updates]))
        return ca.Function("hybrid_belief_update", [b, s, known, y],
                           [ca.vertcat(*families), f.pack(mixture_mean, L_next), min_nis, log_evidence],
                           ["b", "s", "x_known", "y"], ["b_next", "s_next", "min_type_nis", "log_evidence"])

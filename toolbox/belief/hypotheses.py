"""Hidden-type hypotheses with box-valued admissible controls and a Bayesian belief over them.

The hidden type θ is a tuple with one member per *family* (e.g. class × goal); the belief is stored
factored, one probability vector per family, concatenated. Joint types are enumerated in
``itertools.product`` order over the families. Each joint type θ has a box U_θ(x) of admissible
opponent controls, a function of the physical state x, declared as one CasADi Function.

From that one declaration this module derives, as CasADi Functions:

* the Bayesian update f_L (paper eq. 3, scenario spec §3),
* the plausibility mask b(θ_f) ≥ ε_f,
* the inferred bound Û(z) (paper eq. 5): a membership test and its finite candidate set,
* the true-type admissible box A*(x) = U_θ*(x).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from toolbox.symbolic.blocks import box_contains, clip
from toolbox.symbolic.boxes import box_vertices_and_centre_sx

__all__ = ["BoxTypeHypotheses", "CANDIDATES_PER_TYPE"]

CANDIDATES_PER_TYPE = 5  # the 4 vertices and the centre of a 2-D box (2^m + 1 in general)


@dataclass(frozen=True)
class BoxTypeHypotheses:
    """Declaration of the opponent's hidden-type model.

    Attributes:
        family_names: one name per family, e.g. ``("class", "goal")``.
        member_names: the members of each family, e.g. ``(("ped", "seg"), ("g1", ..., "g9"))``.
        type_box: ``casadi.Function`` mapping the physical state ``x`` to ``(low, high)``, each an
            (n_types × m_o) matrix: row θ is the box U_θ(x) of joint type θ, in product order.
        likelihood_sigma: σ of the Gaussian likelihood N(u_o; centre of U_θ(x), σ² I).
        thresholds: default plausibility threshold ε_f of each family.
        belief_floor: each family's belief is clipped below at this value and renormalised.
    """

    family_names: tuple[str, ...]
    member_names: tuple[tuple[str, ...], ...]
    type_box: ca.Function
    likelihood_sigma: float
    thresholds: tuple[float, ...]
    belief_floor: float = 1e-6

    def __post_init__(self) -> None:
        if len(self.family_names) != len(self.member_names) or not self.family_names:
            raise ValueError("family_names and member_names must be nonempty and of equal length")
        if len(self.thresholds) != len(self.family_names):
            raise ValueError(f"thresholds must have one entry per family ({len(self.family_names)})")
        if any(not (0.0 <= t < 1.0) for t in self.thresholds):
            raise ValueError(f"thresholds must lie in [0, 1), got {self.thresholds}")
        if not (self.likelihood_sigma > 0 and math.isfinite(self.likelihood_sigma)):
            raise ValueError(f"likelihood_sigma must be positive and finite, got {self.likelihood_sigma}")
        if self.type_box.n_in() != 1 or self.type_box.n_out() != 2:
            raise ValueError("type_box must be a casadi.Function x -> (low, high)")
        if self.type_box.size1_out(0) != self.n_types:
            raise ValueError(
                f"type_box must return {self.n_types} rows (one per joint type), got {self.type_box.size1_out(0)}"
            )

    # ---- sizes and indexing -------------------------------------------------------------------
    @property
    def family_sizes(self) -> tuple[int, ...]:
        return tuple(len(m) for m in self.member_names)

    @property
    def n_types(self) -> int:
        return int(np.prod(self.family_sizes))

    @property
    def belief_dim(self) -> int:
        return int(sum(self.family_sizes))

    @property
    def physical_dim(self) -> int:
        return self.type_box.size1_in(0)

    @property
    def control_dim(self) -> int:
        return self.type_box.size2_out(0)

    @property
    def n_candidates(self) -> int:
        return self.n_types * (2**self.control_dim + 1)

    def joint_types(self) -> list[tuple[int, ...]]:
        """Member indices of every joint type, in product order."""
        return list(itertools.product(*[range(n) for n in self.family_sizes]))

    def family_slices(self) -> list[slice]:
        """Where each family's probabilities sit inside the belief vector."""
        out, start = [], 0
        for n in self.family_sizes:
            out.append(slice(start, start + n))
            start += n
        return out

    def joint_type_index(self, members: tuple[int, ...]) -> int:
        """Index of the joint type with the given member index in each family."""
        return int(np.ravel_multi_index(tuple(members), self.family_sizes))

    # ---- symbolic pieces -----------------------------------------------------------------------
    def _type_means(self, x: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        low, high = self.type_box(x)
        return low, high, 0.5 * (low + high)

    def _log_prior(self, b: ca.SX) -> list[ca.SX]:
        """log b(θ) = Σ_f log b_f(θ_f) for each joint type θ (factored prior)."""
        slices = self.family_slices()
        return [
            sum((ca.log(b[slices[f].start + m]) for f, m in enumerate(members)), ca.SX(0))
            for members in self.joint_types()
        ]

    def belief_update(self) -> ca.Function:
        """f_L: (b, x, y) -> b_next, with y = u_o observed exactly.

        p(θ) ∝ Π_f b_f(θ_f) · N(y; μ_θ(x), σ² I)  (Bayes on the joint), then each family stores its
        marginal, clipped below at ``belief_floor`` and renormalised. Computed in log space.
        """
        b = ca.SX.sym("b", self.belief_dim)
        x = ca.SX.sym("x", self.physical_dim)
        y = ca.SX.sym("y", self.control_dim)
        _, _, mean = self._type_means(x)
        log_joint: Any = []  # the list, then its vertcat
        for i, log_prior in enumerate(self._log_prior(b)):
            d = y - mean[i, :].T
            log_joint.append(log_prior - 0.5 * ca.sumsqr(d) / self.likelihood_sigma**2)
        log_joint = ca.vertcat(*log_joint)
        peak = ca.mmax(log_joint)
        weights = ca.exp(log_joint - peak)  # ∝ p(θ | y), the common factor cancels
        total = ca.sum1(weights)
        families = []
        types = self.joint_types()
        for f, n in enumerate(self.family_sizes):
            marginal = ca.vertcat(
                *[sum(weights[i] for i, t in enumerate(types) if t[f] == m) / total for m in range(n)]
            )
            floored = ca.fmax(marginal, self.belief_floor)
            families.append(floored / ca.sum1(floored))
        b_next = ca.vertcat(*families)
        return ca.Function("belief_update", [b, x, y], [b_next], ["b", "x", "y"], ["b_next"])

    def belief_update_bounds(self) -> ca.Function:
        """Bounds of f_L over a box of observations: (b, x, y_lo, y_hi) -> (b_next_lo, b_next_hi).

        For a fixed (b, x), every y in [y_lo, y_hi] gives a b_next = f_L(b, x, y) inside the returned
        bounds (in exact arithmetic). Tighter than the natural interval extension of
        :meth:`belief_update`, because it uses the structure of the Gaussian likelihood: the common
        factor exp(−|y|² / 2σ²) cancels in Bayes' rule, so each joint weight is exp(e_θ(y)) with e_θ
        affine in y, and each family marginal is 1 / (1 + Σ_{θ ∉ S} 1 / Σ_{θ' ∈ S} exp(e_θ' − e_θ)),
        whose exponent differences are affine in y and bounded exactly over the box. The floor and
        renormalisation are then bounded with Σ_m marginal_m = 1.
        """
        b = ca.SX.sym("b", self.belief_dim)
        x = ca.SX.sym("x", self.physical_dim)
        y_lo = ca.SX.sym("y_lo", self.control_dim)
        y_hi = ca.SX.sym("y_hi", self.control_dim)
        _, _, mean = self._type_means(x)
        var = self.likelihood_sigma**2
        offsets, slopes = [], []
        for i, log_prior in enumerate(self._log_prior(b)):
            mu = mean[i, :].T
            offsets.append(log_prior - 0.5 * ca.sumsqr(mu) / var)
            slopes.append(mu / var)

        known: dict[tuple[int, int], tuple[ca.SX, ca.SX]] = {}

        def affine_range(i: int, j: int) -> tuple[ca.SX, ca.SX]:
            """min and max over the box of e_j(y) − e_i(y) (that of e_i − e_j, negated, if known)."""
            if (j, i) in known:
                lo, hi = known[(j, i)]
                return -hi, -lo
            if (i, j) not in known:
                c = offsets[j] - offsets[i]
                lo, hi = c, c
                for k in range(self.control_dim):
                    a = slopes[j][k] - slopes[i][k]
                    lo = lo + ca.fmin(a * y_lo[k], a * y_hi[k])
                    hi = hi + ca.fmax(a * y_lo[k], a * y_hi[k])
                known[(i, j)] = (lo, hi)
            return known[(i, j)]

        types = self.joint_types()
        lows, highs = [], []
        for f, n in enumerate(self.family_sizes):
            m_lo, m_hi = [], []
            for m in range(n):
                inside = [i for i, t in enumerate(types) if t[f] == m]
                outside = [i for i, t in enumerate(types) if t[f] != m]
                # bounds of Σ_{θ ∉ S} w_θ / Σ_{θ' ∈ S} w_θ', summed from a Python 0
                ratio_lo: ca.SX | float = 0
                ratio_hi: ca.SX | float = 0
                for i in outside:
                    ranges = [affine_range(i, j) for j in inside]
                    ratio_lo = ratio_lo + 1 / sum(ca.exp(hi) for _, hi in ranges)
                    ratio_hi = ratio_hi + 1 / sum(ca.exp(lo) for lo, _ in ranges)
                m_lo.append(1 / (1 + ratio_hi))
                m_hi.append(1 / (1 + ratio_lo))
            floor = self.belief_floor
            floored_lo = [ca.fmax(v, floor) for v in m_lo]
            floored_hi = [ca.fmax(v, floor) for v in m_hi]
            # Σ_m max(marginal_m, floor) = 1 + Σ_m max(floor − marginal_m, 0), as Σ_m marginal_m = 1
            total_lo = 1 + sum(ca.fmax(floor - v, 0) for v in m_hi)
            total_hi = 1 + sum(ca.fmax(floor - v, 0) for v in m_lo)
            lows += [ca.fmin(v / total_hi, 1) for v in floored_lo]
            highs += [ca.fmin(v / total_lo, 1) for v in floored_hi]
        return ca.Function("belief_update_bounds", [b, x, y_lo, y_hi], [ca.vertcat(*lows), ca.vertcat(*highs)],
                           ["b", "x", "y_lo", "y_hi"], ["b_next_lo", "b_next_hi"])

    def plausible(self) -> ca.Function:
        """(b, thresholds) -> mask (n_types): 1 iff every member of θ has b_f(θ_f) ≥ ε_f."""
        b = ca.SX.sym("b", self.belief_dim)
        eps = ca.SX.sym("thresholds", len(self.family_names))
        slices = self.family_slices()
        mask = []
        for members in self.joint_types():
            ok: ca.SX | int = 1
            for f, m in enumerate(members):
                ok = ca.logic_and(ok, b[slices[f].start + m] >= eps[f])
            mask.append(ok)
        return ca.Function(
            "plausible", [b, eps], [ca.vertcat(*mask)], ["b", "thresholds"], ["mask"]
        )

    def _box_candidates(self, low: ca.SX, high: ca.SX) -> list[ca.SX]:
        """The 2^m vertices and the centre of one box (row vectors)."""
        return box_vertices_and_centre_sx(low, high, self.control_dim)

    def inferred_bound(self) -> ca.Function:
        """Û(z) as a finite candidate set: (b, x, thresholds) -> (candidates (K × m_o), mask (K)).

        K = n_types · (2^m + 1): the vertices and centre of every type box; mask is 1 for the
        boxes of plausible types (paper eq. 5). The minimax over Û uses exactly these points.
        """
        b = ca.SX.sym("b", self.belief_dim)
        x = ca.SX.sym("x", self.physical_dim)
        eps = ca.SX.sym("thresholds", len(self.family_names))
        low, high = self.type_box(x)
        (mask,) = self.plausible().call([b, eps])
        cands, cmask = [], []
        for i in range(self.n_types):
            for c in self._box_candidates(low[i, :], high[i, :]):
                cands.append(c)
                cmask.append(mask[i])
        return ca.Function(
            "inferred_bound_candidates",
            [b, x, eps],
            [ca.vertcat(*cands), ca.vertcat(*cmask)],
            ["b", "x", "thresholds"],
            ["candidates", "mask"],
        )

    def inferred_bound_contains(self) -> ca.Function:
        """(b, x, u, thresholds) -> 1 iff u ∈ Û(z) = ∪_{plausible θ} U_θ(x)  (Inference Hypothesis)."""
        b = ca.SX.sym("b", self.belief_dim)
        x = ca.SX.sym("x", self.physical_dim)
        u = ca.SX.sym("u", self.control_dim)
        eps = ca.SX.sym("thresholds", len(self.family_names))
        low, high = self.type_box(x)
        (mask,) = self.plausible().call([b, eps])
        inside: ca.SX | int = 0
        for i in range(self.n_types):
            inside = ca.logic_or(inside, ca.logic_and(mask[i], box_contains(u, low[i, :].T, high[i, :].T)))
        return ca.Function(
            "inferred_bound_contains", [b, x, u, eps], [inside], ["b", "x", "u", "thresholds"], ["inside"]
        )

    def true_type_box(self) -> ca.Function:
        """(x, θ one-hot (n_types)) -> (low, high) of A*(x) = U_θ*(x)."""
        x = ca.SX.sym("x", self.physical_dim)
        onehot = ca.SX.sym("theta_onehot", self.n_types)
        low, high = self.type_box(x)
        return ca.Function(
            "true_type_box",
            [x, onehot],
            [(onehot.T @ low).T, (onehot.T @ high).T],
            ["x", "theta_onehot"],
            ["low", "high"],
        )

    def project_to_true_type(self) -> ca.Function:
        """(x, θ one-hot, u) -> clip(u, A*(x)): the opponent is physically confined to its type box."""
        x = ca.SX.sym("x", self.physical_dim)
        onehot = ca.SX.sym("theta_onehot", self.n_types)
        u = ca.SX.sym("u", self.control_dim)
        low, high = self.true_type_box().call([x, onehot])
        return ca.Function(
            "project_to_true_type",
            [x, onehot, u],
            [clip(u, low, high)],
            ["x", "theta_onehot", "u"],
            ["u_projected"],
        )

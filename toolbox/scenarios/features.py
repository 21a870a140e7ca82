"""The defaults a declared scenario derives from its declaration for training: feature maps, training states, E(z).

A :class:`~toolbox.scenarios.declaration.ScenarioDeclaration` that declares no ``features``, no
``training_states`` or no ``ego_candidates`` gets these, computed from its own Functions and P_0:

* **P_0's box** (:func:`prior_box`): the per-coordinate minimum and maximum of ``PRIOR_BOX_DRAWS`` raw draws of
  ``draw_prior`` (before the rejection on g) with the fixed seed ``PRIOR_BOX_SEED``; the **training box** is that
  box widened by ``WIDEN_FRACTION`` (25 %) of its width on each side (:func:`training_box`).
* **Feature maps** (:func:`default_feature_functions`), each a CasADi Function z -> φ(z):

  - ``"belief_features"``: the physical state scaled to the training box ((z − centre) / half-width, so
    [−1, 1] on it), the beliefs, every output of g scaled by its ``MARGIN_SCALE_QUANTILE`` quantile of |g| on
    the P_0 draws and clipped to ±``MARGIN_CLIP``, the plausibility indicators b_i ≥ ε_f (1 or 0), and the
    bounding box of Û(z) (the union of the plausible type boxes) scaled to the opponent's control box D
    (an empty Û gives the inverted box: low at D's top, high at D's bottom);
  - ``"inference_features"``: the same map (named ``inference_features``);
  - ``"physical_features"``: the scaled ego and opponent parts and the scaled g (no belief).

* **Training states** (:func:`default_training_states`): n raw draws of P_0; each state's physical part is,
  with probability 1/2, replaced by a uniform draw over the training box; each state's belief is sharpened
  family by family, b ← b^s / Σ b^s with s drawn uniformly from ``SHARPENING_POWERS`` (so that nearly pruned
  hypotheses are seen). A coordinate that P_0 holds constant stays constant.
* **Ego candidates** (:func:`grid_points`): the 3^m_e grid over the ego control box plus the task action
  (:func:`toolbox.filters.maxmin.ego_candidates`' default), except that a task policy that is a constant grid
  point is not listed twice: the grid alone, with the task action at its grid index.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import torch

__all__ = ["PRIOR_BOX_DRAWS", "PRIOR_BOX_SEED", "WIDEN_FRACTION", "MARGIN_SCALE_QUANTILE", "MARGIN_CLIP",
           "SHARPENING_POWERS", "DEFAULT_FEATURES", "prior_box", "training_box", "margin_scales",
           "default_feature_functions", "default_training_states", "grid_points", "constant_task_index"]

PRIOR_BOX_DRAWS = 4096
PRIOR_BOX_SEED = 0
WIDEN_FRACTION = 0.25
MARGIN_SCALE_QUANTILE = 0.9
MARGIN_CLIP = 5.0
SHARPENING_POWERS = (1.0, 2.0, 4.0, 8.0)
DEFAULT_FEATURES = ("belief_features", "inference_features", "physical_features")
"""The feature-set names every declared scenario provides (a declared mapping may replace or add to them)."""


def prior_box(declaration) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P_0's box and its draws: (n_z,) low and high, and the (PRIOR_BOX_DRAWS, n_z) raw draws themselves.

    Raises:
        ValueError: ``draw_prior`` returns states of the wrong shape or non-finite values.
    """
    z, _ = declaration.draw_prior(PRIOR_BOX_DRAWS, np.random.default_rng(PRIOR_BOX_SEED))
    z = np.asarray(z, dtype=np.float64)
    if z.shape != (PRIOR_BOX_DRAWS, declaration.state_dim) or not np.all(np.isfinite(z)):
        raise ValueError(f"draw_prior must return finite states of shape (n, {declaration.state_dim}), got "
                         f"{z.shape}" + ("" if np.all(np.isfinite(z)) else " with non-finite values"))
    return z.min(axis=0), z.max(axis=0), z


def training_box(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """P_0's box widened by WIDEN_FRACTION of its width on each side."""
    pad = WIDEN_FRACTION * (high - low)
    return low - pad, high + pad


def margin_scales(declaration, draws: np.ndarray) -> np.ndarray:
    """One positive scale per output of g: the MARGIN_SCALE_QUANTILE quantile of |g_j| on the P_0 draws (1 if 0)."""
    g = declaration.margin
    values = g.map(draws.shape[0])(draws.T)
    values = values if isinstance(values, (list, tuple)) else [values]
    scales = np.array([float(np.quantile(np.abs(np.asarray(v, dtype=np.float64)), MARGIN_SCALE_QUANTILE))
                       for v in values])
    return np.where(np.isfinite(scales) & (scales > 0), scales, 1.0)


def _scaled(z: ca.SX, low: np.ndarray, high: np.ndarray, index: range) -> list:
    out = []
    for i in index:
        half = 0.5 * (high[i] - low[i])
        out.append((z[i] - 0.5 * (high[i] + low[i])) / (half if half > 0 else 1.0))
    return out


def default_feature_functions(declaration) -> dict[str, ca.Function]:
    """The default feature maps of ``declaration`` (module docstring), by name: (n_z,) -> (d,) column Functions."""
    system, h = declaration.system, declaration.hypotheses
    n, n_e, n_p, n_b = declaration.state_dim, system.ego.state_dim, system.physical_dim, h.belief_dim
    low0, high0, draws = prior_box(declaration)
    low, high = training_box(low0, high0)
    scales = margin_scales(declaration, draws)
    z = ca.SX.sym("z", n)
    physical = _scaled(z, low, high, range(n_p))
    margins = [ca.fmin(ca.fmax(g_j / s, -MARGIN_CLIP), MARGIN_CLIP)
               for g_j, s in zip(declaration.margin.call([z]), scales)]
    b = z[n_p:n_p + n_b]
    thresholds = [float(t) for t in h.thresholds]
    indicators = []
    for family, part in enumerate(h.family_slices()):
        indicators += [ca.if_else(b[i] >= thresholds[family], 1.0, 0.0) for i in range(part.start, part.stop)]
    type_low, type_high = h.type_box(z[:n_p])
    (mask,) = h.plausible().call([b, ca.DM(thresholds)])
    d_low = np.asarray(system.opponent.control_low, dtype=np.float64)
    d_high = np.asarray(system.opponent.control_high, dtype=np.float64)
    box = []
    for j in range(system.opponent.control_dim):
        centre, half = 0.5 * (d_high[j] + d_low[j]), 0.5 * (d_high[j] - d_low[j]) or 1.0
        lo = ca.mmin(ca.vertcat(*[ca.if_else(mask[k], type_low[k, j], d_high[j]) for k in range(h.n_types)]))
        hi = ca.mmax(ca.vertcat(*[ca.if_else(mask[k], type_high[k, j], d_low[j]) for k in range(h.n_types)]))
        box += [(lo - centre) / half, (hi - centre) / half]
    belief = physical + [b[i] for i in range(n_b)] + margins + indicators + box
    functions = {name: ca.Function(name, [z], [ca.vertcat(*belief)], ["z"], ["features"])
                 for name in ("belief_features", "inference_features")}
    del n_e  # the physical features read the ego and opponent parts: all of z[:n_p]
    functions["physical_features"] = ca.Function("physical_features", [z], [ca.vertcat(*(physical + margins))],
                                                 ["z"], ["features"])
    return functions


def default_training_states(declaration, n: int, rng: np.random.Generator,
                            box: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """n training states (float64 numpy (n, n_z)) by the module docstring's rule; ``box``: P_0's box
    (:func:`prior_box`'s low and high) if already computed."""
    system, h = declaration.system, declaration.hypotheses
    n_p = system.physical_dim
    low0, high0 = box if box is not None else prior_box(declaration)[:2]
    low, high = training_box(low0[:n_p], high0[:n_p])
    z, _ = declaration.draw_prior(n, rng)
    z = np.array(z, dtype=np.float64)
    redrawn = rng.uniform(low, high, size=(n, n_p))
    replace = rng.uniform(size=n) < 0.5
    z[replace, :n_p] = redrawn[replace]
    power = rng.choice(np.asarray(SHARPENING_POWERS), size=(n, 1))
    for part in h.family_slices():
        b = z[:, n_p + part.start:n_p + part.stop] ** power
        z[:, n_p + part.start:n_p + part.stop] = b / b.sum(axis=1, keepdims=True)
    return z


def grid_points(low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """The 3^m grid over [low, high] as :func:`toolbox.filters.maxmin.ego_candidates` builds it: (3^m, m)."""
    return torch.stack(torch.meshgrid(*[torch.linspace(float(a), float(b), 3) for a, b in zip(low, high)],
                                      indexing="ij"), -1).reshape(-1, low.numel())


def constant_task_index(task_policy: ca.Function, grid: torch.Tensor, dtype: torch.dtype) -> int | None:
    """The grid row equal to the task action if π_task does not depend on z and is (in ``dtype``) a grid point,
    else None."""
    if task_policy.n_in() != 1 or task_policy.sparsity_jac(0, 0).nnz() != 0:
        return None
    task = torch.as_tensor(np.asarray(task_policy(np.zeros(task_policy.numel_in(0))), dtype=np.float64)
                           .reshape(-1)).to(dtype)
    rows = (grid.to(dtype) == task[None, :]).all(dim=1).nonzero()
    return int(rows[0, 0]) if rows.numel() else None

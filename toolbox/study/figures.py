"""The case study's figures (paper Figs. 2–5), drawn with matplotlib from measured data only.

The level-set slice and the trajectory figure read only the scenario's presentation spec
(:class:`~toolbox.scenarios.presentation.Presentation`, resolved by
:func:`~toolbox.scenarios.presentation.resolve_presentation`): the slice's reference state, axes, labels and
window, the boundaries drawn (the zero level sets of the declared Functions, evaluated on the drawn grid),
the markers and paths, and the traced belief coordinate.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from contourpy import contour_generator  # noqa: E402  (matplotlib's own contouring)

from toolbox.scenarios.presentation import Presentation  # noqa: E402

__all__ = ["plot_coverage", "plot_rejection", "plot_level_set_slices", "plot_belief_trajectory", "slice_grid",
           "zero_level_lines", "draw_boundaries", "draw_level_set_slice", "draw_paths", "BOUNDARY_COLORS"]

BOUNDARY_COLORS = ("gray", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")
"""The colours of the drawn boundaries, in the order the presentation declares them (cycled)."""


def plot_coverage(rows: Sequence[dict], path: Path) -> Path:
    """Certified (1 − ε) and empirical (1 − k/N) safe rates vs δ for DirectCP and JIST (paper Fig. 4)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for method, color in (("directcp", "tab:blue"), ("jist", "tab:orange")):
        r = sorted((x for x in rows if x["method"] == method), key=lambda x: x["level"])
        if not r:
            continue
        levels = [x["level"] for x in r]
        name = "DirectCP" if method == "directcp" else "JIST"
        ax.plot(levels, [100 * x["coverage"] for x in r], "-o", color=color, label=f"{name} certified 1−ε")
        ax.plot(levels, [100 * x["empirical_safe_rate"] for x in r], "--s", color=color, alpha=0.7,
                label=f"{name} empirical 1−k/N")
    ax.set_xlabel("safe-set level δ")
    ax.set_ylabel("safe rate [%]")
    ax.set_title("Certified and empirical safety coverage")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_rejection(levels: Sequence[float], directcp: Sequence[float], jist: Sequence[float],
                   baseline: Sequence[float | None] | None, path: Path) -> Path:
    """Rejection rates vs δ (paper Fig. 3): DirectCP at δ, JIST at δ, and DirectCP at δ_baseline."""
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(levels, [100 * r for r in directcp], "-o", label="DirectCP: V(z₀) < δ")
    ax.plot(levels, [100 * r for r in jist], "-o", label="JIST: V(z₀) < δ or h_L(z₀) < 0")
    if baseline is not None and any(b is not None for b in baseline):
        pts = [(l, b) for l, b in zip(levels, baseline) if b is not None]
        ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], "-s",
                label="DirectCP at δ_baseline (equal coverage)")
    ax.set_xlabel("safe-set level δ")
    ax.set_ylabel("rejection rate on fresh P₀ states [%]")
    ax.set_title("Rejection rates")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def slice_grid(presentation: Presentation, resolution: int, extent=None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid of the presentation's slice: (X, Y) meshes of shape (resolution, resolution) over ``extent``
    (default: the presentation's), and the states (resolution², n_z) float64 they stand for (the reference
    state with its two axes set)."""
    if isinstance(resolution, bool) or not isinstance(resolution, int) or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution!r}")
    window = presentation.extent if extent is None else extent
    if window is None:
        raise ValueError("slice_grid needs an extent (resolve the presentation first, or pass one)")
    (x0, x1), (y0, y1) = window
    X, Y = np.meshgrid(np.linspace(x0, x1, resolution), np.linspace(y0, y1, resolution))
    return X, Y, presentation.slice_states(X, Y)


def zero_level_lines(X: np.ndarray, Y: np.ndarray, values: np.ndarray) -> list[np.ndarray]:
    """The zero level set of ``values`` on the grid (X, Y): a list of (k, 2) polylines (contourpy, as
    matplotlib's contour draws it)."""
    values = np.asarray(values, dtype=np.float64).reshape(X.shape)
    if not np.isfinite(values).all():
        raise ValueError("a boundary Function is NaN or inf on the drawn grid")
    return [np.asarray(line) for line in contour_generator(X, Y, values).lines(0.0)]


def draw_boundaries(ax, presentation: Presentation, X: np.ndarray, Y: np.ndarray, states: np.ndarray,
                    names: Sequence[str] | None = None) -> dict[str, list[np.ndarray]]:
    """Draw the zero level set of every output of the boundaries ``names`` (default: all of them) on ``ax``.

    Each boundary is one colour (`BOUNDARY_COLORS`, in declaration order) and one legend entry; its lines carry
    ``gid = "boundary:NAME"``. Returns the drawn polylines by boundary name.
    """
    declared = list(presentation.boundaries or {})
    drawn: dict[str, list[np.ndarray]] = {}
    for name in (declared if names is None else names):
        color = BOUNDARY_COLORS[declared.index(name) % len(BOUNDARY_COLORS)]
        lines = [line for values in presentation.boundary_values(name, states)
                 for line in zero_level_lines(X, Y, values)]
        for k, line in enumerate(lines):
            ax.plot(line[:, 0], line[:, 1], color=color, lw=2, gid=f"boundary:{name}",
                    label=name if k == 0 else None)
        drawn[name] = lines
    return drawn


@torch.no_grad()
def draw_level_set_slice(ax, scenario, value, inference_score, levels: Mapping[str, float | None],
                         presentation: Presentation, *, resolution: int = 160):
    """Draw {V ≥ δ} (and {V ≥ δ, h_L ≥ 0}) on the presentation's slice into ``ax`` (paper Fig. 5): V's colour
    map and level lines, h_L = 0, the boundaries (the zero sets of their Functions on the same grid) and the
    markers. Returns (the colour mesh, the drawn boundary polylines by name)."""
    X, Y, states = slice_grid(presentation, resolution)
    z = torch.as_tensor(states, dtype=scenario.dtype, device=scenario.device)
    V = value(z).reshape(X.shape).cpu().numpy()
    H = inference_score(z).reshape(X.shape).cpu().numpy() if inference_score is not None else None
    im = ax.pcolormesh(X, Y, V, shading="auto", cmap="RdYlGn", vmin=-2, vmax=1)
    styles = ["-", "--", ":", "-."]
    for (name, level), ls in zip(levels.items(), styles):
        if level is None:
            continue
        ax.contour(X, Y, V, levels=[level], colors="k", linestyles=ls, linewidths=1.5)
        ax.plot([], [], "k" + ls, label=f"V = {level:g} ({name})")
    if H is not None:
        ax.contour(X, Y, H, levels=[0.0], colors="tab:purple", linewidths=1.2)
        ax.plot([], [], color="tab:purple", label="h_L = 0")
    drawn = draw_boundaries(ax, presentation, X, Y, states)
    reference = presentation.reference_state or ()
    for label, (i, j) in (presentation.markers or {}).items():
        ax.plot(reference[i], reference[j], "b*", ms=12, label=label)
    labels = presentation.axis_labels or ("", "")
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_title(presentation.title or "")
    ax.legend(fontsize=7, loc="upper left")
    return im, drawn


def plot_level_set_slices(scenario, value, inference_score, levels: dict[str, float | None], path: Path,
                          *, presentation: Presentation, resolution: int = 160) -> Path:
    """The presentation's planar slice of {V ≥ δ} (and of {V ≥ δ, h_L ≥ 0}) (paper Fig. 5), saved to ``path``.

    Args:
        scenario: the scenario (its dtype and device).
        value: V, states (B, n_z) -> (B,).
        inference_score: h_L (None: not drawn).
        levels: legend name -> δ of the V level lines drawn (None entries are skipped).
        path: where the PNG goes.
        presentation: the resolved presentation (:func:`~toolbox.scenarios.presentation.resolve_presentation`):
            every coordinate but its two axes is the reference state's.
        resolution: grid points per axis.
    """
    fig, ax = plt.subplots(figsize=(8, 3.6))
    im, _ = draw_level_set_slice(ax, scenario, value, inference_score, levels, presentation, resolution=resolution)
    fig.colorbar(im, ax=ax, label="V(z)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def draw_paths(ax, states: np.ndarray, presentation: Presentation, *, resolution: int = 200
               ) -> dict[str, list[np.ndarray]]:
    """Draw one trajectory's paths (the presentation's ``paths``, z_t[i] against z_t[j]) into ``ax``, with the
    ``path_boundaries`` evaluated at its initial state on a grid over the slice's window and the paths'
    range. Returns the drawn boundary polylines by name."""
    states = np.asarray(states, dtype=np.float64)
    paths = presentation.paths or {}
    for label, (i, j) in paths.items():
        ax.plot(states[:, i], states[:, j], "-", label=label)
        ax.plot(states[0, i], states[0, j], "ko", ms=4)
    drawn: dict[str, list[np.ndarray]] = {}
    names = presentation.path_boundaries or ()
    if names and presentation.axes is not None:
        (x0, x1), (y0, y1) = presentation.extent or ((0.0, 1.0), (0.0, 1.0))
        xs = np.concatenate([[x0, x1]] + [states[:, i] for i, _ in paths.values()])
        ys = np.concatenate([[y0, y1]] + [states[:, j] for _, j in paths.values()])
        extent = tuple((float(v.min()) - 0.05 * float(np.ptp(v)), float(v.max()) + 0.05 * float(np.ptp(v)))
                       for v in (xs, ys))
        start = Presentation(reference_state=tuple(states[0]), axes=presentation.axes,
                             boundaries=presentation.boundaries)
        X, Y, grid = slice_grid(start, resolution, extent)
        drawn = draw_boundaries(ax, start, X, Y, grid, names)
    return drawn


def plot_belief_trajectory(states: np.ndarray, dt_s: float, path: Path, *, presentation: Presentation,
                           title: str = "") -> Path:
    """The traced belief along one closed-loop trajectory with its thresholds (paper Fig. 2, right), and the
    trajectory's paths with the presentation's path boundaries.

    Args:
        states: (T + 1, n_z) the trajectory.
        dt_s: the step, for the time axis.
        path: where the PNG goes.
        presentation: the resolved presentation (``belief_index``, ``belief_label``, ``belief_thresholds``,
            ``paths``, ``path_boundaries``, ``path_axis_labels``).
        title: the belief panel's title.
    """
    states = np.asarray(states)
    if states.ndim != 2 or presentation.belief_index is None or states.shape[1] <= presentation.belief_index:
        raise ValueError(f"states must be a (T + 1, n_z) trajectory holding the belief coordinate "
                         f"{presentation.belief_index}, got shape {states.shape}")
    t = np.arange(states.shape[0]) * dt_s
    label = presentation.belief_label or f"z[{presentation.belief_index}]"
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    ax = axes[0]
    ax.plot(t, states[:, presentation.belief_index], label=label)
    for level in presentation.belief_thresholds or ():
        ax.axhline(level, color="r", ls="--", lw=1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("belief")
    ax.set_title(title or "belief trajectory")
    ax.legend(fontsize=8)
    ax = axes[1]
    draw_paths(ax, states, presentation)
    labels = presentation.path_axis_labels or presentation.axis_labels or ("", "")
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_title("paths")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path

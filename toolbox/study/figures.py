"""The case study's figures (paper Figs. 2–5), drawn with matplotlib from measured data only."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

__all__ = ["plot_coverage", "plot_rejection", "plot_level_set_slices", "plot_belief_trajectory"]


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


@torch.no_grad()
def plot_level_set_slices(scenario, value, inference_score, levels: dict[str, float], path: Path,
                          *, reference_state: torch.Tensor, resolution: int = 160) -> Path:
    """Planar x–y slices of {V ≥ δ} (and of {V ≥ δ, h_L ≥ 0}) for the ego position (paper Fig. 5).

    All other coordinates are those of ``reference_state``.
    """
    xs = np.linspace(0.0, 110.0, resolution)
    ys = np.linspace(-1.0, 23.0, resolution)
    X, Y = np.meshgrid(xs, ys)
    z = reference_state.expand(X.size, -1).clone()
    z[:, 0] = torch.as_tensor(X.ravel(), dtype=z.dtype)
    z[:, 1] = torch.as_tensor(Y.ravel(), dtype=z.dtype)
    V = value(z).reshape(X.shape).cpu().numpy()
    H = inference_score(z).reshape(X.shape).cpu().numpy() if inference_score is not None else None
    fig, ax = plt.subplots(figsize=(8, 3.6))
    im = ax.pcolormesh(X, Y, V, shading="auto", cmap="RdYlGn", vmin=-2, vmax=1)
    fig.colorbar(im, ax=ax, label="V(z)")
    styles = ["-", "--", ":", "-."]
    for (name, level), ls in zip(levels.items(), styles):
        if level is None:
            continue
        ax.contour(X, Y, V, levels=[level], colors="k", linestyles=ls, linewidths=1.5)
        ax.plot([], [], "k" + ls, label=f"V = {level:g} ({name})")
    if H is not None:
        ax.contour(X, Y, H, levels=[0.0], colors="tab:purple", linewidths=1.2)
        ax.plot([], [], color="tab:purple", label="h_L = 0")
    road_x = np.linspace(0, 110, 200)
    ax.plot(road_x, 5 + np.clip(6.5 + 11 * (road_x - 60) / 30, 6.5, 17.5), color="gray", lw=2)
    ax.axhline(0.0, color="gray", lw=2)
    hx, hy = float(reference_state[5]), float(reference_state[6])
    ax.plot(hx, hy, "b*", ms=12, label="human")
    ax.set_xlabel("ego x [m]")
    ax.set_ylabel("ego y [m]")
    ax.set_title(f"x–y slice (v={float(reference_state[2]):.0f} m/s, ψ={float(reference_state[3]):.2f})")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_belief_trajectory(states: np.ndarray, dt_s: float, class_threshold: float, path: Path,
                           *, title: str = "") -> Path:
    """b(class = ped) along one closed-loop trajectory with the threshold ε_class (paper Fig. 2, right)."""
    t = np.arange(states.shape[0]) * dt_s
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    ax = axes[0]
    ax.plot(t, states[:, 7], label="b(ped)")
    ax.axhline(class_threshold, color="r", ls="--", lw=1)
    ax.axhline(1 - class_threshold, color="r", ls="--", lw=1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("belief")
    ax.set_title(title or "belief trajectory")
    ax.legend(fontsize=8)
    ax = axes[1]
    ax.plot(states[:, 0], states[:, 1], "-", label="ego (rear axle)")
    ax.plot(states[:, 5], states[:, 6], "-", label="human")
    ax.plot(states[0, 0], states[0, 1], "ko", ms=4)
    ax.plot(states[0, 5], states[0, 6], "ko", ms=4)
    road_x = np.linspace(0, 120, 200)
    ax.plot(road_x, 5 + np.clip(6.5 + 11 * (road_x - 60) / 30, 6.5, 17.5), color="gray", lw=2)
    ax.axhline(0.0, color="gray", lw=2)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("paths")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path

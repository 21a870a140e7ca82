"""How a scenario is drawn: the declared presentation spec the study's figures read (no numerics change).

    presentation = Presentation(
        reference_state=(0.0, 4.0, 15.0, ...),        # the level-set slice's fixed coordinates (n_z)
        axes=(0, 1), axis_labels=("ego x [m]", "ego y [m]"),
        extent=((0.0, 110.0), (-1.0, 23.0)),          # the slice's window on its two axes
        boundaries={"road edges": road_edges},        # CasADi Functions z -> scalar(s): their zero sets are drawn
        markers={"human": (5, 6)},                    # points of the reference state, drawn on the slice
        paths={"ego": (0, 1), "human": (5, 6)},       # the trajectory figure's curves (coordinates of z_t)
        belief_index=7,                               # the belief coordinate traced over time
    )
    declaration = ScenarioDeclaration(..., presentation=presentation)

Every field is optional; :func:`resolve_presentation` fills what is left out from the declaration (see
:class:`Presentation` for each rule). The presentation is not hashed by
:meth:`~toolbox.scenarios.declaration.ScenarioDeclaration.fingerprint`: it changes figures only, never a
certificate, a cached stage or a bundle.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["Presentation", "resolve_presentation", "check_presentation", "margin_part_boundaries",
           "DEFAULT_SEED", "DEFAULT_DRAWS", "DEFAULT_ROLLOUTS"]

DEFAULT_SEED = 0
"""The seed of the P_0 draws a default reference state and window are computed from."""

DEFAULT_DRAWS = 1024
"""How many raw P_0 draws (before rejection on g) a default reference state and window are computed from."""

DEFAULT_ROLLOUTS = 64
"""How many accepted P_0 draws the default window follows under π_task for T steps."""

_SCAN_POINTS = 801  # points of the line on which a default window looks for a boundary's zeros

_WINDOW_PADDING = 0.05  # a default window is the draws' range widened by this share of it on each side


@dataclass(frozen=True, eq=False)
class Presentation:
    """What the study's figures draw for a scenario; every field None is derived (:func:`resolve_presentation`).

    Attributes:
        reference_state: the state whose coordinates the level-set slice keeps fixed, n_z floats. Default: the
            mean of the P_0 draws that g accepts (:data:`DEFAULT_DRAWS` raw draws, seed :data:`DEFAULT_SEED`);
            a mean of beliefs is a belief.
        axes: the two coordinates of z the slice varies, (i, j). Default: the first two coordinates of the
            layout's ``"ego"`` part, or, when the ego part is 1-D, its coordinate against the opponent's first.
        axis_labels: the two axes' labels. Default: the state names of those coordinates (the ego and opponent
            systems' ``state_names``), else ``"z[i]"``.
        extent: the slice's window, ((low_i, high_i), (low_j, high_j)). Default, on each axis: the range of
            the accepted P_0 draws and of where π_task takes the first :data:`DEFAULT_ROLLOUTS` of them in T
            steps with the opponent at the centre of D; then out to the nearest zero of each boundary on either
            side, on the line through the reference state along that axis (searched up to twice the range
            beyond it); then widened by 5 % of the range on each side (±1 when the range is a point).
        boundaries: name -> CasADi Function of z (n_z) with one or more scalar outputs; the zero level set of
            every output is drawn on the slice (and on the trajectory figure, see ``path_boundaries``).
            Default: g's declared parts (the margin's outputs after the first, one boundary each), or g itself
            when the margin has one output (:func:`margin_part_boundaries`).
        path_boundaries: the names of ``boundaries`` also drawn on the trajectory figure's path panel, there
            evaluated at the trajectory's initial state (so a boundary that moves with an agent, e.g. a
            collision disc, is better left out). Default: every boundary that reads only the ego part's
            coordinates and the two axes.
        markers: label -> (i, j), a point (z[i], z[j]) of the reference state drawn on the slice (e.g. the
            opponent's position). Default: the opponent's first two coordinates when the ego and opponent parts
            are both at least 2-D and ``axes`` are the ego's first two, else none.
        paths: label -> (i, j), one curve (z_t[i], z_t[j]) per entry on the trajectory figure's path panel, in
            the plane of ``axes``. Default: the ego's and the opponent's first two coordinates when both parts
            are at least 2-D, else one curve on ``axes``.
        path_axis_labels: the path panel's axis labels. Default: ``axis_labels``.
        title: the slice's title. Default: ``"A–B slice"`` and the reference values of the ego's and the
            opponent's other coordinates (those not on the axes or in ``markers``).
        belief_index: the coordinate of z (inside the layout's ``"belief"`` part) traced over time. Default:
            the belief part's first coordinate.
        belief_label: its label. Default: ``"b(MEMBER)"``, the hypotheses' member name of that coordinate.
        belief_thresholds: the levels drawn beside it. Default: its family's plausibility threshold ε, and
            1 − ε when the family has two members (above it the other member is pruned).
        belief_reference: the uninformed value (1 / the family's size by default); the trajectory plotted is
            the one whose traced belief stays closest to it on average (the deceptive kind).
        horizon: steps of the plotted trajectory. Default: the declaration's T.

    Raises:
        ValueError: a field of the wrong kind (its sizes are checked against the state by
            :func:`check_presentation`, which the declaration calls).
    """

    reference_state: tuple[float, ...] | None = None
    axes: tuple[int, int] | None = None
    axis_labels: tuple[str, str] | None = None
    extent: tuple[tuple[float, float], tuple[float, float]] | None = None
    boundaries: Mapping[str, ca.Function] | None = None
    path_boundaries: tuple[str, ...] | None = None
    markers: Mapping[str, tuple[int, int]] | None = None
    paths: Mapping[str, tuple[int, int]] | None = None
    path_axis_labels: tuple[str, str] | None = None
    title: str | None = None
    belief_index: int | None = None
    belief_label: str | None = None
    belief_thresholds: tuple[float, ...] | None = None
    belief_reference: float | None = None
    horizon: int | None = None

    def __post_init__(self) -> None:
        self._check_slice()
        self._check_drawn()
        self._check_labels()

    def _check_slice(self) -> None:
        """The slice: its reference state, axes, labels and window."""
        if self.reference_state is not None:
            state = np.asarray(self.reference_state, dtype=np.float64)
            if state.ndim != 1 or not np.isfinite(state).all():
                raise ValueError(f"presentation reference_state must be a finite 1-D sequence of floats, got "
                                 f"{self.reference_state!r}")
            object.__setattr__(self, "reference_state", tuple(float(v) for v in state))
        if self.axes is not None:
            object.__setattr__(self, "axes", _index_pair("axes", self.axes))
            if self.axes[0] == self.axes[1]:
                raise ValueError(f"presentation axes must be two distinct coordinates, got {self.axes}")
        for field in ("axis_labels", "path_axis_labels"):
            labels = getattr(self, field)
            if labels is not None:
                if (not isinstance(labels, (tuple, list)) or len(labels) != 2
                        or not all(isinstance(s, str) for s in labels)):
                    raise ValueError(f"presentation {field} must be two strings, got {labels!r}")
                object.__setattr__(self, field, tuple(labels))
        if self.extent is not None:
            object.__setattr__(self, "extent", _extent(self.extent))

    def _check_drawn(self) -> None:
        """What is drawn on it: boundaries, markers and paths."""
        if self.boundaries is not None:
            if not isinstance(self.boundaries, Mapping):
                raise ValueError(f"presentation boundaries must be a mapping name -> casadi.Function, got "
                                 f"{type(self.boundaries).__name__}")
            for name, function in self.boundaries.items():
                if not isinstance(name, str) or not isinstance(function, ca.Function):
                    raise ValueError(f"presentation boundaries[{name!r}] must be a casadi.Function of z, got "
                                     f"{type(function).__name__}")
            object.__setattr__(self, "boundaries", dict(self.boundaries))
        if self.path_boundaries is not None:
            names = tuple(self.path_boundaries)
            if not all(isinstance(n, str) for n in names):
                raise ValueError(f"presentation path_boundaries must be boundary names, got {self.path_boundaries!r}")
            if self.boundaries is not None and not set(names) <= set(self.boundaries):
                raise ValueError(f"presentation path_boundaries {sorted(set(names) - set(self.boundaries))} are "
                                 f"not boundaries; expected names among {sorted(self.boundaries)}")
            object.__setattr__(self, "path_boundaries", names)
        for field in ("markers", "paths"):
            value = getattr(self, field)
            if value is None:
                continue
            if not isinstance(value, Mapping):
                raise ValueError(f"presentation {field} must be a mapping label -> (i, j), got {type(value).__name__}")
            object.__setattr__(self, field, {str(k): _index_pair(f"{field}[{k!r}]", v) for k, v in value.items()})

    def _check_labels(self) -> None:
        """The title, the traced belief and the horizon."""
        if self.title is not None and not isinstance(self.title, str):
            raise ValueError(f"presentation title must be a string, got {self.title!r}")
        if self.belief_index is not None:
            object.__setattr__(self, "belief_index", _index("belief_index", self.belief_index))
        if self.belief_label is not None and not isinstance(self.belief_label, str):
            raise ValueError(f"presentation belief_label must be a string, got {self.belief_label!r}")
        if self.belief_thresholds is not None:
            levels = tuple(self.belief_thresholds) if isinstance(self.belief_thresholds, (tuple, list)) else None
            if levels is None or not all(_probability(v) for v in levels):
                raise ValueError(f"presentation belief_thresholds must be probabilities in [0, 1], got "
                                 f"{self.belief_thresholds!r}")
            object.__setattr__(self, "belief_thresholds", tuple(float(v) for v in levels))
        if self.belief_reference is not None:
            if not _probability(self.belief_reference):
                raise ValueError(f"presentation belief_reference must be a probability in [0, 1], got "
                                 f"{self.belief_reference!r}")
            object.__setattr__(self, "belief_reference", float(self.belief_reference))
        if self.horizon is not None:
            if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon <= 0:
                raise ValueError(f"presentation horizon must be a positive integer, got {self.horizon!r}")
            object.__setattr__(self, "horizon", int(self.horizon))

    def slice_states(self, first: np.ndarray, second: np.ndarray) -> np.ndarray:
        """The reference state with its two ``axes`` set to ``first`` and ``second`` (equal shapes):
        ``(first.size, n_z)`` float64 states, row-major over the inputs."""
        if self.reference_state is None or self.axes is None:
            raise ValueError("slice_states needs a reference_state and axes (resolve the presentation first)")
        first, second = np.asarray(first, dtype=np.float64), np.asarray(second, dtype=np.float64)
        if first.shape != second.shape:
            raise ValueError(f"first and second must have equal shapes, got {first.shape} and {second.shape}")
        states = np.tile(np.asarray(self.reference_state), (first.size, 1))
        states[:, self.axes[0]] = first.ravel()
        states[:, self.axes[1]] = second.ravel()
        return states

    def boundary_values(self, name: str, states: np.ndarray) -> list[np.ndarray]:
        """Every output of ``boundaries[name]`` at ``states`` (B, n_z), float64: one (B,) array per output.

        Raises:
            ValueError: an unknown name, or states of the wrong width.
        """
        if self.boundaries is None or name not in self.boundaries:
            known = [] if self.boundaries is None else sorted(self.boundaries)
            raise ValueError(f"unknown boundary {name!r}; expected one of {known}")
        function = self.boundaries[name]
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != function.size1_in(0):
            raise ValueError(f"states must have shape (batch, {function.size1_in(0)}), got {states.shape}")
        results = function.map(states.shape[0]).call([ca.DM(states.T)])
        return [np.asarray(r, dtype=np.float64).reshape(-1) for r in results]


def _probability(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and 0.0 <= value <= 1.0


def _index(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"presentation {name} must be a nonnegative integer coordinate of z, got {value!r}")
    return int(value)


def _index_pair(name: str, value: Any) -> tuple[int, int]:
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ValueError(f"presentation {name} must be two coordinates (i, j) of z, got {value!r}")
    return _index(name, value[0]), _index(name, value[1])


def _extent(value: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    try:
        (a, b), (c, d) = value
        pairs = ((float(a), float(b)), (float(c), float(d)))
    except (TypeError, ValueError):
        raise ValueError(f"presentation extent must be ((low, high), (low, high)), got {value!r}") from None
    for low, high in pairs:
        if not (math.isfinite(low) and math.isfinite(high) and low < high):
            raise ValueError(f"presentation extent must hold finite increasing pairs, got {value!r}")
    return pairs


def check_presentation(presentation: Presentation | None, state_dim: int) -> Presentation | None:
    """``presentation`` checked against a state of size ``state_dim`` (None passes).

    Raises:
        ValueError: not a :class:`Presentation`, a reference state of another size, a coordinate outside
            [0, n_z), or a boundary that is not a Function of one input of size n_z with scalar outputs.
    """
    if presentation is None:
        return None
    if not isinstance(presentation, Presentation):
        raise ValueError(f"presentation must be a Presentation or None, got {type(presentation).__name__}")
    p = presentation
    if p.reference_state is not None and len(p.reference_state) != state_dim:
        raise ValueError(f"presentation reference_state must have {state_dim} entries (n_z), got "
                         f"{len(p.reference_state)}")
    coordinates = {"axes": p.axes or (), "belief_index": () if p.belief_index is None else (p.belief_index,)}
    for field in ("markers", "paths"):
        for label, pair in (getattr(p, field) or {}).items():
            coordinates[f"{field}[{label!r}]"] = pair
    for name, indices in coordinates.items():
        if any(i >= state_dim for i in indices):
            raise ValueError(f"presentation {name} must be coordinates of z in [0, {state_dim}), got {indices}")
    for name, function in (p.boundaries or {}).items():
        if function.n_in() != 1 or function.size1_in(0) != state_dim or function.size2_in(0) != 1:
            raise ValueError(f"presentation boundaries[{name!r}] must be a Function of one input z of size "
                             f"{state_dim}, got inputs {[function.size_in(i) for i in range(function.n_in())]}")
        if function.n_out() < 1 or any(function.numel_out(i) != 1 for i in range(function.n_out())):
            raise ValueError(f"presentation boundaries[{name!r}] must have scalar outputs (each drawn at 0), got "
                             f"{[function.size_out(i) for i in range(function.n_out())]}")
    return presentation


def margin_part_boundaries(margin: ca.Function) -> dict[str, ca.Function]:
    """g's declared parts as boundaries: one Function z -> part per margin output after the first (g), by
    output name; g itself when the margin has one output."""
    z = ca.SX.sym("z", margin.size1_in(0))
    values = margin.call([z])
    names = margin.name_out()
    chosen = range(1, len(values)) if len(values) > 1 else range(1)
    return {names[k]: ca.Function(names[k], [z], [values[k]], ["z"], [names[k]]) for k in chosen
            if margin.numel_out(k) == 1}


def _parts(declaration) -> tuple[slice, slice, slice]:
    """The ego, opponent and belief slices: the declared layout's, else the system's order (x_e, x_o, b)."""
    layout = declaration.layout
    if layout is not None:
        return layout["ego"], layout["opponent"], layout["belief"]
    system = declaration.system
    n_e, n_p = int(system.ego.state_dim), int(system.physical_dim)
    return slice(0, n_e), slice(n_e, n_p), slice(n_p, n_p + int(system.hypotheses.belief_dim))


def _state_names(declaration, ego: slice, opponent: slice) -> dict[int, str]:
    names: dict[int, str] = {}
    for part, system in ((ego, declaration.system.ego), (opponent, declaration.system.opponent)):
        state_names = tuple(getattr(system, "state_names", ()))
        for k, i in enumerate(range(part.start, part.stop)):
            if k < len(state_names):
                names[i] = state_names[k]
    return names


def _accepted_prior_draws(declaration) -> np.ndarray:
    """The raw P_0 draws (seed :data:`DEFAULT_SEED`) that g accepts (g ≥ 0); all of them if g accepts none."""
    states, _ = declaration.draw_prior(DEFAULT_DRAWS, np.random.default_rng(DEFAULT_SEED))
    states = np.asarray(states, dtype=np.float64)
    (g,) = declaration.margin.map(states.shape[0]).call([ca.DM(states.T)])[:1]
    keep = np.asarray(g, dtype=np.float64).reshape(-1) >= 0.0
    return states[keep] if keep.any() else states


def _task_rollout(declaration, states: np.ndarray) -> np.ndarray:
    """Every state (T + 1, B, n_z) of ``states`` under π_task for T steps, the opponent at the centre of D
    (non-finite states dropped later)."""
    system, n = declaration.system, states.shape[0]
    centre = 0.5 * (np.asarray(system.opponent.control_low, dtype=np.float64)
                    + np.asarray(system.opponent.control_high, dtype=np.float64))
    step, task = system.joint_step().map(n), declaration.task_policy.map(n)
    u_o = ca.DM(np.tile(centre[:, None], (1, n)))
    z = ca.DM(states.T)
    visited = [states]
    for _ in range(int(declaration.horizon)):
        (u_e,) = task.call([z])[:1]
        (z,) = step.call([z, u_e, u_o])[:1]
        visited.append(np.asarray(z, dtype=np.float64).T)
    return np.stack(visited)


def _zeros_beyond(boundaries: Mapping[str, ca.Function], reference: np.ndarray, axis: int, low: float,
                  high: float) -> list[float]:
    """The zeros of the boundaries' outputs on the line through ``reference`` along ``axis`` nearest to
    [low, high] on either side, searched up to twice its width beyond it."""
    width = high - low
    line = np.linspace(low - 2.0 * width, high + 2.0 * width, _SCAN_POINTS)
    states = np.tile(reference, (line.size, 1))
    states[:, axis] = line
    found: list[float] = []
    for function in boundaries.values():
        for values in function.map(line.size).call([ca.DM(states.T)]):
            v = np.asarray(values, dtype=np.float64).reshape(-1)
            change = np.nonzero(np.isfinite(v[:-1]) & np.isfinite(v[1:]) & (np.sign(v[:-1]) * np.sign(v[1:]) < 0))[0]
            zeros = 0.5 * (line[change] + line[change + 1])
            below, above = zeros[zeros < low], zeros[zeros > high]
            found += ([float(below.max())] if below.size else []) + ([float(above.min())] if above.size else [])
    return found


def _window(values: np.ndarray) -> tuple[float, float]:
    values = values[np.isfinite(values)]
    low, high = float(values.min()), float(values.max())
    if not high > low:
        return low - 1.0, high + 1.0
    return low, high


def _padded(low: float, high: float) -> tuple[float, float]:
    pad = _WINDOW_PADDING * (high - low)
    return low - pad, high + pad


def _default_extent(declaration, draws: np.ndarray, axes: tuple[int, int], reference: np.ndarray,
                    boundaries: Mapping[str, ca.Function]) -> tuple[tuple[float, float], ...]:
    visited = _task_rollout(declaration, draws[:DEFAULT_ROLLOUTS]).reshape(-1, draws.shape[1])
    extent = []
    for axis in axes:
        low, high = _window(np.concatenate([draws[:, axis], visited[:, axis]]))
        zeros = _zeros_beyond(boundaries, reference, axis, low, high)
        extent.append(_padded(min([low] + zeros), max([high] + zeros)))
    return tuple(extent)


def _reads(function: ca.Function, state_dim: int) -> set[int]:
    """The coordinates of z that ``function`` depends on (structurally)."""
    read: set[int] = set()
    for k in range(function.n_out()):
        sparsity = function.sparsity_jac(0, k)
        read |= {int(c) for c in np.nonzero(np.asarray(ca.DM(sparsity, 1)).sum(axis=0))[0]}
    return {i for i in read if i < state_dim}


def resolve_presentation(declaration) -> Presentation:
    """The declaration's presentation with every field left out filled by its default (see :class:`Presentation`).

    Args:
        declaration: a :class:`~toolbox.scenarios.declaration.ScenarioDeclaration`.

    Raises:
        ValueError: the declared presentation does not fit the state (:func:`check_presentation`), or the
            belief index is outside the layout's belief part.
    """
    n_z = int(declaration.state_dim)
    declared = check_presentation(getattr(declaration, "presentation", None), n_z) or Presentation()
    ego, opponent, belief = _parts(declaration)
    n_ego, n_opp = ego.stop - ego.start, opponent.stop - opponent.start
    planar = n_ego >= 2 and n_opp >= 2
    values: dict[str, Any] = {}
    draws = None
    if declared.reference_state is None or declared.extent is None:
        draws = _accepted_prior_draws(declaration)
    values["reference_state"] = (declared.reference_state if declared.reference_state is not None
                                 else tuple(float(v) for v in draws.mean(axis=0)))  # type: ignore[union-attr]
    axes = declared.axes or ((ego.start, ego.start + 1) if n_ego >= 2 else (ego.start, opponent.start))
    values["axes"] = axes
    names = _state_names(declaration, ego, opponent)
    values["axis_labels"] = declared.axis_labels or tuple(names.get(i, f"z[{i}]") for i in axes)
    values["path_axis_labels"] = declared.path_axis_labels or values["axis_labels"]
    boundaries = declared.boundaries if declared.boundaries is not None else margin_part_boundaries(declaration.margin)
    values["boundaries"] = boundaries
    values["extent"] = declared.extent or _default_extent(declaration, draws, axes,  # type: ignore[arg-type]
                                                          np.asarray(values["reference_state"]), boundaries)
    ego_axes = axes == (ego.start, ego.start + 1)
    if declared.paths is not None:
        paths = declared.paths
    elif planar and ego_axes:
        paths = {"ego": axes, "opponent": (opponent.start, opponent.start + 1)}
    else:
        paths = {"trajectory": axes}
    values["paths"] = paths
    if declared.path_boundaries is not None:
        values["path_boundaries"] = declared.path_boundaries
    else:  # the boundaries that do not move with the opponent or the belief
        still = set(range(ego.start, ego.stop)) | set(axes)
        values["path_boundaries"] = tuple(n for n, f in boundaries.items() if _reads(f, n_z) <= still)
    if declared.markers is not None:
        values["markers"] = declared.markers
    else:
        values["markers"] = {"opponent": (opponent.start, opponent.start + 1)} if planar and ego_axes else {}
    reference = values["reference_state"]
    if declared.title is not None:
        values["title"] = declared.title
    else:
        shown = set(axes) | {i for pair in values["markers"].values() for i in pair}
        others = [f"{names.get(i, f'z[{i}]')}={reference[i]:.3g}"
                  for i in [*range(ego.start, ego.stop), *range(opponent.start, opponent.stop)] if i not in shown]
        labels = values["axis_labels"]
        values["title"] = f"{labels[0]}–{labels[1]} slice" + (f" ({', '.join(others)})" if others else "")
    values.update(_belief_defaults(declaration, declared, belief))
    values["horizon"] = declared.horizon or int(declaration.horizon)
    return check_presentation(dataclasses.replace(declared, **values), n_z)  # type: ignore[return-value]


def _belief_defaults(declaration, declared: Presentation, belief: slice) -> dict[str, Any]:
    """The traced belief's index, label, thresholds and reference line: declared, else the belief part's first
    coordinate, with its family's ε (and 1 − ε for two members) and the uniform belief."""
    out: dict[str, Any] = {}
    index = declared.belief_index if declared.belief_index is not None else belief.start
    if not belief.start <= index < belief.stop:
        raise ValueError(f"presentation belief_index must lie in the belief part [{belief.start}, {belief.stop}), "
                         f"got {index}")
    hypotheses = declaration.system.hypotheses
    offset, family = index - belief.start, 0
    while offset >= hypotheses.family_sizes[family]:
        offset -= hypotheses.family_sizes[family]
        family += 1
    out["belief_index"] = index
    out["belief_label"] = declared.belief_label or f"b({hypotheses.member_names[family][offset]})"
    epsilon = float(hypotheses.thresholds[family])
    out["belief_thresholds"] = (declared.belief_thresholds if declared.belief_thresholds is not None
                                   else (epsilon, 1.0 - epsilon) if hypotheses.family_sizes[family] == 2
                                   else (epsilon,))
    out["belief_reference"] = (declared.belief_reference if declared.belief_reference is not None
                                  else 1.0 / hypotheses.family_sizes[family])
    return out

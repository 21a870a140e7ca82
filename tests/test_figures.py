"""The study's figures read the scenario's presentation: the slice's state, axes and window, the drawn boundaries
(the zero sets of the declared Functions), the traced belief and the horizon (issue 20 §6)."""

import dataclasses
import json

import casadi as ca
import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from toolbox import scenarios  # noqa: E402
from toolbox.belief.hypotheses import BoxTypeHypotheses  # noqa: E402
from toolbox.dynamics.joint import InteractionSystem  # noqa: E402
from toolbox.dynamics.particle import velocity_particle  # noqa: E402
from toolbox.scenarios import DeclaredScenario, ScenarioDeclaration  # noqa: E402
from toolbox.scenarios.presentation import Presentation, resolve_presentation  # noqa: E402
from toolbox.scenarios.vehicle_pedestrian_model import NARROW_PARAMETERS  # noqa: E402
from toolbox.study import figures  # noqa: E402


def drawn_slice(sc, presentation=None, resolution=120):
    """The boundary lines draw_level_set_slice put on a fresh Axes, read back from the Axes by their gid."""
    presentation = presentation or resolve_presentation(sc.declaration)
    fig, ax = plt.subplots()
    value = lambda z: sc.margin(z, check=False)  # noqa: E731  (any V: the boundaries do not depend on it)
    _, returned = figures.draw_level_set_slice(ax, sc, value, None, {"δ": 0.0}, presentation, resolution=resolution)
    on_axes: dict[str, list[np.ndarray]] = {}
    for line in ax.get_lines():
        gid = line.get_gid() or ""
        if gid.startswith("boundary:"):
            on_axes.setdefault(gid[len("boundary:"):], []).append(np.asarray(line.get_xydata()))
    plt.close(fig)
    assert {k: len(v) for k, v in on_axes.items()} == {k: len(v) for k, v in returned.items()}
    return on_axes


def road_edges(sc):
    lines = drawn_slice(sc)["road edges"]
    assert len(lines) == 2, [line[:3] for line in lines]
    right, left = sorted(lines, key=lambda line: line[:, 1].mean())
    return right, left


def left_edge_at(left, x):
    order = np.argsort(left[:, 0])
    return float(np.interp(x, left[order, 0], left[order, 1]))


# ---- the two vehicle-pedestrian variants: the drawn road is the declared one -----------------------------------
def test_narrow_variant_draws_its_straight_road_at_its_declared_width():
    sc = scenarios.get("vehicle_pedestrian_narrow")
    width = NARROW_PARAMETERS.road_width_end_m
    assert NARROW_PARAMETERS.road_width_start_m == width == 11.5
    right, left = road_edges(sc)
    (x0, x1), (y0, y1) = resolve_presentation(sc.declaration).extent
    for edge, y in ((right, 0.0), (left, width)):
        assert np.allclose(edge[:, 1], y, atol=1e-9), (y, edge[:, 1].min(), edge[:, 1].max())
        assert edge[:, 0].min() == pytest.approx(x0) and edge[:, 0].max() == pytest.approx(x1)  # across the window
    assert y1 < NARROW_PARAMETERS.road_width_end_m + 1.0  # the window fits the narrow road, not the paper's


def test_paper_scenario_draws_its_widening_road_as_before():
    """The paper's left edge is 5 + clip(6.5 + 11 (x − 60)/30, 6.5, 17.5) (the formula the figure hard-coded)."""
    sc = scenarios.get("vehicle_pedestrian")
    right, left = road_edges(sc)
    assert np.allclose(right[:, 1], 0.0, atol=1e-9)
    for x in (10.0, 59.0, 65.0, 75.0, 89.0, 100.0):
        expected = 5 + np.clip(6.5 + 11 * (x - 60) / 30, 6.5, 17.5)
        assert left_edge_at(left, x) == pytest.approx(expected, abs=0.05), x
    p = resolve_presentation(sc.declaration)
    assert p.reference_state == (0.0, 4.0, 15.0, 0.0, 0.0, 85.0, 10.0, 0.5, 0.5) + (1.0 / 9,) * 9
    assert p.extent == ((0.0, 110.0), (-1.0, 23.0)) and p.axes == (0, 1) and p.markers == {"human": (5, 6)}
    assert (p.belief_index, p.belief_label, p.belief_thresholds, p.belief_reference, p.horizon) == \
        (7, "b(ped)", (0.2, 0.8), 0.5, 100)


def test_the_presentation_is_part_of_the_declaration_and_not_of_its_fingerprint():
    sc = scenarios.get("vehicle_pedestrian_narrow")
    declaration = sc.declaration
    assert declaration.presentation is sc.presentation
    assert DeclaredScenario(declaration).declaration.presentation is sc.presentation
    bare = dataclasses.replace(declaration, presentation=None)
    assert bare.fingerprint() == declaration.fingerprint()  # figures only: no cache or bundle is invalidated
    assert resolve_presentation(bare).boundaries.keys() == {"g_road", "g_col", "g_yaw"}  # the default: g's parts


# ---- the corridor: 4-D, 1-D ego and opponent parts, no declared presentation ----------------------------------
def test_corridor_default_presentation_draws_g_on_the_ego_opponent_plane():
    sc = scenarios.get("corridor")
    p = resolve_presentation(sc.declaration)
    assert p.axes == (0, 1) and p.axis_labels == ("x_e", "x_o") and list(p.boundaries) == ["g"]
    assert len(p.reference_state) == 4 and sum(p.reference_state[2:]) == pytest.approx(1.0)
    assert (p.belief_index, p.belief_label, p.belief_reference, p.horizon) == (2, "b(calm)", 0.5, sc.horizon)
    lines = drawn_slice(sc)["g"]
    assert len(lines) == 2
    gaps = sorted(float(np.mean(line[:, 0] - line[:, 1])) for line in lines)
    for line in lines:  # g = 1 − |x_e − x_o| = 0: the two lines x_e − x_o = ±1
        assert np.allclose(np.abs(line[:, 0] - line[:, 1]), 1.0, atol=1e-6)
    assert gaps == pytest.approx([-1.0, 1.0], abs=1e-6)


def test_corridor_study_writes_its_figures_from_the_presentation(tmp_path):
    """`toolbox study --scenario corridor`: 4-D, no physical baseline, its own horizon in the table."""
    from toolbox.study.case_study import StudySettings, run_study

    settings = StudySettings(n=40, confidence=1e-3, levels=(0.1, 0.3), rejection_samples=200, shard_size=40,
                             workers=0, scenario="corridor", baseline_max_steps=1, comparison_n=20)
    logged = []
    result = run_study(settings, tmp_path, progress=False, log=logged.append)
    # the corridor has no physical baseline: the comparison reports BeliefSF alone and says why
    assert list(result.comparison["filters"]) == ["BeliefSF"] and result.comparison["filters"]["BeliefSF"]["all"]["n"] == 20
    assert any("no physical baseline (physical_value, physical_fallback)" in line for line in logged)
    names = sorted(p.split("/")[-1] for p in result.figures)
    assert names == ["belief_trajectory.png", "coverage_vs_delta.png", "level_set_slices.png", "rejection_vs_delta.png"]
    assert all((tmp_path / n).stat().st_size > 10_000 for n in names)
    assert f"T = {scenarios.get('corridor').horizon}, filter" in result.table()
    assert json.loads((tmp_path / "study.json").read_text())["figures"] == result.figures


# ---- a small declared system of another shape: a planar crossing with a round obstacle -------------------------
OBSTACLE, RADIUS, SEPARATION = (5.0, 0.0), 2.0, 1.0


def crossing_declaration(presentation=None):
    """7-D: a planar ego (x_e, y_e), a planar opponent, one family of three types; g = min(obstacle, collision)."""
    ego = dataclasses.replace(velocity_particle(velocity_low_mps=(-1.0, -1.0), velocity_high_mps=(1.0, 1.0)),
                              state_names=("x_e", "y_e"), control_names=("u_x", "u_y"))
    opponent = dataclasses.replace(velocity_particle(velocity_low_mps=(-1.0, -1.0), velocity_high_mps=(1.0, 1.0)),
                                   state_names=("x_o", "y_o"), control_names=("v_x", "v_y"))
    x = ca.SX.sym("x", 4)
    low = ca.SX(ca.DM([[-0.2, -0.2], [-1.0, -1.0], [0.0, 0.0]]))
    high = ca.SX(ca.DM([[0.2, 0.2], [1.0, 1.0], [0.0, 0.0]]))
    hypotheses = BoxTypeHypotheses(family_names=("kind",), member_names=(("slow", "fast", "still"),),
                                   type_box=ca.Function("type_box", [x], [low, high], ["x"], ["low", "high"]),
                                   likelihood_sigma=1.0, thresholds=(0.1,), belief_floor=1e-6)
    system = InteractionSystem(ego=ego, opponent=opponent, hypotheses=hypotheses)
    z = ca.SX.sym("z", 7)
    g_obstacle = ca.sqrt((z[0] - OBSTACLE[0]) ** 2 + (z[1] - OBSTACLE[1]) ** 2) - RADIUS
    g_col = ca.sqrt((z[0] - z[2]) ** 2 + (z[1] - z[3]) ** 2) - SEPARATION
    margin = ca.Function("margin", [z], [ca.fmin(g_obstacle, g_col), g_obstacle, g_col], ["z"],
                         ["g", "g_obstacle", "g_col"])
    task = ca.Function("task", [z], [ca.vertcat(1.0, 0.0)], ["z"], ["u_e"])

    def draw_prior(n, rng):
        ego_xy = np.column_stack([rng.uniform(0.0, 10.0, n), rng.uniform(-4.0, 4.0, n)])
        opponent_xy = np.column_stack([rng.uniform(6.0, 9.0, n), rng.uniform(2.0, 4.0, n)])
        b = rng.dirichlet(np.ones(3), n)
        return np.column_stack([ego_xy, opponent_xy, b]), rng.integers(0, 3, n)

    def task_completed(states):
        return states[..., 0] >= 10.0

    return ScenarioDeclaration(name="crossing", system=system, margin=margin, task_policy=task,
                               draw_prior=draw_prior, horizon=30, task_completed=task_completed,
                               layout={"ego": slice(0, 2), "opponent": slice(2, 4), "belief": slice(4, 7)},
                               presentation=presentation)


def test_a_declared_system_without_presentation_shows_its_own_geometry():
    sc = DeclaredScenario(crossing_declaration())
    p = resolve_presentation(sc.declaration)
    assert p.axes == (0, 1) and p.axis_labels == ("x_e", "y_e") and list(p.boundaries) == ["g_obstacle", "g_col"]
    assert p.markers == {"opponent": (2, 3)} and p.paths == {"ego": (0, 1), "opponent": (2, 3)}
    assert p.path_boundaries == ("g_obstacle",)  # g_col moves with the opponent
    assert (p.belief_label, p.belief_thresholds, p.belief_reference, p.horizon) == ("b(slow)", (0.1,), 1 / 3, 30)
    lines = drawn_slice(sc, resolution=200)
    obstacle = np.concatenate(lines["g_obstacle"])
    assert np.allclose(np.hypot(obstacle[:, 0] - OBSTACLE[0], obstacle[:, 1] - OBSTACLE[1]), RADIUS, atol=0.02)
    opponent = np.asarray(p.reference_state[2:4])
    collision = np.concatenate(lines["g_col"])
    assert np.allclose(np.hypot(*(collision - opponent).T), SEPARATION, atol=0.02)


def test_a_declared_presentation_replaces_the_defaults_field_by_field():
    z = ca.SX.sym("z", 7)
    wall = ca.Function("wall", [z], [z[1] - 3.0])  # a line y_e = 3, not a part of g
    reference = (0.0, 0.0, 7.0, 3.0, 0.2, 0.3, 0.5)
    declared = Presentation(reference_state=reference, extent=((0.0, 10.0), (-2.0, 5.0)),
                            boundaries={"wall": wall}, belief_index=6, horizon=10)
    sc = DeclaredScenario(crossing_declaration(declared))
    p = resolve_presentation(sc.declaration)
    assert p.reference_state == reference and p.extent == ((0.0, 10.0), (-2.0, 5.0)) and p.horizon == 10
    assert p.belief_label == "b(still)" and p.axes == (0, 1)  # the rest is still derived
    (line,) = drawn_slice(sc)["wall"]
    assert np.allclose(line[:, 1], 3.0) and line[:, 0].min() == 0.0 and line[:, 0].max() == 10.0


def test_the_default_window_covers_the_task_rollouts_and_the_nearest_boundary_zeros():
    """P_0 puts the ego in x ∈ [0, 10], y ∈ [−4, 4]; π_task drives +1 m/s for T = 3 s; a wall at y = 6 lies beyond."""
    z = ca.SX.sym("z", 7)
    wall = ca.Function("wall", [z], [6.0 - z[1]])
    p = resolve_presentation(crossing_declaration(Presentation(boundaries={"wall": wall})))
    (x0, x1), (y0, y1) = p.extent
    assert x0 < 0.0 and 13.0 < x1 < 13.0 + 0.06 * 13.2  # draws and rollouts, padded by 5 %
    assert y0 < -4.0 and 6.0 < y1 < 6.0 + 0.06 * 10.0   # out to the wall, padded by 5 %
    far = ca.Function("far", [z], [40.0 - z[1]])  # beyond twice the range: not searched
    (_, _), (_, y1) = resolve_presentation(crossing_declaration(Presentation(boundaries={"far": far}))).extent
    assert y1 < 5.0


def test_trajectory_figure_draws_the_paths_and_static_boundaries(tmp_path):
    sc = DeclaredScenario(crossing_declaration())
    p = resolve_presentation(sc.declaration)
    states = np.tile(np.asarray(p.reference_state), (5, 1))
    states[:, 0] = np.linspace(0.0, 12.0, 5)
    fig, ax = plt.subplots()
    drawn = figures.draw_paths(ax, states, p)
    plt.close(fig)
    assert list(drawn) == ["g_obstacle"]
    ring = np.concatenate(drawn["g_obstacle"])
    assert np.allclose(np.hypot(ring[:, 0] - OBSTACLE[0], ring[:, 1] - OBSTACLE[1]), RADIUS, atol=0.05)
    out = figures.plot_belief_trajectory(states, sc.dt_s, tmp_path / "trajectory.png", presentation=p)
    assert out.stat().st_size > 10_000
    with pytest.raises(ValueError, match="belief coordinate 4"):
        figures.plot_belief_trajectory(states[:, :3], sc.dt_s, tmp_path / "bad.png", presentation=p)


# ---- bad presentations are refused with the field's name --------------------------------------------------------
def function_of(size, output):
    z = ca.SX.sym("z", size)
    return ca.Function("f", [z], [output(z)])


@pytest.mark.parametrize("fields, match", [
    (dict(reference_state=(0.0,) * 5), "reference_state must have 7 entries"),
    (dict(axes=(0, 9)), r"axes must be coordinates of z in \[0, 7\)"),
    (dict(axes=(1, 1)), "two distinct coordinates"),
    (dict(extent=((0.0, 1.0), (2.0, 2.0))), "extent must hold finite increasing pairs"),
    (dict(boundaries={"bad": function_of(4, lambda z: z[0])}), r"boundaries\['bad'\] must be a Function of one "
                                                               "input z of size 7"),
    (dict(boundaries={"bad": function_of(7, lambda z: z[:2])}), "scalar outputs"),
    (dict(boundaries={}, path_boundaries=("road",)), r"path_boundaries \['road'\] are not boundaries"),
    (dict(markers={"h": (5, 70)}), r"markers\['h'\] must be coordinates"),
    (dict(reference_state=(0.0, float("nan"))), "finite 1-D"),
    (dict(belief_thresholds=(1.5,)), "belief_thresholds must be probabilities"),
    (dict(horizon=0), "horizon must be a positive integer"),
])
def test_bad_presentations_are_refused_naming_the_field(fields, match):
    with pytest.raises(ValueError, match=match):
        crossing_declaration(Presentation(**fields))


def test_a_belief_index_outside_the_belief_part_is_refused():
    with pytest.raises(ValueError, match=r"belief_index must lie in the belief part \[4, 7\)"):
        resolve_presentation(crossing_declaration(Presentation(belief_index=1)))


def test_slice_states_vary_only_the_two_axes():
    p = resolve_presentation(crossing_declaration())
    X, Y, states = figures.slice_grid(p, 3)
    reference = np.asarray(p.reference_state)
    assert states.shape == (9, 7) and np.array_equal(states[:, 0], X.ravel()) and np.array_equal(states[:, 1], Y.ravel())
    assert np.array_equal(states[:, 2:], np.tile(reference[2:], (9, 1)))
    with pytest.raises(ValueError, match="NaN or inf"):
        figures.zero_level_lines(X, Y, np.full(9, np.nan))

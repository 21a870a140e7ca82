"""Issue 12: the scenario contract (capabilities), no global state, one helper each."""

import inspect
import os

import casadi as ca
import numpy as np
import pytest
import torch

import toolbox.scenarios as scenarios
from toolbox.filters import make_fallback, make_filter
from toolbox.filters.maxmin import ego_candidates, task_candidate_index
from toolbox.scenarios.base import InteractionScenario
from toolbox.scenarios.capabilities import (
    CAPABILITIES,
    CustomEgoCandidates,
    FilterNetworks,
    PhysicalBaseline,
    ProvidesNetworks,
    Trainable,
    capabilities_of,
    capability_members,
    missing_members,
    require,
    supports,
)
from toolbox.scenarios.corridor import (
    CorridorFallback,
    CorridorParameters,
    CorridorScenario,
    CorridorValue,
    build_margin,
    build_system,
    build_task_policy,
)

F64 = torch.float64


class BareCorridor(InteractionScenario):
    """The corridor's system with only the base contract: no networks of its own."""

    name = "bare_corridor"

    def __init__(self, **options):
        p = self.parameters = CorridorParameters()
        super().__init__(build_system(p), build_margin(p), build_task_policy(p), horizon=p.horizon_steps, **options)

    def draw_prior(self, n, rng):
        return CorridorScenario.draw_prior(self, n, rng)

    def task_completed(self, states):
        return states[..., 0] >= self.parameters.goal_x_m


@pytest.fixture(scope="module")
def corridor():
    return CorridorScenario(dtype=F64)


@pytest.fixture(scope="module")
def vp():
    return scenarios.get("vehicle_pedestrian")


# ---- 1. capabilities ------------------------------------------------------------------------------
def test_capability_members_are_declared():
    assert capability_members(FilterNetworks) == ("value", "fallback")
    assert capability_members(ProvidesNetworks) == ("value", "fallback", "adversary", "inference_score")
    assert capability_members(PhysicalBaseline) == ("physical_value", "physical_fallback")
    assert set(capability_members(Trainable)) == {"FEATURES", "feature_function", "draw_training_states"}
    assert set(capability_members(CustomEgoCandidates)) == {"ego_action_candidates", "task_candidate_index"}
    with pytest.raises(ValueError, match="capability must be one of"):
        capability_members(int)


def test_capabilities_of_the_registered_scenarios(corridor, vp):
    assert capabilities_of(corridor) == ("filter networks", "networks")
    assert capabilities_of(vp) == tuple(CAPABILITIES)
    assert capabilities_of(BareCorridor()) == ()
    assert missing_members(corridor, PhysicalBaseline) == ("physical_value", "physical_fallback")


def test_checking_a_capability_loads_nothing(tmp_path, monkeypatch):
    """The check is static: a scenario whose artifacts are missing still 'provides' them (as properties)."""
    from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian

    monkeypatch.setenv("TOOLBOX_ARTIFACT_DIR", str(tmp_path))  # empty: any load would fail
    sc = VehiclePedestrian()
    assert supports(sc, ProvidesNetworks) and supports(sc, PhysicalBaseline)
    assert require(sc, ProvidesNetworks) is sc
    assert sc._artifacts == {}


def test_make_filter_physical_on_the_corridor_names_the_missing_capability(corridor):
    with pytest.raises(ValueError, match=r"physical baseline capability \(PhysicalBaseline\).*'corridor'.*"
                                         r"physical_value, physical_fallback"):
        make_filter(corridor, "switch", physical=True)
    with pytest.raises(ValueError, match="PhysicalBaseline"):
        make_fallback(corridor, physical=True)


def test_make_filter_works_for_any_scenario_given_its_networks(corridor):
    bare = BareCorridor(dtype=F64)
    with pytest.raises(ValueError, match=r"filter networks capability \(FilterNetworks\).*no value, fallback"):
        make_filter(bare, "switch")

    class OnlyFilterNetworks(BareCorridor):  # V and π^shield suffice for a filter (no adversary, no h_L)
        value = CorridorValue()
        fallback = CorridorFallback()

    assert make_filter(OnlyFilterNetworks(dtype=F64), "switch").value is OnlyFilterNetworks.value
    flt = make_filter(bare, "switch", level=0.1, value=CorridorValue(), fallback_network=CorridorFallback())
    ref = make_filter(corridor, "switch", level=0.1)
    z = torch.tensor([[0.0, 0.5, 0.7, 0.3], [0.2, -0.6, 0.95, 0.05], [1.0, 0.1, 0.6, 0.4]], dtype=F64)
    u = bare.task_policy(z)
    assert torch.equal(flt.filter(z, u).actions, ref.filter(z, u).actions)
    # physical=True with explicit networks needs no physical baseline either: the bound is D
    phys = make_filter(bare, "qp", physical=True, value=CorridorValue(), fallback_network=CorridorFallback())
    assert phys.bound.describe() == "full opponent box D"
    # an explicit bound is used by the filter and its fallback
    bound = bare.inferred_bound((0.3,))
    flt = make_filter(bare, "switch", value=CorridorValue(), fallback_network=CorridorFallback(), bound=bound)
    assert flt.bound is bound and flt.fallback.bound is bound
    assert make_fallback(bare, fallback="network", fallback_network=CorridorFallback()).describe().startswith(
        "closed-form")


def test_training_needs_the_training_capability(corridor):
    from toolbox.synthesis.value_iteration import ValueIterationSettings, train_value

    with pytest.raises(ValueError, match=r"train_value needs the training capability \(Trainable\).*"
                                         r"feature_function, draw_training_states"):
        train_value(corridor, ValueIterationSettings(), progress=False, log=lambda _: None)


def test_ego_candidates_follow_the_capability(corridor, vp):
    z = torch.tensor([[0.0, 0.5, 0.7, 0.3]], dtype=F64)
    grid = ego_candidates(corridor, z)
    assert grid.shape == (1, 4, 1) and task_candidate_index(corridor, grid.shape[1]) == 3
    zv = vp.sample_initial_states(2, 0).states
    assert ego_candidates(vp, zv).shape == (2, 12, 2)
    assert task_candidate_index(vp, 12) == vp.task_candidate_index == 9


# ---- thresholds by family name -----------------------------------------------------------------------
def test_thresholds_by_family_name(vp, corridor):
    assert vp.inferred_bound({"class": 0.1, "goal": 0.3}).thresholds == (0.1, 0.3)
    assert vp.inferred_bound({"goal": 0.3}).thresholds == (vp.default_thresholds[0], 0.3)
    assert corridor.inferred_bound({}).thresholds == corridor.default_thresholds
    z = vp.sample_initial_states(64, 1).states
    by_name, by_order = {"class": 0.05, "goal": 0.15}, (0.05, 0.15)
    for a, b in zip(vp.opponent_candidates(z, by_name), vp.opponent_candidates(z, by_order)):
        assert torch.equal(a, b)
    assert torch.equal(vp.plausible_types(z, by_name), vp.plausible_types(z, by_order))
    with pytest.raises(ValueError, match=r"unknown hypothesis families \['gaol'\].*\('class', 'goal'\)"):
        vp.inferred_bound({"gaol": 0.2})
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):
        vp.inferred_bound({"class": 1.5})


# ---- 2. no global state ---------------------------------------------------------------------------
def test_compilation_is_a_constructor_option(monkeypatch):
    from toolbox.symbolic.lowering import lower

    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [ca.sin(x)], ["x"], ["y"])
    assert lower(f, compile=True).compiled and not lower(f).compiled
    monkeypatch.delenv("TOOLBOX_COMPILE", raising=False)
    sc = CorridorScenario(compile=True)  # torch.compile is lazy: nothing is compiled until a call
    assert sc.compiled and sc._margin.compiled and sc._joint_step.compiled
    monkeypatch.setenv("TOOLBOX_COMPILE", "1")
    assert not CorridorScenario(compile=False)._margin.compiled  # the option wins over the environment
    default = CorridorScenario()  # None: the environment variable, read once at construction
    assert default.compiled and default._margin.compiled
    monkeypatch.setenv("TOOLBOX_COMPILE", "0")
    assert default.compiled  # not re-read
    assert not CorridorScenario().compiled
    with pytest.raises(ValueError, match="compile must be"):
        CorridorScenario(compile="yes")
    import toolbox.scenarios.base as base

    assert not hasattr(base, "compile_twin")  # nothing patches a lowered Function from outside


def test_osqp_redirects_no_file_descriptor(monkeypatch):
    pytest.importorskip("osqp")
    from toolbox.filters.qp_solvers import QPSolverSettings, solve_projection, solve_projection_osqp

    calls = []
    u_ref = torch.tensor([[0.0, 0.0], [2.0, 2.0]], dtype=F64)
    a = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=F64)
    c = torch.tensor([0.5, -1.0], dtype=F64)
    lo, hi = torch.full((2,), -1.0, dtype=F64), torch.full((2,), 1.0, dtype=F64)
    with monkeypatch.context() as m:  # undone before pytest's own capture touches the descriptors again
        m.setattr(os, "dup", lambda *args: calls.append(("dup", args)) or os.open(os.devnull, os.O_WRONLY))
        m.setattr(os, "dup2", lambda *args: calls.append(("dup2", args)))
        sol = solve_projection_osqp(u_ref, a, c, lo, hi)
        quiet = solve_projection(u_ref, a, c, lo, hi, QPSolverSettings(backend="osqp", polish=False, verbose=False))
    assert calls == []
    assert torch.allclose(sol.u, torch.tensor([[0.5, 0.0], [1.0, 1.0]], dtype=F64), atol=1e-6)
    assert quiet.n_failures == 0
    assert "verbose" in inspect.signature(solve_projection_osqp).parameters


# ---- 3. one helper each ---------------------------------------------------------------------------
def test_one_box_vertex_helper(corridor, vp):
    from toolbox.symbolic.boxes import box_corners, box_vertices_and_centre, box_vertices_and_centre_sx

    assert box_corners(2) == ((False, False), (False, True), (True, False), (True, True))
    low, high = torch.tensor([-1.0, 0.0], dtype=F64), torch.tensor([1.0, 2.0], dtype=F64)
    points = box_vertices_and_centre(low, high)
    assert points.tolist() == [[-1, 0], [-1, 2], [1, 0], [1, 2], [0, 1]]
    lo_sx, hi_sx = ca.SX.sym("lo", 1, 2), ca.SX.sym("hi", 1, 2)  # row vectors, as in the hypotheses
    rows = ca.Function("v", [lo_sx, hi_sx], [ca.vertcat(*box_vertices_and_centre_sx(lo_sx, hi_sx, 2))])
    np.testing.assert_array_equal(np.array(rows(low.numpy(), high.numpy())), points.numpy())
    # D's candidates are the helper's points; Û's candidates use the same order (the symbolic helper)
    d_low, d_high = vp.opponent_control_low.double(), vp.opponent_control_high.double()
    assert torch.equal(vp.full_bound()._points, box_vertices_and_centre(d_low, d_high).to(vp.dtype))
    z = vp.sample_initial_states(3, 2).states
    cands, _ = vp.opponent_candidates(z, compact=False)
    t_low, t_high = vp.type_boxes(z)
    expected = box_vertices_and_centre(t_low, t_high).reshape(3, -1, 2)
    assert torch.equal(cands, expected)


def test_one_casadi_adapter(corridor, vp):
    from toolbox.symbolic.adapters import LoweredModule, SingleOutput, first_output, outputs

    assert isinstance(vp.feature_function("belief_features"), SingleOutput)
    assert isinstance(corridor.value, LoweredModule) and isinstance(corridor.adversary, LoweredModule)
    import toolbox.scenarios.vehicle_pedestrian as vp_module

    assert not hasattr(vp_module, "_SingleOutput")
    x = ca.SX.sym("x", 2)
    twin = SingleOutput(__import__("toolbox.symbolic.lowering", fromlist=["lower"]).lower(
        ca.Function("f", [x], [x[0] * x[1]], ["x"], ["y"])))
    out = twin(torch.tensor([[2.0, 3.0]], dtype=F64))
    assert out.tolist() == [[6.0]]
    lo, hi = twin.interval(torch.tensor([[1.0, 1.0]], dtype=F64), torch.tensor([[2.0, 3.0]], dtype=F64))
    assert lo.tolist() == [[1.0]] and hi.tolist() == [[6.0]]
    t = torch.zeros(1)
    assert outputs(t) == (t,) and first_output((t, t + 1)) is t
    with pytest.raises(TypeError):
        SingleOutput(lambda z: z)


def test_one_module_of_argument_checks():
    import argparse

    from toolbox.checks import check_level, check_nonnegative_int, check_positive_int, positive_int_argument

    assert check_positive_int(np.int64(3), "n") == 3 and check_nonnegative_int(0, "seed") == 0
    for bad in (0, -1, True, np.bool_(True), 1.0, "2", None):
        with pytest.raises(ValueError, match="n must be a positive integer"):
            check_positive_int(bad, "n")
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        check_nonnegative_int(-1, "seed")
    assert check_level(np.float32(0.5)) == 0.5
    for bad in (float("nan"), float("inf"), True, "0.1"):
        with pytest.raises(ValueError, match="level must be a finite number"):
            check_level(bad)
    with pytest.raises(argparse.ArgumentTypeError):
        positive_int_argument("0")
    # the layers use the shared checks, not copies
    import toolbox.cli as cli
    import toolbox.conformal.cli as conformal_cli
    import toolbox.conformal.regions as regions
    import toolbox.filters.switch as switch

    assert switch.check_level is check_level and regions._check_level is check_level
    assert regions._check_positive_int is check_positive_int
    assert cli._positive_int is positive_int_argument and conformal_cli._positive_int is positive_int_argument


def test_one_spawn_pool_helper():
    import toolbox.conformal.cli as conformal_cli
    import toolbox.study.case_study as case_study
    import toolbox.study.quality as quality
    from toolbox.pools import one_torch_thread, spawn_pool

    for module in (conformal_cli, quality, case_study):
        assert not hasattr(module, "_one_thread") and not hasattr(module, "_worker_init")
        assert module.spawn_pool is spawn_pool
    pool = spawn_pool(1)  # no process starts before the first submit
    try:
        assert pool._mp_context.get_start_method() == "spawn" and pool._initializer is one_torch_thread
    finally:
        pool.shutdown()
    with pytest.raises(ValueError, match="workers must be a positive integer"):
        spawn_pool(0)


def test_a_scenario_is_one_frozen_declaration(corridor, vp):
    """Every scenario has a frozen declaration (dynamics and hypotheses, g, π_task, P_0, T, completion), and a
    scenario built from it computes what the original does, down to the certificate."""
    import dataclasses

    from toolbox.conformal.verify import verify
    from toolbox.scenarios import DeclaredScenario, ScenarioDeclaration

    declaration = vp.declaration
    assert isinstance(declaration, ScenarioDeclaration) and declaration.hypotheses is vp.system.hypotheses
    with pytest.raises(dataclasses.FrozenInstanceError):
        declaration.horizon = 3  # type: ignore[misc]
    twin = DeclaredScenario(declaration)
    a, b = vp.sample_initial_states(64, 5), twin.sample_initial_states(64, 5)
    assert torch.equal(a.states, b.states) and torch.equal(a.true_types, b.true_types)
    u = vp.task_policy(a.states)
    assert torch.equal(twin.task_policy(a.states), u)
    u_o = torch.zeros(64, vp.opponent_control_dim, dtype=vp.dtype)
    assert torch.equal(twin.step(a.states, u, u_o), vp.step(a.states, u, u_o))
    assert torch.equal(twin.margin(a.states), vp.margin(a.states))
    assert all(torch.equal(x, y) for x, y in zip(twin.inferred_bound().candidates(a.states),
                                                  vp.inferred_bound().candidates(a.states)))

    # the corridor, declared without a subclass, certifies as the corridor does (given its networks)
    declared = DeclaredScenario(corridor.declaration, dtype=corridor.dtype)
    options = dict(method="directcp", n_samples=200, confidence=1e-3, seed=3, progress=False,
                   opponent=corridor.adversary)
    mine = make_filter(declared, "switch", level=0.1, value=corridor.value, fallback_network=corridor.fallback)
    reference = make_filter(corridor, "switch", level=0.1)
    got, expected = verify(declared, mine, **options).certificate, verify(corridor, reference, **options).certificate
    assert (got.n_samples, got.n_failures, got.violation, got.acceptance_rate) == (
        expected.n_samples, expected.n_failures, expected.violation, expected.acceptance_rate)

    with pytest.raises(ValueError, match="margin must be a casadi.Function"):
        dataclasses.replace(declaration, margin=lambda z: z)
    with pytest.raises(ValueError, match="horizon must be a positive integer"):
        dataclasses.replace(declaration, horizon=0)


def test_every_shipped_declaration_fills_its_fields_and_fingerprint():
    """Issue 20: layout, training states, parameters and the information view are declared fields; the fingerprint
    is a deterministic hex digest (a fresh build gives the same), distinct between the shipped scenarios."""
    from toolbox.scenarios.declaration import REQUIRED_LAYOUT_PARTS, ScenarioDeclaration

    prints = {}
    for name in ("vehicle_pedestrian", "vehicle_pedestrian_narrow", "vehicle_pedestrian_noisy", "corridor"):
        sc = scenarios.get(name)
        d = sc.declaration
        assert isinstance(d, ScenarioDeclaration)
        assert all(part in d.layout for part in REQUIRED_LAYOUT_PARTS)
        assert d.parameters is not None
        assert (d.training_states is None) == (name == "corridor")  # the corridor learns nothing
        assert (d.information_view is None) == (name != "vehicle_pedestrian_noisy")
        prints[name] = d.fingerprint()
        assert len(prints[name]) == 64 and int(prints[name], 16) >= 0
    assert len(set(prints.values())) == 4
    from toolbox.scenarios.vehicle_pedestrian_noisy import VehiclePedestrianNoisy

    assert VehiclePedestrianNoisy().declaration.fingerprint() == prints["vehicle_pedestrian_noisy"]
    # a renamed scenario computes the same: the name is not hashed
    import dataclasses

    assert dataclasses.replace(scenarios.get("corridor").declaration, name="other").fingerprint() == prints["corridor"]


def test_an_edit_of_the_dynamics_margin_or_prior_changes_the_fingerprint():
    import dataclasses

    from toolbox.scenarios.corridor import CorridorParameters, CorridorScenario

    base = CorridorScenario().declaration
    reference = base.fingerprint()
    p = CorridorParameters()
    # the dynamics: another time step (the parameters kept, so only the serialised Functions differ)
    assert dataclasses.replace(base, system=build_system(dataclasses.replace(p, dt_s=p.dt_s / 2))).fingerprint() \
        != reference
    # the margin
    z = ca.SX.sym("z", 4)
    other_margin = ca.Function("margin", [z], [0.9 - ca.fabs(z[0] - z[1])], ["z"], ["g"])
    assert dataclasses.replace(base, margin=other_margin).fingerprint() != reference
    # the prior: another source
    def other_prior(n, rng):
        z0, theta = base.draw_prior(n, rng)
        return z0 * 0.5, theta

    assert dataclasses.replace(base, draw_prior=other_prior).fingerprint() != reference
    # the parameters, the horizon, the view, the version
    assert dataclasses.replace(base, parameters=dataclasses.replace(p, rogue_belief_max=0.3)).fingerprint() != reference
    assert dataclasses.replace(base, horizon=base.horizon + 1).fingerprint() != reference
    swap = ca.Function("view", [z], [ca.vertcat(z[0], z[0], z[2], z[3])])
    assert dataclasses.replace(base, information_view=swap).fingerprint() != reference
    assert dataclasses.replace(base, version="2").fingerprint() != reference
    assert CorridorScenario().declaration.fingerprint() == reference  # and nothing else moves it


def test_declared_fields_are_validated():
    import dataclasses

    from toolbox.scenarios.corridor import CorridorScenario

    base = CorridorScenario().declaration
    with pytest.raises(ValueError, match="information_view must map one"):
        z3 = ca.SX.sym("z", 3)
        dataclasses.replace(base, information_view=ca.Function("v", [z3], [z3]))
    with pytest.raises(ValueError, match="information_view must be a casadi.Function"):
        dataclasses.replace(base, information_view=lambda z: z)
    with pytest.raises(ValueError, match=r"layout must name the parts .* missing \['belief'\]"):
        dataclasses.replace(base, layout={"ego": slice(0, 1), "opponent": slice(1, 2)})
    with pytest.raises(ValueError, match=r"layout\['belief'\] must be a slice"):
        dataclasses.replace(base, layout={"ego": slice(0, 1), "opponent": slice(1, 2), "belief": slice(2, 9)})
    with pytest.raises(ValueError, match="training_states must be callable"):
        dataclasses.replace(base, training_states=3)
    with pytest.raises(ValueError, match="version must be a string"):
        dataclasses.replace(base, version=2)
    with pytest.raises(TypeError):
        base.layout["ego"] = slice(0, 2)  # read-only
    prior = eval("lambda n, rng: base.draw_prior(n, rng)", {"base": base})  # no source inspect can read
    with pytest.raises(ValueError, match="source of draw_prior is unavailable"):
        dataclasses.replace(base, draw_prior=prior).fingerprint()
    assert dataclasses.replace(base, draw_prior=prior, version="1").fingerprint() != base.fingerprint()


def test_a_declared_view_is_composed_by_the_declared_scenario():
    """A DeclaredScenario built from the noisy declaration reads the estimate in F and Û, as the noisy scenario does."""
    from toolbox.scenarios import DeclaredScenario

    noisy = scenarios.get("vehicle_pedestrian_noisy")
    twin = DeclaredScenario(noisy.declaration)
    z = noisy.sample_initial_states(16, 3).states
    moved = z.clone()
    moved[:, 5:7] += 0.7  # the true human position: F and Û do not read it
    for sc in (noisy, twin):
        cands, mask = sc.opponent_candidates(z, compact=False)
        assert all(torch.equal(a, b) for a, b in zip((cands, mask), sc.opponent_candidates(moved, compact=False)))
        u = sc.task_policy(z)
        assert torch.equal(sc.successors(z, u, cands), sc.successors(moved, u, cands))
        assert torch.equal(sc.ego_successors(z, u), sc.ego_successors(moved, u))
        assert torch.equal(sc.opponent_successors(z, cands[:, 0]), sc.opponent_successors(moved, cands[:, 0]))
    assert torch.equal(twin.successors(z, u, cands), noisy.successors(z, u, cands))


@pytest.mark.parametrize("name", ["vehicle_pedestrian", "vehicle_pedestrian_narrow", "vehicle_pedestrian_noisy"])
def test_a_shipped_declaration_carries_its_feature_maps_and_ego_candidates(name):
    """The 18-D scenarios' declarations record the feature maps their networks read and their E(z): a
    DeclaredScenario built from the declaration alone computes the same features, candidates and switch
    decisions, bit for bit."""
    from toolbox.scenarios.declaration import DeclaredScenario

    sc = scenarios.get(name)
    twin = DeclaredScenario(sc.declaration)
    z = torch.as_tensor(sc.draw_prior(300, np.random.default_rng(7))[0], dtype=sc.dtype)
    assert set(twin.FEATURES) == set(sc.FEATURES)
    for features in sc.FEATURES:
        assert torch.equal(sc.feature_function(features)(z), twin.feature_function(features)(z)), features
    assert twin.task_candidate_index == sc.task_candidate_index
    assert torch.equal(sc.ego_action_candidates(z), twin.ego_action_candidates(z))
    u = sc.task_policy(z, check=False)
    ours = make_filter(sc, "switch", level=0.1).filter(z, u)
    theirs = make_filter(twin, "switch", level=0.1, value=sc.value, fallback_network=sc.fallback).filter(z, u)
    assert torch.equal(ours.actions, theirs.actions)

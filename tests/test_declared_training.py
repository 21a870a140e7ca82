"""A declared scenario is always trainable (contract 1): default feature maps, training states and ego candidates
derived from its declaration, and declared ones that replace them name by name."""

import dataclasses

import casadi as ca
import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.filters.maxmin import ego_candidates, task_candidate_index
from toolbox.scenarios import DeclaredScenario
from toolbox.scenarios.capabilities import CustomEgoCandidates, Trainable, require, supports
from toolbox.scenarios.features import DEFAULT_FEATURES, WIDEN_FRACTION, prior_box

F64 = torch.float64


@pytest.fixture(scope="module")
def corridor_declaration():
    return scenarios.get("corridor").declaration


@pytest.fixture(scope="module")
def declared(corridor_declaration):
    return DeclaredScenario(corridor_declaration, dtype=F64)


def test_a_declared_scenario_is_trainable_with_the_default_feature_sets(declared):
    assert supports(declared, Trainable) and require(declared, Trainable) is declared
    assert declared.FEATURES == DEFAULT_FEATURES
    z = declared.sample_initial_states(50, 1).states
    n_p, n_b = declared.physical_dim, declared.system.hypotheses.belief_dim
    m_o = declared.opponent_control_dim
    n_margin = declared.margin_function.n_out()
    belief = declared.feature_function("belief_features")(z)
    # scaled physical state, beliefs, g's parts, one indicator per belief entry, Û's box (low, high per dim)
    assert belief.shape == (50, n_p + n_b + n_margin + n_b + 2 * m_o) and belief.dtype == F64
    assert declared.feature_function("physical_features")(z).shape == (50, n_p + n_margin)
    torch.testing.assert_close(declared.feature_function("inference_features")(z), belief, rtol=0, atol=0)
    # the beliefs are passed through, the indicators are b >= ε
    torch.testing.assert_close(belief[:, n_p:n_p + n_b], z[:, n_p:], rtol=0, atol=0)
    eps = declared.default_thresholds[0]
    indicators = belief[:, n_p + n_b + n_margin:n_p + 2 * n_b + n_margin]
    assert torch.equal(indicators, (z[:, n_p:] >= eps).to(F64))
    # Û's box, scaled to D = [-2, 2]: calm only -> [-0.25, 0.25], rogue plausible -> [-1, 1]
    box = belief[:, -2:]
    rogue = z[:, 3] >= eps
    torch.testing.assert_close(box[rogue], torch.tensor([-1.0, 1.0], dtype=F64).expand(int(rogue.sum()), 2))
    torch.testing.assert_close(box[~rogue], torch.tensor([-0.25, 0.25], dtype=F64).expand(int((~rogue).sum()), 2))
    # the scaled physical state is in [-1, 1] on the training box, so inside (-1, 1) on P_0's own box
    assert bool((belief[:, :n_p].abs() < 1.0).all())


def test_the_interval_mode_encloses_the_point_values(declared):
    rng = np.random.default_rng(4)
    z = declared.draw_training_states(200, rng)
    for name in declared.FEATURES:
        phi = declared.feature_function(name)
        width = torch.as_tensor(rng.uniform(0.0, 0.05, size=z.shape), dtype=F64)
        lo, hi = phi.interval(z - width, z + width)
        assert lo.shape == hi.shape == phi(z).shape
        for t in np.linspace(0.0, 1.0, 5):
            inner = phi(z - width + 2 * t * width)
            assert bool((lo <= inner + 1e-12).all() and (inner <= hi + 1e-12).all()), name
        point_lo, point_hi = phi.interval(z, z)
        torch.testing.assert_close(point_lo, phi(z)), torch.testing.assert_close(point_hi, phi(z))


def test_an_unknown_feature_set_names_the_known_ones(declared):
    with pytest.raises(ValueError, match=r"unknown feature set 'velocity'.*belief_features.*physical_features"):
        declared.feature_function("velocity")
    with pytest.raises(ValueError, match="unknown feature set"):
        declared.separable_features("velocity")


def test_separable_features_reassemble_the_whole_map(declared):
    z = declared.sample_initial_states(30, 2).states
    separable = declared.separable_features("belief_features")
    whole = declared.feature_function("belief_features")(z)
    assert separable is not None
    n_e = declared.system.ego.state_dim
    pair, opponent = separable.pair(z), separable.opponent(z[:, n_e:])
    torch.testing.assert_close(separable.assemble(pair, opponent), whole, rtol=0, atol=1e-12)


def test_default_training_states_widen_p0_and_sharpen_beliefs(declared, corridor_declaration):
    z = declared.draw_training_states(4000, np.random.default_rng(0))
    assert z.shape == (4000, declared.state_dim) and z.dtype == F64
    again = declared.draw_training_states(4000, np.random.default_rng(0))
    assert torch.equal(z, again)  # deterministic in the rng
    low, high, _ = prior_box(corridor_declaration)
    pad = WIDEN_FRACTION * (high - low)
    n_p = declared.physical_dim
    x = z[:, :n_p].numpy()
    assert np.all(x >= low[:n_p] - pad[:n_p] - 1e-12) and np.all(x <= high[:n_p] + pad[:n_p] + 1e-12)
    assert np.any(x < low[:n_p]) and np.any(x > high[:n_p])  # the widened box is reached
    b = z[:, n_p:]
    torch.testing.assert_close(b.sum(1), torch.ones(4000, dtype=F64))
    # sharpened: some beliefs are more certain than P_0 ever is (b(rogue) <= 0.4, so b(calm) >= 0.6)
    assert float(b[:, 1].min()) < float(torch.as_tensor(low[n_p + 1])) + 1e-9
    assert float((b[:, 0] > 0.99).float().mean()) > float(
        (torch.as_tensor(corridor_declaration.draw_prior(4000, np.random.default_rng(0))[0][:, 2]) > 0.99)
        .float().mean())
    with pytest.raises(ValueError, match="n must be a positive integer"):
        declared.draw_training_states(0, np.random.default_rng(0))


def test_declared_features_and_training_states_override_the_defaults(corridor_declaration):
    z = ca.SX.sym("z", 4)
    gap = ca.Function("gap", [z], [ca.vertcat(z[0] - z[1], z[3])], ["z"], ["features"])

    def box(n, rng):
        return np.column_stack([rng.uniform(-1, 1, n), np.zeros(n), np.full(n, 0.5), np.full(n, 0.5)])

    mine = dataclasses.replace(corridor_declaration, features={"belief_features": gap, "gap_only": gap},
                               training_states=box)
    sc = DeclaredScenario(mine, dtype=F64)
    assert sc.FEATURES == DEFAULT_FEATURES + ("gap_only",)
    states = sc.sample_initial_states(10, 0).states
    torch.testing.assert_close(sc.feature_function("belief_features")(states),
                               torch.stack([states[:, 0] - states[:, 1], states[:, 3]], -1))
    assert sc.feature_function("physical_features")(states).shape == (10, 3)  # the default stays for the rest
    assert sc.feature_functions()["gap_only"] is gap and sc.feature_function("gap_only").twin.name == "gap"
    t = sc.draw_training_states(7, np.random.default_rng(1))
    assert torch.equal(t, torch.as_tensor(box(7, np.random.default_rng(1)), dtype=F64))
    assert mine.fingerprint() != corridor_declaration.fingerprint()  # declared features are hashed

    def wrong(n, rng):
        return np.zeros((n, 3))

    with pytest.raises(ValueError, match=r"training_states must return finite states of shape \(5, 4\)"):
        DeclaredScenario(dataclasses.replace(corridor_declaration, training_states=wrong)).draw_training_states(
            5, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"features\['bad'\] must map one \(4, 1\) input"):
        x = ca.SX.sym("x", 3)
        dataclasses.replace(corridor_declaration, features={"bad": ca.Function("f", [x], [x[0]])})
    with pytest.raises(ValueError, match="features must be a mapping"):
        dataclasses.replace(corridor_declaration, features=[gap])


def test_the_task_action_is_not_listed_twice_when_it_is_a_grid_point(corridor_declaration):
    """The corridor's π_task = +1 is a point of the grid {-1, 0, 1}: the declared twin lists the grid alone, with
    the task action at its index; the subclass keeps the 4 candidates; their decisions and values agree."""
    corridor = scenarios.get("corridor", dtype=F64)
    sc = DeclaredScenario(corridor_declaration, dtype=F64)
    z = sc.sample_initial_states(40, 3).states
    mine, theirs = ego_candidates(sc, z), ego_candidates(corridor, z)
    assert mine.shape == (40, 3, 1) and theirs.shape == (40, 4, 1)
    index = task_candidate_index(sc, 3)
    torch.testing.assert_close(mine[:, index], sc.task_policy(z), rtol=0, atol=0)
    torch.testing.assert_close(mine, theirs[:, :3], rtol=0, atol=0)
    assert supports(sc, CustomEgoCandidates) and not supports(corridor, CustomEgoCandidates)
    assert sc.ego_action_candidates_function().size_out(0) == (1, 3)


def test_a_state_dependent_task_keeps_the_default_grid_plus_task(corridor_declaration):
    z = ca.SX.sym("z", 4)
    chase = ca.Function("task_policy", [z], [ca.fmin(ca.fmax(z[1] - z[0], -1.0), 1.0)], ["z"], ["u_e"])
    sc = DeclaredScenario(dataclasses.replace(corridor_declaration, task_policy=chase), dtype=F64)
    assert not supports(sc, CustomEgoCandidates)
    states = sc.sample_initial_states(8, 0).states
    assert ego_candidates(sc, states).shape == (8, 4, 1) and task_candidate_index(sc, 4) == 3


def test_declared_ego_candidates(corridor_declaration):
    z = ca.SX.sym("z", 4)
    two = ca.Function("ego_candidates", [z], [ca.horzcat(-1.0, ca.fmin(ca.fmax(z[1] - z[0], -1.0), 1.0), 1.0)])
    sc = DeclaredScenario(dataclasses.replace(corridor_declaration, ego_candidates=two, task_candidate_index=2),
                          dtype=F64)
    states = sc.sample_initial_states(8, 0).states
    cands = ego_candidates(sc, states)
    assert cands.shape == (8, 3, 1) and task_candidate_index(sc, 3) == 2
    torch.testing.assert_close(cands[:, 1, 0], (states[:, 1] - states[:, 0]).clamp(-1, 1), rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"task_candidate_index must be the column .* \[0, 3\)"):
        dataclasses.replace(corridor_declaration, ego_candidates=two, task_candidate_index=3)
    with pytest.raises(ValueError, match="task_candidate_index is given"):
        dataclasses.replace(corridor_declaration, task_candidate_index=0)
    with pytest.raises(ValueError, match=r"ego_candidates must map one \(4, 1\) input to one \(1 × I\)"):
        dataclasses.replace(corridor_declaration, ego_candidates=ca.Function("e", [z], [ca.vertcat(z[0], z[1])]),
                            task_candidate_index=0)


def test_velocity_particle_names_no_agent_unless_planar_or_told():
    from toolbox.dynamics import velocity_particle

    line = velocity_particle(dimension=1, velocity_low_mps=(-1.0,), velocity_high_mps=(1.0,))
    assert line.state_names == ("p_1",) and line.control_names == ("v_p_1",)
    assert velocity_particle().state_names == ("x_H", "y_H")  # the running example's pedestrian
    named = velocity_particle(dimension=3, velocity_low_mps=(-1.0,) * 3, velocity_high_mps=(1.0,) * 3,
                              state_names=("x_d", "y_d", "h"))
    assert named.control_names == ("v_x_d", "v_y_d", "v_h")
    with pytest.raises(ValueError, match="state_names must be 1 nonempty strings"):
        velocity_particle(dimension=1, velocity_low_mps=(-1.0,), velocity_high_mps=(1.0,), state_names=("a", "b"))


def test_a_module_in_the_working_directory_resolves_without_python_m(tmp_path):
    """A console script (``toolbox train``) does not put the working directory on sys.path; ``module:attribute``
    is looked up there too, so ``examples.NAME:declaration`` resolves from the repository root."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    work, scripts = tmp_path / "work", tmp_path / "bin"
    work.mkdir(), scripts.mkdir()
    (work / "my_corridor.py").write_text("from toolbox import scenarios\n"
                                         "declaration = scenarios.get('corridor').declaration\n")
    (scripts / "probe.py").write_text("from toolbox import scenarios\n"
                                      "print(type(scenarios.get('my_corridor:declaration')).__name__)\n"
                                      "try:\n    scenarios.get('not_a_module_here:declaration')\n"
                                      "except ValueError as e:\n    print('refused', 'cannot import' in str(e))\n")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = subprocess.run([sys.executable, str(scripts / "probe.py")], cwd=work, env=env, capture_output=True,
                         text=True, check=True).stdout.split("\n")
    assert out[:2] == ["DeclaredScenario", "refused True"]

"""The two systems declared in examples/ (issue 20 §5): small user files on the public API, resolvable as
``examples.NAME:declaration``, trainable by default, and differing from the 18-D example and from each other."""

import ast
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from toolbox import scenarios
from toolbox.rollout import NominalOpponent, rollout
from toolbox.scenarios import DeclaredScenario, ScenarioDeclaration
from toolbox.scenarios.capabilities import Trainable, supports

HERE = Path(__file__).parent
if str(HERE.parent) not in sys.path:  # `examples.NAME:declaration` is resolved from the repository root
    sys.path.insert(0, str(HERE.parent))
SYSTEMS = ("unicycle_crossing", "drone_landing")
PUBLIC = {"toolbox.belief", "toolbox.dynamics", "toolbox.scenarios", "casadi", "numpy", "torch"}


@pytest.mark.parametrize("name", SYSTEMS)
def test_a_small_user_file_on_the_public_api(name):
    source = (HERE / f"{name}.py").read_text(encoding="utf-8")
    assert len(source.splitlines()) < 120
    imported = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            imported.add(node.module)
        elif isinstance(node, ast.Import):
            imported.update(a.name for a in node.names)
    assert imported <= PUBLIC, imported - PUBLIC


@pytest.mark.parametrize("name", SYSTEMS)
def test_the_declaration_resolves_and_is_trainable(name):
    sc = scenarios.get(f"examples.{name}:declaration")
    assert isinstance(sc, DeclaredScenario) and isinstance(sc.declaration, ScenarioDeclaration)
    assert sc.name == name and sc.state_dim <= 10 and supports(sc, Trainable)
    assert len(sc.declaration.fingerprint()) == 64
    z = sc.draw_training_states(64, np.random.default_rng(0))
    for feature_set in sc.FEATURES:
        phi = sc.feature_function(feature_set)(z)
        assert phi.shape[0] == 64 and bool(torch.isfinite(phi).all())
    init = sc.sample_initial_states(32, 0)
    assert bool((sc.margin(init.states) >= 0).all())


def test_the_two_systems_differ_from_the_example_and_from_each_other():
    vp = scenarios.get("vehicle_pedestrian")
    a, b = (scenarios.get(f"examples.{n}:declaration") for n in SYSTEMS)
    ego = {sc.system.ego.state_names for sc in (vp, a, b)}
    opponent_controls = {sc.opponent_control_dim for sc in (vp, a, b)}
    families = {sc.system.hypotheses.member_names for sc in (vp, a, b)}
    assert len(ego) == len(opponent_controls) == len(families) == 3
    assert opponent_controls == {1, 2, 3}


@pytest.mark.parametrize("name, safe_type", [("unicycle_crossing", "yield"), ("drone_landing", "slow")])
def test_the_hidden_type_decides_whether_the_task_alone_is_safe(name, safe_type):
    """Against the nominal opponent (its type box's centre), the unfiltered task fails often for one type and
    (almost) never for the other: the belief matters."""
    sc = scenarios.get(f"examples.{name}:declaration")
    init = sc.sample_initial_states(1000, 0)
    result = rollout(sc, None, NominalOpponent(sc), init)
    members = sc.system.hypotheses.member_names[0]
    safe = init.true_types == members.index(safe_type)
    assert float(result.unsafe[safe].float().mean()) < 0.02
    assert float(result.unsafe[~safe].float().mean()) > 0.3

"""`scenarios.get` resolves a user's own module (``package.module:attribute``) and installed entry points."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import types

import pytest

from toolbox import scenarios
from toolbox.scenarios import DeclaredScenario, InteractionScenario

USER_MODULE = textwrap.dedent('''
    from toolbox import scenarios

    declaration = scenarios.get("corridor").declaration   # a declaration a user would write by hand

    def factory(**options):
        return declaration

    def scenario_factory(**options):
        return scenarios.DeclaredScenario(declaration, **options)

    class Holder:
        inner = declaration

    not_a_scenario = 42
''')


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    name = "user_scenarios_for_test"
    (tmp_path / f"{name}.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    sys.modules.pop(name, None)


@pytest.mark.parametrize("attribute", ["declaration", "factory", "scenario_factory", "Holder.inner"])
def test_module_attribute_names_a_declaration_or_factory(user_module, attribute):
    sc = scenarios.get(f"{user_module}:{attribute}")
    assert isinstance(sc, InteractionScenario)
    assert sc.name == "corridor"
    reference = scenarios.get("corridor")
    init = reference.sample_initial_states(64, 3)
    mine = sc.sample_initial_states(64, 3)
    assert (init.states == mine.states).all() and (init.true_types == mine.true_types).all()
    u_e = reference.task_policy(init.states)
    u_o = reference.opponent_control_low.expand(64, -1)
    assert (reference.step(init.states, u_e, u_o) == sc.step(init.states, u_e, u_o)).all()
    assert scenarios.get(f"{user_module}:{attribute}") is sc  # cached like a registered name


def test_module_attribute_errors_name_what_is_wrong(user_module):
    with pytest.raises(ValueError, match="cannot import module 'no_such_module_xyz'"):
        scenarios.get("no_such_module_xyz:declaration")
    with pytest.raises(ValueError, match="has no attribute 'missing'"):
        scenarios.get(f"{user_module}:missing")
    with pytest.raises(ValueError, match="names a int; expected a ScenarioDeclaration"):
        scenarios.get(f"{user_module}:not_a_scenario")
    with pytest.raises(ValueError, match="expected 'package.module:attribute'"):
        scenarios.get(f"{user_module}:")
    with pytest.raises(ValueError, match="unknown scenario 'nonexistent'.*package.module:attribute"):
        scenarios.get("nonexistent")


def test_entry_point_group_registers_installed_scenarios(user_module, monkeypatch):
    module = __import__(user_module)
    entry = types.SimpleNamespace(name="installed_corridor", load=lambda: module.declaration)
    monkeypatch.setattr(scenarios, "_entry_points", lambda: {"installed_corridor": entry})
    assert "installed_corridor" in scenarios.names()
    sc = scenarios.get("installed_corridor")
    assert isinstance(sc, DeclaredScenario) and sc.declaration is module.declaration


def test_cli_takes_module_attribute(user_module, tmp_path):
    """The command line reaches the same resolution (here `toolbox simulate`, unfiltered)."""
    out = subprocess.run([sys.executable, "-m", "toolbox.cli", "simulate", "--scenario",
                          f"{user_module}:declaration", "--n-samples", "20", "--filter", "none",
                          "--opponent", "nominal", "--no-progress"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert f"scenario {user_module}:declaration, N = 20" in out.stdout

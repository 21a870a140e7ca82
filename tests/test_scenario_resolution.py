"""`scenarios.get` resolves a user's own module (``package.module:attribute``) and installed entry points, and every
command, the regimes and the pytest plugin take that spelling."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import types

import pytest

from toolbox import scenarios
from toolbox.scenarios import DeclaredScenario, InteractionScenario

pytest_plugins = ["pytester"]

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


# ---- every command, the regimes, the pytest plugin ------------------------------------------------------------
class Reached(Exception):
    """Raised by the stand-ins of the library calls below, with the scenario they would run on."""


def _stop_with_scenario(name_argument: str = "scenario"):
    def stand_in(*args, **kwargs):
        raise Reached(scenarios.get(kwargs[name_argument]))
    return stand_in


COMMANDS = {
    "simulate": (["--n-samples", "2"], "toolbox.simulate", "simulate"),
    "evaluate": (["--n-samples", "2"], "toolbox.study.quality", "evaluate_quality"),
    "attack": (["--n-samples", "2"], "toolbox.study.attack", "run_attack"),
    "train": (["--preset", "smoke"], "toolbox.synthesis.pipeline", "train_all"),
    "study": (["--out", "OUT"], "toolbox.study", "run_study"),
    "verify": (["--method", "directcp", "--level", "0.1", "--n-samples", "2", "--confidence", "0.1", "--seed", "0"],
               "toolbox.filters", "make_filter"),
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_resolves_module_attribute(user_module, command, monkeypatch, tmp_path):
    """Each sub-command hands the library the spelling, which resolves to the user's declared scenario."""
    import importlib

    from toolbox.cli import main

    monkeypatch.setattr(scenarios, "_CACHE", {})
    options, module, function = COMMANDS[command]
    if function == "run_study":
        monkeypatch.setattr(importlib.import_module(module), function,
                            lambda settings, *a, **k: (_ for _ in ()).throw(Reached(scenarios.get(settings.scenario))))
    elif function == "make_filter":
        monkeypatch.setattr(importlib.import_module(module), function,
                            lambda scenario, *a, **k: (_ for _ in ()).throw(Reached(scenario)))
    else:
        monkeypatch.setattr(importlib.import_module(module), function, _stop_with_scenario())
    spelling = f"{user_module}:declaration"
    argv = [command, "--scenario", spelling, *[str(tmp_path) if o == "OUT" else o for o in options]]
    with pytest.raises(Reached) as reached:
        main(argv)
    sc = reached.value.args[0]
    assert isinstance(sc, DeclaredScenario) and sc.name == "corridor" and sc is scenarios.get(spelling)


def test_regimes_take_module_attribute_scenarios(user_module, monkeypatch, tmp_path):
    import toolbox.study.regimes as regimes
    from toolbox.cli import main

    assert regimes.parse_regimes(f"{user_module}:declaration:free, vehicle_pedestrian:typed") == (
        (f"{user_module}:declaration", "free"), ("vehicle_pedestrian", "typed"))
    with pytest.raises(ValueError, match="package.module:attribute:MODEL"):
        regimes.parse_regimes(f"{user_module}:declaration")
    seen = []
    monkeypatch.setattr(regimes, "run_regimes", lambda settings, out, *, regimes, **k: seen.append(regimes) or
                        (_ for _ in ()).throw(Reached(regimes)))
    with pytest.raises(Reached):
        main(["regimes", "--out", str(tmp_path), "--regimes", f"{user_module}:declaration:typed"])
    assert seen == [((f"{user_module}:declaration", "typed"),)]
    assert isinstance(scenarios.get(f"{user_module}:declaration"), DeclaredScenario)


def test_a_bundle_for_no_regime_is_refused(monkeypatch, tmp_path):
    from toolbox.cli import main
    from toolbox.networks.artifacts import ARTIFACT_ROOT

    code = main(["regimes", "--out", str(tmp_path), "--regimes", "vehicle_pedestrian:typed", "--bundle",
                 str(ARTIFACT_ROOT / "vehicle_pedestrian_narrow")])
    assert code == 2


PLUGIN_TEST = '''
from toolbox.scenarios import DeclaredScenario

def test_scenario(toolbox_scenario):
    assert isinstance(toolbox_scenario, DeclaredScenario)
    assert toolbox_scenario.name == "corridor"
'''


def _plugin_arguments():
    import importlib.metadata

    plugin = "toolbox.conformal.pytest_plugin"
    if any(ep.value == plugin for ep in importlib.metadata.entry_points(group="pytest11")):
        return []
    return ["-p", plugin]


def test_pytest_plugin_takes_the_same_spelling(pytester):
    """``--toolbox-scenario package.module:attribute`` (and the ini's toolbox_scenario), the module in the rootdir."""
    name = "plugin_user_scenarios_for_test"
    pytester.makepyfile(**{name: USER_MODULE, "test_inner": PLUGIN_TEST})
    try:
        result = pytester.runpytest_subprocess(*_plugin_arguments(), "-p", "no:cacheprovider", "--toolbox-scenario",
                                               f"{name}:declaration")
        result.assert_outcomes(passed=1)
        pytester.makeini(f"[pytest]\ntoolbox_scenario = {name}:factory\n")
        result = pytester.runpytest_subprocess(*_plugin_arguments(), "-p", "no:cacheprovider")
        result.assert_outcomes(passed=1)
        result = pytester.runpytest_subprocess(*_plugin_arguments(), "-p", "no:cacheprovider", "--toolbox-scenario",
                                               f"{name}:not_a_scenario")
        result.assert_outcomes(errors=1)
        result.stdout.fnmatch_lines(["*--toolbox-scenario*names a int; expected a ScenarioDeclaration*"])
    finally:
        sys.modules.pop(name, None)


def test_lead_pursuit_takes_a_declared_layout():
    """A declared scenario's layout is a read-only Mapping (StateLayout), not a dict: lead pursuit accepts it."""
    from toolbox.rollout.league import LeadPursuit
    from toolbox.scenarios.declaration import StateLayout

    declared = DeclaredScenario(scenarios.get("vehicle_pedestrian").declaration)
    assert isinstance(declared.layout, StateLayout)
    member = LeadPursuit(declared)
    assert member.name == "lead_pursuit_adaptive"

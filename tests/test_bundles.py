"""Bundles (`toolbox.networks.bundle`): networks keyed by scenario name and declaration fingerprint.

Round trip, refusal of another declaration (naming both hashes) or of changed bytes, the search order, the
shipped manifests against today's declarations (in fresh interpreters, so the fingerprint is also shown to
be stable across processes), the scenario layer importing no networks, and a declared scenario that finds
the networks `install_bundle` put in the user's bundle directory with no flag.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from toolbox import scenarios
from toolbox.networks import bundle as bundles
from toolbox.networks.artifacts import ARTIFACT_ROOT, ArtifactDirectory, network_hash, save_network
from toolbox.networks.bundle import (
    MANIFEST_NAME,
    Bundle,
    BundleNotFoundError,
    attach_networks,
    find_bundle,
    install_bundle,
    load_bundle,
    scenario_fingerprint,
    write_bundle,
)
from toolbox.networks.resolve import resolve_scenario
from toolbox.scenarios.networks import ScenarioNetworks
from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian, VehiclePedestrianParameters

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ("vehicle_pedestrian", "vehicle_pedestrian_narrow", "vehicle_pedestrian_noisy")


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch):
    """No user bundles, no artifact override, and a fresh scenario cache (attaching mutates cached objects)."""
    monkeypatch.setenv(bundles.BUNDLE_DIR_VARIABLE, str(tmp_path / "user-bundles"))
    monkeypatch.delenv(bundles.ARTIFACT_DIR_VARIABLE, raising=False)
    monkeypatch.setattr(scenarios, "_CACHE", {})


def _copy_artifacts(source: Path, target: Path) -> Path:
    """The artifacts of ``source`` (not its manifest) copied to ``target``."""
    target.mkdir(parents=True)
    for path in source.iterdir():
        if path.name != MANIFEST_NAME:
            shutil.copy2(path, target / path.name)
    return target


@pytest.fixture(scope="module")
def vp():
    torch.set_num_threads(1)
    return VehiclePedestrian()


@pytest.fixture(scope="module")
def edited():
    """The paper's scenario, same name, one parameter edited: another declaration."""
    return VehiclePedestrian(dataclasses.replace(VehiclePedestrianParameters(), goal_x_m=120.0))


# ---- the shipped manifests ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_manifest_matches_todays_declaration(name):
    """Re-created in a fresh interpreter (another hash seed), the manifest is byte for byte the shipped one."""
    env = dict(os.environ, PYTHONHASHSEED="12345", OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    result = subprocess.run([sys.executable, "-m", "toolbox.networks.bundle", "--write-manifest", name, "--check"],
                            cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    manifest = json.loads((ARTIFACT_ROOT / name / MANIFEST_NAME).read_text())
    assert manifest["scenario"] == name
    assert manifest["fingerprint"] == scenario_fingerprint(scenarios.get(name))  # and in this process
    assert "after training" in manifest["provenance"]["attached"]
    assert manifest["provenance"]["command"] == f"python -m toolbox.networks.bundle --write-manifest {name}"
    listed = {entry["file"] for entry in manifest["artifacts"].values()}
    assert listed == {p.name for p in (ARTIFACT_ROOT / name).glob("*.safetensors")}


def test_the_manifest_check_fails_on_a_stale_manifest(tmp_path):
    """The --check above can fail: a manifest with another fingerprint is reported out of date."""
    directory = _copy_artifacts(ARTIFACT_ROOT / "vehicle_pedestrian", tmp_path / "b")
    stale = json.loads((ARTIFACT_ROOT / "vehicle_pedestrian" / MANIFEST_NAME).read_text())
    stale["fingerprint"] = "0" * 64
    (directory / MANIFEST_NAME).write_text(json.dumps(stale, indent=2, sort_keys=True) + "\n")
    assert bundles.main(["--write-manifest", "vehicle_pedestrian", "--directory", str(directory), "--check"]) == 1
    assert bundles.main(["--write-manifest", "vehicle_pedestrian", "--directory", str(directory)]) == 0
    assert bundles.main(["--write-manifest", "vehicle_pedestrian", "--directory", str(directory), "--check"]) == 0


def test_shipped_scenarios_load_their_networks_through_their_bundles(vp):
    from toolbox.scenarios.capabilities import PhysicalBaseline, ProvidesNetworks, supports

    sc = VehiclePedestrian()
    assert supports(sc, ProvidesNetworks) and supports(sc, PhysicalBaseline)  # checked statically:
    assert isinstance(sc.networks, ScenarioNetworks) and sc.networks.loaded == ()  # nothing loaded
    value = sc.value
    source = sc.networks.attached
    assert isinstance(source, Bundle) and source.directory == ARTIFACT_ROOT / "vehicle_pedestrian"
    assert source.fingerprint == scenario_fingerprint(sc)
    assert sc.networks.loaded == ("value",) and sc.value is value
    noisy = scenarios.get("vehicle_pedestrian_noisy")
    assert noisy.adversary_network is noisy.networks.load(noisy, "adversary")
    assert noisy.networks.attached.directory == ARTIFACT_ROOT / "vehicle_pedestrian_noisy"


# ---- round trip and refusals --------------------------------------------------------------------------------
def test_round_trip(vp, tmp_path):
    directory = _copy_artifacts(ARTIFACT_ROOT / "vehicle_pedestrian", tmp_path / "b")
    written = write_bundle(directory, vp, provenance={"attached": "by a test", "command": "pytest"})
    text = (directory / MANIFEST_NAME).read_text()
    loaded = load_bundle(directory, vp)
    assert loaded == written and loaded.manifest.provenance == {"attached": "by a test", "command": "pytest"}
    assert loaded.names == tuple(sorted(p.stem for p in (ARTIFACT_ROOT / "vehicle_pedestrian").glob("*.safetensors")))
    for name in ("value", "fallback", "inference_score"):
        assert network_hash(loaded.load(name, vp)) == network_hash(getattr(vp, name))
    write_bundle(directory, vp, provenance={"attached": "by a test", "command": "pytest"})
    assert (directory / MANIFEST_NAME).read_text() == text  # the same content, the same bytes
    with pytest.raises(FileNotFoundError, match=r"has no network 'physical_value'.*holds \['fallback', 'value'\]"):
        write_bundle(directory, vp, artifacts=["value", "fallback"])
        load_bundle(directory, vp).load("physical_value", vp)


def test_another_declaration_is_refused_naming_both_hashes(vp, edited):
    ours, theirs = scenario_fingerprint(edited), scenario_fingerprint(vp)
    assert ours != theirs
    with pytest.raises(ValueError) as error:
        load_bundle(ARTIFACT_ROOT / "vehicle_pedestrian", edited)
    assert ours in str(error.value) and theirs in str(error.value)
    assert "another declaration of scenario 'vehicle_pedestrian'" in str(error.value)


def test_another_scenario_is_refused_naming_both(vp):
    narrow = scenarios.get("vehicle_pedestrian_narrow")
    with pytest.raises(ValueError) as error:
        load_bundle(ARTIFACT_ROOT / "vehicle_pedestrian_narrow", vp)
    message = str(error.value)
    assert "'vehicle_pedestrian_narrow'" in message and "not 'vehicle_pedestrian'" in message
    assert scenario_fingerprint(vp) in message and scenario_fingerprint(narrow) in message
    with pytest.raises(ValueError, match="is for scenario 'vehicle_pedestrian_narrow'"):
        attach_networks(VehiclePedestrian(), load_bundle(ARTIFACT_ROOT / "vehicle_pedestrian_narrow", narrow))


def test_changed_bytes_are_refused(vp, tmp_path):
    directory = _copy_artifacts(ARTIFACT_ROOT / "vehicle_pedestrian", tmp_path / "b")
    write_bundle(directory, vp)
    weights = directory / "value.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1  # one bit of the last weight
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"value.safetensors has SHA-256 [0-9a-f]{64}, but the manifest records"):
        load_bundle(directory, vp)
    (directory / "fallback.safetensors").unlink()
    with pytest.raises(ValueError, match="lists artifact 'fallback' as fallback.safetensors, which is missing"):
        Bundle(directory, json_manifest(directory)).load("fallback", vp)


def json_manifest(directory: Path):
    return bundles.BundleManifest.from_dict(json.loads((directory / MANIFEST_NAME).read_text()))


def test_malformed_manifests_name_the_field(tmp_path, vp):
    directory = _copy_artifacts(ARTIFACT_ROOT / "vehicle_pedestrian", tmp_path / "b")
    with pytest.raises(FileNotFoundError, match="bundle.json is missing"):
        load_bundle(directory, vp)
    good = write_bundle(directory, vp).manifest.to_dict()
    for broken, match in ((dict(good, format="other/9"), "format"), (dict(good, fingerprint="abc"), "64 hex"),
                          (dict(good, artifacts={}), "must list its artifacts"),
                          (dict(good, artifacts={"value": {"file": "../x.safetensors", "sha256": "0" * 64,
                                                           "kind": "value", "features": "f"}}), "a file in the bundle")):
        (directory / MANIFEST_NAME).write_text(json.dumps(broken))
        with pytest.raises(ValueError, match=match):
            load_bundle(directory, vp)


# ---- where bundles are found ------------------------------------------------------------------------------
def test_search_order(vp, edited, tmp_path, monkeypatch):
    assert find_bundle(vp).directory == ARTIFACT_ROOT / "vehicle_pedestrian"  # the package's
    with pytest.raises(BundleNotFoundError) as error:  # the package's is another declaration's; no user bundle
        find_bundle(edited)
    assert scenario_fingerprint(edited) in str(error.value) and scenario_fingerprint(vp) in str(error.value)
    assert isinstance(error.value, ValueError)  # the command line reports it as an error, no traceback
    source = _retrained(edited, tmp_path / "train")
    installed = install_bundle(source, edited)
    assert installed == tmp_path / "user-bundles" / f"vehicle_pedestrian-{scenario_fingerprint(edited)[:12]}"
    found = find_bundle(edited)
    assert isinstance(found, Bundle) and found.directory == installed
    assert "at the end of training" in found.manifest.provenance["attached"]
    with pytest.raises(ValueError, match="another declaration"):  # explicit: it must match, never skipped
        find_bundle(edited, ARTIFACT_ROOT / "vehicle_pedestrian")
    monkeypatch.setenv(bundles.ARTIFACT_DIR_VARIABLE, str(tmp_path))
    assert isinstance(find_bundle(vp), ArtifactDirectory)  # the override, checked per artifact


def _retrained(scenario, directory: Path, names=("value", "fallback"), seed: int = 0) -> Path:
    """Networks 'trained' for ``scenario``: the shipped ones, saved again with its name (and ``seed``) in their
    metadata."""
    directory.mkdir(parents=True)
    shipped = VehiclePedestrian()
    for name in names:
        network = getattr(shipped, name)
        save_network(network, directory / f"{name}.safetensors", dict(network.metadata, scenario=scenario.name,
                                                                     seed=seed))
    return directory


def test_install_adds_to_an_earlier_bundle_of_the_same_declaration(edited, tmp_path):
    first = install_bundle(_retrained(edited, tmp_path / "first", names=("value",)), edited)
    second = install_bundle(_retrained(edited, tmp_path / "second", names=("fallback",)), edited)
    assert first == second and load_bundle(second, edited).names == ("fallback", "value")
    before = load_bundle(second, edited).manifest.artifacts["value"].sha256
    install_bundle(_retrained(edited, tmp_path / "again", names=("value",), seed=1), edited)  # value retrained
    again = load_bundle(second, edited)
    assert again.names == ("fallback", "value") and again.manifest.artifacts["value"].sha256 != before
    (second / "value.safetensors").write_bytes(b"changed")  # no longer the file the manifest lists: dropped
    install_bundle(_retrained(edited, tmp_path / "third", names=("fallback",)), edited)
    assert load_bundle(second, edited).names == ("fallback",)


def test_install_refuses_another_scenarios_artifacts(vp, tmp_path):
    with pytest.raises(ValueError, match="records scenario 'vehicle_pedestrian', not 'vehicle_pedestrian_narrow'"):
        install_bundle(ARTIFACT_ROOT / "vehicle_pedestrian", scenarios.get("vehicle_pedestrian_narrow"),
                       tmp_path / "b")
    assert not (tmp_path / "b").exists()  # checked before anything is copied


# ---- a declared scenario gets its networks with no flag -----------------------------------------------------
USER_MODULE = '''
import dataclasses

from toolbox import scenarios
from toolbox.scenarios import DeclaredScenario

_paper = scenarios.get("vehicle_pedestrian")
declaration = dataclasses.replace(_paper.declaration, name="my_crossing")


class MyCrossing(DeclaredScenario):
    """A declared scenario a user trains: its feature maps are the paper's."""

    FEATURES = _paper.FEATURES

    def feature_function(self, name):
        return _paper.feature_function(name)

    def draw_training_states(self, n, rng):
        return _paper.draw_training_states(n, rng)


def factory(**options):
    return MyCrossing(declaration, **options)
'''


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    name = "my_crossing_for_bundles"
    (tmp_path / f"{name}.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    sys.modules.pop(name, None)


def test_a_declared_scenario_finds_its_installed_bundle(user_module, tmp_path):
    sc = scenarios.get(f"{user_module}:factory")
    assert not hasattr(sc, "value")
    with pytest.raises(BundleNotFoundError, match="no networks for scenario 'my_crossing'"):
        find_bundle(sc)
    assert resolve_scenario(f"{user_module}:factory") is sc and not hasattr(sc, "value")  # none yet: still resolves
    installed = install_bundle(_retrained(sc, tmp_path / "train"), sc)
    assert resolve_scenario(f"{user_module}:factory") is sc
    assert sc.networks.attached.directory == installed
    assert network_hash(sc.value) == network_hash(VehiclePedestrian().value)
    assert not hasattr(sc, "adversary")  # what the bundle holds, and nothing more
    from toolbox.scenarios.capabilities import FilterNetworks, ProvidesNetworks, supports

    assert supports(sc, FilterNetworks) and not supports(sc, ProvidesNetworks)


CONSOLE_SCRIPT = "import sys\nfrom toolbox.cli import main\nsys.exit(main())\n"


def _toolbox(args, cwd: Path, tmp_path: Path):
    """The ``toolbox`` console script as installed (its own directory first on sys.path, not the cwd)."""
    script = tmp_path / "bin" / "toolbox_console.py"
    script.parent.mkdir(exist_ok=True)
    script.write_text(CONSOLE_SCRIPT)
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, str(script), *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)


def test_verify_finds_the_trained_networks_with_no_flag(user_module, tmp_path):
    """After training (install_bundle), `toolbox verify --scenario module:attr` from the module's directory."""
    sc = scenarios.get(f"{user_module}:factory")
    install_bundle(_retrained(sc, tmp_path / "train", names=("value", "fallback", "adversary")), sc)
    out = _toolbox(["verify", "--scenario", f"{user_module}:factory", "--method", "directcp", "--level", "0.1",
                    "--n-samples", "20", "--confidence", "0.001", "--seed", "0", "--workers", "0", "--no-progress"],
                   cwd=tmp_path, tmp_path=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "N=20" in out.stdout and "V " + network_hash(VehiclePedestrian().value)[:12] in out.stdout


def test_an_explicit_bundle_of_another_declaration_is_refused_by_the_cli(tmp_path, capsys):
    from toolbox.cli import main

    code = main(["simulate", "--scenario", "vehicle_pedestrian", "--bundle",
                 str(ARTIFACT_ROOT / "vehicle_pedestrian_narrow"), "--n-samples", "2", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "toolbox simulate: error: bundle" in err
    assert scenario_fingerprint(scenarios.get("vehicle_pedestrian_narrow")) in err
    assert scenario_fingerprint(scenarios.get("vehicle_pedestrian")) in err


# ---- the layers -------------------------------------------------------------------------------------------
def test_the_scenario_layer_imports_no_networks():
    """No import chain from toolbox.scenarios to toolbox.networks, and no exception for one in the contract."""
    import grimp

    graph = grimp.build_graph("toolbox")
    assert not graph.chain_exists(importer="toolbox.scenarios", imported="toolbox.networks", as_packages=True)
    assert graph.chain_exists(importer="toolbox.networks", imported="toolbox.scenarios", as_packages=True)
    contract = (ROOT / "pyproject.toml").read_text()
    assert "toolbox.scenarios.vehicle_pedestrian -> toolbox.networks" not in contract


def test_without_the_networks_layer_a_scenario_finds_its_networks_through_the_entry_point():
    """In a process that imported only the scenario layer, the first network asked for finds the bundle search
    through the entry-point group (the scenario layer names no module above it); with the group empty, the
    LookupError names the missing import."""
    code = ("import sys\n"
            "from toolbox.scenarios.vehicle_pedestrian import VehiclePedestrian\n"
            "import toolbox.scenarios.networks as hook\n"
            "sc = VehiclePedestrian()\n"
            "assert not any(m.startswith('toolbox.networks') for m in sys.modules), 'networks imported'\n"
            "if sys.argv[1] == 'empty':\n    hook.FINDER_ENTRY_POINTS = 'no.such.group'\n"
            "try:\n    print('loaded', type(sc.value).__name__)\nexcept LookupError as e:\n    print('LookupError:', e)\n")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    found = subprocess.run([sys.executable, "-c", code, "installed"], env=env, capture_output=True, text=True,
                           timeout=300)
    assert found.returncode == 0, found.stderr
    assert "loaded ValueNetwork" in found.stdout
    empty = subprocess.run([sys.executable, "-c", code, "empty"], env=env, capture_output=True, text=True, timeout=300)
    assert empty.returncode == 0, empty.stderr
    assert "LookupError:" in empty.stdout and "import toolbox.networks" in empty.stdout

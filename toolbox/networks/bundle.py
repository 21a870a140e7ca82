"""Bundles: a scenario's trained networks as one directory, with a manifest keyed by its declaration.

A bundle is a directory of artifacts (``<name>.safetensors`` + ``<name>.json``, see
:mod:`toolbox.networks.artifacts`) and a manifest, ``bundle.json``, that records

* the scenario's name and its declaration fingerprint (``scenario.declaration.fingerprint()``, a hash of
  the serialised CasADi Functions, the prior's source, the parameters, ...);
* every artifact with the SHA-256 of its ``.safetensors`` file, its network kind and the feature set it reads;
* how the manifest was made (e.g. attached after training, by which command).

:func:`load_bundle` refuses a bundle made for another scenario name or another declaration fingerprint (a
ValueError naming both hashes), and an artifact whose bytes are not the ones the manifest records. The
shipped networks are bundles: ``toolbox/artifacts/vehicle_pedestrian/`` and its two variants, whose
manifests ``python -m toolbox.networks.bundle --write-manifest NAME`` re-creates.

Where a scenario's bundle is found (:func:`find_bundle`), first hit wins:

1. an explicit directory (``find_bundle(sc, directory)``, ``toolbox ... --bundle DIR``): it must match;
2. ``TOOLBOX_ARTIFACT_DIR``, when set: a directory of artifacts checked by their own metadata only (no
   manifest; kept for the retraining how-to and the tests that re-ship a network);
3. the package's bundle ``toolbox/artifacts/<name>/``, when its manifest records this fingerprint (so a user's
   training of the same declaration never silently replaces the networks the shipped certificates pin);
4. the user's bundle ``<root>/<name>-<fingerprint[:12]>/``, where ``toolbox train`` installs
   (:func:`install_bundle`); the root is ``TOOLBOX_BUNDLE_DIR`` if set, else
   ``$XDG_CACHE_HOME/toolbox/bundles`` (``~/.cache/toolbox/bundles``).

How a scenario gets its networks without the scenario layer importing this one (the layers contract in
``pyproject.toml``): **dependency inversion.** The scenario layer declares the seam,
:mod:`toolbox.scenarios.networks` (a ``NetworkSource`` protocol, a finder hook and a typed lazy
``ScenarioNetworks``); this module registers :func:`find_bundle` as the finder when it is imported, and
:class:`Bundle` is a ``NetworkSource``. The alternative, the command line attaching a bundle to the
scenario it resolved, would leave the Python API (``scenarios.get("vehicle_pedestrian").value``, the
notebooks, the tests) without networks, so it is used only where a scenario has no network properties of
its own: :func:`attach_networks` gives a declared scenario (a ``DeclaredScenario`` of a user's module) the
networks of its bundle as attributes, so that the capability checks (:mod:`toolbox.scenarios.capabilities`)
see exactly the networks the bundle holds, and :func:`~toolbox.networks.resolve.resolve_scenario` (every ``--scenario`` of the
command line, the pytest plugin) does it for the scenario it resolves.

>>> from toolbox import scenarios
>>> bundle = find_bundle(scenarios.get("vehicle_pedestrian"))     # doctest: +SKIP
>>> bundle.names                                                  # doctest: +SKIP
('adversary', 'fallback', 'inference_score', 'inference_score_free', 'physical_fallback', 'physical_value', 'value')
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from toolbox.networks.artifacts import ARTIFACT_ROOT, ArtifactDirectory, network_from_bytes, safetensors_metadata
from toolbox.scenario_options import importable_working_directory
from toolbox.scenarios.capabilities import Trainable, require
from toolbox.scenarios.networks import NETWORK_NAMES, NetworkSource, ScenarioNetworks

__all__ = ["MANIFEST_NAME", "MANIFEST_FORMAT", "BUNDLE_DIR_VARIABLE", "ARTIFACT_DIR_VARIABLE", "BundleArtifact",
           "BundleManifest", "Bundle", "BundleNotFoundError", "scenario_fingerprint", "write_bundle", "load_bundle",
           "find_bundle", "attach_networks", "install_bundle", "user_bundle_root", "user_bundle_directory",
           "package_bundle_directory", "read_manifest", "main"]

MANIFEST_NAME = "bundle.json"
MANIFEST_FORMAT = "toolbox-bundle/1"
BUNDLE_DIR_VARIABLE = "TOOLBOX_BUNDLE_DIR"
"""The environment variable that replaces the root of the user's bundles (``~/.cache/toolbox/bundles``)."""
ARTIFACT_DIR_VARIABLE = "TOOLBOX_ARTIFACT_DIR"
"""The environment variable naming a directory of artifacts, without a manifest, that overrides the search."""


class BundleNotFoundError(FileNotFoundError, ValueError):
    """No bundle of the scenario's declaration was found; the message lists where the search looked."""


@dataclass(frozen=True)
class BundleArtifact:
    """One artifact of a bundle, as the manifest records it.

    Attributes:
        file: the ``.safetensors`` file's name, inside the bundle's directory.
        sha256: the SHA-256 of that file's bytes (64 hex digits).
        kind: the network's kind (``NetworkSpec.kind``).
        features: the feature set it reads (``NetworkSpec.features``).
    """

    file: str
    sha256: str
    kind: str
    features: str

    def to_dict(self) -> dict[str, str]:
        return {"file": self.file, "sha256": self.sha256, "kind": self.kind, "features": self.features}


@dataclass(frozen=True)
class BundleManifest:
    """What ``bundle.json`` records.

    Attributes:
        scenario: the scenario's name.
        fingerprint: its declaration's fingerprint (``scenario.declaration.fingerprint()``).
        artifacts: by name (``value``, ``fallback``, ...).
        provenance: how the manifest was made (``attached``, ``command``, ...), strings.
    """

    scenario: str
    fingerprint: str
    artifacts: Mapping[str, BundleArtifact]
    provenance: Mapping[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"format": MANIFEST_FORMAT, "scenario": self.scenario, "fingerprint": self.fingerprint,
                "artifacts": {name: self.artifacts[name].to_dict() for name in sorted(self.artifacts)},
                "provenance": dict(sorted(self.provenance.items()))}

    def to_json(self) -> str:
        """The manifest's text: sorted keys, two-space indents, a final newline (the same bytes for the same
        content, so that a re-created manifest shows no diff)."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True, ensure_ascii=False) + "\n"

    @classmethod
    def from_dict(cls, data: Any, where: str = "the manifest") -> "BundleManifest":
        """Parse and check a manifest's JSON object.

        Raises:
            ValueError: naming the field that is missing or malformed.
        """
        if not isinstance(data, dict):
            raise ValueError(f"{where} must be a JSON object, got {type(data).__name__}")
        if data.get("format") != MANIFEST_FORMAT:
            raise ValueError(f"{where} has format {data.get('format')!r}; expected {MANIFEST_FORMAT!r}")
        for key in ("scenario", "fingerprint"):
            if not isinstance(data.get(key), str) or not data[key]:
                raise ValueError(f"{where} must record a nonempty string {key!r}, got {data.get(key)!r}")
        if not _is_sha256(data["fingerprint"]):
            raise ValueError(f"{where}: fingerprint must be 64 hex digits, got {data['fingerprint']!r}")
        raw = data.get("artifacts")
        if not isinstance(raw, dict) or not raw:
            raise ValueError(f"{where} must list its artifacts (a nonempty object 'artifacts'), got {raw!r}")
        artifacts = {}
        for name, entry in raw.items():
            fields = ("file", "sha256", "kind", "features")
            if not isinstance(entry, dict) or any(not isinstance(entry.get(k), str) for k in fields):
                raise ValueError(f"{where}: artifact {name!r} must record strings {fields}, got {entry!r}")
            if not _is_sha256(entry["sha256"]) or Path(entry["file"]).name != entry["file"]:
                raise ValueError(f"{where}: artifact {name!r} must name a file in the bundle and its 64-hex sha256, "
                                 f"got {entry!r}")
            artifacts[str(name)] = BundleArtifact(**{k: entry[k] for k in fields})
        provenance = data.get("provenance", {})
        if not isinstance(provenance, dict) or any(not isinstance(v, str) for v in provenance.values()):
            raise ValueError(f"{where}: provenance must be an object of strings, got {provenance!r}")
        return cls(data["scenario"], data["fingerprint"], artifacts, dict(provenance))


@dataclass(frozen=True)
class Bundle:
    """A bundle checked against a scenario (what :func:`load_bundle` returns): a
    :class:`~toolbox.scenarios.networks.NetworkSource`.

    Attributes:
        directory: where its files are.
        manifest: its manifest.
    """

    directory: Path
    manifest: BundleManifest

    @property
    def names(self) -> tuple[str, ...]:
        """The artifacts it holds, sorted."""
        return tuple(sorted(self.manifest.artifacts))

    @property
    def fingerprint(self) -> str:
        """The declaration fingerprint it is keyed by."""
        return self.manifest.fingerprint

    def describe(self) -> str:
        return (f"bundle {self.directory} (scenario {self.manifest.scenario!r}, fingerprint "
                f"{self.manifest.fingerprint[:12]}…)")

    def load(self, name: str, scenario: Any, *, dtype: torch.dtype = torch.float32,
             device: str | torch.device = "cpu") -> torch.nn.Module:
        """Network ``name`` wired to ``scenario``'s own feature Functions; the bytes loaded are the bytes hashed.

        Raises:
            FileNotFoundError: the bundle holds no artifact ``name`` (the message lists those it holds).
            ValueError: ``scenario`` has another name than the bundle's, or the file's content is not what
                the manifest records.
        """
        scenario_name = getattr(scenario, "name", None)
        if scenario_name != self.manifest.scenario:
            raise ValueError(f"{self.describe()} is for scenario {self.manifest.scenario!r}, not {scenario_name!r}")
        if name not in self.manifest.artifacts:
            raise FileNotFoundError(f"{self.describe()} has no network {name!r}; it holds {list(self.names)} (train "
                                    f"it: toolbox train --scenario ... --stages {name})")
        entry = self.manifest.artifacts[name]
        data = _read_checked(self.directory, name, entry)
        meta = safetensors_metadata(data, str(self.directory / entry.file))
        features = require(scenario, Trainable, purpose=f"loading network {name!r}").feature_function(
            meta["spec"]["features"])
        return network_from_bytes(data, features, dtype=dtype, device=device, where=str(self.directory / entry.file))


def _is_sha256(text: str) -> bool:
    return len(text) == 64 and all(c in "0123456789abcdef" for c in text)


def _read_checked(directory: Path, name: str, entry: BundleArtifact) -> bytes:
    path = directory / entry.file
    if not path.exists():
        raise ValueError(f"bundle {directory} lists artifact {name!r} as {entry.file}, which is missing")
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    if digest != entry.sha256:
        raise ValueError(f"bundle {directory}: {entry.file} has SHA-256 {digest}, but the manifest records "
                         f"{entry.sha256}: the file changed after the manifest was written (re-create the manifest "
                         "only if the new file is meant to ship)")
    return data


_FINGERPRINTS: "weakref.WeakKeyDictionary[Any, str]" = weakref.WeakKeyDictionary()


def scenario_fingerprint(scenario: Any) -> str:
    """``scenario.declaration.fingerprint()``, computed once per scenario object.

    Raises:
        ValueError: ``scenario`` has no declaration (it is not an InteractionScenario).
    """
    try:
        return _FINGERPRINTS[scenario]
    except (KeyError, TypeError):
        pass
    declaration = getattr(scenario, "declaration", None)
    if declaration is None or not callable(getattr(declaration, "fingerprint", None)):
        raise ValueError(f"scenario must be an InteractionScenario (with a declaration), got {type(scenario).__name__}")
    fingerprint = declaration.fingerprint()
    try:
        _FINGERPRINTS[scenario] = fingerprint
    except TypeError:  # not weak-referenceable: recomputed next time
        pass
    return fingerprint


def _artifact_entry(directory: Path, name: str, stem: str, scenario_name: str) -> BundleArtifact:
    weights = directory / f"{stem}.safetensors"
    if not weights.exists():
        raise FileNotFoundError(f"no artifact {stem!r} in {directory} ({weights.name} is missing)")
    data = weights.read_bytes()
    meta = safetensors_metadata(data, str(weights))
    recorded = meta.get("scenario")
    if recorded is not None and recorded != scenario_name:
        raise ValueError(f"artifact {weights} records scenario {recorded!r}, not {scenario_name!r}: it belongs to "
                         "another scenario's bundle")
    spec = meta.get("spec")
    if not isinstance(spec, dict) or not isinstance(spec.get("kind"), str) or not isinstance(spec.get("features"), str):
        raise ValueError(f"artifact {weights} has no network spec (kind, features) in its metadata")
    return BundleArtifact(file=f"{name}.safetensors", sha256=hashlib.sha256(data).hexdigest(), kind=spec["kind"],
                          features=spec["features"])


def _artifact_names(directory: Path) -> list[str]:
    """The artifacts of ``directory``: every ``<name>.safetensors`` with a ``<name>.json`` beside it."""
    return sorted(p.stem for p in directory.glob("*.safetensors") if p.with_suffix(".json").exists())


def write_bundle(directory: str | Path, scenario: Any, *, artifacts: Sequence[str] | None = None,
                 provenance: Mapping[str, str] | None = None) -> Bundle:
    """Write the manifest of the artifacts in ``directory``, keyed by ``scenario``'s name and fingerprint.

    Args:
        directory: holds ``<name>.safetensors`` and ``<name>.json`` per artifact.
        scenario: the scenario the networks were trained for (its declaration is fingerprinted now).
        artifacts: the names to list; default every ``<name>.safetensors`` with a ``<name>.json`` beside it.
        provenance: how the bundle was made, e.g. ``{"attached": "after training", "command": "..."}``.

    Returns:
        The bundle, as :func:`load_bundle` would return it.

    Raises:
        FileNotFoundError: ``directory`` or a named artifact is missing.
        ValueError: no artifacts; an artifact recording another scenario name, or without a network spec.
    """
    directory = Path(directory)
    manifest = _manifest(directory, scenario, artifacts, provenance)
    (directory / MANIFEST_NAME).write_text(manifest.to_json(), encoding="utf-8")
    return Bundle(directory, manifest)


def _manifest(directory: Path, scenario: Any, artifacts: Sequence[str] | None,
              provenance: Mapping[str, str] | None) -> BundleManifest:
    """The manifest :func:`write_bundle` writes (nothing is written)."""
    if not directory.is_dir():
        raise FileNotFoundError(f"directory {directory} does not exist")
    name = _scenario_name(scenario)
    names = _artifact_names(directory) if artifacts is None else list(artifacts)
    if not names:
        raise ValueError(f"directory {directory} holds no artifacts (<name>.safetensors with <name>.json)")
    entries = {n: _artifact_entry(directory, n, n, name) for n in names}
    provenance = dict(provenance or {})
    if any(not isinstance(k, str) or not isinstance(v, str) for k, v in provenance.items()):
        raise ValueError(f"provenance must map strings to strings, got {provenance!r}")
    return BundleManifest(name, scenario_fingerprint(scenario), entries, provenance)


def read_manifest(directory: Path) -> BundleManifest:
    """The manifest of the bundle in ``directory`` (checked: its format and fields; raises ValueError otherwise)."""
    path = directory / MANIFEST_NAME
    if not path.exists():
        raise FileNotFoundError(f"no bundle at {directory}: {MANIFEST_NAME} is missing (write one with "
                                "toolbox.networks.bundle.write_bundle, or train with toolbox train)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as error:
        raise ValueError(f"bundle manifest {path} is not JSON ({error})") from error
    return BundleManifest.from_dict(data, str(path))


def load_bundle(directory: str | Path, scenario: Any) -> Bundle:
    """The bundle in ``directory``, checked against ``scenario``.

    Args:
        directory: a bundle directory (with ``bundle.json``).
        scenario: the scenario whose networks it must hold.

    Raises:
        FileNotFoundError: no manifest in ``directory``.
        ValueError: the manifest names another scenario, or records another declaration fingerprint (the
            message names both hashes); an artifact it lists is missing or has other bytes than it records.
    """
    directory = Path(directory)
    manifest = read_manifest(directory)
    name, fingerprint = _scenario_name(scenario), scenario_fingerprint(scenario)
    if manifest.scenario != name:
        raise ValueError(f"bundle {directory} is for scenario {manifest.scenario!r} (fingerprint {manifest.fingerprint}), "
                         f"not {name!r} (fingerprint {fingerprint})")
    if manifest.fingerprint != fingerprint:
        raise ValueError(f"bundle {directory} was made for another declaration of scenario {name!r}: the bundle's "
                         f"fingerprint is {manifest.fingerprint}, this declaration's is {fingerprint} (retrain with "
                         f"toolbox train --scenario ..., or, if the change cannot affect the networks, re-create the "
                         f"manifest with python -m toolbox.networks.bundle --write-manifest SCENARIO --directory "
                         f"{directory})")
    for artifact, entry in manifest.artifacts.items():
        _read_checked(directory, artifact, entry)
    return Bundle(directory, manifest)


def _scenario_name(scenario: Any) -> str:
    name = getattr(scenario, "name", None)
    if not isinstance(name, str) or not name:
        raise ValueError(f"scenario must have a nonempty name, got {type(scenario).__name__} named {name!r}")
    return name


def user_bundle_root() -> Path:
    """The root of the user's bundles: ``TOOLBOX_BUNDLE_DIR`` if set, else ``$XDG_CACHE_HOME/toolbox/bundles``
    (``~/.cache/toolbox/bundles``)."""
    if os.environ.get(BUNDLE_DIR_VARIABLE):
        return Path(os.environ[BUNDLE_DIR_VARIABLE]).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path("~/.cache").expanduser())
    return Path(cache) / "toolbox" / "bundles"


def user_bundle_directory(scenario: Any) -> Path:
    """Where :func:`install_bundle` puts ``scenario``'s bundle: ``<root>/<name>-<fingerprint[:12]>``."""
    return user_bundle_root() / f"{_safe(_scenario_name(scenario))}-{scenario_fingerprint(scenario)[:12]}"


def package_bundle_directory(scenario: Any) -> Path:
    """Where the package ships ``scenario``'s bundle: ``toolbox/artifacts/<name>``."""
    return ARTIFACT_ROOT / _safe(_scenario_name(scenario))


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in name)


def find_bundle(scenario: Any, directory: str | Path | None = None) -> NetworkSource:
    """The source of ``scenario``'s networks, searched in the order the module's docstring gives.

    Args:
        scenario: the scenario.
        directory: an explicit bundle directory: then only it is tried, and it must match.

    Returns:
        A :class:`Bundle` (or, under ``TOOLBOX_ARTIFACT_DIR``, an :class:`~toolbox.networks.artifacts.ArtifactDirectory`).

    Raises:
        BundleNotFoundError: nothing matches (the message lists every place searched and why each was passed
            over; a package bundle of another declaration: both fingerprints), or the declaration cannot be
            fingerprinted.
        ValueError: ``directory`` holds a bundle of another scenario or declaration (see :func:`load_bundle`).
    """
    if directory is not None:
        return load_bundle(directory, scenario)
    if os.environ.get(ARTIFACT_DIR_VARIABLE):
        return ArtifactDirectory(os.environ[ARTIFACT_DIR_VARIABLE])
    name = _scenario_name(scenario)
    try:
        fingerprint = scenario_fingerprint(scenario)
    except ValueError as error:  # e.g. a prior whose source inspect cannot read, and no version
        raise BundleNotFoundError(f"no networks for scenario {name!r}: its declaration cannot be fingerprinted, so no "
                                  f"bundle can be keyed by it ({error})") from error
    searched = []
    package = package_bundle_directory(scenario)
    if (package / MANIFEST_NAME).exists():
        manifest = read_manifest(package)
        if manifest.scenario == name and manifest.fingerprint == fingerprint:
            return load_bundle(package, scenario)
        searched.append(f"{package}: the shipped bundle of scenario {manifest.scenario!r} is for fingerprint "
                        f"{manifest.fingerprint}, this declaration's is {fingerprint}")
    else:
        searched.append(f"{package}: no {MANIFEST_NAME}")
    user = user_bundle_directory(scenario)
    if (user / MANIFEST_NAME).exists():
        return load_bundle(user, scenario)
    searched.append(f"{user}: no {MANIFEST_NAME}")
    raise BundleNotFoundError(f"no networks for scenario {name!r} (declaration fingerprint {fingerprint[:12]}…): "
                              f"train them with toolbox train --scenario ..., or pass --bundle DIR; searched\n  "
                              + "\n  ".join(searched))


def attach_networks(scenario: Any, source: NetworkSource | None = None) -> Any:
    """Give ``scenario`` the networks of ``source`` (default: :func:`find_bundle`'s); return ``scenario``.

    A scenario with network properties of its own (``scenario.networks``, a
    :class:`~toolbox.scenarios.networks.ScenarioNetworks`: the shipped ones) takes the source, and loads
    each network on first use. Any other scenario (a ``DeclaredScenario``) gets every network of the
    source, loaded now, as an attribute (``scenario.value``, ``scenario.fallback``, ...), so that the
    capability checks see what the bundle holds and nothing more.

    Raises:
        ValueError: a bundle of another scenario or declaration; a scenario whose class defines a network
            attribute itself (it would hide the attached one).
        BundleNotFoundError: ``source`` is None and no bundle is found.
    """
    if source is None:
        source = find_bundle(scenario)
    if isinstance(source, Bundle):
        if source.manifest.scenario != _scenario_name(scenario) or source.fingerprint != scenario_fingerprint(scenario):
            load_bundle(source.directory, scenario)  # raises, naming both names or both hashes
    networks = _static(scenario, "networks")
    if isinstance(networks, ScenarioNetworks):
        networks.attach(source)
        return scenario
    shadowed = [n for n in source.names if n in NETWORK_NAMES and _static(type(scenario), n) is not None]
    if shadowed:
        raise ValueError(f"scenario {_scenario_name(scenario)!r} ({type(scenario).__name__}) defines {shadowed} "
                         "itself; give it a ScenarioNetworks as .networks to take networks from a bundle")
    holder = ScenarioNetworks(source)
    loaded = {n: holder.load(scenario, n) for n in source.names if n in NETWORK_NAMES}
    scenario.networks = holder
    for n, module in loaded.items():
        setattr(scenario, n, module)
    return scenario


def _static(obj: Any, name: str) -> Any:
    import inspect

    try:
        return inspect.getattr_static(obj, name)
    except AttributeError:
        return None


def install_bundle(source_dir: str | Path, scenario: Any, destination: str | Path | None = None, *,
                   artifacts: Mapping[str, str] | None = None, command: str | None = None) -> Path:
    """Copy finished artifacts into a bundle directory and write its manifest; return the directory.

    What ``toolbox train`` calls at its end, so that every other command finds the networks with no flag. An
    earlier bundle of the same declaration in ``destination`` keeps its other artifacts (a run of some stages
    adds to it); one of another declaration, or whose files changed, is replaced.

    Args:
        source_dir: holds the finished ``<stem>.safetensors`` + ``<stem>.json``.
        scenario: the scenario they were trained for.
        destination: the bundle directory (default :func:`user_bundle_directory`); ``source_dir`` itself
            writes the manifest in place (e.g. ``toolbox train --ship``).
        artifacts: shipped name -> stem in ``source_dir`` (e.g. ``{"adversary": "adversary_br"}``); default
            every artifact of ``source_dir`` under its own name.
        command: recorded in the manifest (default this process's command line).

    Raises:
        FileNotFoundError: ``source_dir`` or a named artifact is missing.
        ValueError: no artifacts; an artifact recording another scenario name.
    """
    source = Path(source_dir)
    if not source.is_dir():
        raise FileNotFoundError(f"source_dir {source} does not exist")
    mapping = dict(artifacts) if artifacts is not None else {n: n for n in _artifact_names(source)}
    if not mapping:
        raise ValueError(f"source_dir {source} holds no artifacts (<name>.safetensors with <name>.json)")
    name = _scenario_name(scenario)
    for shipped, stem in mapping.items():
        _artifact_entry(source, shipped, stem, name)  # every artifact checked before anything is copied
    target = Path(destination) if destination is not None else user_bundle_directory(scenario)
    target.mkdir(parents=True, exist_ok=True)
    kept = _still_valid(target, scenario, exclude=set(mapping))
    for shipped, stem in mapping.items():
        for suffix in (".safetensors", ".json"):
            src, dst = source / f"{stem}{suffix}", target / f"{shipped}{suffix}"
            if src.exists() and src.resolve() != dst.resolve():
                shutil.copy2(src, dst)
    write_bundle(target, scenario, artifacts=sorted(set(mapping) | kept), provenance={
        "attached": "at the end of training (toolbox.networks.bundle.install_bundle)",
        "command": command if command is not None else " ".join(["toolbox"] + sys.argv[1:])})
    return target


def _still_valid(directory: Path, scenario: Any, exclude: set[str]) -> set[str]:
    """The artifacts, but ``exclude``, that an earlier manifest of the same scenario and declaration in
    ``directory`` lists and whose bytes are still the ones it records (a run that trains some stages adds them
    to the bundle instead of dropping the others)."""
    try:
        earlier = read_manifest(directory)
    except (FileNotFoundError, ValueError):
        return set()
    if earlier.scenario != _scenario_name(scenario) or earlier.fingerprint != scenario_fingerprint(scenario):
        return set()
    kept = set()
    for name, entry in earlier.artifacts.items():
        if name in exclude:
            continue
        try:
            _read_checked(directory, name, entry)
        except ValueError:
            continue  # missing or changed since: not carried over
        kept.add(name)
    return kept


# ---- re-creating the shipped manifests ----------------------------------------------------------------------
def main(argv: Sequence[str] | None = None) -> int:
    """``python -m toolbox.networks.bundle --write-manifest SCENARIO [--directory DIR] [--check]``.

    Writes (or, with ``--check``, only compares) the manifest of a bundle directory (default the package's
    ``toolbox/artifacts/<name>/``) for the scenario's current declaration, listing every artifact there; the
    manifest records that it was attached after training, by this command. Returns 0, or 1 when ``--check``
    finds the manifest missing or out of date.
    """
    parser = argparse.ArgumentParser(prog="python -m toolbox.networks.bundle", description="Write a bundle manifest.")
    parser.add_argument("--write-manifest", metavar="SCENARIO", required=True,
                        help="the scenario (a registered name or package.module:attribute)")
    parser.add_argument("--directory", default=None, help="the bundle directory (default: the package's)")
    parser.add_argument("--check", action="store_true", help="compare with the existing manifest instead of writing")
    args = parser.parse_args(argv)
    from toolbox import scenarios

    if ":" in args.write_manifest:
        importable_working_directory()
    scenario = scenarios.get(args.write_manifest)
    directory = Path(args.directory) if args.directory else package_bundle_directory(scenario)
    command = f"python -m toolbox.networks.bundle --write-manifest {args.write_manifest}" + (
        f" --directory {args.directory}" if args.directory else "")
    manifest = _manifest(directory, scenario, None, {
        "attached": "after training: the networks predate the manifest, which records the fingerprint of the "
                    "declaration they ship with, computed when the manifest was written",
        "command": command})
    path = directory / MANIFEST_NAME
    if args.check:
        old = path.read_text(encoding="utf-8") if path.exists() else None
        if old != manifest.to_json():
            print(f"{path} is {'missing' if old is None else 'out of date'} (the declaration's fingerprint is "
                  f"{manifest.fingerprint}); re-create it with {command}")
            return 1
        print(f"{path} is up to date")
        return 0
    path.write_text(manifest.to_json(), encoding="utf-8")
    print(f"wrote {path} (scenario {manifest.scenario!r}, fingerprint {manifest.fingerprint}, "
          f"{len(manifest.artifacts)} artifacts)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

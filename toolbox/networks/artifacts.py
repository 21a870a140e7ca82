"""Trained networks as weights-only safetensors files with JSON metadata, shipped inside the package.

Each artifact ``<name>`` of scenario ``<scenario>`` is two files under ``toolbox/artifacts/<scenario>/``:
``<name>.safetensors`` (the weights, plus the metadata as a string) and ``<name>.json`` (the same
metadata, readable): the network spec, the command, seed and commit that made it, and its metrics.
The directory is a bundle (:mod:`toolbox.networks.bundle`): its ``bundle.json`` keys it by the scenario's
name and declaration fingerprint and records each artifact's content hash.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

import torch
from safetensors.torch import save_file

from toolbox.networks.modules import NetworkSpec, build_network
from toolbox.scenarios.capabilities import Trainable, require
from toolbox.scenarios.networks import register_network_finder

__all__ = ["ARTIFACT_ROOT", "save_network", "load_network", "network_from_bytes", "safetensors_metadata",
           "load_artifact", "artifact_metadata", "ArtifactDirectory", "parameters_hash", "git_commit", "network_hash"]

ARTIFACT_ROOT = Path(__file__).resolve().parent.parent / "artifacts"


def git_commit() -> str:
    """The current git commit of the toolbox checkout, or "unknown"."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ARTIFACT_ROOT.parent, capture_output=True,
                             text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ARTIFACT_ROOT.parent,
                               capture_output=True, text=True, timeout=10)
        return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def network_hash(module: torch.nn.Module) -> str:
    """SHA-256 of what a network computes: its class, spec (if any), and every state tensor's name,
    shape and bytes (as float32 on the CPU, as shipped).

    Two modules with equal hashes compute the same function of the same features; metadata such as
    the creation time or commit does not enter it. A parameter-free module (a closed form) is hashed
    by its class and ``describe()`` text.

    Args:
        module: a torch module, e.g. a shipped network.

    Returns:
        64 hex digits.
    """
    if not isinstance(module, torch.nn.Module):
        raise ValueError(f"module must be a torch.nn.Module, got {type(module).__name__}")
    digest = hashlib.sha256()
    digest.update(f"{type(module).__module__}.{type(module).__qualname__}".encode())
    spec = getattr(module, "spec", None)
    if spec is not None and hasattr(spec, "to_dict"):
        digest.update(json.dumps(spec.to_dict(), sort_keys=True).encode())
    state = module.state_dict()
    describe = getattr(module, "describe", None) if not state else None
    if describe is not None:
        digest.update(str(describe()).encode())
    for name in sorted(state):
        tensor = state[name].detach().to(device="cpu", dtype=torch.float32).contiguous()
        digest.update(f"{name}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()


def save_network(module: torch.nn.Module, path: str | Path, metadata: dict) -> Path:
    """Write ``module``'s weights to ``path`` (.safetensors) and its metadata beside it (.json)."""
    path = Path(path).with_suffix(".safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(metadata)
    spec = getattr(module, "spec", None)
    if not isinstance(spec, NetworkSpec):
        raise ValueError(f"save_network needs a network with a NetworkSpec (its spec), got {type(module).__name__}")
    meta["spec"] = spec.to_dict()
    tensors = {k: v.detach().to(torch.float32).contiguous().cpu() for k, v in module.state_dict().items()}
    save_file(tensors, str(path), metadata={"toolbox": json.dumps(meta, sort_keys=True)})
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return path


def load_network(path: str | Path, features, *, dtype: torch.dtype = torch.float32,
                 device: str | torch.device = "cpu") -> torch.nn.Module:
    """Rebuild the network saved at ``path`` reading ``features``; weights only, never unpickled."""
    path = Path(path).with_suffix(".safetensors")
    if not path.exists():
        raise FileNotFoundError(f"no trained network at {path}; run `toolbox train` to make one")
    return network_from_bytes(path.read_bytes(), features, dtype=dtype, device=device, where=str(path))


def safetensors_metadata(data: bytes, where: str = "the file") -> dict:
    """The toolbox metadata embedded in the bytes of a ``.safetensors`` file (what :func:`save_network` wrote).

    Raises:
        ValueError: the bytes are not a safetensors file with toolbox metadata.
    """
    try:
        size = int.from_bytes(data[:8], "little")
        header = json.loads(data[8:8 + size].decode("utf-8"))
        return json.loads(header["__metadata__"]["toolbox"])
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as error:
        raise ValueError(f"{where} is not a safetensors file with toolbox metadata ({error})") from error


def network_from_bytes(data: bytes, features, *, dtype: torch.dtype = torch.float32,
                       device: str | torch.device = "cpu", where: str = "the file") -> torch.nn.Module:
    """Rebuild a network from the bytes of its ``.safetensors`` file (so that the bytes checked are the ones loaded).

    Args:
        data: the file's bytes.
        features: the feature Function it reads (the scenario's ``feature_function(spec.features)``).
        dtype: the network's dtype.
        device: the network's device.
        where: the file's name, for messages.

    Returns:
        The network in eval mode, without gradients, its metadata as ``module.metadata``.
    """
    from safetensors.torch import load as load_tensors

    meta = safetensors_metadata(data, where)
    module = build_network(NetworkSpec.from_dict(meta["spec"]), features)
    module.load_state_dict(load_tensors(data))
    setattr(module, "metadata", meta)  # the spec, provenance and metrics, as saved
    return module.to(device=device, dtype=dtype).eval().requires_grad_(False)


def artifact_metadata(scenario: str, name: str) -> dict:
    """The metadata JSON of a shipped artifact."""
    return json.loads((ARTIFACT_ROOT / scenario / f"{name}.json").read_text())


def load_artifact(scenario, name: str, *, dtype: torch.dtype = torch.float32,
                  device: str | torch.device = "cpu") -> torch.nn.Module:
    """Load artifact ``name`` of ``scenario`` from the bundle :func:`toolbox.networks.bundle.find_bundle` finds,
    wired to that scenario's own feature Functions.

    Args:
        scenario: the scenario object (preferred: its own features are used, so a scenario built with
            custom parameters gets networks wired to them), or a registered scenario name.
        name: the artifact's name (``value``, ``fallback``, …).
        dtype: the network's dtype.
        device: the network's device.

    The bundle is keyed by the scenario's name and declaration fingerprint (see :mod:`toolbox.networks.bundle`).
    ``TOOLBOX_ARTIFACT_DIR`` (a directory of ``<name>.safetensors`` + ``<name>.json``, without a manifest)
    overrides the search: each artifact there is checked by its own metadata only (an artifact whose metadata
    records another scenario name, or a hash of other scenario parameters (`parameters_hash`), is refused with
    a ValueError).
    """
    from toolbox.networks.bundle import find_bundle

    if isinstance(scenario, str):
        from toolbox import scenarios

        sc = scenarios.get(scenario)
    else:
        sc = scenario
    return find_bundle(sc).load(name, sc, dtype=dtype, device=device)


class ArtifactDirectory:
    """A directory of artifacts without a manifest (``TOOLBOX_ARTIFACT_DIR``), each checked by its own metadata.

    The recorded scenario name and `parameters_hash` of each artifact must be the scenario's; a
    ``bundle.json`` in the directory is not read. Use a bundle (:mod:`toolbox.networks.bundle`) where the
    networks must match a declaration.

    Args:
        directory: holds ``<name>.safetensors`` and ``<name>.json`` per artifact.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)

    @property
    def names(self) -> tuple[str, ...]:
        """The artifacts the directory holds (a ``.safetensors`` with its ``.json``)."""
        if not self.directory.is_dir():
            return ()
        return tuple(sorted(p.stem for p in self.directory.glob("*.safetensors") if p.with_suffix(".json").exists()))

    def describe(self) -> str:
        return f"artifact directory {self.directory} (TOOLBOX_ARTIFACT_DIR, no manifest)"

    def load(self, name: str, scenario, *, dtype: torch.dtype = torch.float32,
             device: str | torch.device = "cpu") -> torch.nn.Module:
        """Artifact ``name`` wired to ``scenario``'s features, after the checks of its metadata.

        Raises:
            FileNotFoundError: no such artifact in the directory.
            ValueError: its metadata records another scenario name or other parameters.
        """
        scenario_name = str(getattr(scenario, "name", scenario))
        path = self.directory / f"{name}.safetensors"
        if not path.with_suffix(".json").exists():
            raise FileNotFoundError(f"no artifact {name!r} for scenario {scenario_name!r} under {self.directory}")
        meta = json.loads(path.with_suffix(".json").read_text())
        recorded = meta.get("scenario")
        if recorded is not None and recorded != scenario_name:
            raise ValueError(f"artifact {path} was trained on scenario {recorded!r}, not {scenario_name!r}")
        recorded_hash = meta.get("parameters_hash")
        if recorded_hash is not None and recorded_hash != parameters_hash(scenario):
            raise ValueError(f"artifact {path} was trained on other parameters of {scenario_name!r} than this "
                             f"scenario's (parameters hash {recorded_hash[:12]}… vs {parameters_hash(scenario)[:12]}…)")
        features = require(scenario, Trainable, purpose=f"loading artifact {name!r}").feature_function(
            meta["spec"]["features"])
        return load_network(path, features, dtype=dtype, device=device)


def parameters_hash(scenario) -> str:
    """SHA-256 of ``repr(scenario.parameters)`` (the frozen settings; ``None`` if it has none)."""
    return hashlib.sha256(repr(getattr(scenario, "parameters", None)).encode()).hexdigest()


def _find_bundle(scenario):
    """:func:`toolbox.networks.bundle.find_bundle`, imported on first use (so that ``python -m
    toolbox.networks.bundle`` does not import the module twice)."""
    from toolbox.networks.bundle import find_bundle

    return find_bundle(scenario)


register_network_finder(_find_bundle)  # the scenario layer's networks come from bundles (toolbox.scenarios.networks)

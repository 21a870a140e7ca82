"""Trained networks as weights-only safetensors files with JSON metadata, shipped inside the package.

Each artifact ``<name>`` of scenario ``<scenario>`` is two files under ``toolbox/artifacts/<scenario>/``:
``<name>.safetensors`` (the weights, plus the metadata as a string) and ``<name>.json`` (the same
metadata, readable): the network spec, the command, seed and commit that made it, and its metrics.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from toolbox.networks.modules import NetworkSpec, build_network
from toolbox.scenarios.capabilities import Trainable, require

__all__ = ["ARTIFACT_ROOT", "save_network", "load_network", "load_artifact", "artifact_metadata", "parameters_hash",
           "git_commit", "network_hash"]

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
    from safetensors import safe_open

    path = Path(path).with_suffix(".safetensors")
    if not path.exists():
        raise FileNotFoundError(f"no trained network at {path}; run `toolbox train` to make one")
    with safe_open(str(path), framework="pt") as f:
        meta = json.loads(f.metadata()["toolbox"])
    module = build_network(NetworkSpec.from_dict(meta["spec"]), features)
    module.load_state_dict(load_file(str(path)))
    module.metadata = meta
    return module.to(device=device, dtype=dtype).eval().requires_grad_(False)


def artifact_metadata(scenario: str, name: str) -> dict:
    """The metadata JSON of a shipped artifact."""
    return json.loads((ARTIFACT_ROOT / scenario / f"{name}.json").read_text())


def load_artifact(scenario, name: str, *, dtype: torch.dtype = torch.float32,
                  device: str | torch.device = "cpu") -> torch.nn.Module:
    """Load shipped artifact ``name`` of ``scenario``, wired to that scenario's own feature Functions.

    Args:
        scenario: the scenario object (preferred: its own features are used, so a scenario built with
            custom parameters gets networks wired to them), or a registered scenario name.
        name: the artifact's name (``value``, ``fallback``, …).
        dtype: the network's dtype.
        device: the network's device.

    The artifacts are looked up under the scenario's name. ``TOOLBOX_ARTIFACT_DIR`` (a directory of
    ``<name>.safetensors`` + ``<name>.json``) overrides the shipped ones, e.g. to use networks from
    ``toolbox train --out DIR``. An artifact whose metadata records another scenario name, or a hash of
    other scenario parameters (`parameters_hash`), is refused with a ValueError.
    """
    import os

    if isinstance(scenario, str):
        from toolbox import scenarios

        sc = scenarios.get(scenario)
    else:
        sc = scenario
    scenario_name = str(getattr(sc, "name", scenario))
    root = Path(os.environ["TOOLBOX_ARTIFACT_DIR"]) if os.environ.get("TOOLBOX_ARTIFACT_DIR") else ARTIFACT_ROOT / scenario_name
    path = root / f"{name}.safetensors"
    meta = json.loads((path.with_suffix(".json")).read_text()) if path.with_suffix(".json").exists() else None
    if meta is None:
        raise FileNotFoundError(f"no artifact {name!r} for scenario {scenario_name!r} under {root}")
    recorded = meta.get("scenario")
    if recorded is not None and recorded != scenario_name:
        raise ValueError(f"artifact {path} was trained on scenario {recorded!r}, not {scenario_name!r}")
    recorded_hash = meta.get("parameters_hash")
    if recorded_hash is not None and recorded_hash != parameters_hash(sc):
        raise ValueError(f"artifact {path} was trained on other parameters of {scenario_name!r} than this "
                         f"scenario's (parameters hash {recorded_hash[:12]}… vs {parameters_hash(sc)[:12]}…)")
    features = require(sc, Trainable, purpose=f"loading artifact {name!r}").feature_function(meta["spec"]["features"])
    return load_network(path, features, dtype=dtype, device=device)


def parameters_hash(scenario) -> str:
    """SHA-256 of ``repr(scenario.parameters)`` (the frozen settings; ``None`` if it has none)."""
    import hashlib

    return hashlib.sha256(repr(getattr(scenario, "parameters", None)).encode()).hexdigest()

"""Checkpoints of certificate runs: finished shards and finished certificates on disk, so a killed run resumes.

A `CheckpointStore` is one directory per run identity. The identity is a dict of everything that decides
the result (method, δ, N, β, seed, T, shard size, scenario, filter and opponent descriptions and a
`fingerprint` of their network weights); its SHA-256 names the sub-directory, so a run with other settings,
or retrained networks, never reads another run's files. Inside:

* ``identity.json``: the identity, for people;
* ``shard-000012.npz``: the per-trial arrays of shard 12 (`toolbox.conformal.verify` writes one per
  finished shard);
* ``certificate-<name>.json``: a finished `Certificate`.

Every file is written to a temporary name and renamed into place (``os.replace``, atomic on POSIX), so a
run killed at any instant leaves either the whole file or none. Results are bit-identical whatever the
shard size and executor (``tests/test_determinism.py``), so a shard or certificate read back is exactly the
one a fresh computation would give; a restarted run therefore gives identical results while redoing no
finished shard or certificate.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import numpy as np

from toolbox.conformal.certificate import Certificate
from toolbox.identity import safe_describe

__all__ = ["CheckpointStore", "fingerprint"]


def fingerprint(*objects: Any) -> str:
    """SHA-256 over the descriptions and network weights of ``objects`` (a scenario, filter, opponent, …).

    Each object contributes its type, its ``describe()`` (when it has one), its ``parameters`` (a scenario's
    settings dataclass) and, for itself and its attributes ``value``, ``fallback``, ``inference_score`` that are
    torch modules, every tensor of their ``state_dict``. So retraining a network changes the fingerprint.

    Args:
        objects: anything; ``None`` entries are skipped.
    """
    digest = hashlib.sha256()
    for thing in objects:
        if thing is None:
            continue
        digest.update(type(thing).__qualname__.encode())
        digest.update(safe_describe(thing).encode())
        parameters = getattr(thing, "parameters", None)
        if parameters is not None and not callable(parameters):
            digest.update(repr(parameters).encode())
        modules = [thing] + [getattr(thing, name, None) for name in ("value", "fallback", "inference_score")]
        for module in modules:
            _hash_module(digest, module)
    return digest.hexdigest()


def _hash_module(digest, module: Any) -> None:
    state_dict = getattr(module, "state_dict", None)
    if not callable(state_dict) or not hasattr(module, "parameters"):
        return
    try:
        state = state_dict()
    except Exception:  # noqa: BLE001
        return
    for name, tensor in state.items():
        digest.update(name.encode())
        array = tensor.detach().cpu().contiguous().numpy()
        digest.update(str(array.dtype).encode() + str(array.shape).encode())
        digest.update(array.tobytes())


class CheckpointStore:
    """Finished shards and certificates of one run identity, under ``root / <kind>-<hash of identity>``.

    Args:
        root: the checkpoint directory (created if missing).
        identity: JSON-serialisable dict of everything that decides the result.
        kind: a prefix of the sub-directory, e.g. ``"verify"`` or ``"study"``.

    Attributes:
        directory: the run's sub-directory.
        key: the hash of the identity.
    """

    def __init__(self, root: Union[str, os.PathLike], identity: Mapping[str, Any], *, kind: str = "run") -> None:
        text = json.dumps(dict(identity), sort_keys=True, default=str)
        self.key = hashlib.sha256(text.encode()).hexdigest()
        self.identity = json.loads(text)
        self.directory = Path(root) / f"{kind}-{self.key[:16]}"
        self.directory.mkdir(parents=True, exist_ok=True)
        identity_file = self.directory / "identity.json"
        if not identity_file.exists():
            _atomic_write(identity_file, (json.dumps(self.identity, sort_keys=True, indent=2) + "\n").encode())

    def child(self, name: str) -> "CheckpointStore":
        """A store for a part of this run (e.g. one δ of a study), in a sub-directory named by ``name``."""
        return CheckpointStore(self.directory, {"parent": self.key, "part": name}, kind=_safe(name))

    # ---- shards ---------------------------------------------------------------------------------------
    def shard_path(self, index: int) -> Path:
        return self.directory / f"shard-{int(index):06d}.npz"

    def has_shard(self, index: int) -> bool:
        """Whether shard ``index`` is finished."""
        return self.shard_path(index).exists()

    def load_shard(self, index: int) -> dict[str, np.ndarray]:
        """The arrays saved for shard ``index``."""
        with np.load(self.shard_path(index), allow_pickle=False) as data:
            return {name: data[name].copy() for name in data.files}

    def save_shard(self, index: int, arrays: Mapping[str, np.ndarray]) -> None:
        """Save shard ``index``'s arrays atomically."""
        path = self.shard_path(index)
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                # numpy's stub cannot tell the arrays from its allow_pickle: bool keyword
                np.savez(f, **{name: np.asarray(a) for name, a in arrays.items()})  # type: ignore[arg-type]
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    def finished_shards(self) -> list[int]:
        """Indices of the finished shards, increasing."""
        return sorted(int(p.name[6:12]) for p in self.directory.glob("shard-*.npz"))

    # ---- certificates ---------------------------------------------------------------------------------
    def certificate_path(self, name: str) -> Path:
        return self.directory / f"certificate-{_safe(name)}.json"

    def load_certificate(self, name: str = "certificate") -> Optional[Certificate]:
        """The finished certificate ``name``, or None."""
        path = self.certificate_path(name)
        return Certificate.from_json(path) if path.exists() else None

    def save_certificate(self, certificate: Certificate, name: str = "certificate") -> Path:
        """Save ``certificate`` atomically under ``name``; returns its path."""
        path = self.certificate_path(name)
        _atomic_write(path, (certificate.to_json() + "\n").encode())
        return path


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.+" else "_" for c in str(name))


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise

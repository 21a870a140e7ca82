"""Shipped artifacts are made from a clean commit: no `-dirty` (or unknown) commit in their metadata.

Both copies of the metadata are checked: the readable ``<name>.json`` and the string embedded in
``<name>.safetensors`` (what `load_network` reads). The networks below were trained from a checkout
with uncommitted changes, so their provenance cannot be traced to a commit; they can only be fixed
by retraining from a clean commit (``toolbox train --preset full --seed 0 --ship``, which now
refuses a dirty tree), not by editing the metadata. Until then their tests are strict xfails: they
fail when the metadata becomes clean, so the marker is removed with the retraining.
"""

import json
import re
from pathlib import Path

import pytest
from safetensors import safe_open

from toolbox.networks.artifacts import ARTIFACT_ROOT

DIRTY_TODAY: set[str] = set()  # retrain from a clean commit (toolbox train --preset full --seed 0 --ship) and delete the entry
CLEAN_COMMIT = re.compile(r"[0-9a-f]{40}")


def shipped_metadata() -> list[Path]:
    return sorted(p for p in ARTIFACT_ROOT.rglob("*.json") if p.name != "bundle.json")  # bundle.json: the manifest


def params():
    for path in shipped_metadata():
        name = path.relative_to(ARTIFACT_ROOT).as_posix()
        marks = [pytest.mark.xfail(strict=True, reason="trained from a dirty checkout; retrain from a clean commit "
                                   "with `toolbox train --preset full --seed 0 --ship`")] if name in DIRTY_TODAY else []
        yield pytest.param(path, id=name, marks=marks)


def test_there_are_shipped_artifacts():
    assert len(shipped_metadata()) >= 6
    assert DIRTY_TODAY <= {p.relative_to(ARTIFACT_ROOT).as_posix() for p in shipped_metadata()}


@pytest.mark.parametrize("path", list(params()))
def test_shipped_artifact_records_a_clean_commit(path):
    readable = json.loads(path.read_text(encoding="utf-8"))
    weights = path.with_suffix(".safetensors")
    assert weights.exists(), f"{path} has no weights beside it"
    with safe_open(str(weights), framework="pt") as f:
        embedded = json.loads(f.metadata()["toolbox"])
    for where, meta in (("json", readable), ("safetensors", embedded)):
        commit = meta.get("commit", "")
        assert CLEAN_COMMIT.fullmatch(commit), f"{path} ({where}) records commit {commit!r}: not a clean commit"
    assert readable["commit"] == embedded["commit"], f"{path}: the two metadata copies disagree"


def test_the_check_refuses_dirty_metadata(tmp_path):
    """The predicate itself can fail: a `-dirty` or unknown commit does not match."""
    for commit in ("ebe840bf1d4e678c728af0ecb6c375f72dca479e-dirty", "unknown", ""):
        assert not CLEAN_COMMIT.fullmatch(commit)
    assert CLEAN_COMMIT.fullmatch("ebe840bf1d4e678c728af0ecb6c375f72dca479e")


def test_shipping_refuses_a_dirty_or_unknown_commit(tmp_path, monkeypatch):
    import toolbox.synthesis.pipeline as pipeline

    work = tmp_path / "work"
    work.mkdir()
    (work / "value.safetensors").write_bytes(b"")
    (work / "value.json").write_text(json.dumps({"commit": "0" * 40 + "-dirty"}))
    with pytest.raises(ValueError, match="clean commit"):
        pipeline.check_clean_provenance(work, ("value",))
    (work / "value.json").write_text(json.dumps({"commit": "0" * 40}))
    pipeline.check_clean_provenance(work, ("value",))  # clean: accepted
    monkeypatch.setattr(pipeline, "git_commit", lambda: "1" * 40 + "-dirty")
    with pytest.raises(ValueError, match="clean commit"):
        pipeline.train_all(preset="smoke", seed=0, work_dir=work, out_dir=tmp_path / "out", stages=("value",),
                           progress=False, require_clean=True)

"""Runs that survive faults (issue 11, deliverable 9): checkpoints, restarts after a kill, workers that die.

* A study (and a `toolbox verify`) killed after its first checkpoint, restarted, gives the results of an
  uninterrupted run and recomputes nothing it had finished (the finished files are not rewritten, and the
  restored certificate keeps its first run's wall time).
* A worker process that dies (``os._exit``, injected by the `kill_worker` fixture, which stands `DyingShard` in
  for the worker's shard function; production code has no test hook) is retried, and one that always dies is
  reported by `ShardFailedError`, in a process pool and on Ray. A broken ProcessPoolExecutor is replaced by one
  with the same arguments; an executor whose arguments are unknown is reported, not rebuilt.
"""

import concurrent.futures
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest
import torch

import toolbox
from toolbox import scenarios
from toolbox.conformal import Certificate, ShardFailedError, shards, verify
from toolbox.filters import make_filter

ROOT = Path(toolbox.__file__).resolve().parents[1]

STUDY_SCRIPT = """
import sys, torch
torch.set_num_threads(1)
from toolbox.study import StudySettings, run_study
settings = StudySettings(n=6, levels=(0.0, 0.3), rejection_samples=256, shard_size=4, workers=0)
run_study(settings, sys.argv[1], progress=False, log=lambda line: print(line, flush=True))
"""


def _environment() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env["MPLBACKEND"] = "Agg"
    return env


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], env=_environment(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _run(args: list[str], timeout: float = 900) -> str:
    process = _start(args)
    out, _ = process.communicate(timeout=timeout)
    assert process.returncode == 0, out
    return out


def _kill_when(process: subprocess.Popen, directory: Path, pattern: str, timeout: float = 600) -> list[Path]:
    """SIGKILL ``process`` as soon as a file matching ``pattern`` exists under ``directory``; those files."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = sorted(directory.glob(pattern)) if directory.exists() else []
        if found:
            process.send_signal(signal.SIGKILL)
            process.communicate()
            return sorted(directory.glob(pattern))
        if process.poll() is not None:
            pytest.fail(f"the run ended before writing {pattern}: {process.communicate()[0]}")
        time.sleep(0.05)
    process.kill()
    pytest.fail(f"no {pattern} under {directory} within {timeout} s")


@pytest.mark.slow
def test_killed_study_restarts_with_identical_results_and_redoes_no_finished_certificate(tmp_path):
    out = tmp_path / "killed"
    first = _kill_when(_start(["-c", STUDY_SCRIPT, str(out)]), out / "checkpoints", "*/certificate-*.json")
    assert not (out / "study.json").exists()  # killed before the end
    finished = {path: (path.read_text(), path.stat().st_mtime_ns) for path in first}

    log = _run(["-c", STUDY_SCRIPT, str(out)])
    assert "restored from" in log
    for path, (text, mtime) in finished.items():  # never rewritten
        assert path.read_text() == text and path.stat().st_mtime_ns == mtime
    restarted = json.loads((out / "study.json").read_text())
    restarted_certificates = [Certificate.from_dict(c) for c in restarted["certificates"]]
    for text, _ in finished.values():  # the very certificate of the killed run, wall time included
        assert Certificate.from_json(text) in restarted_certificates

    _run(["-c", STUDY_SCRIPT, str(tmp_path / "reference")])  # uninterrupted
    reference = json.loads((tmp_path / "reference" / "study.json").read_text())
    assert len(restarted_certificates) == len(reference["certificates"]) == 4
    for a, b in zip(restarted_certificates, reference["certificates"]):
        assert a.same_result_as(Certificate.from_dict(b)), a.result_differences(Certificate.from_dict(b))
    assert restarted["rows"] == reference["rows"] and restarted["baseline"] == reference["baseline"]


VERIFY_ARGS = ["-m", "toolbox.cli", "verify", "--method", "jist", "--level", "0.1", "--n-samples", "24",
               "--confidence", "1e-3", "--seed", "2", "--horizon", "20", "--shard-size", "4", "--workers", "0",
               "--no-progress"]


@pytest.mark.slow
def test_killed_verify_restarts_from_its_finished_shards(tmp_path):
    checkpoints = tmp_path / "checkpoints"
    args = VERIFY_ARGS + ["--checkpoint-dir", str(checkpoints), "--json", str(tmp_path / "restarted.json")]
    first = _kill_when(_start(args), checkpoints, "verify-*/shard-*.npz")
    assert not (tmp_path / "restarted.json").exists()
    finished = {path: path.stat().st_mtime_ns for path in first}

    _run(args)
    for path, mtime in finished.items():  # finished shards were read back, not recomputed
        assert path.stat().st_mtime_ns == mtime
    (run_directory,) = checkpoints.glob("verify-*")
    assert len(list(run_directory.glob("shard-*.npz"))) == 6
    _run(VERIFY_ARGS + ["--json", str(tmp_path / "reference.json")])
    restarted = Certificate.from_json(tmp_path / "restarted.json")
    reference = Certificate.from_json(tmp_path / "reference.json")
    assert restarted.same_result_as(reference), restarted.result_differences(reference)
    # a third run returns the saved certificate itself
    again = _run(args[:-2] + ["--json", str(tmp_path / "again.json")])
    assert Certificate.from_json(tmp_path / "again.json") == restarted, again


# ---- workers that die ---------------------------------------------------------------------------------
class DyingShard:
    """Stands in for `toolbox.conformal.shards.rollout_shard_from_payload`, the function a worker process runs per
    shard: the worker (never the test's own process) that starts shard ``index`` dies with ``os._exit(70)``; with
    ``marker``, only if it can create that file, so only once. Pickled by reference (spawned workers import this
    module from the parent's sys.path) or, for Ray, by value."""

    def __init__(self, index: int, marker=None):
        self.index, self.marker, self.caller = index, None if marker is None else str(marker), os.getpid()

    def __call__(self, payload, index, *args):
        if index == self.index and os.getpid() != self.caller and self._first_death():
            os._exit(70)
        return shards.rollout_shard_from_payload(payload, index, *args)  # the real one: nothing is patched here

    def _first_death(self) -> bool:
        if self.marker is None:
            return True
        try:
            os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return False
        return True


@pytest.fixture
def kill_worker(monkeypatch):
    """``kill_worker(index, marker=None)``: from now on in this test, the worker that starts shard ``index`` dies."""
    def arm(index: int, marker=None) -> DyingShard:
        dying = DyingShard(index, marker)
        monkeypatch.setattr(shards, "rollout_shard_from_payload", dying)
        return dying

    return arm


@pytest.fixture(scope="module")
def corridor():
    return scenarios.get("corridor")


@pytest.fixture(scope="module")
def corridor_filter(corridor):
    return make_filter(corridor, "switch", level=0.1)


def _corridor_run(corridor, corridor_filter, executor=None, **options):
    return verify(corridor, corridor_filter, method="directcp", n_samples=60, confidence=1e-3, seed=4, shard_size=10,
                  executor=executor, progress=False, **options)


def _same(first, second):
    assert first.certificate.same_result_as(second.certificate)
    for name in ("safety_score", "inference_failed", "interventions"):
        assert torch.equal(getattr(first.rollouts, name), getattr(second.rollouts, name))


def _pool():
    return ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn"), initializer=torch.set_num_threads,
                               initargs=(1,))


@pytest.mark.slow
def test_a_worker_killed_in_a_process_pool_is_retried(corridor, corridor_filter, tmp_path, kill_worker):
    reference = _corridor_run(corridor, corridor_filter)
    marker = tmp_path / "died"
    kill_worker(3, marker)
    with _pool() as pool, pytest.warns(RuntimeWarning, match="worker died running shard"):
        retried = _corridor_run(corridor, corridor_filter, pool)
    assert marker.exists()  # a worker really died on shard 3
    _same(reference, retried)


@pytest.mark.slow
def test_a_worker_that_always_dies_is_reported_not_lost(corridor, corridor_filter, kill_worker):
    kill_worker(2)
    with _pool() as pool, pytest.warns(RuntimeWarning), pytest.raises(ShardFailedError, match=r"shards \[.*2.*\]"):
        _corridor_run(corridor, corridor_filter, pool, retries=1)


def test_checkpointed_shards_are_reused_by_a_later_run(corridor, corridor_filter, tmp_path, monkeypatch):
    reference = _corridor_run(corridor, corridor_filter, checkpoint_dir=tmp_path)
    (run_directory,) = tmp_path.glob("verify-*")
    assert len(list(run_directory.glob("shard-*.npz"))) == 6
    (run_directory / "certificate-certificate.json").unlink()
    calls = []
    original = shards.rollout_shard
    monkeypatch.setattr(shards, "rollout_shard", lambda *a, **k: calls.append(1) or original(*a, **k))
    again = _corridor_run(corridor, corridor_filter, checkpoint_dir=tmp_path)
    assert not calls  # every shard read back
    _same(reference, again)


@pytest.mark.slow
def test_a_ray_worker_killed_is_retried(corridor, corridor_filter, tmp_path, kill_worker):
    pytest.importorskip("ray", reason="Ray is an optional extra (pip install 'toolbox[ray]')")
    from ray import cloudpickle

    from toolbox.conformal import RayExecutor

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # Ray's workers need not find this module
    reference = _corridor_run(corridor, corridor_filter)
    marker = tmp_path / "died"
    kill_worker(1, marker)
    with RayExecutor(num_cpus=2, include_dashboard=False, log_to_driver=False) as executor, \
            pytest.warns(RuntimeWarning, match="worker died running shard"):
        retried = _corridor_run(corridor, corridor_filter, executor)
    assert marker.exists()
    _same(reference, retried)


class _BreaksAtSubmission:
    """Makes a pool report itself broken on its ``breaks_at``-th submission (and, with ``stays_broken``, on every
    later one, as a broken pool does), as a pool does when a worker died between two submissions (the race
    the CI run of 2026-12-15 hit)."""

    breaks_at: int
    submitted: int
    stays_broken = False

    def submit(self, fn, /, *args, **kwargs):
        self.submitted += 1
        if self.submitted == self.breaks_at or (self.stays_broken and self.submitted > self.breaks_at):
            from concurrent.futures.process import BrokenProcessPool

            raise BrokenProcessPool("a child process terminated abruptly (injected at submit)")
        return super().submit(fn, *args, **kwargs)


class _BreaksOnSubmit(_BreaksAtSubmission, ProcessPoolExecutor):
    """A ``ProcessPoolExecutor`` that breaks on a submission (with ``stays_broken``, for good)."""

    def __init__(self, breaks_at: int, stays_broken: bool = False):
        super().__init__(2, mp_context=multiprocessing.get_context("spawn"), initializer=torch.set_num_threads,
                         initargs=(1,))
        self.breaks_at, self.submitted, self.stays_broken = breaks_at, 0, stays_broken


@pytest.mark.slow
@pytest.mark.parametrize("breaks_at, stays_broken", [(3, False), (2, True)], ids=["breaks once", "stays broken"])
def test_a_pool_that_breaks_at_submission_is_replaced_and_loses_no_shard(corridor, corridor_filter, breaks_at,
                                                                         stays_broken):
    """A broken ProcessPoolExecutor is replaced by one with its arguments (even one that stays broken), and no
    shard is lost."""
    reference = _corridor_run(corridor, corridor_filter)
    pool = _BreaksOnSubmit(breaks_at, stays_broken)
    try:
        with pytest.warns(RuntimeWarning, match="resubmitting"):
            recovered = _corridor_run(corridor, corridor_filter, pool)
    finally:
        pool.shutdown(wait=True)
    _same(recovered, reference)


class _ForeignBreaks(_BreaksAtSubmission, concurrent.futures.Executor):
    """An executor that is not a process pool (its arguments unknown), broken from its first submission."""

    stays_broken = True

    def __init__(self):
        self.breaks_at, self.submitted = 1, 0


def test_a_broken_executor_of_unknown_arguments_is_reported_not_rebuilt(corridor, corridor_filter):
    with pytest.warns(RuntimeWarning, match="resubmitting"), \
            pytest.raises(ShardFailedError, match="cannot be rebuilt.*not a ProcessPoolExecutor"):
        _corridor_run(corridor, corridor_filter, _ForeignBreaks())
"""``toolbox train``: every shipped network of a scenario, from one seed, resumable stage by stage.

The stages are a table (:func:`~toolbox.synthesis.stages.stage_table`); which of them run is decided by what
the scenario provides (:func:`~toolbox.synthesis.stages.plan_stages`): a default stage runs iff the scenario
provides every feature set it reads and its inputs run (or are finished, or shipped); the others are printed
as skipped with the reason, and a stage named in ``stages`` that cannot run is an error. All of it (feature
sets, network inputs, dependencies) is checked before the first stage trains.

Each stage writes a weights-only safetensors file plus metadata (command, seed, overrides, commit, settings,
metrics, the scenario's declaration fingerprint) into the work directory; a rerun skips finished stages and
resumes the value iteration from its checkpoint. ``out_dir`` receives the finished artifacts.

Finished stages and checkpoints are caches keyed by everything that made them (`stage_key`: the stage,
preset and its overrides, settings, seed, the scenario's name and declaration fingerprint, the feature maps
the stage reads, and the content hashes of the upstream networks): a work directory made by other inputs — an edit of the scenario's
dynamics, margin or prior included — is refused with a ValueError instead of being silently reused.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import torch

from toolbox.networks.artifacts import git_commit, load_network, network_hash, parameters_hash, save_network
from toolbox.networks.bundle import install_bundle
from toolbox.scenarios.capabilities import Trainable, require
from toolbox.synthesis.keys import feature_hashes, scenario_fingerprint, scenario_identity
from toolbox.synthesis.presets import FULL, PRESETS, SHORT, SMOKE, TrainingPreset
from toolbox.synthesis.stages import OPTIONAL_STAGES, STAGES, Stage, StagePlan, plan_stages, stage_table

__all__ = ["TrainingPreset", "PRESETS", "FULL", "SMOKE", "SHORT", "Stage", "StagePlan", "TrainingRun", "stage_table",
           "plan_stages", "train_all", "STAGES", "OPTIONAL_STAGES", "check_clean_provenance", "stage_key",
           "resolve_scenario"]


def stage_key(stage: str, preset: str, settings, seed: int, scenario, inputs: dict[str, str], *,
              fingerprint: str | None = None, overrides: Mapping[str, Any] | None = None,
              features: Mapping[str, str] | None = None) -> str:
    """SHA-256 of everything that makes a stage: its name, the preset (name and command-line overrides),
    settings and seed, the scenario (name and ``declaration.fingerprint()``: its serialised Functions, the
    prior's source or declared version, its parameters), the feature maps it reads, and the content hashes
    of its upstream networks.

    Args:
        stage: the stage's name.
        preset: the preset's name.
        settings: the stage's settings (a dataclass).
        seed: the run's seed.
        scenario: the scenario.
        inputs: the upstream networks' hashes by stage name.
        fingerprint: the scenario's fingerprint if already computed (:func:`~toolbox.synthesis.keys.scenario_fingerprint`).
        overrides: the preset's command-line overrides (:attr:`TrainingPreset.overrides`).
        features: the hashes of the feature maps the stage reads (:func:`~toolbox.synthesis.keys.feature_hashes`).

    Raises:
        ValueError: the scenario's fingerprint cannot be computed.
    """
    description = {"stage": stage, "preset": preset, "overrides": dict(sorted(dict(overrides or {}).items())),
                   "settings": dataclasses.asdict(settings), "seed": int(seed),
                   "scenario": scenario_identity(scenario, fingerprint), "features": dict(sorted((features or {}).items())),
                   "inputs": dict(sorted(inputs.items()))}
    return hashlib.sha256(json.dumps(description, sort_keys=True, default=str).encode()).hexdigest()


_CLEAN_COMMIT = re.compile(r"[0-9a-f]{40}")


def check_clean_provenance(work_dir: str | Path, stages: tuple[str, ...]) -> None:
    """Raise a ValueError unless every finished stage in ``work_dir`` records a clean commit (no ``-dirty``), and so
    does the selection that chose it, if one did (``toolbox select --write``)."""
    bad = []
    for stage in stages:
        meta_path = Path(work_dir) / f"{stage}.json"
        if meta_path.exists():
            meta = json.loads(meta_path.read_text())
            commits = [(stage, meta.get("commit", ""))]
            if isinstance(meta.get("selection"), dict):
                commits.append((f"{stage}'s selection", meta["selection"].get("commit", "")))
            bad += [f"{what} ({commit!r})" for what, commit in commits if not _CLEAN_COMMIT.fullmatch(str(commit))]
    if bad:
        raise ValueError(f"shipping needs artifacts made from a clean commit; {', '.join(bad)} in {work_dir} "
                         f"were not: retrain them from a clean checkout (delete them from the work dir; a selection: rerun "
                         f"`toolbox select --write`)")


# ---- one run: the work directory as a cache -----------------------------------------------------------------
@dataclass
class TrainingRun:
    """A training run's context, handed to every stage's trainer: the seeded preset, the scenario and its
    declaration fingerprint (computed once), the work directory (the cache of finished stages, checked by
    :func:`stage_key`) and how to report."""

    preset: TrainingPreset
    seed: int
    scenario: Any
    trainable: Trainable
    work: Path
    command: str
    progress: bool
    fingerprint: str = field(default="")
    _feature_hashes: dict[str, dict[str, str]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not self.fingerprint:
            self.fingerprint = scenario_fingerprint(self.scenario)

    def finished(self, name: str) -> bool:
        return (self.work / f"{name}.safetensors").exists()

    def load(self, name: str) -> torch.nn.Module:
        meta = json.loads((self.work / f"{name}.json").read_text())
        return load_network(self.work / f"{name}.safetensors", self.trainable.feature_function(meta["spec"]["features"]))

    def networks(self, stage: Stage) -> tuple[dict[str, torch.nn.Module], dict[str, str]]:
        """The input networks of ``stage`` and their hashes (``shipped:`` marks the scenario's own)."""
        networks, hashes = {}, {}
        for up in stage.inputs:
            if self.finished(up) or not stage.shipped_inputs:
                networks[up] = self.load(up)
                hashes[up] = network_hash(networks[up])
            else:
                networks[up] = getattr(self.scenario, up)
                hashes[up] = "shipped:" + network_hash(networks[up])
        return networks, hashes

    def key(self, stage: Stage, hashes: dict[str, str]) -> str:
        return stage_key(stage.name, self.preset.name, stage.settings, self.seed, self.scenario, hashes,
                         fingerprint=self.fingerprint, overrides=dict(self.preset.overrides),
                         features=self._features_of(stage))

    def _refused(self, what: str) -> ValueError:
        return ValueError(f"{what} was made by other inputs (preset, overrides, settings, seed, the scenario's "
                          f"declaration or upstream networks) than this run (preset {self.preset.name!r}, seed "
                          f"{self.seed}, scenario {self.scenario.name!r} with fingerprint {self.fingerprint[:12]}); "
                          f"use another work_dir or delete it")

    def check_finished(self, stage: Stage) -> bool:
        """Whether ``stage`` is finished in the work directory (a ValueError if other inputs made it)."""
        path = self.work / f"{stage.name}.safetensors"
        if not path.exists():
            return False
        recorded = json.loads((self.work / f"{stage.name}.json").read_text()).get("cache_key")
        if recorded != self.key(stage, self.networks(stage)[1]):
            raise self._refused(str(path))
        return True

    def checkpoint_key(self, stage: Stage) -> str:
        """The key a stage's checkpoint must carry: :meth:`key` without the wall-clock caps (``time_budget_s``
        and the ``time_cap`` override), which only stop a run early (γ is scheduled by iteration), so a run can
        resume its checkpoint with a longer cap."""
        settings = stage.settings
        if "time_budget_s" in {f.name for f in dataclasses.fields(settings)}:
            settings = dataclasses.replace(settings, time_budget_s=1.0)
        overrides = {k: v for k, v in self.preset.overrides if k != "time_cap"}
        return stage_key(stage.name, self.preset.name, settings, self.seed, self.scenario, {},
                         fingerprint=self.fingerprint, overrides=overrides, features=self._features_of(stage))

    def _features_of(self, stage: Stage) -> dict[str, str]:
        if stage.name not in self._feature_hashes:
            self._feature_hashes[stage.name] = feature_hashes(self.trainable, stage.features)
        return self._feature_hashes[stage.name]

    def check_checkpoint(self, stage: Stage) -> None:
        key = self.checkpoint_key(stage)  # only the value stages, which have no inputs, checkpoint
        ckpt, sidecar = self.work / f"{stage.name}.ckpt", self.work / f"{stage.name}.ckpt.key"
        if ckpt.exists() and (not sidecar.exists() or sidecar.read_text().strip() != key):
            raise self._refused(f"checkpoint {ckpt}")
        sidecar.write_text(key + "\n")

    def record(self, stage: Stage, net: torch.nn.Module, hashes: dict[str, str], metrics: dict) -> None:
        meta = {
            "artifact": stage.artifact,
            "scenario": self.scenario.name,
            "scenario_fingerprint": self.fingerprint,
            "parameters_hash": parameters_hash(self.scenario),
            "command": self.command,
            "seed": self.seed,
            "commit": git_commit(),
            "preset": self.preset.name,
            "overrides": dict(self.preset.overrides),
            "settings": dataclasses.asdict(stage.settings),
            "metrics": metrics,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "torch": torch.__version__,
            "inputs": hashes,
            "cache_key": self.key(stage, hashes),
        }
        save_network(net, self.work / f"{stage.name}.safetensors", meta)


def resolve_scenario(scenario: Any) -> Any:
    """The scenario ``train_all`` trains: a registered name, a
    :class:`~toolbox.scenarios.declaration.ScenarioDeclaration` (built as a
    :class:`~toolbox.scenarios.declaration.DeclaredScenario`), or a scenario object (used as it is).

    Raises:
        ValueError: an unknown scenario name.
    """
    from toolbox import scenarios
    from toolbox.scenarios.declaration import DeclaredScenario, ScenarioDeclaration

    if isinstance(scenario, str):
        return scenarios.get(scenario)
    if isinstance(scenario, ScenarioDeclaration):
        return DeclaredScenario(scenario)
    return scenario


def _check_artifacts_once(table: tuple[Stage, ...], stages: tuple[str, ...]) -> None:
    """No two stages of a shipping run write the same artifact."""
    artifacts = [s.artifact for s in table if s.name in stages]
    twice = sorted({a for a in artifacts if artifacts.count(a) > 1})
    if twice:
        raise ValueError(f"train_all cannot run the requested stages:\n  stages "
                         f"{[s.name for s in table if s.artifact in twice and s.name in stages]} would all ship as "
                         f"{twice}: ship one of them per run")


def train_all(*, preset: str | TrainingPreset = "full", seed: int = 0, work_dir: str | Path = "runs/train",
              out_dir: str | Path | None = None, stages: tuple[str, ...] | None = None,
              extra_stages: tuple[str, ...] = (), progress: bool = True, command: str | None = None,
              install: bool = True,
              require_clean: bool = False, scenario: Any = "vehicle_pedestrian",
              log: Callable[[str], None] = print) -> dict:
    """Run the training stages the scenario supports; return the metrics of the stages it trained.

    Finished stages in ``work_dir`` are reused (and refused if other inputs made them). Before the first
    stage runs, every planned stage's feature sets, network inputs and dependencies are checked
    (:func:`~toolbox.synthesis.stages.plan_stages`); the default stages the scenario cannot run are logged as
    skipped, with the reason.

    Args:
        preset: a name in :data:`PRESETS`, or a :class:`TrainingPreset` (e.g.
            ``PRESETS["short"].with_overrides(width=32)``).
        seed: seeds every stage (``TrainingPreset.with_seed``).
        work_dir: the cache of finished stages and checkpoints.
        out_dir: where the finished artifacts of the planned stages are copied, under their shipped names.
        stages: the stages to run, by name (any order: they run in the table's order); each must be able to
            run. None: every default stage the scenario supports.
        extra_stages: with ``stages=None``, optional stages to run as well (each must be able to).
        progress: progress bars.
        command: the command line recorded in the metadata (default: this process's).
        install: install the finished networks as the scenario's user bundle
            (:func:`~toolbox.networks.bundle.install_bundle`: ``$TOOLBOX_BUNDLE_DIR`` or
            ``~/.cache/toolbox/bundles``, keyed by the declaration's fingerprint), so that ``toolbox verify``,
            ``study``, ``evaluate`` and ``attack`` find them with no flag. ``out_dir`` also gets a manifest.
        require_clean: (``toolbox train --ship``) the checkout must be a clean commit and every stage
            copied to ``out_dir`` must record one; otherwise a ValueError is raised before anything is
            trained or copied.
        scenario: a registered scenario name, a declaration, or a scenario (:func:`resolve_scenario`).
        log: where the skipped stages are reported.

    Raises:
        ValueError: an unknown preset, stage or scenario; a scenario without the training capability or whose
            declaration fingerprint cannot be computed; a requested stage with a missing feature set, network
            input or input; a dirty checkout with ``require_clean``; or a finished stage or checkpoint in
            ``work_dir`` made by other inputs.
    """
    if require_clean and not _CLEAN_COMMIT.fullmatch(git_commit()):
        raise ValueError(f"shipping needs a clean commit, the checkout is at {git_commit()!r}: commit or stash "
                         f"your changes first")
    if isinstance(preset, str) and preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    cfg = (PRESETS[preset] if isinstance(preset, str) else preset).with_seed(seed)
    table = stage_table(cfg)
    unknown = (set(stages or ()) | set(extra_stages)) - {s.name for s in table}
    if unknown:
        raise ValueError(f"unknown stages {sorted(unknown)}; stages are {STAGES + OPTIONAL_STAGES}")
    sc = resolve_scenario(scenario)
    run = TrainingRun(preset=cfg, seed=seed, scenario=sc, trainable=require(sc, Trainable, purpose="train_all"),
                      work=Path(work_dir), command=command or " ".join(["toolbox"] + sys.argv[1:]), progress=progress)
    plan = plan_stages(sc, cfg, stages=None if stages is None else tuple(stages),
                       extra_stages=tuple(extra_stages), work_dir=run.work)
    if out_dir is not None:
        _check_artifacts_once(table, plan.stages)
    for name, reason in plan.skipped:
        log(f"skipping stage {name}: {reason}")
    run.work.mkdir(parents=True, exist_ok=True)
    metrics: dict = {}
    for stage in table:  # torch's thread count is the caller's (`toolbox --threads`)
        if stage.name not in plan.stages or run.check_finished(stage):
            continue
        t = time.perf_counter()
        networks, hashes = run.networks(stage)
        net, info = stage.trainer(run, stage, networks)
        metrics[stage.name] = {**info, "wall_time_s": round(time.perf_counter() - t)}
        run.record(stage, net, hashes, metrics[stage.name])
    finished = {s.artifact: s.name for s in table
                if s.name in plan.stages and (run.work / f"{s.name}.safetensors").exists()}
    if install and finished:  # every other command now finds these networks by the declaration's fingerprint
        log(f"bundle installed in {install_bundle(run.work, sc, artifacts=finished, command=run.command)}")
    if out_dir is not None:
        if require_clean:
            check_clean_provenance(run.work, plan.stages)
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for stage in table:
            for suffix in (".safetensors", ".json"):
                if stage.name in plan.stages and (run.work / f"{stage.name}{suffix}").exists():
                    shutil.copy2(run.work / f"{stage.name}{suffix}", out / f"{stage.artifact}{suffix}")
        if finished:  # the manifest makes ``out`` a bundle (``--bundle out``; with --ship, the package's)
            install_bundle(out, sc, destination=out, command=run.command)
    return metrics

"""``toolbox train``: every shipped network of a scenario, from one seed, resumable stage by stage.

The stages are a table (:func:`stage_table`): each row (:class:`Stage`) names its settings, the finished
stages it is trained from (``inputs``), the scenario feature sets it reads, its trainer and the artifact it
ships as. In order: the BeliefSF value and the physical-baseline value (minimax fitted value iteration),
their fallback actors, the adversarial opponent (against the deployed switch filter), and the inference
score h_L; two optional stages run only when named. Before the first stage runs, :func:`train_all` checks
that every input and feature set of every requested stage is available, and names what is missing.

Each stage writes a weights-only safetensors file plus metadata (command, seed, commit, settings, metrics)
into the work directory; a rerun skips finished stages and resumes the value iteration from its
checkpoint. ``out_dir`` receives the finished artifacts.

Finished stages and checkpoints are caches keyed by everything that made them (`stage_key`: the
stage, preset, settings, seed, scenario, and the content hashes of the upstream networks): a work
directory made by other inputs is refused with a ValueError instead of being silently reused.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import json
import math
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable, Mapping

import torch

from toolbox.checks import check_positive_int
from toolbox.networks.artifacts import git_commit, load_network, network_hash, parameters_hash, save_network
from toolbox.scenarios.capabilities import (FilterNetworks, PhysicalBaseline, ProvidesNetworks, Trainable, require,
                                            supports)
from toolbox.synthesis.best_response import BestResponseSettings, train_best_response
from toolbox.synthesis.inference_score import InferenceScoreSettings, train_inference_score
from toolbox.synthesis.policies import AdversarySettings, FallbackSettings, train_adversary, train_fallback
from toolbox.synthesis.value_iteration import ValueIterationSettings, train_value

__all__ = ["TrainingPreset", "PRESETS", "Stage", "TrainingRun", "stage_table", "train_all", "STAGES", "OPTIONAL_STAGES",
           "check_clean_provenance", "stage_key"]


@dataclass(frozen=True)
class TrainingPreset:
    """Settings of every stage. ``full`` fits in about an hour on 2 CPU cores; ``smoke`` in minutes.

    Attributes:
        name: the preset's name (it enters every cache key and the metadata).
        value: the BeliefSF value's value iteration.
        physical_value: the physical baseline's value iteration.
        fallback: the BeliefSF fallback actor.
        physical_fallback: the physical baseline's fallback actor.
        adversary: the adversarial opponent.
        inference_score: h_L (also the settings of the optional ``inference_score_free``).
        description: one line for ``toolbox train --help`` and the docs.
        adversary_br: the optional best-response adversary.
    """

    name: str
    value: ValueIterationSettings
    physical_value: ValueIterationSettings
    fallback: FallbackSettings
    physical_fallback: FallbackSettings
    adversary: AdversarySettings
    inference_score: InferenceScoreSettings
    description: str = field(default="")
    adversary_br: BestResponseSettings = field(default=BestResponseSettings())

    def _stage_settings(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self) if f.name not in ("name", "description"))

    def derive(self, name: str, description: str, **changes: Mapping[str, Any] | Any) -> "TrainingPreset":
        """Another preset: this one with some stages' settings changed.

        Args:
            name: the new preset's name.
            description: its description.
            **changes: per stage settings field (``value=``, ``fallback=``, ...), either a mapping of the
                fields to change (``{"width": 32}``) or a whole settings object.

        Raises:
            ValueError: a key that is not a stage settings field of the preset.
        """
        unknown = sorted(set(changes) - set(self._stage_settings()))
        if unknown:
            raise ValueError(f"unknown stage settings {unknown}; a preset has {self._stage_settings()}")
        replaced = {k: dataclasses.replace(getattr(self, k), **v) if isinstance(v, Mapping) else v
                    for k, v in changes.items()}
        return dataclasses.replace(self, name=name, description=description, **replaced)

    def with_seed(self, seed: int) -> "TrainingPreset":
        """This preset with every stage seeded by ``seed``."""
        return dataclasses.replace(self, **{k: dataclasses.replace(getattr(self, k), seed=seed)
                                            for k in self._stage_settings()})

    def with_overrides(self, *, seed: int | None = None, width: int | None = None, depth: int | None = None,
                       time_budget_scale: float | None = None) -> "TrainingPreset":
        """This preset with the usual command-line overrides applied to every stage (None: unchanged).

        The preset keeps its name; the changed settings enter every stage's cache key.

        Args:
            seed: seeds every stage.
            width: hidden width of every trained network (the best-response adversary copies the adversary's).
            depth: hidden layers of every trained network.
            time_budget_scale: multiplies every stage's wall-clock budget ``time_budget_s`` (h_L has none).

        Raises:
            ValueError: a width or depth that is not a positive integer, or a scale that is not positive
                and finite.
        """
        preset = self if seed is None else self.with_seed(seed)
        network = {}
        for label, v in (("width", width), ("depth", depth)):
            if v is not None:
                network[label] = check_positive_int(v, label)
        if time_budget_scale is not None and not (math.isfinite(time_budget_scale) and time_budget_scale > 0):
            raise ValueError(f"time_budget_scale must be positive and finite, got {time_budget_scale!r}")
        changes = {}
        for k in self._stage_settings():
            settings = getattr(preset, k)
            names = {f.name for f in dataclasses.fields(settings)}
            update = {n: v for n, v in network.items() if n in names}
            if time_budget_scale is not None and "time_budget_s" in names:  # h_L has no budget: N is fixed
                update["time_budget_s"] = settings.time_budget_s * time_budget_scale
            changes[k] = dataclasses.replace(settings, **update)
        return dataclasses.replace(preset, **changes)


# the shipped networks; the other presets are this one with smaller budgets
_FULL_VALUE = ValueIterationSettings(features="belief_features", bound="inferred", width=128, depth=3,
                                     time_budget_s=2400, fit_steps=40, batch_size=2048, evaluate_every=30,
                                     evaluation_trials=2000)
_FULL_FALLBACK = FallbackSettings(steps=2500, imitation_steps=500, time_budget_s=420)
FULL = TrainingPreset(
    name="full",
    value=_FULL_VALUE,
    physical_value=dataclasses.replace(_FULL_VALUE, features="physical_features", bound="full", depth=2,
                                       time_budget_s=900),
    fallback=_FULL_FALLBACK,
    physical_fallback=dataclasses.replace(_FULL_FALLBACK, steps=2000, time_budget_s=300),
    # BPTT fine-tuning (steps > 0) made the opponent weaker than the greedy minimiser it starts
    # from in our measurements, so the shipped adversary is the warm start alone
    adversary=AdversarySettings(steps=0, batch_size=192, horizon=40, time_budget_s=300,
                                imitation_trajectories=1500, imitation_steps=3000),
    inference_score=InferenceScoreSettings(n_train=30000, n_test=10000, epochs=30),
    description="the shipped networks: about 75 minutes on 2 CPU cores",
    adversary_br=BestResponseSettings(iterations=4, rollouts=256, labels=768, label_horizon=30, mpc_plans=12,
                                      mpc_pieces=4, fit_steps=1000, heldout=512, time_budget_s=780),
)

_SMOKE_VALUE = dict(width=32, depth=2, fresh_states=128, broad_states=128, replay_states=128, rollouts=4,
                    rollout_horizon=10, fit_steps=5, batch_size=256, warmup_steps=20, evaluate_every=2,
                    evaluation_trials=16)
_SMOKE_FALLBACK = dict(width=32, depth=2, imitation_steps=10, batch_size=64, time_budget_s=30)
SMOKE = FULL.derive(
    "smoke", "a CI smoke run: every stage, tiny budgets (minutes)",
    value={**_SMOKE_VALUE, "time_budget_s": 20},
    physical_value={**_SMOKE_VALUE, "time_budget_s": 10},
    fallback={**_SMOKE_FALLBACK, "steps": 30},
    physical_fallback={**_SMOKE_FALLBACK, "steps": 20},
    adversary=dict(width=32, depth=2, steps=3, batch_size=16, horizon=5, time_budget_s=30, imitation_trajectories=8,
                   imitation_steps=5),
    inference_score=dict(n_train=128, n_test=64, width=32, depth=2, epochs=2, batch_size=64, shard_size=128),
    adversary_br=dict(iterations=1, rollouts=8, labels=8, label_horizon=5, mpc_plans=9, mpc_pieces=2, fit_steps=5,
                      batch_size=8, heldout=8, time_budget_s=60),
)

_SHORT_VALUE = dict(width=64, depth=2, fresh_states=256, broad_states=256, replay_states=512, rollouts=8,
                    rollout_horizon=50, fit_steps=20, batch_size=512, warmup_steps=200, evaluate_every=10,
                    evaluation_trials=96)
SHORT = FULL.derive(
    "short", "a short run (about 20 minutes on one core): for variants and experiments, not shipping quality",
    value={**_SHORT_VALUE, "time_budget_s": 420},
    physical_value={**_SHORT_VALUE, "time_budget_s": 180},
    fallback=dict(width=64, depth=2, steps=400, imitation_steps=150, batch_size=256, time_budget_s=150),
    physical_fallback=dict(width=64, depth=2, steps=300, imitation_steps=100, batch_size=256, time_budget_s=90),
    adversary=dict(width=64, depth=2, steps=0, batch_size=64, horizon=20, time_budget_s=60,
                   imitation_trajectories=192, imitation_steps=600),
    inference_score=dict(n_train=1500, n_test=750, width=64, depth=2, epochs=40, batch_size=256, shard_size=500),
    adversary_br=BestResponseSettings(),  # short was never given a best-response budget of its own
)

PRESETS: dict[str, TrainingPreset] = {p.name: p for p in (FULL, SMOKE, SHORT)}


# ---- the stage table --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stage:
    """One row of the training table: what a stage needs, how it trains, and what it writes.

    Attributes:
        name: the stage, and the stem of its files in the work directory (``<name>.safetensors``, ``.json``).
        settings: its settings (a field of the preset, seeded).
        inputs: the stages whose networks it is trained from; their content hashes enter its cache key.
        features: the scenario feature sets (``Trainable.feature_function`` names) it reads.
        trainer: ``trainer(run, stage, networks) -> (network, metrics)``, with ``networks`` the input networks
            by stage name.
        artifact: the name it ships as (``out_dir``, ``toolbox train --ship``).
        optional: runs only when named in ``stages``.
        shipped_inputs: an input that neither this run nor the work directory provides is the scenario's
            shipped network (otherwise it must be trained here or be finished in the work directory).
    """

    name: str
    settings: Any
    inputs: tuple[str, ...]
    features: tuple[str, ...]
    trainer: Callable[["TrainingRun", "Stage", dict[str, torch.nn.Module]], tuple[torch.nn.Module, dict]]
    artifact: str
    optional: bool = False
    shipped_inputs: bool = False


def _value_stage(run: "TrainingRun", stage: Stage, networks: dict) -> tuple[torch.nn.Module, dict]:
    run.check_checkpoint(stage)
    r = train_value(run.scenario, stage.settings, checkpoint=run.work / f"{stage.name}.ckpt", progress=run.progress)
    best = max(r.history, key=lambda h: h["score"]) if r.history else {}  # the checkpoint returned
    return r.value, {"best_heldout": best, "best_score": r.best_score, "iterations": r.iterations,
                     "bellman_targets": r.targets, "history": r.history}


def _fallback_stage(run: "TrainingRun", stage: Stage, networks: dict, *, value: str) -> tuple[torch.nn.Module, dict]:
    """π^shield of the value stage ``value``, against the opponent set that V was trained against."""
    bound = run.scenario.inferred_bound() if getattr(run.preset, value).bound == "inferred" else run.scenario.full_bound()
    return train_fallback(run.scenario, networks[value], bound, stage.features[0], stage.settings,
                          progress=run.progress)


def _deployed(scenario, value, fallback_network):
    """The filter the adversary and h_L are trained against, as :func:`~toolbox.filters.make_filter` deploys it:
    the δ = 0 switch filter over Û(z) with the exact max–min fallback."""
    from toolbox.filters import make_filter

    return make_filter(scenario, "switch", level=0.0, value=value, fallback_network=fallback_network)


def _adversary_stage(run: "TrainingRun", stage: Stage, networks: dict) -> tuple[torch.nn.Module, dict]:
    flt = _deployed(run.scenario, networks["value"], networks["fallback"])
    return train_adversary(run.scenario, flt, stage.settings, progress=run.progress)


def _inference_score_stage(run: "TrainingRun", stage: Stage, networks: dict, *, free: bool) -> tuple[torch.nn.Module, dict]:
    flt = _deployed(run.scenario, networks["value"], networks["fallback"])
    if free:  # labelled against the free model's deterministic adversary (toolbox.rollout.opponents)
        from toolbox.rollout.opponents import free_adversary

        opponent, cache = free_adversary(run.scenario, flt), "inference_labels_free"
    else:
        opponent, cache = run.scenario.sampled_opponent(networks["adversary"]), "inference_labels"
    net, info = train_inference_score(run.scenario, flt, opponent, stage.settings, progress=run.progress,
                                      label_cache=run.work / f"{cache}.safetensors")
    return net, ({**info, "opponent_model": "free"} if free else info)


def _best_response_stage(run: "TrainingRun", stage: Stage, networks: dict) -> tuple[torch.nn.Module, dict]:
    flt = _deployed(run.scenario, networks["value"], networks["fallback"])
    adversary, info = train_best_response(run.scenario, flt, networks["adversary"], stage.settings,
                                          progress=run.progress)
    return adversary, {**info, "filter": flt.describe()}


def stage_table(preset: TrainingPreset) -> tuple[Stage, ...]:
    """The stages of ``preset``, in the order they run: the default ones, then the optional ones."""
    p = preset
    h_l = (p.inference_score.features,)
    return (
        Stage("value", p.value, inputs=(), features=(p.value.features,), trainer=_value_stage, artifact="value"),
        Stage("physical_value", p.physical_value, inputs=(), features=(p.physical_value.features,),
              trainer=_value_stage, artifact="physical_value"),
        Stage("fallback", p.fallback, inputs=("value",), features=("belief_features",),
              trainer=partial(_fallback_stage, value="value"), artifact="fallback"),
        Stage("physical_fallback", p.physical_fallback, inputs=("physical_value",), features=("physical_features",),
              trainer=partial(_fallback_stage, value="physical_value"), artifact="physical_fallback"),
        Stage("adversary", p.adversary, inputs=("value", "fallback"), features=("belief_features",),
              trainer=_adversary_stage, artifact="adversary"),
        Stage("inference_score", p.inference_score, inputs=("value", "fallback", "adversary"), features=h_l,
              trainer=partial(_inference_score_stage, free=False), artifact="inference_score"),
        # h_L labelled against the free model's deterministic adversary and the deployed (exact) filter
        Stage("inference_score_free", p.inference_score, inputs=("value", "fallback"), features=h_l,
              trainer=partial(_inference_score_stage, free=True), artifact="inference_score_free", optional=True,
              shipped_inputs=True),
        # the best-response adversary (DAgger over the league), against this run's filter or the shipped one; it
        # copies its warm start's spec, so it reads the adversary's features
        Stage("adversary_br", p.adversary_br, inputs=("value", "fallback", "adversary"), features=(),
              trainer=_best_response_stage, artifact="adversary", optional=True, shipped_inputs=True),
    )


STAGES = tuple(s.name for s in stage_table(FULL) if not s.optional)
"""The stages ``train_all`` runs by default, in order."""
OPTIONAL_STAGES = tuple(s.name for s in stage_table(FULL) if s.optional)
"""The stages that run only when named."""

# the capability a scenario needs to ship each network (for stages whose inputs may be shipped)
_SHIPPED_BY = {"value": FilterNetworks, "fallback": FilterNetworks, "adversary": ProvidesNetworks,
               "inference_score": ProvidesNetworks, "physical_value": PhysicalBaseline,
               "physical_fallback": PhysicalBaseline}


def stage_key(stage: str, preset: str, settings, seed: int, scenario, inputs: dict[str, str]) -> str:
    """SHA-256 of everything that makes a stage: its name, the preset, settings and seed, the scenario
    (name and parameters), and the content hashes of its upstream networks (``inputs``)."""
    description = {"stage": stage, "preset": preset, "settings": dataclasses.asdict(settings), "seed": int(seed),
                   "scenario": {"name": scenario.name, "parameters": repr(getattr(scenario, "parameters", None))},
                   "inputs": dict(sorted(inputs.items()))}
    return hashlib.sha256(json.dumps(description, sort_keys=True, default=str).encode()).hexdigest()


_CLEAN_COMMIT = re.compile(r"[0-9a-f]{40}")


def check_clean_provenance(work_dir: str | Path, stages: tuple[str, ...]) -> None:
    """Raise a ValueError unless every finished stage in ``work_dir`` records a clean commit (no ``-dirty``)."""
    bad = []
    for stage in stages:
        meta_path = Path(work_dir) / f"{stage}.json"
        if meta_path.exists():
            commit = json.loads(meta_path.read_text()).get("commit", "")
            if not _CLEAN_COMMIT.fullmatch(str(commit)):
                bad.append(f"{stage} ({commit!r})")
    if bad:
        raise ValueError(f"shipping needs artifacts made from a clean commit; {', '.join(bad)} in {work_dir} "
                         f"were not: retrain them from a clean checkout (delete them from the work dir)")


# ---- one run: the work directory as a cache -----------------------------------------------------------------
@dataclass
class TrainingRun:
    """A training run's context, handed to every stage's trainer: the seeded preset, the scenario, the work
    directory (the cache of finished stages, checked by :func:`stage_key`) and how to report."""

    preset: TrainingPreset
    seed: int
    scenario: Any
    trainable: Trainable
    work: Path
    command: str
    progress: bool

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
        return stage_key(stage.name, self.preset.name, stage.settings, self.seed, self.scenario, hashes)

    def check_finished(self, stage: Stage) -> bool:
        """Whether ``stage`` is finished in the work directory (a ValueError if other inputs made it)."""
        path = self.work / f"{stage.name}.safetensors"
        if not path.exists():
            return False
        recorded = json.loads((self.work / f"{stage.name}.json").read_text()).get("cache_key")
        if recorded != self.key(stage, self.networks(stage)[1]):
            raise ValueError(f"{path} was made by other inputs (preset, settings, seed or upstream networks) than "
                             f"this run (preset {self.preset.name!r}, seed {self.seed}); use another work_dir or "
                             f"delete it")
        return True

    def check_checkpoint(self, stage: Stage) -> None:
        key = self.key(stage, {})  # only the value stages, which have no inputs, checkpoint
        ckpt, sidecar = self.work / f"{stage.name}.ckpt", self.work / f"{stage.name}.ckpt.key"
        if ckpt.exists() and (not sidecar.exists() or sidecar.read_text().strip() != key):
            raise ValueError(f"checkpoint {ckpt} was made by other inputs than this run (preset "
                             f"{self.preset.name!r}, seed {self.seed}); use another work_dir or delete it")
        sidecar.write_text(key + "\n")

    def record(self, stage: Stage, net: torch.nn.Module, hashes: dict[str, str], metrics: dict) -> None:
        meta = {
            "artifact": stage.artifact,
            "scenario": self.scenario.name,
            "parameters_hash": parameters_hash(self.scenario),
            "command": self.command,
            "seed": self.seed,
            "commit": git_commit(),
            "preset": self.preset.name,
            "settings": dataclasses.asdict(stage.settings),
            "metrics": metrics,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "torch": torch.__version__,
            "inputs": hashes,
            "cache_key": self.key(stage, hashes),
        }
        save_network(net, self.work / f"{stage.name}.safetensors", meta)


def _check_available(run: TrainingRun, table: tuple[Stage, ...], requested: tuple[str, ...], ship: bool) -> None:
    """Before anything runs: every input and feature set of every requested stage is there (else a
    ValueError that lists everything missing), and no two shipped stages write the same artifact."""
    missing, trained = [], set()
    for stage in table:
        if stage.name not in requested:
            continue
        for up in stage.inputs:
            if up in trained or run.finished(up):
                continue
            if stage.shipped_inputs and supports(run.scenario, _SHIPPED_BY[up]):
                continue
            where = "" if not stage.shipped_inputs else f", and scenario {run.scenario.name!r} ships no {up}"
            missing.append(f"stage {stage.name} needs {up}: it is not among the stages of this run and not "
                           f"finished in {run.work}{where}")
        for name in stage.features:
            try:
                run.trainable.feature_function(name)
            except (ValueError, KeyError) as error:
                missing.append(f"stage {stage.name} reads the feature set {name!r}, which scenario "
                               f"{run.scenario.name!r} does not provide ({error})")
        trained.add(stage.name)
    artifacts = [s.artifact for s in table if s.name in requested]
    twice = sorted({a for a in artifacts if artifacts.count(a) > 1})
    if ship and twice:
        missing.append(f"stages {[s.name for s in table if s.artifact in twice and s.name in requested]} would all "
                       f"ship as {twice}: ship one of them per run")
    if missing:
        raise ValueError("train_all cannot run the requested stages:\n  " + "\n  ".join(missing))


def train_all(*, preset: str | TrainingPreset = "full", seed: int = 0, work_dir: str | Path = "runs/train",
              out_dir: str | Path | None = None, stages: tuple[str, ...] = STAGES, progress: bool = True,
              command: str | None = None, require_clean: bool = False, scenario: str = "vehicle_pedestrian") -> dict:
    """Run the training stages of the registered ``scenario``; return the metrics of the stages it trained.

    Finished stages in ``work_dir`` are reused (and refused if other inputs made them). Before the first
    stage runs, every requested stage's inputs and feature sets are checked.

    Args:
        preset: a name in :data:`PRESETS`, or a :class:`TrainingPreset` (e.g.
            ``PRESETS["short"].with_overrides(width=32)``).
        seed: seeds every stage (``TrainingPreset.with_seed``).
        work_dir: the cache of finished stages and checkpoints.
        out_dir: where the finished artifacts of ``stages`` are copied, under their shipped names.
        stages: the stages to run, by name (any order: they run in the table's order).
        progress: progress bars.
        command: the command line recorded in the metadata (default: this process's).
        require_clean: (``toolbox train --ship``) the checkout must be a clean commit and every stage
            copied to ``out_dir`` must record one; otherwise a ValueError is raised before anything is
            trained or copied.
        scenario: a registered scenario name.

    Raises:
        ValueError: an unknown preset, stage or scenario; a scenario without the training capability; a
            missing input or feature set; a dirty checkout with ``require_clean``; or a finished stage or
            checkpoint in ``work_dir`` made by other inputs.
    """
    from toolbox import scenarios

    if require_clean and not _CLEAN_COMMIT.fullmatch(git_commit()):
        raise ValueError(f"shipping needs a clean commit, the checkout is at {git_commit()!r}: commit or stash "
                         f"your changes first")
    if isinstance(preset, str) and preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    cfg = (PRESETS[preset] if isinstance(preset, str) else preset).with_seed(seed)
    table = stage_table(cfg)
    unknown = set(stages) - {s.name for s in table}
    if unknown:
        raise ValueError(f"unknown stages {sorted(unknown)}; stages are {STAGES + OPTIONAL_STAGES}")
    sc = scenarios.get(scenario)
    run = TrainingRun(preset=cfg, seed=seed, scenario=sc, trainable=require(sc, Trainable, purpose="train_all"),
               work=Path(work_dir), command=command or " ".join(["toolbox"] + sys.argv[1:]), progress=progress)
    run.work.mkdir(parents=True, exist_ok=True)
    _check_available(run, table, tuple(stages), ship=out_dir is not None)
    metrics: dict = {}
    for stage in table:  # torch's thread count is the caller's (`toolbox --threads`)
        if stage.name not in stages or run.check_finished(stage):
            continue
        t = time.perf_counter()
        networks, hashes = run.networks(stage)
        net, info = stage.trainer(run, stage, networks)
        metrics[stage.name] = {**info, "wall_time_s": round(time.perf_counter() - t)}
        run.record(stage, net, hashes, metrics[stage.name])
    if out_dir is not None:
        if require_clean:
            check_clean_provenance(run.work, tuple(stages))
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for stage in table:
            for suffix in (".safetensors", ".json"):
                if stage.name in stages and (run.work / f"{stage.name}{suffix}").exists():
                    shutil.copy2(run.work / f"{stage.name}{suffix}", out / f"{stage.artifact}{suffix}")
    return metrics

"""``toolbox train``: every shipped network of a scenario, from one seed, resumable stage by stage.

Stages, in order: the BeliefSF value and the physical-baseline value (minimax fitted value iteration),
their fallback actors, the adversarial opponent (against the BeliefSF switch filter), and the
inference score h_L. Each stage writes a weights-only safetensors file plus metadata (command, seed,
commit, settings, metrics) into the work directory; a rerun skips finished stages and resumes the
value iteration from its checkpoint. ``--out`` receives the finished artifacts.

Finished stages and checkpoints are caches keyed by everything that made them (`stage_key`: the
stage, preset, settings, seed, scenario, and the content hashes of the upstream networks): a work
directory made by other inputs is refused with a ValueError instead of being silently reused.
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

import torch

from toolbox.networks.artifacts import git_commit, load_network, network_hash, save_network
from toolbox.scenarios.capabilities import FilterNetworks, ProvidesNetworks, Trainable, require
from toolbox.synthesis.best_response import BestResponseSettings, train_best_response
from toolbox.synthesis.inference_score import InferenceScoreSettings, train_inference_score
from toolbox.synthesis.policies import AdversarySettings, FallbackSettings, train_adversary, train_fallback
from toolbox.synthesis.value_iteration import ValueIterationSettings, train_value

__all__ = ["TrainingPreset", "PRESETS", "train_all", "STAGES", "check_clean_provenance", "stage_key"]

UPSTREAM: dict[str, tuple[str, ...]] = {
    "value": (), "physical_value": (), "fallback": ("value",), "physical_fallback": ("physical_value",),
    "adversary": ("value", "fallback"), "inference_score": ("value", "fallback", "adversary"),
    "adversary_br": ("value", "fallback", "adversary"),
    "inference_score_free": ("value", "fallback"),
}
"""The finished stages each stage is trained from (their content hashes enter its cache key)."""

STAGES = ("value", "physical_value", "fallback", "physical_fallback", "adversary", "inference_score")
# run only when named: the best-response adversary (DAgger over the league); h_L labelled against the free
# model's deterministic adversary (toolbox.rollout.opponents.free_adversary) and the deployed (exact) filter
OPTIONAL_STAGES = ("adversary_br", "inference_score_free")
_SHIPPED_AS = {"adversary_br": "adversary"}  # --out / --ship name of an optional stage's artifact


@dataclass(frozen=True)
class TrainingPreset:
    """Settings of every stage. ``full`` fits in about an hour on 2 CPU cores; ``smoke`` in minutes."""

    name: str
    value: ValueIterationSettings
    physical_value: ValueIterationSettings
    fallback: FallbackSettings
    physical_fallback: FallbackSettings
    adversary: AdversarySettings
    inference_score: InferenceScoreSettings
    description: str = field(default="")
    adversary_br: BestResponseSettings = field(default=BestResponseSettings())

    def with_seed(self, seed: int) -> "TrainingPreset":
        r = dataclasses.replace
        return r(self, value=r(self.value, seed=seed), physical_value=r(self.physical_value, seed=seed),
                 fallback=r(self.fallback, seed=seed), physical_fallback=r(self.physical_fallback, seed=seed),
                 adversary=r(self.adversary, seed=seed), inference_score=r(self.inference_score, seed=seed),
                 adversary_br=r(self.adversary_br, seed=seed))


PRESETS: dict[str, TrainingPreset] = {
    "full": TrainingPreset(
        name="full",
        value=ValueIterationSettings(features="belief_features", bound="inferred", width=128, depth=3,
                                     time_budget_s=2400, fit_steps=40, batch_size=2048, evaluate_every=30,
                                     evaluation_trials=2000),
        physical_value=ValueIterationSettings(features="physical_features", bound="full", width=128, depth=2,
                                              time_budget_s=900, fit_steps=40, batch_size=2048, evaluate_every=30,
                                              evaluation_trials=2000),
        fallback=FallbackSettings(steps=2500, imitation_steps=500, time_budget_s=420),
        physical_fallback=FallbackSettings(steps=2000, imitation_steps=500, time_budget_s=300),
        # BPTT fine-tuning (steps > 0) made the opponent weaker than the greedy minimiser it starts
        # from in our measurements, so the shipped adversary is the warm start alone
        adversary=AdversarySettings(steps=0, batch_size=192, horizon=40, time_budget_s=300,
                                    imitation_trajectories=1500, imitation_steps=3000),
        inference_score=InferenceScoreSettings(n_train=30000, n_test=10000, epochs=30),
        description="the shipped networks: about 75 minutes on 2 CPU cores",
        adversary_br=BestResponseSettings(iterations=4, rollouts=256, labels=768, label_horizon=30, mpc_plans=12,
                                          mpc_pieces=4, fit_steps=1000, heldout=512, time_budget_s=780),
    ),
    "smoke": TrainingPreset(
        name="smoke",
        value=ValueIterationSettings(features="belief_features", bound="inferred", width=32, depth=2,
                                     time_budget_s=20, fresh_states=128, broad_states=128, replay_states=128,
                                     rollouts=4, rollout_horizon=10, fit_steps=5, batch_size=256, warmup_steps=20,
                                     evaluate_every=2, evaluation_trials=16),
        physical_value=ValueIterationSettings(features="physical_features", bound="full", width=32, depth=2,
                                              time_budget_s=10, fresh_states=128, broad_states=128,
                                              replay_states=128, rollouts=4, rollout_horizon=10, fit_steps=5,
                                              batch_size=256, warmup_steps=20, evaluate_every=2,
                                              evaluation_trials=16),
        fallback=FallbackSettings(width=32, depth=2, steps=30, imitation_steps=10, batch_size=64, time_budget_s=30),
        physical_fallback=FallbackSettings(width=32, depth=2, steps=20, imitation_steps=10, batch_size=64,
                                           time_budget_s=30),
        adversary=AdversarySettings(width=32, depth=2, steps=3, batch_size=16, horizon=5, time_budget_s=30,
                                    imitation_trajectories=8, imitation_steps=5),
        inference_score=InferenceScoreSettings(n_train=128, n_test=64, width=32, depth=2, epochs=2, batch_size=64,
                                               shard_size=128),
        description="a CI smoke run: every stage, tiny budgets (minutes)",
        adversary_br=BestResponseSettings(iterations=1, rollouts=8, labels=8, label_horizon=5, mpc_plans=9,
                                          mpc_pieces=2, fit_steps=5, batch_size=8, heldout=8, time_budget_s=60),
    ),
    "short": TrainingPreset(
        name="short",
        value=ValueIterationSettings(features="belief_features", bound="inferred", width=64, depth=2,
                                     time_budget_s=420, fresh_states=256, broad_states=256, replay_states=512,
                                     rollouts=8, rollout_horizon=50, fit_steps=20, batch_size=512,
                                     warmup_steps=200, evaluate_every=10, evaluation_trials=96),
        physical_value=ValueIterationSettings(features="physical_features", bound="full", width=64, depth=2,
                                              time_budget_s=180, fresh_states=256, broad_states=256,
                                              replay_states=512, rollouts=8, rollout_horizon=50, fit_steps=20,
                                              batch_size=512, warmup_steps=200, evaluate_every=10,
                                              evaluation_trials=96),
        fallback=FallbackSettings(width=64, depth=2, steps=400, imitation_steps=150, batch_size=256,
                                  time_budget_s=150),
        physical_fallback=FallbackSettings(width=64, depth=2, steps=300, imitation_steps=100, batch_size=256,
                                           time_budget_s=90),
        adversary=AdversarySettings(width=64, depth=2, steps=0, batch_size=64, horizon=20, time_budget_s=60,
                                    imitation_trajectories=192, imitation_steps=600),
        inference_score=InferenceScoreSettings(n_train=1500, n_test=750, width=64, depth=2, epochs=40,
                                               batch_size=256, shard_size=500),
        description="a short run (about 20 minutes on one core): for variants and experiments, not shipping "
                    "quality",
    ),
}


def stage_key(stage: str, preset: str, settings, seed: int, scenario, inputs: dict[str, str]) -> str:
    """SHA-256 of everything that makes a stage: its name, the preset, settings and seed, the scenario
    (name and parameters), and the content hashes of its upstream networks (``inputs``)."""
    description = {"stage": stage, "preset": preset, "settings": dataclasses.asdict(settings), "seed": int(seed),
                   "scenario": {"name": scenario.name, "parameters": repr(getattr(scenario, "parameters", None))},
                   "inputs": dict(sorted(inputs.items()))}
    return hashlib.sha256(json.dumps(description, sort_keys=True, default=str).encode()).hexdigest()


def _metadata(stage: str, preset: TrainingPreset, settings, seed: int, command: str, metrics: dict,
              scenario: str = "vehicle_pedestrian", parameters: str | None = None) -> dict:
    return {
        "artifact": stage,
        "scenario": scenario,
        **({} if parameters is None else {"parameters_hash": parameters}),
        "command": command,
        "seed": seed,
        "commit": git_commit(),
        "preset": preset.name,
        "settings": dataclasses.asdict(settings),
        "metrics": metrics,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "torch": torch.__version__,
    }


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


def train_all(*, preset: str = "full", seed: int = 0, work_dir: str | Path = "runs/train",
              out_dir: str | Path | None = None, stages: tuple[str, ...] = STAGES, progress: bool = True,
              command: str | None = None, require_clean: bool = False, scenario: str = "vehicle_pedestrian") -> dict:
    """Run the training stages of the registered ``scenario``; return their metrics. Finished stages in
    ``work_dir`` are reused.

    With ``require_clean`` (``toolbox train --ship``), the checkout must be a clean commit and every
    stage copied to ``out_dir`` must record one; otherwise a ValueError is raised before anything is
    trained or copied.
    """
    from toolbox import scenarios

    if require_clean and not _CLEAN_COMMIT.fullmatch(git_commit()):
        raise ValueError(f"shipping needs a clean commit, the checkout is at {git_commit()!r}: commit or stash "
                         f"your changes first")
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    unknown = set(stages) - set(STAGES) - set(OPTIONAL_STAGES)
    if unknown:
        raise ValueError(f"unknown stages {sorted(unknown)}; stages are {STAGES + OPTIONAL_STAGES}")
    cfg = PRESETS[preset].with_seed(seed)  # torch's thread count is the caller's (`toolbox --threads`)
    command = command or " ".join(["toolbox"] + sys.argv[1:])
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    sc = scenarios.get(scenario)
    trainable: Trainable = require(sc, Trainable, purpose="train_all")  # once, before any stage runs
    metrics: dict = {}

    stage_settings = {"value": cfg.value, "physical_value": cfg.physical_value, "fallback": cfg.fallback,
                      "physical_fallback": cfg.physical_fallback, "adversary": cfg.adversary,
                      "inference_score": cfg.inference_score, "adversary_br": cfg.adversary_br,
                      "inference_score_free": cfg.inference_score}

    def load(stage: str):
        meta = json.loads((work / f"{stage}.json").read_text())
        return load_network(work / f"{stage}.safetensors", trainable.feature_function(meta["spec"]["features"]))

    def inputs(stage: str) -> dict[str, str]:
        # an upstream stage this run did not train is the shipped network (only the optional stages allow it)
        return {up: network_hash(load(up)) if (work / f"{up}.safetensors").exists() or stage in STAGES
                else "shipped:" + network_hash(getattr(sc, up)) for up in UPSTREAM[stage]}

    def key(stage: str) -> str:
        return stage_key(stage, cfg.name, stage_settings[stage], seed, sc, inputs(stage))

    def done(stage: str) -> Path | None:
        p = work / f"{stage}.safetensors"
        if not p.exists():
            return None
        recorded = json.loads((work / f"{stage}.json").read_text()).get("cache_key")
        if recorded != key(stage):
            raise ValueError(f"{p} was made by other inputs (preset, settings, seed or upstream networks) than "
                             f"this run (preset {cfg.name!r}, seed {seed}); use another work_dir or delete it")
        return p

    def check_checkpoint(stage: str) -> None:
        ckpt, sidecar = work / f"{stage}.ckpt", work / f"{stage}.ckpt.key"
        if ckpt.exists() and (not sidecar.exists() or sidecar.read_text().strip() != key(stage)):
            raise ValueError(f"checkpoint {ckpt} was made by other inputs than this run (preset {cfg.name!r}, "
                             f"seed {seed}); use another work_dir or delete it")
        sidecar.write_text(key(stage) + "\n")

    def record(stage, net, settings, m):
        from toolbox.networks.artifacts import parameters_hash

        meta = _metadata(_SHIPPED_AS.get(stage, stage), cfg, settings, seed, command, m, scenario, parameters_hash(sc))
        meta["inputs"] = inputs(stage)
        meta["cache_key"] = key(stage)
        save_network(net, work / f"{stage}.safetensors", meta)
        metrics[stage] = m

    for stage, settings in (("value", cfg.value), ("physical_value", cfg.physical_value)):
        if stage in stages and not done(stage):
            t = time.perf_counter()
            check_checkpoint(stage)
            r = train_value(sc, settings, checkpoint=work / f"{stage}.ckpt", progress=progress)
            best = max(r.history, key=lambda h: h["score"]) if r.history else {}  # the checkpoint returned
            record(stage, r.value, settings, {"best_heldout": best,
                                              "best_score": r.best_score, "iterations": r.iterations,
                                              "bellman_targets": r.targets,
                                              "history": r.history, "wall_time_s": round(time.perf_counter() - t)})
    for stage, vstage, fallback_settings, bound, feats in (
            ("fallback", "value", cfg.fallback, sc.inferred_bound(), "belief_features"),
            ("physical_fallback", "physical_value", cfg.physical_fallback, sc.full_bound(), "physical_features")):
        if stage in stages and not done(stage):
            t = time.perf_counter()
            actor, info = train_fallback(sc, load(vstage), bound, feats, fallback_settings, progress=progress)
            info["wall_time_s"] = round(time.perf_counter() - t)
            record(stage, actor, fallback_settings, info)
    def deployed(value_net, fallback_net):
        # the filter as make_filter deploys it: δ = 0 switch filter with the exact max–min fallback
        from toolbox.filters.fallback import MaxMinFallback
        from toolbox.filters.switch import SwitchFilter

        bound = sc.inferred_bound()
        return SwitchFilter(sc, value_net, MaxMinFallback(sc, value_net, bound, fallback_net), level=0.0, bound=bound)

    if "adversary" in stages and not done("adversary"):
        t = time.perf_counter()
        flt = deployed(load("value"), load("fallback"))
        adversary, info = train_adversary(sc, flt, cfg.adversary, progress=progress)
        info["wall_time_s"] = round(time.perf_counter() - t)
        record("adversary", adversary, cfg.adversary, info)
    if "inference_score" in stages and not done("inference_score"):
        t = time.perf_counter()
        flt = deployed(load("value"), load("fallback"))
        net, info = train_inference_score(sc, flt, sc.sampled_opponent(load("adversary")), cfg.inference_score, progress=progress,
                                          label_cache=work / "inference_labels.safetensors")
        info["wall_time_s"] = round(time.perf_counter() - t)
        record("inference_score", net, cfg.inference_score, info)
    if "inference_score_free" in stages and not done("inference_score_free"):
        from toolbox.rollout.opponents import free_adversary

        t = time.perf_counter()
        shipped = "inference_score_free without this run's value and fallback"
        value_net = (load("value") if (work / "value.safetensors").exists()
                     else require(sc, FilterNetworks, purpose=shipped).value)
        fallback_net = (load("fallback") if (work / "fallback.safetensors").exists()
                        else require(sc, FilterNetworks, purpose=shipped).fallback)
        flt = deployed(value_net, fallback_net)
        net, info = train_inference_score(sc, flt, free_adversary(sc, flt), cfg.inference_score, progress=progress,
                                          label_cache=work / "inference_labels_free.safetensors")
        info["wall_time_s"] = round(time.perf_counter() - t)
        info["opponent_model"] = "free"
        record("inference_score_free", net, cfg.inference_score, info)
    if "adversary_br" in stages and not done("adversary_br"):
        # against the deployed filter: this run's V and π^shield if it trained them, else the shipped ones
        t = time.perf_counter()
        if done("value") and done("fallback"):
            flt = deployed(load("value"), load("fallback"))
        else:
            from toolbox.filters import make_filter

            flt = make_filter(sc, "switch", level=0.0)
        warm = (load("adversary") if done("adversary")
                else require(sc, ProvidesNetworks, purpose="adversary_br without this run's adversary").adversary)
        adversary, info = train_best_response(sc, flt, warm, cfg.adversary_br, progress=progress)
        info["wall_time_s"] = round(time.perf_counter() - t)
        info["filter"] = flt.describe()
        record("adversary_br", adversary, cfg.adversary_br, info)
    if out_dir is not None:
        if require_clean:
            check_clean_provenance(work, stages)
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        for stage in stages:
            for suffix in (".safetensors", ".json"):
                if (work / f"{stage}{suffix}").exists():
                    shutil.copy2(work / f"{stage}{suffix}", out / f"{_SHIPPED_AS.get(stage, stage)}{suffix}")
    return metrics

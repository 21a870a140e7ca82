"""The training stages as a table, and which of them a scenario can run (:func:`plan_stages`).

Each row (:class:`Stage`) names its settings, the finished stages it is trained from (``inputs``), the scenario
feature sets it reads, its trainer and the artifact it ships as. In order: the BeliefSF value and the
physical-baseline value (minimax fitted value iteration), their fallback actors, the adversarial opponent
(against the deployed switch filter), and the inference score h_L; two optional stages run only when named.

A default stage runs iff the scenario provides every feature set it reads (``scenario.FEATURES``, or, for a
scenario without it, ``feature_function(name)`` succeeds) and each of its inputs runs, is finished in the
work directory, or (for the stages that take them) is shipped by the scenario; the others are skipped with
the reason. A stage named explicitly that cannot run is an error. Everything is checked before the first
stage trains: every feature set evaluates to a finite vector on P_0 states (and its split for value iteration,
where the scenario has one, agrees with it), and every network read from the work directory or the scenario
was built for the feature map's output dimension.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import torch

from toolbox.scenarios.capabilities import FilterNetworks, PhysicalBaseline, ProvidesNetworks, supports
from toolbox.synthesis.best_response import train_best_response
from toolbox.synthesis.inference_score import train_inference_score
from toolbox.synthesis.policies import train_adversary, train_fallback
from toolbox.synthesis.presets import FULL, TrainingPreset
from toolbox.synthesis.value_iteration import train_value

if TYPE_CHECKING:
    from toolbox.synthesis.pipeline import TrainingRun

__all__ = ["Stage", "StagePlan", "stage_table", "plan_stages", "STAGES", "OPTIONAL_STAGES"]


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
    r = train_value(run.scenario, stage.settings, checkpoint=run.work / f"{stage.name}.ckpt", progress=run.progress,
                    candidates_dir=run.work / f"{stage.name}.candidates")
    best = max(r.history, key=lambda h: h["score"]) if r.history else {}  # the checkpoint returned
    return r.value, {"best_heldout": best, "best_score": r.best_score, "iterations": r.iterations,
                     "stopped_by": r.stopped_by, "bellman_targets": r.targets, "history": r.history}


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
        Stage("fallback", p.fallback, inputs=("value",), features=(p.value.features,),
              trainer=partial(_fallback_stage, value="value"), artifact="fallback"),
        Stage("physical_fallback", p.physical_fallback, inputs=("physical_value",),
              features=(p.physical_value.features,), trainer=partial(_fallback_stage, value="physical_value"),
              artifact="physical_fallback"),
        Stage("adversary", p.adversary, inputs=("value", "fallback"), features=(p.adversary.features,),
              trainer=_adversary_stage, artifact="adversary"),
        Stage("inference_score", p.inference_score, inputs=("value", "fallback", "adversary"), features=h_l,
              trainer=partial(_inference_score_stage, free=False), artifact="inference_score"),
        # h_L labelled against the free model's deterministic adversary and the deployed (exact) filter
        Stage("inference_score_free", p.inference_score, inputs=("value", "fallback"), features=h_l,
              trainer=partial(_inference_score_stage, free=True), artifact="inference_score_free", optional=True,
              shipped_inputs=True),
        # the best-response adversary (DAgger over the league), against this run's filter or the shipped one; it
        # copies its warm start (the adversary input), whose network input is checked like every input's
        Stage("adversary_br", p.adversary_br, inputs=("value", "fallback", "adversary"), features=(),
              trainer=_best_response_stage, artifact="adversary", optional=True, shipped_inputs=True),
    )


STAGES = tuple(s.name for s in stage_table(FULL) if not s.optional)
"""The stages ``train_all`` runs by default (where the scenario supports them), in order."""
OPTIONAL_STAGES = tuple(s.name for s in stage_table(FULL) if s.optional)
"""The stages that run only when named."""

# the capability a scenario needs to ship each network (for stages whose inputs may be shipped)
_SHIPPED_BY = {"value": FilterNetworks, "fallback": FilterNetworks, "adversary": ProvidesNetworks,
               "inference_score": ProvidesNetworks, "physical_value": PhysicalBaseline,
               "physical_fallback": PhysicalBaseline}


# ---- which stages can run ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class StagePlan:
    """The stages a run trains (or finds finished), and the default stages it leaves out.

    Attributes:
        stages: the stages to run, in the table's order.
        skipped: ``(stage, reason)`` for every default stage the scenario cannot run.
    """

    stages: tuple[str, ...]
    skipped: tuple[tuple[str, str], ...]


class _FeatureProbe:
    """The scenario's feature sets, looked up and evaluated once each: what is provided and its size."""

    def __init__(self, scenario: Any) -> None:
        declared = getattr(scenario, "FEATURES", None)
        self.scenario = scenario
        self.declared = None if declared is None else tuple(declared)
        self._results: dict[str, tuple[int | None, str | None]] = {}
        self._states: torch.Tensor | None = None

    def _probe_states(self) -> torch.Tensor:
        if self._states is None:  # a fixed private stream: the probe never touches a training or calibration draw
            rng = np.random.default_rng(np.random.SeedSequence(0, spawn_key=(0xFEA7,)))
            self._states = self.scenario.sample_initial_states(8, rng).states
        return self._states

    def check(self, name: str) -> tuple[int | None, str | None]:
        """(output dimension, None) if the scenario provides feature set ``name``, else (None, the reason)."""
        if name not in self._results:
            self._results[name] = self._check(name)
        return self._results[name]

    def _check(self, name: str) -> tuple[int | None, str | None]:
        sc = getattr(self.scenario, "name", "?")
        if self.declared is not None and name not in self.declared:
            return None, f"the feature set {name!r}, which scenario {sc!r} does not provide (its FEATURES are " \
                         f"{self.declared})"
        try:
            features = self.scenario.feature_function(name)
        except (AttributeError, ValueError, KeyError, NotImplementedError) as error:
            return None, f"the feature set {name!r}, which scenario {sc!r} does not provide ({error})"
        with torch.no_grad():
            zero = features(torch.zeros(1, self.scenario.state_dim, dtype=self.scenario.dtype))
            values = features(self._probe_states())
        if not (isinstance(zero, torch.Tensor) and zero.ndim == 2 and zero.shape[0] == 1 and zero.shape[1] >= 1):
            return None, (f"the feature set {name!r}, whose map gives {getattr(zero, 'shape', type(zero).__name__)} "
                          f"for one state instead of (1, d)")
        if not bool(torch.isfinite(values).all()):
            return None, f"the feature set {name!r}, whose map is not finite on P_0 states of scenario {sc!r}"
        split = self._split(name)
        if split is not None:
            with torch.no_grad():
                assembled = split(self._probe_states())
            if assembled.shape != values.shape or not torch.allclose(assembled, values, rtol=1e-5, atol=1e-5):
                return None, (f"the feature set {name!r}, whose split for value iteration "
                              f"(scenario.separable_features({name!r}), {tuple(assembled.shape)}) disagrees with "
                              f"feature_function({name!r}) ({tuple(values.shape)}) on P_0 states")
        return int(zero.shape[1]), None

    def _split(self, name: str):
        """The scenario's split of feature set ``name`` (value iteration's and the fallback's), or None."""
        separable = getattr(self.scenario, "separable_features", None)
        if separable is None:
            return None
        try:
            return separable(name)
        except (ValueError, KeyError):
            return None


def _spec_problem(probe: _FeatureProbe, spec: dict, n_types: int, where: str) -> str | None:
    """Why a network read from ``where`` (its spec as a dict) cannot read the scenario's features, or None."""
    if not isinstance(spec, dict) or "features" not in spec or "input_dim" not in spec:
        return None  # a closed form or a network without a spec: nothing to check
    dim, problem = probe.check(spec["features"])
    if problem or dim is None:
        return f"reads {where}, built for {problem}"
    expected = dim + (n_types if spec.get("kind") == "opponent_policy" else 0)
    if int(spec["input_dim"]) != expected:
        return (f"reads {where}, built for {spec['input_dim']} inputs, but the scenario's {spec['features']!r} "
                f"gives {expected}" + (f" (with the {n_types} type indicators)" if spec.get("kind") ==
                                       "opponent_policy" else ""))
    return None


def _loaded_input_problem(probe: _FeatureProbe, scenario: Any, up: str, work: Path | None) -> str | None:
    """The network input check of an input that is read, not trained: from the work directory or shipped."""
    n_types = int(getattr(scenario, "n_types", 0))
    if work is not None and (work / f"{up}.safetensors").exists():
        meta_path = work / f"{up}.json"
        spec = json.loads(meta_path.read_text()).get("spec") if meta_path.exists() else None
        return _spec_problem(probe, spec or {}, n_types, f"{up} finished in {work}")
    try:
        network = getattr(scenario, up)
    except (FileNotFoundError, ValueError, KeyError) as error:
        return f"reads the shipped {up}, which does not load ({error})"
    spec = getattr(network, "spec", None)
    spec_dict = spec.to_dict() if spec is not None and hasattr(spec, "to_dict") else {}
    return _spec_problem(probe, spec_dict, n_types, f"the shipped {up}")


def plan_stages(scenario: Any, preset: TrainingPreset, *, stages: tuple[str, ...] | None = None,
                extra_stages: tuple[str, ...] = (), work_dir: str | Path | None = None) -> StagePlan:
    """Which stages of ``preset`` run on ``scenario``: checked before anything trains.

    Args:
        scenario: the scenario (its ``feature_function`` and, where it has them, ``FEATURES`` and
            ``separable_features`` are read).
        preset: the (seeded) preset.
        stages: the stages to run, each of which must be able to (any order); None: every default stage the
            scenario can run (the others are skipped with the reason), plus ``extra_stages``.
        extra_stages: stages to run in addition to the defaults (with ``stages=None``); each must be able to.
        work_dir: the work directory whose finished stages count as available inputs, or None.

    Returns:
        The plan: the stages that run, and the skipped default stages with their reasons.

    Raises:
        ValueError: an unknown stage; a requested stage with a missing feature set, input or network input
            (one line each, naming what is missing); or, with ``stages=None``, a scenario that can run no stage.
    """
    if stages is not None and not tuple(stages):
        raise ValueError("stages must name at least one stage (or be None: the defaults the scenario supports)")
    table = stage_table(preset)
    names = {s.name for s in table}
    unknown = sorted((set(stages or ()) | set(extra_stages)) - names)
    if unknown:
        raise ValueError(f"unknown stages {unknown}; stages are {STAGES + OPTIONAL_STAGES}")
    required = set(stages) if stages is not None else set(extra_stages)
    candidates = required | (set() if stages is not None else {s.name for s in table if not s.optional})
    work = None if work_dir is None else Path(work_dir)
    probe = _FeatureProbe(scenario)
    sc = getattr(scenario, "name", "?")
    planned: list[str] = []
    skipped: dict[str, str] = {}
    missing: list[str] = []
    for stage in table:
        if stage.name not in candidates:
            continue
        reasons = []
        for name in stage.features:
            _, problem = probe.check(name)
            if problem:
                reasons.append(f"reads {problem}")
        for up in stage.inputs:
            if up in planned:
                continue
            finished = work is not None and (work / f"{up}.safetensors").exists()
            if finished or (stage.shipped_inputs and supports(scenario, _SHIPPED_BY[up])):
                problem = _loaded_input_problem(probe, scenario, up, work if finished else None)
                if problem:
                    reasons.append(problem)
                continue
            why = f" (skipped: {skipped[up]})" if up in skipped else ""
            where = "" if not stage.shipped_inputs else f", and scenario {sc!r} ships no {up}"
            finished_where = "" if work is None else f" and not finished in {work}"
            reasons.append(f"needs {up}: it is not among the stages of this run{why}{finished_where}{where}")
        if stage.name in required:
            missing += [f"stage {stage.name} {r}" for r in reasons]
            planned.append(stage.name)  # its own problems are named; the stages after it are checked as if it ran
        elif reasons:
            skipped[stage.name] = "; ".join(reasons)
        else:
            planned.append(stage.name)
    if missing:
        raise ValueError("train_all cannot run the requested stages:\n  " + "\n  ".join(missing))
    if not planned:
        raise ValueError(f"scenario {sc!r} can run none of the default stages:\n  " +
                         "\n  ".join(f"{k}: {v}" for k, v in skipped.items()))
    return StagePlan(stages=tuple(planned), skipped=tuple(skipped.items()))

"""The settings of every training stage in one frozen object (:class:`TrainingPreset`), and the shipped presets.

``full`` trains the shipped networks; ``smoke`` and ``short`` are it with smaller budgets. Value iteration is
counted in iterations (its γ anneals over them), so a preset gives the same γ sequence on any machine; the
wall-clock budgets are caps that stop a stage early.

The γ schedule of ``full`` is the one the shipped networks were trained with, measured in iterations from
their metadata (``toolbox/artifacts/vehicle_pedestrian/value.json``'s history): the wall-clock schedule then
reached γ_mid = 0.99 at about iteration 145 of 289 (V) and 138 of 205 (the physical V), and γ_end at the
last iteration. Those runs used their whole wall-clock budgets (2400 s and 900 s), so the caps of the value
stages are 1.5 times those budgets: on a machine as fast as that one the iterations end the run, not the cap.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from toolbox.checks import check_positive_int
from toolbox.synthesis.best_response import BestResponseSettings
from toolbox.synthesis.inference_score import InferenceScoreSettings
from toolbox.synthesis.policies import AdversarySettings, FallbackSettings
from toolbox.synthesis.value_iteration import ValueIterationSettings

__all__ = ["TrainingPreset", "FULL", "SMOKE", "SHORT", "CONSERVATIVE", "PRESETS"]

_ITERATION_COUNTS = ("max_iterations", "gamma_mid_iteration", "gamma_end_iteration")
# the stages that read one value's shaped margin: they must agree on its cap c
_MARGIN_LINES = (("value", "fallback", "adversary"), ("physical_value", "physical_fallback"))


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
        overrides: the command-line overrides applied by :meth:`with_overrides` (width, depth, budget scale),
            as sorted (name, value) pairs (recorded in the metadata and every cache key; the seed is recorded
            and keyed on its own).

    Raises:
        ValueError: a value stage and the stages that read its value (its fallback, and the adversary for
            the BeliefSF value) with different ``margin_cap``.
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
    overrides: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        for line in _MARGIN_LINES:
            caps = {stage: getattr(self, stage).margin_cap for stage in line}
            if len(set(caps.values())) > 1:
                raise ValueError(f"preset {self.name!r}: the stages {line} read one value's shaped margin and must "
                                 f"share its margin_cap, got {caps}")

    def _stage_settings(self) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(self) if f.name not in ("name", "description", "overrides"))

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
                       budget_scale: float | None = None, time_cap: float | None = None) -> "TrainingPreset":
        """This preset with the usual command-line overrides applied to every stage (None: unchanged).

        The preset keeps its name; the width, depth and budget scale are recorded in :attr:`overrides`, and the
        changed settings enter every stage's cache key (the seed enters it and the metadata as the run's seed).

        Args:
            seed: seeds every stage.
            width: hidden width of every trained network (the best-response adversary copies the adversary's).
            depth: hidden layers of every trained network.
            budget_scale: multiplies every stage's budget: each wall-clock cap ``time_budget_s`` (h_L has none:
                its N is fixed), and value iteration's iterations with its γ schedule (``max_iterations``,
                ``gamma_mid_iteration``, ``gamma_end_iteration``, rounded; at least one iteration).
            time_cap: sets the value stages' wall-clock cap ``time_budget_s`` (s), after ``budget_scale``; their
                iterations and γ schedule are unchanged, so it only lets a run go on longer (or stop earlier) on
                a slower (or faster) machine, and a value stage's checkpoint resumes under another cap. The
                other stages keep their caps (their budgets are steps whose cap is part of the preset).

        Raises:
            ValueError: a width or depth that is not a positive integer, or a scale that is not positive
                and finite.
        """
        preset = self if seed is None else self.with_seed(seed)
        network = {}
        for label, v in (("width", width), ("depth", depth)):
            if v is not None:
                network[label] = check_positive_int(v, label)
        if budget_scale is not None and not (isinstance(budget_scale, (int, float)) and math.isfinite(budget_scale)
                                             and budget_scale > 0):
            raise ValueError(f"budget_scale must be positive and finite, got {budget_scale!r}")
        if time_cap is not None and not (isinstance(time_cap, (int, float)) and math.isfinite(time_cap)
                                         and time_cap > 0):
            raise ValueError(f"time_cap must be positive and finite (seconds), got {time_cap!r}")
        changes = {}
        for k in self._stage_settings():
            settings = getattr(preset, k)
            names = {f.name for f in dataclasses.fields(settings)}
            update: dict[str, Any] = {n: v for n, v in network.items() if n in names}
            if budget_scale is not None:
                if "time_budget_s" in names:
                    update["time_budget_s"] = settings.time_budget_s * budget_scale
                for count in _ITERATION_COUNTS:
                    if count in names:
                        update[count] = int(round(getattr(settings, count) * budget_scale))
                if "max_iterations" in names:
                    update["max_iterations"] = max(1, update["max_iterations"])
            if time_cap is not None and "max_iterations" in names:  # the value stages only
                update["time_budget_s"] = float(time_cap)
            changes[k] = dataclasses.replace(settings, **update)
        given = {"width": width, "depth": depth, "budget_scale": budget_scale, "time_cap": time_cap}
        recorded = {**dict(self.overrides), **{k: v for k, v in given.items() if v is not None}}
        if budget_scale is not None and "budget_scale" in dict(self.overrides):  # scales compose
            recorded["budget_scale"] = dict(self.overrides)["budget_scale"] * budget_scale
        return dataclasses.replace(preset, overrides=tuple(sorted(recorded.items())), **changes)


# the shipped networks; the other presets are this one with smaller budgets
_FULL_VALUE = ValueIterationSettings(features="belief_features", bound="inferred", width=128, depth=3,
                                     time_budget_s=3600, max_iterations=289, gamma_mid_iteration=145,
                                     gamma_end_iteration=289, fit_steps=40, batch_size=2048, evaluate_every=30,
                                     evaluation_trials=2000)
_FULL_FALLBACK = FallbackSettings(steps=2500, imitation_steps=500, time_budget_s=420)
FULL = TrainingPreset(
    name="full",
    value=_FULL_VALUE,
    physical_value=dataclasses.replace(_FULL_VALUE, features="physical_features", bound="full", depth=2,
                                       time_budget_s=1350, max_iterations=205, gamma_mid_iteration=138,
                                       gamma_end_iteration=205),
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

# smoke and short: iterations measured to fit their former wall-clock budgets on the shared 2-core machine
# (smoke: 4 and 2 iterations in 20 s and 10 s; short: 12 iterations in 66 s and 34 s, so about 80 and 64 in
# 420 s and 180 s), with caps of 3 (smoke) and 1.5 (short) times those budgets; γ reaches γ_mid at about the
# same share of the run as in full
_SMOKE_VALUE = dict(width=32, depth=2, fresh_states=128, broad_states=128, replay_states=128, rollouts=4,
                    rollout_horizon=10, fit_steps=5, batch_size=256, warmup_steps=20, evaluate_every=2,
                    evaluation_trials=16)
_SMOKE_FALLBACK = dict(width=32, depth=2, imitation_steps=10, batch_size=64, time_budget_s=30)
SMOKE = FULL.derive(
    "smoke", "a CI smoke run: every stage, tiny budgets (minutes)",
    value={**_SMOKE_VALUE, "time_budget_s": 60, "max_iterations": 4, "gamma_mid_iteration": 2,
           "gamma_end_iteration": 4},
    physical_value={**_SMOKE_VALUE, "time_budget_s": 30, "max_iterations": 2, "gamma_mid_iteration": 1,
                    "gamma_end_iteration": 2},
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
    value={**_SHORT_VALUE, "time_budget_s": 630, "max_iterations": 80, "gamma_mid_iteration": 40,
           "gamma_end_iteration": 80},
    physical_value={**_SHORT_VALUE, "time_budget_s": 270, "max_iterations": 64, "gamma_mid_iteration": 43,
                    "gamma_end_iteration": 64},
    fallback=dict(width=64, depth=2, steps=400, imitation_steps=150, batch_size=256, time_budget_s=150),
    physical_fallback=dict(width=64, depth=2, steps=300, imitation_steps=100, batch_size=256, time_budget_s=90),
    adversary=dict(width=64, depth=2, steps=0, batch_size=64, horizon=20, time_budget_s=60,
                   imitation_trajectories=192, imitation_steps=600),
    inference_score=dict(n_train=1500, n_test=750, width=64, depth=2, epochs=40, batch_size=256, shard_size=500),
    adversary_br=BestResponseSettings(),  # short was never given a best-response budget of its own
)

# the third release's networks: full, with the two conservative options of issue 21 that keep V a plain MLP
# (so it keeps its interval bounds, export and early exit), chosen on the oracle games
# (examples/conservative_ablation.py): an asymmetric loss near V = 0 and counterexample replay. The physical
# baseline's value gets the same two, so the baseline is the same synthesis without the belief
_CONSERVATIVE_OPTIONS = {"loss": "asymmetric", "over_weight": 10.0, "asymmetric_band": 0.25,
                         "counterexample_replay": 256}
CONSERVATIVE = FULL.derive(
    "conservative", "full, with an asymmetric loss near V = 0 and counterexample replay in both values",
    value=_CONSERVATIVE_OPTIONS, physical_value=_CONSERVATIVE_OPTIONS,
)

PRESETS: dict[str, TrainingPreset] = {p.name: p for p in (FULL, SMOKE, SHORT, CONSERVATIVE)}

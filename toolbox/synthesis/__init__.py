"""Learning the filters: minimax value iteration, fallback actors, the adversary, and h_L."""

from toolbox.synthesis.best_response import BestResponseSettings, train_best_response
from toolbox.synthesis.inference_score import InferenceScoreSettings, train_inference_score
from toolbox.synthesis.keys import scenario_fingerprint
from toolbox.synthesis.pipeline import train_all
from toolbox.synthesis.policies import AdversarySettings, FallbackSettings, train_adversary, train_fallback
from toolbox.synthesis.presets import PRESETS, TrainingPreset
from toolbox.synthesis.stages import OPTIONAL_STAGES, STAGES, Stage, StagePlan, plan_stages, stage_table
from toolbox.synthesis.value_iteration import ValueIterationSettings, shaped_margin, train_value

__all__ = ["ValueIterationSettings", "train_value", "shaped_margin", "FallbackSettings", "train_fallback",
           "AdversarySettings", "train_adversary", "BestResponseSettings", "train_best_response",
           "InferenceScoreSettings", "train_inference_score", "TrainingPreset", "PRESETS", "Stage", "StagePlan",
           "stage_table", "plan_stages", "STAGES", "OPTIONAL_STAGES", "train_all", "scenario_fingerprint"]

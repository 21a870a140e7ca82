"""Learning the filters: minimax value iteration, fallback actors, the adversary, and h_L."""

from toolbox.synthesis.best_response import BestResponseSettings, train_best_response
from toolbox.synthesis.inference_score import InferenceScoreSettings, train_inference_score
from toolbox.synthesis.pipeline import OPTIONAL_STAGES, PRESETS, STAGES, Stage, TrainingPreset, stage_table, train_all
from toolbox.synthesis.policies import AdversarySettings, FallbackSettings, train_adversary, train_fallback
from toolbox.synthesis.value_iteration import ValueIterationSettings, shaped_margin, train_value

__all__ = ["ValueIterationSettings", "train_value", "shaped_margin", "FallbackSettings", "train_fallback",
           "AdversarySettings", "train_adversary", "BestResponseSettings", "train_best_response",
           "InferenceScoreSettings", "train_inference_score", "TrainingPreset", "PRESETS", "Stage", "stage_table",
           "STAGES", "OPTIONAL_STAGES", "train_all"]

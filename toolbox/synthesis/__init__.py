"""Learning the filters: minimax value iteration, fallback actors, the adversary, and h_L."""

from toolbox.synthesis.best_response import BestResponseSettings, train_best_response
from toolbox.synthesis.inference_score import InferenceScoreSettings, train_inference_score
from toolbox.synthesis.minimax import MinimaxGrid, minimax_grid, shaped_margin
from toolbox.synthesis.pipeline import PRESETS, STAGES, TrainingPreset, train_all
from toolbox.synthesis.policies import AdversarySettings, FallbackSettings, train_adversary, train_fallback
from toolbox.synthesis.value_iteration import ValueIterationSettings, train_value

__all__ = ["InferenceScoreSettings", "train_inference_score", "MinimaxGrid", "minimax_grid", "shaped_margin",
           "PRESETS", "STAGES", "TrainingPreset", "train_all", "AdversarySettings", "FallbackSettings",
           "train_adversary", "train_fallback", "ValueIterationSettings", "train_value", "BestResponseSettings",
           "train_best_response"]

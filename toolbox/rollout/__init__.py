"""Batched closed-loop rollouts and opponent policies."""

from toolbox.rollout.closed_loop import RolloutResult, rollout
from toolbox.rollout.opponents import GreedyOpponent, NominalOpponent, OpponentPolicy, RandomVertexOpponent

__all__ = ["RolloutResult", "rollout", "GreedyOpponent", "NominalOpponent", "OpponentPolicy",
           "RandomVertexOpponent"]

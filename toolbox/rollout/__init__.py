"""Batched closed-loop rollouts and opponent policies."""

from toolbox.rollout.closed_loop import RolloutResult, rollout
from toolbox.rollout.league import (ConstantPlan, DeceiveThenStrike, GreedyMember, League, LeagueMember,
                                    LeagueResult, LeadPursuit, LearnedAdversary, MemberResult, ModelPredictiveSearch,
                                    NominalMember, default_members)
from toolbox.rollout.opponents import GreedyOpponent, NominalOpponent, OpponentPolicy, RandomVertexOpponent

__all__ = ["RolloutResult", "rollout", "GreedyOpponent", "NominalOpponent", "OpponentPolicy",
           "RandomVertexOpponent", "ConstantPlan", "DeceiveThenStrike", "GreedyMember", "League", "LeagueMember",
           "LeagueResult", "LeadPursuit", "LearnedAdversary", "MemberResult", "ModelPredictiveSearch", "NominalMember",
           "default_members"]

"""The commands that roll out in shards give the same results bit for bit in this process and on worker processes.

``--workers`` defaults to one process per available core (``tests/test_cli.py``); ``--workers 0`` keeps the
in-process mode. Each test runs one command's library function at a small N both ways, on a two-process pool,
with shards small enough that several are in flight, and compares every number (wall times aside).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from toolbox import scenarios

TIMES = ("wall_time_s", "belief_seconds_per_step", "physical_seconds_per_step")


def _without_times(report: dict) -> dict:
    """The report with its wall-clock fields dropped and NaN as None (NaN ≠ NaN)."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in report.items() if k not in TIMES}


@pytest.mark.slow
def test_evaluate_is_the_same_whatever_the_workers():
    from toolbox.study.quality import evaluate_quality

    options = dict(n_samples=7, seed=3, shard_size=3, progress=False, log=lambda *_: None)
    in_process = evaluate_quality(workers=0, **options).to_dict()
    pooled = evaluate_quality(workers=2, **options).to_dict()
    assert _without_times(in_process) == _without_times(pooled)
    assert in_process["n"] == 7 and 0.0 <= in_process["belief_safe_rate"] <= 1.0


@pytest.mark.slow
def test_attack_is_the_same_whatever_the_workers():
    from toolbox.study.attack import run_attack

    options = dict(n_samples=5, seed=9, members=("nominal", "deceive_strike", "mpc_search"), mpc_plans=9, mpc_pieces=2, shard_size=2, progress=False, log=None)
    in_process = run_attack(workers=0, **options).to_dict()
    pooled = run_attack(workers=2, **options).to_dict()
    assert _without_times(in_process) == _without_times(pooled)
    assert [m["name"] for m in in_process["members"]] == list(options["members"])


def test_league_outcomes_in_shards_equal_the_league_run_in_one_batch():
    """`member_outcomes` (shards of a feedback member, the search's batches as separate tasks) reproduces
    `League.run`'s own path (each member's `evaluate` on all starts at once) bit for bit."""
    from toolbox.filters import make_filter
    from toolbox.rollout.league import League, LeadPursuit, ModelPredictiveSearch
    from toolbox.study.attack import member_outcomes

    sc = scenarios.get("vehicle_pedestrian")
    flt = make_filter(sc, "switch", level=0.0)
    members = [LeadPursuit(sc), ModelPredictiveSearch(sc, plans=9, pieces=2, max_rows=18)]
    initial = sc.sample_initial_states(5, np.random.default_rng(1))  # the search: batches of 2, 2 and 1 starts
    league = League(sc, flt, members)
    reference = league.run(initial)
    sharded = league.run(initial, evaluate=member_outcomes(sc, flt, initial, shard_size=2))
    assert torch.equal(sharded.safety_scores, reference.safety_scores)
    assert torch.equal(sharded.best_member, reference.best_member)
    assert torch.equal(sharded.first_actions, reference.first_actions)
    assert [m.to_dict() for m in sharded.members] == [m.to_dict() for m in reference.members]
    assert sharded.best_response.to_dict() == reference.best_response.to_dict()


@pytest.mark.slow
def test_study_is_the_same_whatever_the_workers(tmp_path):
    from toolbox.study.case_study import StudySettings, run_study

    settings = StudySettings(n=12, confidence=0.1, levels=(0.0, 0.1), rejection_samples=100, shard_size=5,
                             comparison_n=6, baseline_search="grid")
    studies = []
    for workers in (0, 2):
        result = run_study(replace(settings, workers=workers), tmp_path / str(workers),
                           progress=False, log=lambda *_: None)
        data = result.to_dict()
        data.pop("wall_time_s")
        data["settings"].pop("workers")
        for certificate in data["certificates"] + data["extra_certificates"]:
            certificate.pop("wall_time_s", None)
        data.pop("figures", None)
        studies.append(data)
    assert studies[0] == studies[1]

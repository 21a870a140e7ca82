"""``toolbox train --time-cap``: a wall-clock cap changes the finished stage's key but not its checkpoint's, so a
value stage resumes its checkpoint under a longer cap (γ is scheduled by iteration, the cap only stops a run)."""

from pathlib import Path

import pytest

from toolbox.scenarios.capabilities import Trainable, require
from toolbox.synthesis.pipeline import PRESETS, TrainingRun, stage_table


def _run(preset, tmp_path: Path, name: str) -> TrainingRun:
    from toolbox.networks.resolve import resolve_scenario

    sc = resolve_scenario(name)
    return TrainingRun(preset=preset, seed=0, scenario=sc, trainable=require(sc, Trainable, purpose="test"),
                       work=tmp_path, command="test", progress=False)


@pytest.mark.parametrize("name", ["vehicle_pedestrian", "examples.unicycle_crossing:declaration"])
def test_the_cap_is_outside_the_checkpoint_key_only(tmp_path, name):
    base = PRESETS["smoke"]
    capped = base.with_overrides(time_cap=1234.0)
    assert capped.value.time_budget_s == 1234.0 and capped.value.max_iterations == base.value.max_iterations
    assert capped.physical_value.time_budget_s == 1234.0
    assert capped.fallback == base.fallback and capped.adversary == base.adversary  # only the value stages
    assert dict(capped.overrides)["time_cap"] == 1234.0
    value = next(s for s in stage_table(base) if s.name == "value")
    value_capped = next(s for s in stage_table(capped) if s.name == "value")
    a, b = _run(base, tmp_path, name), _run(capped, tmp_path, name)
    assert a.checkpoint_key(value) == b.checkpoint_key(value_capped)
    assert a.key(value, {}) != b.key(value_capped, {})
    other = base.with_overrides(budget_scale=2.0)  # more iterations: another run, another checkpoint
    c = _run(other, tmp_path, name)
    assert c.checkpoint_key(next(s for s in stage_table(other) if s.name == "value")) != a.checkpoint_key(value)


@pytest.mark.parametrize("bad", [0, -1.0, float("inf"), float("nan")])
def test_a_bad_cap_is_refused(bad):
    with pytest.raises(ValueError, match="time_cap"):
        PRESETS["smoke"].with_overrides(time_cap=bad)

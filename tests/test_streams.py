"""Random streams come from SeedSequence spawn keys, never from seed arithmetic (`toolbox.streams`)."""

import re
from pathlib import Path

import numpy as np
import pytest

from toolbox.conformal import proposal_generator
from toolbox.streams import (
    EVALUATION_STREAM,
    SEED_LIMIT,
    STREAMS,
    check_seed,
    generator,
    stream,
    torch_seed,
)

TOOLBOX = Path(__file__).resolve().parent.parent / "toolbox"
SEEDS = range(5001)
BLOCKS = range(3)  # proposal blocks per seed compared (a calibration run at N ≤ ~1000 uses block 0 only)


def state(seed_sequence: np.random.SeedSequence) -> bytes:
    return seed_sequence.generate_state(4).tobytes()


def block_state(seed, block: int) -> bytes:
    """The first 128 bits of proposal block ``block`` of ``seed`` (an int or a SeedSequence), as sample_region."""
    return proposal_generator(seed, block).bit_generator.seed_seq.generate_state(4).tobytes()


@pytest.fixture(scope="module")
def calibration_states():
    return {block_state(seed, block) for seed in SEEDS for block in BLOCKS}


def captured_quality_seed(monkeypatch):
    """The seed that ``evaluate_quality(seed=s)`` passes to `sample_region`, for s = 0 (stopped right there)."""
    import toolbox.study.quality as quality

    class Captured(Exception):
        pass

    seen = []

    def fake_sample_region(scenario, region, n, seed, **options):
        seen.append(seed)
        raise Captured

    monkeypatch.setattr(quality, "sample_region", fake_sample_region)
    with pytest.raises(Captured):
        quality.evaluate_quality(n_samples=10, seed=0, workers=1, progress=False, log=lambda *_: None)
    return seen[0]


def test_evaluate_draws_from_a_stream_no_calibration_seed_uses(monkeypatch, calibration_states):
    # Formerly `seed + 0x0A11`: evaluate with seed 0 drew exactly calibration seed 2577's states.
    seed = captured_quality_seed(monkeypatch)
    assert isinstance(seed, np.random.SeedSequence), seed
    evaluate_states = {block_state(seed, block) for block in BLOCKS}
    assert not evaluate_states & calibration_states
    # ... and for every evaluate seed 0 … 5000, against every calibration seed 0 … 5000
    evaluate_all = {block_state(stream(s, "quality"), block) for s in SEEDS for block in BLOCKS}
    assert len(evaluate_all) == len(SEEDS) * len(BLOCKS)
    assert not evaluate_all & calibration_states


def test_named_streams_are_pairwise_distinct_and_apart_from_calibration_and_rejection(calibration_states):
    seeds = range(200)
    named = {}
    for name in STREAMS:
        for s in seeds:
            named[(name, s)] = state(stream(s, name))
            for block in range(2):
                named[(name, s, "block", block)] = block_state(stream(s, name), block)
    rejection = {block_state(np.random.SeedSequence(s, spawn_key=(EVALUATION_STREAM,)), b) for s in seeds
                 for b in BLOCKS}
    values = list(named.values())
    assert len(set(values)) == len(values)
    assert not set(values) & calibration_states and not set(values) & rejection
    assert not rejection & calibration_states


def test_the_structural_argument_distinct_assembled_entropy():
    """numpy hashes the assembled entropy (seed words padded to 4, then the key): equal only for equal (seed, key)."""
    def assembled(s, key):
        return tuple((s >> (32 * j)) & 0xFFFFFFFF for j in range(4)) + tuple(key)  # seed in exactly 4 words

    seen = {}
    for s in [0, 1, 2577, 2**32 - 1, 2**32, 2**63, SEED_LIMIT - 1]:
        keys = [(i,) for i in BLOCKS] + [(EVALUATION_STREAM, i) for i in BLOCKS]
        keys += [tuple(stream(s, name).spawn_key) for name in STREAMS]
        keys += [tuple(stream(s, name).spawn_key) + (i,) for name in STREAMS for i in BLOCKS]
        for key in keys:
            entropy = assembled(s, key)
            # numpy hashes exactly this: the stream equals the key-less SeedSequence of the assembled words
            assert state(np.random.SeedSequence(list(entropy))) == state(np.random.SeedSequence(s, spawn_key=key))
            assert seen.setdefault(entropy, (s, key)) == (s, key)


def test_seed_arithmetic_collides_which_is_why_seeds_are_bounded():
    # the bug this module removes: a list entropy [seed, tag] is the integer seed + tag · 2**32
    assert state(np.random.SeedSequence([7, 0x0A11])) == state(np.random.SeedSequence(7 + (0x0A11 << 32)))
    # and a 5-word seed meets a spawn key: hence seeds below 2**64
    assert state(np.random.SeedSequence(5 + (1 << 128))) == state(np.random.SeedSequence(5, spawn_key=(1,)))
    for bad in (-1, SEED_LIMIT, 5 + (1 << 128), 1.5, True, "3"):
        with pytest.raises(ValueError, match="seed must be an integer in"):
            check_seed(bad)
    from toolbox.conformal import sample_region
    from toolbox import scenarios

    with pytest.raises(ValueError, match="seed must be an integer in"):
        sample_region(scenarios.get("corridor"), None, 5, SEED_LIMIT)


def test_stream_helpers():
    assert generator(3, "quality").random() == np.random.default_rng(stream(3, "quality")).random()
    assert torch_seed(3, "value_init") != torch_seed(3, "value_torch") and 0 <= torch_seed(3, "value_init") < 2**63
    assert torch_seed(3, "value_resume", 5) != torch_seed(3, "value_resume", 6)
    with pytest.raises(ValueError, match="registered stream"):
        stream(0, "nope")
    parent = np.random.SeedSequence(4, spawn_key=(9,))
    assert stream(parent, "quality").spawn_key == (9, *stream(4, "quality").spawn_key)


SEED_ARITHMETIC = re.compile(r"seed\w*\s*[-+*^%]\s*\w|\w\s*[-+*^%]\s*\w*seed\b|SeedSequence\(\s*\[")


def test_no_seed_arithmetic_in_the_toolbox():
    offenders = []
    for path in sorted(TOOLBOX.rglob("*.py")):
        if path.name == "streams.py":
            continue  # it documents the bug it removes
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            code = line.split("#", 1)[0]
            if SEED_ARITHMETIC.search(code) and "seed_" not in code.split("=")[0]:
                offenders.append(f"{path.relative_to(TOOLBOX.parent)}:{number}: {line.strip()}")
    assert not offenders, "seed arithmetic (use toolbox.streams):\n" + "\n".join(offenders)


def test_the_selection_streams_are_new_and_apart_from_attack_calibration_and_reporting(calibration_states):
    """``toolbox select`` draws its starts, coverage states and search plans from streams of its own: none of them
    meets calibration, ``toolbox attack`` (spawn key (ATTACK_STREAM, i)), the value iteration's held-out starts, or
    evaluate/study (reporting) for any seed 0 … 5000."""
    from toolbox.study.attack import attack_stream
    from toolbox.synthesis.selection import SELECTION_STREAM

    names = (SELECTION_STREAM, "selection_coverage", "selection_plans")
    assert SELECTION_STREAM == "selection" and all(name in STREAMS for name in names)
    assert len({STREAMS[n] for n in names}) == 3
    selection = {block_state(stream(s, SELECTION_STREAM), b) for s in SEEDS for b in BLOCKS}
    selection |= {state(stream(s, name)) for s in SEEDS for name in names[1:]}
    assert len(selection) == len(SEEDS) * (len(BLOCKS) + 2)
    others = {block_state(attack_stream(s, i), b) for s in range(200) for i in range(2) for b in BLOCKS}
    others |= {state(attack_stream(s, i)) for s in range(200) for i in range(2)}
    others |= {state(stream(s, name)) for s in range(200) for name in STREAMS if name not in names}
    others |= {block_state(stream(s, name), b) for s in range(200) for b in BLOCKS
               for name in ("quality", "comparison", "value_heldout")}
    assert not selection & calibration_states and not selection & others

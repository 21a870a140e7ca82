"""Named random streams: every generator comes from a ``numpy.random.SeedSequence`` spawn key, never from seed arithmetic.

Seed arithmetic collides: ``evaluate`` used to draw with ``seed + 0x0A11``, which *is* calibration
seed 2577's stream, and ``SeedSequence([seed, tag])`` equals ``SeedSequence(seed + tag · 2**32)``,
a legitimate calibration seed. Here every stream is ``SeedSequence(seed, spawn_key=key)`` with a key
whose *length* says what it is for:

| stream | spawn key | key length |
|---|---|---|
| root (``default_rng(seed)``; ``toolbox simulate``) | ``()`` | 0 |
| calibration, proposal block i (`sample_region` with a seed) | ``(i,)`` | 1 |
| rejection-rate states, block i | ``(EVALUATION_STREAM, i)`` | 2 |
| named stream ``name`` | ``(STREAM_NAMESPACE, STREAMS[name], *path)`` | ≥ 2 |
| its proposal block i (`sample_region`) | ``(STREAM_NAMESPACE, STREAMS[name], *path, i)`` | ≥ 3 |

Why two streams never coincide (the structural argument, checked in ``tests/test_streams.py``):
numpy hashes the *assembled entropy*: the seed's 32-bit words, zero-padded to the 4-word pool when a
spawn key is present, followed by the spawn key's words. For a seed below `SEED_LIMIT` = 2**64 the
seed part is exactly 4 words, so two (seed, key) pairs have the same assembled entropy only if the
seeds are equal *and* the keys are equal. Calibration keys have length 1; every other stream's key
has another length, or starts with `STREAM_NAMESPACE` / `EVALUATION_STREAM` where a length-2 key
could otherwise meet another length-2 key. The named streams differ in their second word, and the
namespaces differ from each other. A root stream (no key) is the seed's own 1–2 words, shorter than any
keyed stream's 5 or more. Seeds at or above 2**64 are refused (`check_seed`): with 5+
words, ``SeedSequence(s + i · 2**128)`` would equal ``SeedSequence(s, spawn_key=(i,))``.

This module is outside the layers and imports none of them (numpy only), so every layer may draw from it
(the conformal samplers, synthesis, the studies); the import-linter contract checks that.
"""

from __future__ import annotations

import numbers
from typing import Mapping, Union

import numpy as np

__all__ = ["EVALUATION_STREAM", "SEED_LIMIT", "STREAMS", "STREAM_NAMESPACE", "check_seed", "generator",
           "seed_sequence", "stream", "torch_seed"]

SEED_LIMIT = 2**64
"""Seeds must be below this (see the module docstring: the seed fills exactly the 4-word pool)."""

EVALUATION_STREAM = 0x52454A
"""Spawn key of the fresh evaluation states of `rejection_rates`: they are the children of
``SeedSequence(seed, spawn_key=(EVALUATION_STREAM,))`` (keys of length 2), while calibration
(`sample_region` in `verify`) uses the children of ``SeedSequence(seed)`` (keys of length 1)."""

STREAM_NAMESPACE = 0x5354524D  # "STRM"
"""First spawn-key word of every named stream (differs from `EVALUATION_STREAM`)."""

STREAMS: Mapping[str, int] = {
    # toolbox evaluate (toolbox.study.quality)
    "quality": 1,               # starts in Ω_0 (via sample_region: its children are the proposal blocks)
    "quality_volume": 2,        # fresh P_0 states for the volume P_0(V ≥ 0)
    # toolbox study (toolbox.study.case_study)
    "comparison": 3,            # P_0 starts of the BeliefSF-vs-physical comparison (never calibration)
    # toolbox train (toolbox.synthesis)
    "value_init": 10,           # torch initial weights of V
    "value_data": 11,           # training states of the value iteration
    "value_heldout": 12,        # held-out P_0 starts that pick the best V
    "value_torch": 13,          # minibatch indices (torch.Generator)
    "value_resume": 14,         # after resuming at iteration j: path (j,)
    "fallback_init": 20,
    "fallback_data": 21,
    "adversary_init": 30,
    "adversary_data": 31,
    "inference_init": 40,       # h_L initial weights
    "inference_train": 41,      # h_L training states (labelled by rollouts)
    "inference_test": 42,       # h_L held-out test states
    "inference_torch": 43,      # h_L minibatch permutations
    # toolbox select (toolbox.synthesis.selection): choosing V among the value iteration's candidates
    "selection": 50,            # starts in each candidate's Ω_δ (via sample_region: its children are the blocks)
    "selection_coverage": 51,   # fresh P_0 states for each candidate's coverage P_0(V ≥ δ)
    "selection_plans": 52,      # the model-predictive search's random plans
}
"""The registered named streams and their spawn-key tags (distinct; a new use gets a new name)."""

if len(set(STREAMS.values())) != len(STREAMS):  # pragma: no cover - a guard on the table above
    raise RuntimeError("STREAMS tags must be distinct")


def check_seed(seed: object, name: str = "seed") -> int:
    """A seed as a Python int in [0, 2**64), else a ValueError naming ``name``."""
    value = None if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral) else int(seed)
    if value is None or not 0 <= value < SEED_LIMIT:
        raise ValueError(f"{name} must be an integer in [0, 2**64), got {seed!r}")
    return value


def seed_sequence(seed: Union[int, np.random.SeedSequence]) -> np.random.SeedSequence:
    """``seed`` as a SeedSequence: a SeedSequence itself, or the root ``SeedSequence(seed)`` of a checked integer seed.

    Raises:
        ValueError: if an integer seed is outside [0, 2**64).
    """
    if isinstance(seed, np.random.SeedSequence):
        return seed
    return np.random.SeedSequence(check_seed(seed))


def stream(seed: Union[int, np.random.SeedSequence], name: str, *path: int) -> np.random.SeedSequence:
    """The named stream ``name`` of ``seed``: ``SeedSequence(seed, spawn_key=(STREAM_NAMESPACE, tag, *path))``.

    Args:
        seed: an integer in [0, 2**64), or a SeedSequence (its spawn key is extended).
        name: a key of `STREAMS`.
        *path: non-negative integers naming a sub-stream (e.g. a resumed iteration).

    Returns:
        The SeedSequence; pass it to `sample_region` (which draws from its children) or to
        ``numpy.random.default_rng`` — not both for one name.
    """
    if name not in STREAMS:
        raise ValueError(f"name must be a registered stream {sorted(STREAMS)}, got {name!r}")
    for part in path:
        check_seed(part, "path")
    key = (STREAM_NAMESPACE, STREAMS[name], *(int(p) for p in path))
    if isinstance(seed, np.random.SeedSequence):
        return np.random.SeedSequence(seed.entropy, spawn_key=tuple(seed.spawn_key) + key, pool_size=seed.pool_size)
    return np.random.SeedSequence(check_seed(seed), spawn_key=key)


def generator(seed: Union[int, np.random.SeedSequence], name: str, *path: int) -> np.random.Generator:
    """``numpy.random.default_rng(stream(seed, name, *path))``."""
    return np.random.default_rng(stream(seed, name, *path))


def torch_seed(seed: Union[int, np.random.SeedSequence], name: str, *path: int) -> int:
    """A 63-bit integer for ``torch.manual_seed`` / ``torch.Generator.manual_seed``, from the named stream."""
    return int(stream(seed, name, *path).generate_state(1, np.uint64)[0] >> np.uint64(1))

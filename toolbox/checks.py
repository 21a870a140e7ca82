"""Argument checks shared by every layer.

Each check returns the normalised value or raises a ValueError naming the argument; the ``*_argument``
variants are ``argparse`` types (they raise ``argparse.ArgumentTypeError``). The process pool that the CLI
and the studies run rollout shards in is `toolbox.pools.spawn_pool`.
"""

from __future__ import annotations

import argparse
import math
import numbers
from typing import Any

import numpy as np

__all__ = ["check_positive_int", "check_nonnegative_int", "check_level", "positive_int_argument",
           "nonnegative_int_argument"]


def _is_integer(value: object) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, numbers.Integral)


def check_positive_int(value: Any, name: str) -> int:
    """``value`` as an int if it is an integer > 0 (not a bool), else ValueError naming ``name``."""
    if not _is_integer(value) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def check_nonnegative_int(value: Any, name: str) -> int:
    """``value`` as an int if it is an integer ≥ 0 (not a bool), else ValueError naming ``name``."""
    if not _is_integer(value) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


def check_level(level: Any, name: str = "level") -> float:
    """δ (or another level) as a float: a finite real scalar given as a Python or numpy number, or as a 0-d
    numpy array or torch tensor (not a bool); else ValueError naming ``name``."""
    scalar = level
    if not isinstance(level, numbers.Number) and getattr(level, "ndim", None) == 0 and callable(
            getattr(level, "item", None)):
        scalar = level.item()  # a 0-d numpy array or torch tensor
    if isinstance(scalar, (bool, np.bool_)) or not isinstance(scalar, numbers.Real) or not math.isfinite(scalar):
        raise ValueError(f"{name} must be a finite number (Python, numpy or 0-d torch scalar), got {level!r}")
    return float(scalar)


def positive_int_argument(text: str) -> int:
    """argparse type: an integer > 0."""
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def nonnegative_int_argument(text: str) -> int:
    """argparse type: an integer ≥ 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be a non-negative integer, got {text}")
    return value

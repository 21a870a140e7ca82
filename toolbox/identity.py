"""What a certificate certifies, as content hashes: V, h_L, the opponent (`object_hash`), and scalar checks.

`object_hash` identifies a callable by what it computes: a torch module by
`toolbox.networks.artifacts.network_hash` (class, spec and every weight); any other object by its class, its
``describe()`` and the hashes of the modules and functions among its attributes; a plain function by its
qualified name and byte code; a wrapper that sets ``__wrapped__`` (the `functools.wraps` convention) by what it
wraps. Equal hashes mean the same function for the toolbox's networks and closed
forms; a hash of ``""`` means "not identified" (older certificates).

`as_level` accepts the scalar types a level arrives in (Python, numpy and 0-d torch numbers).
"""

from __future__ import annotations

import hashlib
from typing import Any

from toolbox.checks import check_level as as_level  # the one level check, under the name certificates use

__all__ = ["as_level", "object_hash", "safe_describe", "describe"]

_MAX_DEPTH = 3


def object_hash(thing: Any) -> str:
    """SHA-256 (64 hex digits) of what ``thing`` computes; ``""`` for ``None``.

    For a torch module this is `toolbox.networks.artifacts.network_hash`, so a certificate's ``value_hash``
    can be compared with the hashes the shipped networks are pinned by.

    Args:
        thing: a torch module (a network or a parameter-free closed form), an opponent object, a function, …
    """
    if thing is None:
        return ""
    import torch

    while getattr(thing, "__wrapped__", None) is not None and not isinstance(thing, type):
        thing = thing.__wrapped__
    if isinstance(thing, torch.nn.Module):  # the very network_hash the shipped networks are pinned by
        from toolbox.networks.artifacts import network_hash

        return network_hash(thing)
    digest = hashlib.sha256()
    _update(digest, thing, _MAX_DEPTH, set())
    return digest.hexdigest()


def _update(digest, thing: Any, depth: int, seen: set[int]) -> None:
    import torch

    wrapped = getattr(thing, "__wrapped__", None)
    if wrapped is not None and not isinstance(thing, type):  # a transparent wrapper (functools convention)
        _update(digest, wrapped, depth, seen | {id(thing)})
        return
    if id(thing) in seen:
        digest.update(b"<cycle>")
        return
    seen = seen | {id(thing)}
    if isinstance(thing, torch.nn.Module):
        from toolbox.networks.artifacts import network_hash

        digest.update(b"module:" + network_hash(thing).encode())
        return
    kind = type(thing)
    digest.update(f"{kind.__module__}.{kind.__qualname__}|".encode())
    code = getattr(thing, "__code__", None)
    if code is not None:  # a function: its code and the callables it closes over
        digest.update(getattr(thing, "__qualname__", "").encode())
        digest.update(code.co_code)
        digest.update(repr([c for c in code.co_consts if isinstance(c, (int, float, str, bytes, tuple))]).encode())
        cells = [cell.cell_contents for cell in (getattr(thing, "__closure__", None) or ())
                 if _has_contents(cell)]
        children = [c for c in cells if callable(c) or isinstance(c, (int, float, str))]
    else:
        digest.update(safe_describe(thing).encode())
        attributes = getattr(thing, "__dict__", {})
        children = [attributes[name] for name in sorted(attributes)
                    if isinstance(attributes[name], torch.nn.Module) or _is_function(attributes[name])]
    if depth <= 0:
        return
    for child in children:
        if isinstance(child, (int, float, str)):
            digest.update(repr(child).encode())
        else:
            _update(digest, child, depth - 1, seen)


def _has_contents(cell) -> bool:
    try:
        cell.cell_contents
    except ValueError:
        return False
    return True


def _is_function(value: Any) -> bool:
    return callable(value) and hasattr(value, "__code__")


def safe_describe(thing: Any) -> str:
    """``thing.describe()`` as a str, or ``""`` if it has none or it raises: an identification (a hash, a
    fingerprint) must never break a run."""
    describe = getattr(thing, "describe", None)
    if not callable(describe):
        return ""
    try:
        return str(describe())
    except Exception:  # noqa: BLE001 (see above)
        return ""


def describe(thing: Any) -> str:
    """``thing.describe()``, or the name of its type if it has none or it raises (what a certificate or a
    report records of a filter or an opponent)."""
    return safe_describe(thing) or type(thing).__name__

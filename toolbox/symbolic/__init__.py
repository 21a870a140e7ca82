"""CasADi building blocks and the one CasADi → torch lowering.

``from toolbox.symbolic import lower`` (imported on first use, so the package stays cheap to import).
"""

from importlib import import_module
from typing import Any

_LAZY_EXPORTS = {
    "TorchFunction": "lowering",
    "interval_operations": "lowering",
    "lower": "lowering",
    "lower_cached": "lowering",
    "supported_operations": "lowering",
}

__all__ = ["TorchFunction", "interval_operations", "lower", "lower_cached", "supported_operations"]


def __getattr__(name: str) -> Any:
    module_name = _LAZY_EXPORTS.get(name)
    if module_name is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module_name}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

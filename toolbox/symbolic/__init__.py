"""CasADi building blocks and the one CasADi → torch lowering.

``from toolbox.symbolic import lower`` (imported on first use, so the package stays cheap to import).
"""

from toolbox._lazy import lazy_exports

_LAZY_EXPORTS = {
    "TorchFunction": "lowering",
    "interval_operations": "codegen",
    "lower": "lowering",
    "lower_cached": "lowering",
    "supported_operations": "codegen",
}

__all__ = ["TorchFunction", "interval_operations", "lower", "lower_cached", "supported_operations"]


__getattr__, __dir__ = lazy_exports(__name__, _LAZY_EXPORTS, __all__)

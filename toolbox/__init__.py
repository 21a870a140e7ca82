"""toolbox: build, script and certify belief-space safety filters.

The layers, lowest first: ``symbolic`` → ``belief`` → ``dynamics`` → ``scenarios`` → ``networks`` →
``filters`` → ``rollout`` → ``simulate`` → ``conformal`` → ``synthesis`` → ``study`` → ``cli``
(checked by import-linter; see docs/concepts/layers.md).

The subpackages below are imported on first attribute access, so that ``import toolbox.conformal``
(and with it the pytest plugin) does not import torch and CasADi:

>>> import toolbox as tb
>>> sc = tb.scenarios.get("vehicle_pedestrian")
"""

from importlib import import_module
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

__all__ = ["__version__", "conformal", "filters", "networks", "rollout", "scenarios"]

if TYPE_CHECKING:
    from toolbox import conformal, filters, networks, rollout, scenarios


def __getattr__(name: str) -> Any:
    if name not in __all__:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module = import_module(f"{__name__}.{name}")  # the import sets the attribute: later lookups skip this
    if name == "scenarios":  # the networks layer registers the bundle search that scenarios' networks use
        import_module(f"{__name__}.networks")
    return module


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

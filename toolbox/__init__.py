"""toolbox: build, script and certify belief-space safety filters.

The layers, lowest first: ``symbolic`` → ``dynamics`` / ``belief`` → ``scenarios`` → ``networks`` →
``filters`` → ``rollout`` → ``conformal`` → ``synthesis`` → ``study``.

>>> import toolbox as tb
>>> sc = tb.scenarios.get("vehicle_pedestrian")
"""

__version__ = "0.1.0"

from toolbox import conformal, filters, networks, rollout, scenarios  # noqa: E402

__all__ = ["__version__", "conformal", "filters", "networks", "rollout", "scenarios"]

"""toolbox: build, script and certify belief-space safety filters.

The layers, lowest first: ``symbolic`` → ``dynamics`` / ``belief`` → ``scenarios`` → ``networks`` →
``filters`` → ``rollout`` → ``conformal`` → ``synthesis`` → ``study``.
"""

__version__ = "0.1.0"

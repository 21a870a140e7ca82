"""Shared test set-up: one torch thread per test process (pytest-xdist runs two on two cores)."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

torch.set_num_threads(1)

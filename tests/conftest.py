"""Shared test set-up: one torch thread per test process (pytest-xdist runs two on two cores), and a scratch
user bundle directory."""

import os
import tempfile

os.environ.setdefault("MPLBACKEND", "Agg")
# `toolbox train` installs what it trains as a user bundle: the tests' go to a scratch directory, not ~/.cache
os.environ.setdefault("TOOLBOX_BUNDLE_DIR", tempfile.mkdtemp(prefix="toolbox-test-bundles-"))

import torch  # noqa: E402

torch.set_num_threads(1)

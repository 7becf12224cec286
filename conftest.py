"""Test-session set-up shared by tests/ and the doctests in the packages."""

import os

import torch

# `make test` runs pytest-xdist with one worker per core; two torch threads per worker would
# oversubscribe the cores, and OpenMP spin-waiting then makes small ops ~10x slower.
if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)

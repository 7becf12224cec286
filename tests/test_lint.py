"""Lint: ``ruff check`` (configured in pyproject.toml) passes on the whole repository.

ruff comes with the ``test`` extra (``pip install -e '.[test]'``, which ``make test`` runs); a
missing ruff fails this test rather than skipping it, so an unlinted tree never passes silently.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Files that other work in progress still changes; each is linted again once it lands.
EXCLUDED: tuple[str, ...] = ()  # files ruff skips (none: the whole repository is checked)


def test_ruff_check_passes():
    if importlib.util.find_spec("ruff") is None:
        pytest.fail("ruff is not installed: install the test extra, pip install -e '.[test]'")
    cmd = [sys.executable, "-m", "ruff", "check", "--no-cache", str(ROOT)]
    if EXCLUDED:
        cmd += ["--extend-exclude", ",".join(EXCLUDED)]
    # ruff resolves pyproject.toml and relative excludes from the working directory
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, f"ruff check failed ({' '.join(cmd)}):\n{res.stdout}{res.stderr}"

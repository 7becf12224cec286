"""Packaging: `pip install tctorch` is the toolkit only, and the extras cover what data_gen imports.

The base dependencies of pyproject.toml must be exactly the distributions that tctorch's sources
import, and importing every tctorch module must not load data_gen's heavy dependencies.
"""

from __future__ import annotations

import ast
import importlib.metadata
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib" if sys.version_info >= (3, 11) else "tomli")

ROOT = Path(__file__).resolve().parents[1]
# data_gen's dependencies (the `data` extra) that no tctorch module may load
DATA_ONLY = ("embreex", "trimesh", "dask", "distributed", "matplotlib")

IMPORT_EVERY_MODULE = f"""
import importlib, json, pkgutil, sys
import tctorch
names = [m.name for m in pkgutil.walk_packages(tctorch.__path__, "tctorch.")]
for name in names:
    importlib.import_module(name)
print(json.dumps({{"modules": names, "loaded": sorted(m for m in {DATA_ONLY!r} if m in sys.modules)}}))
"""


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _name(requirement: str) -> str:
    """The normalised distribution name of a PEP 508 requirement (``"torch>=2.3"`` -> ``"torch"``)."""
    name = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement).group(1)
    return re.sub(r"[-_.]+", "-", name).lower()


def _imported_distributions(package: str) -> set[str]:
    """Distributions (normalised names) of the third-party modules imported anywhere in ``package``'s
    sources, function-level imports included."""
    top = set()
    for path in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                top.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                top.add(node.module.split(".")[0])
    top -= set(sys.stdlib_module_names) | {"tctorch", "data_gen"}
    dists = importlib.metadata.packages_distributions()
    missing = sorted(m for m in top if m not in dists)
    assert not missing, f"{package} imports modules that no installed distribution provides: {missing}"
    return {_name(d) for m in top for d in dists[m]}


def test_every_tctorch_module_imports_without_data_gen_dependencies():
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    run = subprocess.run([sys.executable, "-c", IMPORT_EVERY_MODULE], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    report = json.loads(run.stdout.strip().splitlines()[-1])
    assert {"tctorch.core", "tctorch.techniques", "tctorch.utils"} <= set(report["modules"])
    assert report["loaded"] == [], f"importing tctorch loaded {report['loaded']}"


def test_base_dependencies_are_exactly_what_tctorch_imports():
    base = {_name(r) for r in _pyproject()["project"]["dependencies"]}
    assert base == _imported_distributions("tctorch")
    assert base == {"torch", "kornia", "numpy", "safetensors"}


def test_data_extra_covers_what_data_gen_imports():
    project = _pyproject()["project"]
    available = {_name(r) for r in project["dependencies"] + project["optional-dependencies"]["data"]}
    assert _imported_distributions("data_gen") <= available

"""The README stays true: its tctorch tour runs as written, and the modules, files and benchmarks it names exist."""

import importlib
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_tctorch_tour_runs(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    tour = [b for b in blocks if "reprojection_taps" in b and "taps.still" not in b]
    assert len(tour) == 1, "the README's tctorch tour block is missing"
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(tour[0], "README.md", "exec"), ns)
    assert ns["warped"].shape == (1, 3, 120, 160)
    assert ns["mean"].shape == (1, 3, 120, 160)
    assert ns["ao"].shape == (1, 1, 120, 160)
    assert 0.5 < ns["res"].hit_rate <= 1.0
    # the spatio-temporal upsampling block runs on the tour's frames as written
    up = [b for b in blocks if "SpatioTemporalUpsampler(" in b]
    assert len(up) == 1, "the README's upsampling block is missing"
    exec(compile(up[0], "README.md", "exec"), ns)
    assert ns["image"].shape == (1, 3, 120, 160)
    # the still pair's taps block (a jittered still camera) runs and keeps what the identity refuses
    still = [b for b in blocks if "taps.still" in b]
    assert len(still) == 1, "the README's still-taps block is missing"
    exec(compile(still[0], "README.md", "exec"), ns)
    assert ns["taps"].still and bool(ns["taps"].valid.all())


def _resolve(dotted: str):
    """The module or attribute a dotted name such as ``tctorch.utils.data.SequenceDataset`` names."""
    parts = dotted.split(".")
    for n in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:n]))
        except ModuleNotFoundError as e:
            if e.name is None or not dotted.startswith(e.name):
                raise  # a dependency is missing, not the README's module
            continue
        for attr in parts[n:]:
            obj = getattr(obj, attr)
        return obj
    raise ModuleNotFoundError(dotted)


def test_named_modules_and_files_exist():
    text = README.read_text()
    root = README.parent
    files = set(re.findall(r"\b(?:tctorch|data_gen|benchmarks|examples|tests|docs)/[\w/]*\w\.(?:py|md)\b", text))
    assert files, "the README names no files"
    missing = sorted(f for f in files if not (root / f).is_file())
    assert not missing, f"the README names files that do not exist: {missing}"
    benchmarks = set(re.findall(r"-m benchmarks\.(\w+)", text))
    assert {"run_all"} < benchmarks
    missing = sorted(b for b in benchmarks if not (root / "benchmarks" / f"{b}.py").is_file())
    assert not missing, f"the README runs benchmarks that do not exist: {missing}"
    names = set(re.findall(r"\b(?:tctorch|data_gen)(?:\.\w+)+", text))
    unresolved = []
    for name in sorted(names):
        try:
            _resolve(name)
        except (ImportError, AttributeError):
            unresolved.append(name)
    assert not unresolved, f"the README names modules or attributes that do not exist: {unresolved}"

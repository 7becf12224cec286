"""The README's tctorch tour runs as written (so the README stays true)."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_tctorch_tour_runs(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    tour = [b for b in blocks if "reprojection_taps" in b]
    assert len(tour) == 1, "the README's tctorch tour block is missing"
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(tour[0], "README.md", "exec"), ns)
    assert ns["warped"].shape == (1, 3, 120, 160)
    assert ns["mean"].shape == (1, 3, 120, 160)
    assert ns["ao"].shape == (1, 1, 120, 160)
    assert 0.5 < ns["res"].hit_rate <= 1.0

"""The technique sections of the demo report (data_gen.report_sections), at a tiny size."""

from __future__ import annotations

import math
import re
import subprocess
import sys

import numpy as np
from PIL import Image

from data_gen import report, report_sections
from data_gen.cli import main

TINY = ["--size", "48x32", "--frames", "3", "--quiet", "--ao-rays", "4", "--area-samples", "4"]
TITLES = ("## Reprojection cache", "## Ambient occlusion", "## Stereo")
IMAGES = ("reprojection_cache.png", "ambient_occlusion.png", "stereo.png")


def _section(md: str, title: str) -> str:
    start = md.index(title)
    nxt = md.find("\n## ", start + len(title))
    return md[start:] if nxt < 0 else md[start:nxt]


def _table_rows(text: str) -> list[list[str]]:
    rows = [line.strip("|").split("|") for line in text.splitlines() if line.startswith("| ")]
    return [[c.strip() for c in r] for r in rows[1:]]  # without the header


def test_sections_registered_by_importing_the_report():
    """A fresh interpreter: importing data_gen.report alone registers the built-in and technique sections."""
    code = "import data_gen.report as r; print('|'.join(s.title for s in r.SECTIONS))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    titles = out.strip().split("|")
    for t in ("## Sequence", "## Contact sheet", "## Ground truth") + TITLES:
        assert t[3:] in titles
    assert [s.title for s in report.SECTIONS if s.title in titles] == titles


def test_user_module_registers_a_section(tmp_path, monkeypatch):
    """The extension point: a module of the user's registers with @register_section, named in SECTION_MODULES."""
    (tmp_path / "my_report_sections.py").write_text(
        "from data_gen.report import SectionOutput, register_section\n\n\n"
        "@register_section('My technique', order=70)\n"
        "def my_section(ctx):\n"
        "    return SectionOutput(f'my figure at frame {ctx.frame}: {ctx.gbuffer().hit.float().mean():.3f}')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(report, "SECTION_MODULES", ["my_report_sections"])
    before = list(report.SECTIONS)
    # The registry is under test, not the techniques: only the sections up to the stereo one run
    # (the shadow, ISM, soft-shadow and LOD sections have their own tests).
    report.SECTIONS[:] = [s for s in before if s.order <= 60]
    try:
        out = tmp_path / "demo"
        assert main(["demo", "--out", str(out), *TINY]) == 0
        md = (out / "report.md").read_text()
        assert "## My technique" in md and "my figure at frame 1: " in md
        assert md.index(TITLES[-1]) < md.index("## My technique")  # order 70: after the stereo section
    finally:
        report.SECTIONS[:] = before
        sys.modules.pop("my_report_sections", None)


def test_demo_technique_sections(tmp_path, monkeypatch):
    captured = {}
    real_build = report.build_report

    def build(ctx, path=None):  # keep the context to read the figures the sections computed
        captured["ctx"] = ctx
        return real_build(ctx, path)

    monkeypatch.setattr(report, "build_report", build)
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), *TINY]) == 0
    md = (out / "report.md").read_text()
    assert "failed" not in md
    for t in TITLES:
        assert t in md
    assert md.index("## Ground truth") < md.index(TITLES[0]) < md.index(TITLES[1]) < md.index(TITLES[2])
    for name in IMAGES:
        assert f"![{name}]({name})" in md
        img = np.asarray(Image.open(out / name))
        assert img.ndim == 3 and img.shape[0] == 32 and img.shape[1] > 2 * 48
        assert img[..., :3].std() > 5  # not blank

    # every figure in the three sections' tables is a finite number
    for t in TITLES:
        rows = _table_rows(_section(md, t))
        assert rows
        for r in rows:
            for cell in r:
                for num in re.findall(r"(?<![\w.])-?\d+(?:\.\d+)?", cell):
                    assert math.isfinite(float(num))
                assert "nan" not in cell.lower() and "inf" not in cell.lower() and "n/a" not in cell

    cache = captured["ctx"].cache
    rep = cache["report_sections.reprojection"]
    assert len(rep["noisy"]) == 3 and np.isfinite(rep["noisy"]).all() and np.isfinite(rep["accumulated"]).all()
    assert rep["accumulated"][-1] < rep["noisy"][-1]
    assert rep["hit_rate"][0] == 0.0 and 0.5 < rep["hit_rate"][-1] <= 1.0
    # the accumulated RMSE in the report's table: below the noisy one on the last frame
    last = _table_rows(_section(md, TITLES[0]))[-1]
    assert float(last[3]) < float(last[2])

    ao = cache["report_sections.ao"]
    assert all(math.isfinite(v) and 0.0 <= v < 1.0 for v in ao.values())
    st = cache["report_sections.stereo"]
    for mode in ("full", "split"):
        assert 0.0 < st[mode]["hit_rate"] <= 1.0
        assert math.isfinite(st[mode]["psnr"]) and st[mode]["psnr"] > 10.0
        assert math.isfinite(st[mode]["ratio"]) and st[mode]["ratio"] > 0.0


def test_side_by_side_joins_with_gap():
    a, b = np.zeros((4, 5, 3)), np.ones((4, 6, 3))
    j = report_sections._side_by_side(a, b)
    assert j.shape == (4, 5 + report_sections.SEPARATOR_PX + 6, 3)

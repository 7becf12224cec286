"""The spatio-temporal upsampling section of the demo report (data_gen.report_upsample), at a tiny size."""

from __future__ import annotations

import math

import numpy as np

from data_gen import report, report_upsample
from data_gen.cli import main

TINY = ["--size", "48x32", "--frames", "5", "--quiet", "--ao-rays", "4", "--area-samples", "4"]


def test_section_on_the_demo_frames(tmp_path, monkeypatch):
    captured = {}

    def build(ctx, path=None):  # keep the context; the section is registered by the integrator
        captured["ctx"] = ctx
        return "report.md", []

    monkeypatch.setattr(report, "build_report", build)
    assert main(["demo", "--out", str(tmp_path / "demo"), *TINY]) == 0
    ctx = captured["ctx"]
    out = report_upsample.section(ctx)
    assert "| spatio-temporal |" in out.markdown
    rows = [line.strip("|").split("|") for line in out.markdown.splitlines() if line.startswith("| ")][1:]
    assert [r[0].strip() for r in rows] == ["bilinear", "joint bilateral", "spatio-temporal"]
    for r in rows:
        for cell in r[1:]:
            v = cell.strip()
            assert v == "exact" or math.isfinite(float(v))
    img = out.images["upsample.png"]
    assert img.shape[0] == 32 and img.shape[1] > 4 * 48 and np.isfinite(img).all() and img.std() > 0.01
    psnr = ctx.cache["report_upsample"]
    assert psnr["joint bilateral"] > psnr["bilinear"]

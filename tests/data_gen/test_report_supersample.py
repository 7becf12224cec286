"""The amortized supersampling section of the demo report (data_gen.report_supersample), at a tiny size."""

from __future__ import annotations

import math

import numpy as np

from data_gen import report, report_supersample
from data_gen.cli import main

TINY = ["--size", "48x32", "--frames", "7", "--quiet", "--ao-rays", "4", "--area-samples", "4"]


def _context(tmp_path, monkeypatch, frames="7"):
    captured = {}

    def build(ctx, path=None):  # keep the context; the section is run by the test
        captured["ctx"] = ctx
        return "report.md", []

    monkeypatch.setattr(report, "build_report", build)
    args = [a if a != "7" else frames for a in TINY]
    assert main(["demo", "--out", str(tmp_path / "demo"), *args]) == 0
    return captured["ctx"]


def test_section_on_the_demo_frames(tmp_path, monkeypatch):
    ctx = _context(tmp_path, monkeypatch)
    out = report_supersample.section(ctx)
    rows = [line.strip("|").split("|") for line in out.markdown.splitlines() if line.startswith("| ")][1:]
    assert [r[0].strip() for r in rows] == list(report_supersample.METHODS)
    for r in rows:
        for cell in r[1:]:
            assert math.isfinite(float(cell.strip()))
    img = out.images["supersample.png"]
    assert img.shape[0] == 32 and img.shape[1] > 4 * 48 and np.isfinite(img).all() and img.std() > 0.01
    rmse = ctx.cache["report_supersample"]
    assert all(0.0 < v < 0.5 for v in rmse.values())
    # the supersampler's quadrant buffers beat one sample per pixel against the supersampled reference
    assert rmse["amortized supersampling"] < rmse["one sample per pixel"]
    still = ctx.cache["report_supersample_still"]
    assert all(0.0 < v < 0.5 for v in still.values()) and len(rows[0]) == 4
    # held still the histories converge: both temporal methods below one sample per pixel, the supersampler lowest
    assert still["amortized supersampling"] < still["clipped TAA"] < still["one sample per pixel"]


def test_section_skips_a_short_demo(tmp_path, monkeypatch):
    ctx = _context(tmp_path, monkeypatch, frames="3")
    out = report_supersample.section(ctx)
    assert out.markdown.startswith("Skipped") and not out.images

"""The discrete LOD blending section of the demo report (data_gen.report_lod), at a tiny size."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from data_gen import lod, lod_run, report_lod, scenes


def test_section_table_and_image(tmp_path, monkeypatch):
    monkeypatch.setenv(lod.LOD_CACHE_ENV, str(tmp_path / "lod"))
    monkeypatch.setattr(scenes, "LOD_FIELD_SUBDIVISIONS", 4)  # 5 k-triangle blobs: a quick build
    ctx = SimpleNamespace(width=64, height=36, cache={})
    out = report_lod.section(ctx, frames=(28, 32))
    rows = [line.strip("|").split("|") for line in out.markdown.splitlines() if line.startswith("| ")][1:]
    assert [r[0].strip() for r in rows] == list(lod_run.METHODS)
    for r in rows:
        for cell in r[1:]:
            v = cell.strip()
            assert v in ("exact", "n/a") or math.isfinite(float(v))
    img = out.images[report_lod.IMAGE]
    assert img.shape[0] == 36 and img.shape[1] > 4 * 64 and np.isfinite(img).all() and img.std() > 0.01
    res = ctx.cache["report_lod"]
    assert res["both-LODs dissolve"]["psnr_vs_both_db"] == math.inf
    assert res["alternate-frame dissolve"]["rays_per_frame"] == 64 * 36
    assert res["both-LODs dissolve"]["rays_per_frame"] == 2 * 64 * 36

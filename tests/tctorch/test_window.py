"""tctorch.core.window: the shifted-pass square filters against max_pool2d (the obviously-correct
reference), and changed_texels on them against its max_pool2d formulation."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from tctorch.core import window
from tctorch.core.camera import Camera, look_at
from tctorch.techniques.shadows import ShadowMap, changed_texels


@pytest.mark.parametrize("shape", [(2, 1, 9, 13), (1, 2, 1, 7), (1, 1, 5, 1), (1, 1, 2, 2)])
@pytest.mark.parametrize("r", [0, 1, 2, 3])
def test_dilate_and_filters_are_max_pool(shape, r):
    g = torch.Generator().manual_seed(r)
    mask = torch.rand(shape, generator=g) < 0.1
    ref = F.max_pool2d(mask.float(), 2 * r + 1, 1, r) > 0 if r else mask
    out = window.dilate(mask, r)
    assert out.dtype == torch.bool and torch.equal(out, ref)
    assert out is not mask and torch.equal(mask, torch.rand(shape, generator=torch.Generator().manual_seed(r)) < 0.1)
    x = torch.randn(shape, generator=g)
    x[..., 0, 0] = math.inf
    x.view(-1)[-1] = math.nan
    ref_max = F.max_pool2d(x, 2 * r + 1, 1, r)
    assert torch.equal(window.max_filter(x, r).nan_to_num(1e9), ref_max.nan_to_num(1e9))
    assert torch.equal(window.min_filter(x, r).nan_to_num(1e9), (-F.max_pool2d(-x, 2 * r + 1, 1, r)).nan_to_num(1e9))


def _changed_texels_pooled(shadow_map, previous, tolerance, dilate):
    """changed_texels as first written (max_pool2d for the 2x2 ranges and the dilation)."""
    ct = torch.promote_types(shadow_map.depth.dtype, torch.float32)
    cur = shadow_map.depth.to(ct)
    hs, ws = shadow_map.size
    padded = F.pad(previous.depth.to(ct), (1, 1, 1, 1), mode="replicate")
    hi_all = F.max_pool2d(padded, 2, stride=1)
    lo_all = -F.max_pool2d(-padded, 2, stride=1)
    fx = shadow_map.camera.intrinsics[:, 0, 0].to(ct).view(-1, 1, 1, 1)
    footprint = 1.0 / fx if shadow_map.camera.orthographic else torch.where(torch.isfinite(cur), cur, 0.0) / fx
    tol = float(tolerance) * footprint
    shift = (shadow_map.camera.jitter - previous.camera.jitter).expand(cur.shape[0], 2)
    out = []
    for bi in range(cur.shape[0]):
        ox, oy = (int(math.floor(float(v))) + 1 for v in shift[bi])
        lo = lo_all[bi:bi + 1, :, oy:oy + hs, ox:ox + ws]
        hi = hi_all[bi:bi + 1, :, oy:oy + hs, ox:ox + ws]
        c, t = cur[bi:bi + 1], tol[min(bi, tol.shape[0] - 1):][:1]
        out.append((c < lo - t) | (c > hi + t))
    changed = torch.cat(out)
    for m in (shadow_map, previous):
        if m.dynamic is not None:
            changed = changed | m.dynamic
    if dilate > 0:
        changed = F.max_pool2d(changed.to(ct), 2 * dilate + 1, stride=1, padding=dilate) > 0
    return changed


@pytest.mark.parametrize("orthographic", [True, False])
def test_changed_texels_equals_its_max_pool_formulation(orthographic):
    hs, ws = 17, 23
    pose = look_at((0.0, 10.0, 0.0), (0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0))
    if orthographic:
        cam = Camera.orthographic_from_extent(8.0, ws, hs, pose)
    else:
        cam = Camera.from_fov(60.0, ws, hs, pose)
    g = torch.Generator().manual_seed(3)
    for jit_a, jit_b in (((0.1, 0.7), (0.9, 0.2)), ((0.5, 0.5), (0.5, 0.5)), ((0.95, 0.05), (0.0, 0.99))):
        depth = 10.0 + 0.05 * torch.randn(2, 1, hs, ws, generator=g)
        prev = depth + 0.2 * (torch.rand(2, 1, hs, ws, generator=g) < 0.05)
        depth[0, 0, 2, 3] = math.inf
        prev[1, 0, 5, 6] = math.inf
        dyn = torch.rand(2, 1, hs, ws, generator=g) < 0.02
        cams = [Camera.stack([cam.with_jitter(j), cam.with_jitter(j[::-1])]) for j in (jit_a, jit_b)]
        kind = "directional" if orthographic else "spot"
        a, b = ShadowMap(depth, cams[0], kind, dynamic=dyn), ShadowMap(prev, cams[1], kind)
        for dilate in (0, 1, 2):
            for tol in (0.0, 0.5):
                assert torch.equal(changed_texels(a, b, tol, dilate), _changed_texels_pooled(a, b, tol, dilate))

"""Tests of tctorch.core.gbuffer.GBuffer: validation, indexing, device/dtype moves, concatenation."""

from __future__ import annotations

from dataclasses import FrozenInstanceError, fields

import pytest
import torch

from tctorch.core.errors import DeviceError, DTypeError, ShapeError
from tctorch.core.gbuffer import BACKGROUND_ID, GBuffer

from conftest import assert_close

B, H, W = 3, 6, 5


def make(b=B, dtype=torch.float32, **over):
    g = torch.Generator().manual_seed(b)
    hit = torch.rand(b, 1, H, W, generator=g) > 0.3
    f = hit.to(dtype)
    layers = dict(
        hit=hit,
        depth=torch.where(hit, 1 + torch.rand(b, 1, H, W, generator=g).to(dtype), torch.full_like(f, float("inf"))),
        normal=torch.randn(b, 3, H, W, generator=g).to(dtype) * f,
        albedo=torch.rand(b, 3, H, W, generator=g).to(dtype) * f,
        object_id=torch.where(hit, torch.zeros_like(hit, dtype=torch.int32),
                              torch.full_like(hit, BACKGROUND_ID, dtype=torch.int32)),
        motion=torch.randn(b, 2, H, W, generator=g).to(dtype) * f,
        barycentric=torch.rand(b, 2, H, W, generator=g).to(dtype) * f,
    )
    layers.update(over)
    return GBuffer(**layers)


def test_construction_and_layers():
    gb = make()
    assert gb.shape == (B, H, W) and len(gb) == B
    names = [k for k, _ in gb.items()]
    assert names[0] == "hit"
    assert set(names) == {"hit", "depth", "normal", "albedo", "object_id", "motion", "barycentric"}
    assert gb.layers().keys() == set(names)
    assert gb.position is None and gb.prev_depth is None
    assert set(GBuffer.CHANNELS) == {f.name for f in fields(GBuffer)}
    with pytest.raises(FrozenInstanceError):
        gb.depth = None
    only_hit = GBuffer(hit=torch.zeros(2, 1, 4, 4, dtype=torch.bool))
    assert list(only_hit.layers()) == ["hit"] and only_hit.shape == (2, 4, 4)


def test_every_layer_channel_count_checked():
    hit = torch.ones(1, 1, 2, 2, dtype=torch.bool)
    for name, c in GBuffer.CHANNELS.items():
        if name == "hit":
            continue
        dtype = torch.int32 if name in GBuffer.INT_LAYERS else torch.float32
        GBuffer(hit=hit, **{name: torch.zeros(1, c, 2, 2, dtype=dtype)})
        with pytest.raises(ShapeError, match=f"{name}: expected size {c} at dim 1"):
            GBuffer(hit=hit, **{name: torch.zeros(1, c + 1, 2, 2, dtype=dtype)})


@pytest.mark.parametrize("bad,match", [
    (dict(depth=torch.ones(B, 1, H, W + 1)), r"depth: dim 3 \('W'\) must be 5"),
    (dict(depth=torch.ones(B + 1, 1, H, W)), r"depth: dim 0 \('B'\) must be 3"),
    (dict(normal=torch.ones(B, 3, H)), r"normal: expected shape \(B, 3, H, W\)"),
    (dict(albedo=torch.ones(B, 4, H, W)), "albedo: expected size 3 at dim 1"),
])
def test_shape_mismatch(bad, match):
    with pytest.raises(ShapeError, match=match):
        make(**bad)


@pytest.mark.parametrize("bad,match", [
    (dict(hit=torch.ones(B, 1, H, W)), "hit: expected dtype"),
    (dict(hit=torch.ones(B, 1, H, W, dtype=torch.uint8)), "hit: expected dtype"),
    (dict(object_id=torch.zeros(B, 1, H, W)), "object_id: expected dtype"),
    (dict(primitive_id=torch.zeros(B, 1, H, W, dtype=torch.int16)), "primitive_id: expected dtype"),
    (dict(depth=torch.ones(B, 1, H, W, dtype=torch.int32)), "depth: expected a floating"),
    (dict(normal=torch.zeros(B, 3, H, W, dtype=torch.bool)), "normal: expected a floating"),
])
def test_wrong_dtype(bad, match):
    with pytest.raises(DTypeError, match=match):
        make(**bad)
    with pytest.raises(TypeError):
        make(**bad)


def test_not_a_tensor():
    with pytest.raises(DTypeError, match="depth: expected a torch.Tensor"):
        make(depth=[[1.0]])


def test_device_mismatch():
    meta = torch.ones(B, 1, H, W, device="meta")
    with pytest.raises(DeviceError, match="depth is on meta"):
        make(depth=meta)


def test_indexing_by_frame():
    gb = make()
    one = gb[1]
    assert one.shape == (1, H, W)
    for k, v in one.items():
        assert v.shape[0] == 1
        assert torch.equal(v, gb.layers()[k][1:2])
    assert torch.equal(gb[-1].depth, gb.depth[-1:])
    assert torch.equal(gb[-2].depth, gb.depth[-2:-1])
    sl = gb[1:]
    assert len(sl) == 2 and torch.equal(sl.albedo, gb.albedo[1:])
    assert gb[::2].shape == (2, H, W)
    assert sl.position is None  # absent layers stay absent


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16])
def test_to_casts_float_layers_only(dtype):
    gb = make()
    out = gb.to("cpu", dtype)
    for k, v in out.items():
        if k == "hit":
            assert v.dtype == torch.bool
        elif k in GBuffer.INT_LAYERS:
            assert v.dtype == torch.int32
        else:
            assert v.dtype == dtype
            assert_close(v.float(), gb.layers()[k], scale=1e3 if dtype == torch.float16 else 1.0, equal_nan=False)
    assert torch.isinf(out.depth[~out.hit]).all()  # background stays +inf
    same = gb.to()
    for k, v in same.items():
        assert v.dtype == gb.layers()[k].dtype
    assert gb.to(dtype=torch.float64).depth.dtype == torch.float64


def test_cat():
    a, b = make(2), make(1)
    c = GBuffer.cat([a, b])
    assert c.shape == (3, H, W)
    assert torch.equal(c.normal, torch.cat([a.normal, b.normal]))
    assert torch.equal(c.hit[2:], b.hit)
    assert torch.equal(GBuffer.cat([a]).depth, a.depth)


def test_cat_bad():
    a = make(2)
    b = GBuffer(hit=a.hit, depth=a.depth)
    with pytest.raises(ShapeError, match="layers"):
        GBuffer.cat([a, b])
    with pytest.raises(ShapeError, match="layers"):
        GBuffer.cat([b, a])
    with pytest.raises(ShapeError, match="at least one"):
        GBuffer.cat([])
    with pytest.raises(ShapeError, match="W"):
        GBuffer.cat([b, GBuffer(hit=torch.ones(1, 1, H, W + 1, dtype=torch.bool),
                                depth=torch.ones(1, 1, H, W + 1))])


def test_background_values_and_no_nan():
    gb = make()
    bg = ~gb.hit
    assert torch.isinf(gb.depth[bg]).all() and (gb.depth[bg] > 0).all()
    assert (gb.object_id[bg] == BACKGROUND_ID).all()
    assert (gb.normal * bg == 0).all()
    for _, v in gb.items():
        if v.is_floating_point():
            assert not torch.isnan(v).any()


def test_non_contiguous_layers_accepted():
    gb = make()
    nc = gb.albedo.transpose(2, 3).contiguous().transpose(2, 3)
    assert not nc.is_contiguous()
    out = make(albedo=nc)
    assert torch.equal(out.albedo, gb.albedo)

"""Imperfect shadow maps and TemporalISM (tctorch.techniques.ism)."""

from __future__ import annotations

import math

import pytest
import torch

from tctorch import GBuffer
from tctorch.core.errors import NonFiniteError, SettingsError, ShapeError
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings
from tctorch.techniques.ism import (
    ISMSettings,
    ScenePoints,
    TemporalISM,
    TemporalISMSettings,
    VPLs,
    build_ism,
    indirect,
    paraboloid_basis,
    paraboloid_project,
    paraboloid_unproject,
    pull_push,
    splat_atlas,
)


def _vpls(pos, nrm, flux, dtype=torch.float32):
    pos = torch.as_tensor(pos, dtype=dtype).reshape(-1, 3)
    nrm = torch.nn.functional.normalize(torch.as_tensor(nrm, dtype=dtype).reshape(-1, 3), dim=-1)
    return VPLs(pos, nrm, torch.as_tensor(flux, dtype=dtype).reshape(-1, 3), torch.arange(len(pos)))


def _plane_gbuffer(h=6, w=8, y=0.0, dtype=torch.float32, extent=2.0):
    """A floor y = const seen from above: positions on a grid over [-extent, extent]^2, normals +y."""
    xs = torch.linspace(-extent, extent, w, dtype=dtype)
    zs = torch.linspace(-extent, extent, h, dtype=dtype)
    zz, xx = torch.meshgrid(zs, xs, indexing="ij")
    pos = torch.stack((xx, torch.full_like(xx, y), zz))[None]
    nrm = torch.zeros_like(pos)
    nrm[:, 1] = 1.0
    return GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), position=pos, normal=nrm, geometric_normal=nrm)


def _points(pos, dtype=torch.float32):
    pos = torch.as_tensor(pos, dtype=dtype).reshape(-1, 3)
    nrm = torch.zeros_like(pos)
    nrm[:, 1] = 1
    return ScenePoints(pos, nrm, torch.ones(len(pos), dtype=dtype))


# ----------------------------------------------------------------------------------- paraboloid
def test_paraboloid_round_trip():
    g = torch.Generator().manual_seed(0)
    v = torch.nn.functional.normalize(torch.randn(500, 3, generator=g, dtype=torch.float64), dim=-1)
    v[:, 2] = v[:, 2].abs() + 1e-2
    v = torch.nn.functional.normalize(v, dim=-1)
    uv, front = paraboloid_project(v)
    assert bool(front.all()) and bool((uv.norm(dim=-1) <= 1 + 1e-12).all())
    torch.testing.assert_close(paraboloid_unproject(uv), v, atol=1e-12, rtol=0)
    uv2 = torch.rand(100, 2, generator=g, dtype=torch.float64) * 1.4 - 0.7
    torch.testing.assert_close(paraboloid_project(paraboloid_unproject(uv2))[0], uv2, atol=1e-12, rtol=0)


def test_basis_is_a_rotation_with_the_normal_as_z():
    n = torch.nn.functional.normalize(torch.randn(20, 3, dtype=torch.float64), dim=-1)
    r = paraboloid_basis(n)
    torch.testing.assert_close(r @ r.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(20, 3, 3))
    torch.testing.assert_close(r[:, 2], n)


def test_a_point_splatted_into_an_empty_map_reads_back_at_its_depth():
    v = _vpls([0, 0, 0], [0, 1, 0], [1, 1, 1])
    p = _points([[0.3, 2.0, -0.4]])
    s = ISMSettings(size=16)
    atlas = splat_atlas(v, p, s, z_far=10.0)
    written = torch.isfinite(atlas)
    assert int(written.sum()) == 1
    assert float(atlas[written]) == pytest.approx(math.sqrt(0.09 + 4 + 0.16) / 10.0, rel=1e-6)
    # the texel is the one the gather looks up for that point: the point itself is lit, one behind it is not
    ism = build_ism(v, p, ISMSettings(size=16, pull_push=False, z_far=10.0, slope_bias=0.0))
    gb = GBuffer(hit=torch.ones(1, 1, 1, 2, dtype=torch.bool),
                 position=torch.tensor([[0.3, 2.0, -0.4], [0.6, 4.0, -0.8]]).T.reshape(1, 3, 1, 2),
                 normal=torch.tensor([[0.0, -1.0, 0.0]] * 2).T.reshape(1, 3, 1, 2))
    e = indirect(gb, v, ism)
    assert float(e[0, 0, 0, 0]) > 0 and float(e[0, 0, 0, 1]) == 0


def test_points_behind_the_vpl_are_culled_and_the_nearest_wins():
    v = _vpls([0, 0, 0], [0, 1, 0], [1, 1, 1])
    p = _points([[0, -1.0, 0], [0.01, 3.0, 0.0], [0.01, 1.0, 0.0]])
    atlas = splat_atlas(v, p, ISMSettings(size=16), z_far=10.0)
    fin = atlas[torch.isfinite(atlas)]
    assert fin.numel() == 1 and float(fin) == pytest.approx(math.hypot(0.01, 1.0) / 10, rel=1e-6)


# ------------------------------------------------------------------------------------ pull-push
def test_pull_push_keeps_written_texels_and_fills_the_holes():
    g = torch.Generator().manual_seed(1)
    d = torch.full((3, 16, 16), math.inf)
    mask = torch.rand(3, 16, 16, generator=g) < 0.2
    d[mask] = torch.rand(int(mask.sum()), generator=g)
    d[2] = math.inf  # an empty map stays empty
    d[2, 5, 7] = 0.5  # ... but one written texel fills its whole map
    mask[2] = False
    mask[2, 5, 7] = True
    out = pull_push(d)
    assert torch.equal(out[mask], d[mask])
    assert bool(torch.isfinite(out).all())
    assert bool((out[2] == 0.5).all())
    empty = pull_push(torch.full((1, 16, 16), math.inf))
    assert bool(torch.isinf(empty).all())


def test_pull_push_fills_between_two_depths_with_values_between_them():
    d = torch.full((1, 16, 16), math.inf)
    d[0, :, :8:3] = 0.2
    d[0, :, 8::3] = 0.4
    out = pull_push(d, interval=1.0)
    assert bool(((out >= 0.2 - 1e-6) & (out <= 0.4 + 1e-6)).all())


def test_pull_prefers_the_front_layer():
    d = torch.full((1, 16, 16), math.inf)
    d[0, 0, 0], d[0, 0, 1] = 0.1, 0.9  # one 2x2 block: a near and a far child
    levels_mean = pull_push(d, interval=0.05)[0, 1, 1]  # a hole in that block takes the front layer
    assert float(levels_mean) == pytest.approx(0.1)


def test_pull_push_bad_input():
    with pytest.raises(ShapeError):
        pull_push(torch.zeros(1, 12, 12))
    with pytest.raises(ShapeError):
        pull_push(torch.zeros(16, 16))


# ------------------------------------------------------------------------------------- indirect
def test_one_vpl_over_an_open_plane_equals_the_closed_form():
    gb = _plane_gbuffer(dtype=torch.float64)
    v = _vpls([0.3, 1.5, -0.2], [0.2, -1.0, 0.1], [2.0, 1.0, 0.5], torch.float64)
    plane = gb.position[0].permute(1, 2, 0).reshape(-1, 3)
    pts = _points(plane, torch.float64)  # the plane's own points: all in the VPL's front, none in front of the plane
    s = ISMSettings(min_distance=1e-3)
    e = indirect(gb, v, build_ism(v, pts, s))
    rel = plane - v.position
    r = rel.norm(dim=-1)
    cos_l = (rel / r[:, None] @ v.normal[0]).clamp_min(0)
    cos_x = (-rel[:, 1] / r).clamp_min(0)
    closed = v.flux[0][None] * (cos_l * cos_x / (math.pi * r * r))[:, None]
    torch.testing.assert_close(e[0].permute(1, 2, 0).reshape(-1, 3), closed, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(e, indirect(gb, v, None))


def _loop_reference(gb, vpls, ism):
    """Per pixel, per VPL: the formula of the module notes with a nearest-texel ISM lookup (float64)."""
    s, size = ism.settings, ism.settings.size
    b, _, h, w = gb.position.shape
    out = torch.zeros(b, 3, h, w, dtype=torch.float64)
    rot = paraboloid_basis(vpls.normal.double())
    for i in range(h):
        for j in range(w):
            if not gb.hit[0, 0, i, j]:
                continue
            x, nx = gb.position[0, :, i, j].double(), gb.normal[0, :, i, j].double()
            for k in range(len(vpls)):
                d = x - vpls.position[k].double()
                r = float(d.norm())
                u = d / r
                cl, cx = max(0.0, float(u @ vpls.normal[k].double())), max(0.0, float(-u @ nx))
                if cl == 0 or cx == 0:
                    continue
                v = rot[k] @ u
                uv = v[:2] / (1 + v[2])
                tj = min(size - 1, max(0, math.floor((float(uv[0]) * 0.5 + 0.5) * size)))
                ti = min(size - 1, max(0, math.floor((float(uv[1]) * 0.5 + 0.5) * size)))
                tan = min(math.sqrt(max(0.0, 1 - max(cx, 0.1) ** 2)) / max(cx, 0.1), 10.0)
                bias = 1 + s.depth_bias + s.slope_bias * 4.0 / size * tan
                lit = r <= float(ism.depth[k, ti, tj]) * ism.z_far * bias
                g = cl * cx / (math.pi * max(r * r, s.min_distance ** 2))
                out[0, :, i, j] += g * lit * vpls.flux[k].double()
    return out


def test_indirect_matches_a_per_pixel_loop_with_an_occluder():
    gb = _plane_gbuffer(5, 6)
    g = torch.Generator().manual_seed(3)
    n = 5
    v = _vpls(torch.rand(n, 3, generator=g) * torch.tensor([3.0, 1.0, 3.0]) + torch.tensor([-1.5, 1.5, -1.5]),
              torch.tensor([[0.0, -1.0, 0.0]]).repeat(n, 1) + 0.3 * torch.randn(n, 3, generator=g),
              torch.rand(n, 3, generator=g))
    occ = torch.rand(600, 3, generator=g) * torch.tensor([1.5, 0.0, 1.5]) + torch.tensor([-0.5, 0.8, -0.5])
    floor = gb.position[0].permute(1, 2, 0).reshape(-1, 3)
    pts = _points(torch.cat([occ, floor]))
    ism = build_ism(v, pts, ISMSettings(size=16, points_per_vpl=10_000))
    e = indirect(gb, v, ism)
    ref = _loop_reference(gb, v, ism)
    torch.testing.assert_close(e.double(), ref, rtol=1e-4, atol=1e-6)
    assert float(e.sum()) < float(indirect(gb, v, None).sum())  # the occluder shadows some pairs
    small = indirect(gb, v, build_ism(v, pts, ISMSettings(size=16, points_per_vpl=10_000, chunk_pairs=7)))
    torch.testing.assert_close(small, e)


def test_indirect_float64_and_background():
    gb = _plane_gbuffer(4, 4, dtype=torch.float64)
    hit = gb.hit.clone()
    hit[..., 0, 0] = False
    pos = gb.position.clone()
    pos[..., 0, 0] = 0
    gb = GBuffer(hit=hit, position=pos, normal=gb.normal)
    v = _vpls([[0, 1, 0], [0.5, 2, 0.5]], [[0, -1, 0], [0, -1, 0]], [[1, 1, 1], [2, 2, 2]], torch.float64)
    e = indirect(gb, v, build_ism(v, _points([[5.0, 5.0, 5.0]], torch.float64)))
    assert e.dtype == torch.float64 and e.shape == (1, 3, 4, 4)
    assert float(e[..., 0, 0].abs().sum()) == 0 and bool((e[..., 1:, 1:] > 0).all())


def test_bad_input():
    gb = _plane_gbuffer()
    pts = _points([[0.0, 1.0, 0.0]])
    empty = VPLs(torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0, dtype=torch.int64))
    e = indirect(gb, empty, build_ism(empty, pts))
    assert e.shape == (1, 3, 6, 8) and float(e.abs().sum()) == 0
    # a VPL on the very surface being shaded: clamped, finite
    on = _vpls(gb.position[0, :, 2, 3], [0, 1, 0], [1, 1, 1])
    e = indirect(gb, on, build_ism(on, pts))
    assert bool(torch.isfinite(e).all())
    inside = _vpls(gb.position[0, :, 2, 3] + torch.tensor([0, 1e-3, 0]), [0, -1, 0], [1, 1, 1])
    e = indirect(gb, inside, None)
    assert bool(torch.isfinite(e).all())
    assert float(e.max()) <= 1.0 / (math.pi * ISMSettings().min_distance ** 2) + 1e-4
    with pytest.raises(NonFiniteError):
        _vpls([math.nan, 0, 0], [0, 1, 0], [1, 1, 1])
    with pytest.raises(NonFiniteError):
        _points([[math.nan, 0.0, 0.0]])
    pos = gb.position.clone()
    pos[0, 0, 1, 1] = math.nan
    with pytest.raises(NonFiniteError):
        indirect(GBuffer(hit=gb.hit, position=pos, normal=gb.normal), on, None)
    with pytest.raises(ShapeError):
        indirect(GBuffer(hit=torch.ones(1, 1, 0, 4, dtype=torch.bool), position=torch.zeros(1, 3, 0, 4),
                         normal=torch.zeros(1, 3, 0, 4)), on, None)
    with pytest.raises(ShapeError):
        indirect(GBuffer(hit=gb.hit), on, None)
    with pytest.raises(ShapeError):
        VPLs(torch.zeros(2, 3), torch.zeros(3, 3), torch.zeros(2, 3), torch.zeros(2, dtype=torch.int64))
    for bad in (dict(size=48), dict(size=8), dict(depth_bias=-1.0), dict(min_distance=0.0), dict(z_far=math.inf)):
        with pytest.raises(SettingsError):
            ISMSettings(**bad)


# ---------------------------------------------------------------------------------- TemporalISM
def _frames(n, shift=0.0):
    gb = _plane_gbuffer(6, 8)
    motion = torch.zeros(1, 2, 6, 8)
    motion[:, 0] = shift  # along x only
    gb = GBuffer(hit=gb.hit, position=gb.position, normal=gb.normal, depth=torch.full((1, 1, 6, 8), 2.0),
                 prev_depth=torch.full((1, 1, 6, 8), 2.0), motion=motion,
                 object_id=torch.zeros(1, 1, 6, 8, dtype=torch.int32))
    return [gb] * n


def test_temporal_first_frame_and_constant_input():
    stream, t = FrameStream(), TemporalISM()
    est = torch.rand(1, 3, 6, 8)
    for k, gb in enumerate(_frames(4)):
        out = t.update(stream.next(gb), est)
        torch.testing.assert_close(out, est)
        if k == 0:
            assert float(t.confidence.abs().sum()) == 0
        else:
            torch.testing.assert_close(t.confidence, torch.full_like(t.confidence, t.settings.max_confidence))


def test_temporal_is_the_confidence_blend_and_misses_take_the_estimate():
    g = torch.Generator().manual_seed(0)
    s = TemporalISMSettings(illumination_weight=0.0, position_weight=0.0,
                            reproject=ReprojectSettings(filter="nearest"))
    stream, t = FrameStream(), TemporalISM(s)
    frames = _frames(3, shift=-1.0)  # content moves 1 px right: column 0 misses
    a = torch.rand(1, 3, 6, 8, generator=g)
    t.update(stream.next(frames[0]), a)
    b = torch.rand(1, 3, 6, 8, generator=g)
    out = t.update(stream.next(frames[1]), b)
    c = s.max_confidence
    torch.testing.assert_close(out[..., 1:], c * a[..., :-1] + (1 - c) * b[..., 1:])
    torch.testing.assert_close(out[..., :1], b[..., :1])
    assert bool((t.confidence >= 0).all()) and bool((t.confidence <= c).all())


def test_illumination_change_lowers_the_confidence():
    stream, t = FrameStream(), TemporalISM(illumination_weight=8.0)
    f = _frames(2)
    t.update(stream.next(f[0]), torch.ones(1, 3, 6, 8))
    est = torch.ones(1, 3, 6, 8)
    est[..., :3, :] = 3.0  # a sudden change in the top rows
    t.update(stream.next(f[1]), est)
    assert float(t.confidence[..., :3, :].max()) < 0.5 * float(t.confidence[..., 3:, :].min())


def test_temporal_bad_input():
    stream, t = FrameStream(), TemporalISM()
    f = stream.next(_frames(1)[0])
    with pytest.raises(ShapeError):
        t.update(f, torch.zeros(1, 1, 6, 8))
    bad = torch.zeros(1, 3, 6, 8)
    bad[0, 0, 0, 0] = math.nan
    with pytest.raises(NonFiniteError):
        t.update(f, bad)
    with pytest.raises(SettingsError):
        TemporalISM(max_confidence=1.0)
    with pytest.raises(SettingsError):
        TemporalISM(position_weight=-1.0)
    with pytest.raises(SettingsError):
        TemporalISM().update(FrameStream().next(GBuffer(hit=torch.ones(1, 1, 2, 2, dtype=torch.bool))),
                             torch.zeros(1, 3, 2, 2))


def test_position_change_drops_the_confidence():
    # the toy frames move 1 px but keep their positions: the history's point is one grid step away
    stream, t = FrameStream(), TemporalISM(reproject=ReprojectSettings(filter="nearest"), illumination_weight=0.0,
                                      position_weight=10.0)
    frames = _frames(2, shift=-1.0)
    t.update(stream.next(frames[0]), torch.ones(1, 3, 6, 8))
    t.update(stream.next(frames[1]), torch.ones(1, 3, 6, 8))
    assert float(t.confidence.max()) == 0.0  # 10 / unit x 0.57 unit > 1

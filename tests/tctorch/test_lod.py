"""Discrete LOD blending (tctorch.techniques.lod): visibility texture, selection, combination, alternate frames."""

from __future__ import annotations

import math

import pytest
import torch

from tctorch import GBuffer
from tctorch.core.errors import NonFiniteError, SettingsError, ShapeError
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings
from tctorch.techniques.lod import (
    COARSE,
    FINE,
    SAME_SURFACE,
    AlternateFrameDissolve,
    VisibilityTexture,
    alpha_blend,
    dissolve_combine,
    hard_levels,
    lod_keep,
    select_lod,
    transition_visibility,
    visible,
)


def _plane_coords(h=256, w=256, extent=8.0, dtype=torch.float32):
    """Object coordinates of a plane z = 0 seen head-on: (1, 3, h, w), x and y over [0, extent)."""
    y, x = torch.meshgrid(torch.arange(h, dtype=dtype), torch.arange(w, dtype=dtype), indexing="ij")
    p = torch.stack([x * extent / w, y * extent / h, torch.zeros_like(x)])[None]
    return p


# -------------------------------------------------------------------------------- visibility texture
def test_threshold_zero_keeps_nothing_one_keeps_all_and_fraction_tracks_threshold():
    tex = VisibilityTexture()
    v = tex(_plane_coords(512, 512, extent=16.0))  # 16 units * 24 texels/unit = 384 texels a side: 6 tiles
    assert float(v.min()) >= 0.0 and float(v.max()) < 1.0
    assert not bool(visible(v, 0.0).any())
    assert bool(visible(v, 1.0).all())
    last = -1.0
    for th in torch.linspace(0, 1, 21).tolist():
        frac = float(visible(v, th).float().mean())
        assert frac >= last
        assert abs(frac - th) <= 0.02, (th, frac)
        last = frac


def test_lecture_mapping_and_pluggable_noise():
    p = torch.randn(2, 3, 3, 4, dtype=torch.float64)
    uv = VisibilityTexture.coordinates(p)
    for b in range(2):
        for i in range(3):
            for j in range(4):
                x, y, z = p[b, :, i, j].tolist()
                assert uv[b, 0, i, j].item() == pytest.approx(x + z) and uv[b, 1, i, j].item() == pytest.approx(y + z)
    seen = {}

    def stripes(uv):
        seen["uv"] = uv
        return torch.remainder(uv[:, :1], 1.0)

    tex = VisibilityTexture(texels_per_unit=2.0, noise=stripes)
    out = tex(p)
    assert torch.allclose(seen["uv"], uv * 2.0)
    assert torch.allclose(out, torch.remainder(uv[:, :1] * 2.0, 1.0))
    # the texture is a function of object space only: the same point gives the same value
    assert torch.equal(tex(p), tex(p.clone()))
    for bad in (lambda uv: uv[:, :1] * 0 + 1.0, lambda uv: uv[:, :1] * 0 - 0.5, lambda uv: uv[:, :1] * math.nan):
        with pytest.raises(SettingsError, match=r"noise\(uv\)"):
            VisibilityTexture(noise=bad)(p)


def test_texture_default_tile_is_a_stratified_permutation_and_bad_settings_raise():
    tex = VisibilityTexture(size=8)
    vals = sorted(tex.tile.flatten().tolist())
    assert vals == pytest.approx([(i + 0.5) / 64 for i in range(64)])
    for kw in (dict(texels_per_unit=0.0), dict(size=0), dict(noise=3), dict(texels_per_unit=float("nan"))):
        with pytest.raises(SettingsError):
            VisibilityTexture(**kw)


# -------------------------------------------------------------------------------------- transition
def test_transition_mapping_fade_in_then_fade_out():
    t = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0], dtype=torch.float64)
    fine, coarse = transition_visibility(t)
    assert fine.tolist() == [1.0, 1.0, 1.0, 0.5, 0.0]
    assert coarse.tolist() == [0.0, 0.5, 1.0, 1.0, 1.0]
    for bad, err in ((float("nan"), NonFiniteError), (1.5, SettingsError), (-0.1, SettingsError),
                     (float("inf"), NonFiniteError)):
        with pytest.raises(err):
            transition_visibility(torch.tensor([0.2, bad]))


def test_lod_keep_against_a_per_pixel_loop():
    g = torch.Generator().manual_seed(1)
    values = torch.rand(2, 1, 5, 6, generator=g)
    ids = torch.randint(-1, 4, (2, 1, 5, 6), generator=g, dtype=torch.int32)
    t = torch.tensor([[0.0, 0.3, 0.7], [1.0, 0.5, 0.1]])  # object 3 has no entry: never in transition
    for side in (FINE, COARSE):
        keep = lod_keep(values, ids, t, side)
        for b in range(2):
            for i in range(5):
                for j in range(6):
                    o = int(ids[b, 0, i, j])
                    v = float(values[b, 0, i, j])
                    if o < 0 or o >= 3:
                        want = True
                    else:
                        tt = float(t[b, o])
                        want = v >= 1 - min(1.0, 2 - 2 * tt) if side == FINE else v < min(1.0, 2 * tt)
                    assert bool(keep[b, 0, i, j]) == want
    # every pixel is drawn by at least one of the two buffers
    assert bool((lod_keep(values, ids, t, FINE) | lod_keep(values, ids, t, COARSE)).all())


def test_lod_keep_bad_input():
    v, ids = torch.rand(1, 1, 2, 2), torch.zeros(1, 1, 2, 2, dtype=torch.int32)
    with pytest.raises(NonFiniteError):
        lod_keep(v, ids, torch.tensor([float("nan")]), FINE)
    with pytest.raises(SettingsError):
        lod_keep(v, ids, torch.tensor([1.01]), FINE)
    with pytest.raises(SettingsError):
        lod_keep(v, ids, torch.tensor([0.5]), 2)
    with pytest.raises(ShapeError):
        lod_keep(v, ids, torch.zeros(3, 1), FINE)
    with pytest.raises(ShapeError):
        lod_keep(v[:, :, :1], ids, torch.zeros(1), FINE)


# --------------------------------------------------------------------------------------- selection
def test_select_lod_band_mapping():
    band = 0.25
    sw = (100.0, 40.0, 10.0)
    size = torch.tensor([1000.0, 125.0, 100.0, 81.0, 60.0, 40.0 * 1.25, 40.0, 20.0, 10.0, 1.0, math.inf],
                        dtype=torch.float64)
    level, t = select_lod(size, sw, band)
    h = math.log(1.25)
    assert level.tolist() == [0, 0, 0, 0, 1, 1, 1, 2, 2, 3, 0]
    assert t[0] == 0 and t[1] == 0 and t[4] == 0 and t[7] == 0 and t[9] == 0 and t[10] == 0
    assert float(t[2]) == pytest.approx(0.5)  # the switch size is the band's middle
    assert float(t[3]) == pytest.approx((math.log(125.0) - math.log(81.0)) / (2 * h))
    assert float(t[6]) == pytest.approx(0.5) and float(t[8]) == pytest.approx(0.5)
    hard = hard_levels(level, t).tolist()  # (exactly at a switch size t is 1/2 up to rounding: left out)
    assert [hard[i] for i in (0, 1, 3, 4, 5, 7, 9, 10)] == [0, 0, 1, 1, 1, 2, 3, 0]
    # t grows as the object shrinks on screen, through the whole band
    s = torch.linspace(124.9, 80.1, 50, dtype=torch.float64)
    lv, tt = select_lod(s, sw, band)
    assert (lv == 0).all() and bool((tt[1:] > tt[:-1]).all()) and 0 < float(tt.min()) and float(tt.max()) < 1


def test_select_lod_one_level_and_bad_input():
    level, t = select_lod(torch.tensor([5.0, 500.0]), ())  # an object with one level: level 0, no transition
    assert level.tolist() == [0, 0] and t.tolist() == [0.0, 0.0]
    with pytest.raises(SettingsError):
        select_lod(torch.tensor([5.0]), (100.0, 90.0), 0.25)  # bands overlap
    with pytest.raises(SettingsError):
        select_lod(torch.tensor([5.0]), (10.0, 100.0), 0.25)  # not decreasing
    with pytest.raises(SettingsError):
        select_lod(torch.tensor([float("nan")]), (10.0,))
    with pytest.raises(SettingsError):
        select_lod(torch.tensor([0.0]), (10.0,))
    with pytest.raises(SettingsError):
        select_lod(torch.tensor([1.0]), (10.0,), band=0.0)
    with pytest.raises(NonFiniteError):
        hard_levels(torch.zeros(1, dtype=torch.int64), torch.tensor([float("nan")]))


# ------------------------------------------------------------------------------------- combination
def test_dissolve_combine_against_a_per_pixel_loop():
    g = torch.Generator().manual_seed(2)
    f, c = torch.rand(1, 3, 4, 5, generator=g), torch.rand(1, 3, 4, 5, generator=g)
    kf, kc = torch.rand(1, 1, 4, 5, generator=g) < 0.6, torch.rand(1, 1, 4, 5, generator=g) < 0.6
    zf, zc = torch.rand(1, 1, 4, 5, generator=g) + 1, torch.rand(1, 1, 4, 5, generator=g) + 1
    zc[0, 0, 0, 0] = zf[0, 0, 0, 0]  # a tie: the coarse fragment
    zc[0, 0, 0, 1] = zf[0, 0, 0, 1] * 1.005  # one surface: the coarse fragment
    out = dissolve_combine(f, kf, zf, c, kc, zc)
    for i in range(4):
        for j in range(5):
            a, b = bool(kf[0, 0, i, j]), bool(kc[0, 0, i, j])
            if a and b:
                src = c if zc[0, 0, i, j] <= zf[0, 0, i, j] * (1 + SAME_SURFACE) else f
            else:
                src = c if (b and not a) else f
            assert torch.equal(out[0, :, i, j], src[0, :, i, j])
    with pytest.raises(ShapeError):
        dissolve_combine(f, kf, zf, c[:, :2], kc, zc)


def test_alpha_blend_uses_the_objects_t():
    f, c = torch.zeros(1, 1, 1, 3), torch.ones(1, 1, 1, 3)
    fid = torch.tensor([[[[0, -1, 1]]]], dtype=torch.int32)
    cid = torch.tensor([[[[0, 1, -1]]]], dtype=torch.int32)
    out = alpha_blend(f, fid, c, cid, torch.tensor([0.25, 0.75]))
    assert out.flatten().tolist() == [0.25, 0.75, 0.75]


# -------------------------------------------------------------------------------- alternate frames
def _level_buffers(h=12, w=16, dtype=torch.float32):
    """Two 'levels' of one object (id 0): the same plane patch at slightly different depths, static camera."""
    g = torch.Generator().manual_seed(3)
    coords = _plane_coords(h, w, extent=2.0, dtype=dtype)
    hit = torch.ones(1, 1, h, w, dtype=torch.bool)
    hit[..., :2] = False  # a background strip
    ids = torch.where(hit, 0, -1).to(torch.int32)
    out = []
    for k in range(2):
        depth = 5.0 + 0.01 * torch.rand(1, 1, h, w, generator=g, dtype=dtype)
        depth = torch.where(hit, depth, torch.full_like(depth, math.inf))
        gb = GBuffer(hit=hit, depth=depth, prev_depth=depth, object_id=ids,
                     object_coordinates=torch.where(hit, coords, 0.0), motion=torch.zeros(1, 2, h, w, dtype=dtype),
                     normal=torch.where(hit, torch.tensor([0.0, 0.0, -1.0], dtype=dtype).view(1, 3, 1, 1), 0.0))
        colour = torch.where(hit, torch.rand(1, 3, h, w, generator=g, dtype=dtype) * 0.5 + 0.5 * k, 0.0)
        out.append((gb, colour))
    return out


def _both(buffers, tex, t):
    (gf, sf), (gc, sc) = buffers
    kf = lod_keep(tex(gf.object_coordinates), gf.object_id, t, FINE)
    kc = lod_keep(tex(gc.object_coordinates), gc.object_id, t, COARSE)
    return dissolve_combine(sf, kf, gf.depth, sc, kc, gc.depth)


def test_static_transition_shows_each_level_exactly_at_its_ends_and_matches_the_both_lods_dissolve():
    buffers = _level_buffers()
    tech = AlternateFrameDissolve(texels_per_unit=6.0)
    stream = FrameStream()
    ts = torch.linspace(0, 1, 9)
    for k, tv in enumerate(ts.tolist()):
        side = tech.side_for(k)
        gb, colour = buffers[side]
        t = torch.tensor([tv])
        out = tech.update(stream.next(gb), colour, t, side)
        if k == 0:
            assert torch.equal(out, buffers[FINE][1])  # t = 0: the fine level alone
        if k >= 1:  # static camera: the reprojected buffer is last frame's exactly
            assert torch.equal(out, _both(buffers, tech.texture, t))
    assert torch.equal(out, buffers[COARSE][1])  # t = 1: the coarse level alone
    # partway, both levels show (one surface: from t = 1/2 on it is the coarse level's)
    t = torch.tensor([0.25])
    mid = _both(buffers, tech.texture, t)
    hit = buffers[0][0].hit.expand_as(mid)
    assert bool((mid == buffers[FINE][1])[hit].any()) and bool((mid == buffers[COARSE][1])[hit].any())


def test_alternate_first_frame_cut_and_same_side_show_the_rendered_buffer():
    buffers = _level_buffers()
    tech = AlternateFrameDissolve()
    stream = FrameStream()
    t = torch.tensor([0.75])
    gb, colour = buffers[COARSE]
    assert torch.equal(tech.update(stream.next(gb), colour, t, COARSE), colour)  # nothing of the fine buffer yet
    assert torch.equal(tech.update(stream.next(gb), colour, t, COARSE), colour)  # same side again: still nothing
    gf, sf = buffers[FINE]
    out = tech.update(stream.next(gf, cut=True), sf, t, FINE)
    assert torch.equal(out, sf)


def test_alternate_float64_and_finite_output_with_background():
    buffers = _level_buffers(dtype=torch.float64)
    tech = AlternateFrameDissolve()
    stream = FrameStream()
    for k in range(4):
        side = tech.side_for(k)
        gb, colour = buffers[side]
        out = tech.update(stream.next(gb), colour, torch.tensor([0.4], dtype=torch.float64), side)
        assert out.dtype == torch.float64 and bool(torch.isfinite(out).all())


def test_alternate_bad_input_leaves_state_unchanged():
    buffers = _level_buffers()
    tech = AlternateFrameDissolve()
    stream = FrameStream()
    gb, colour = buffers[FINE]
    tech.update(stream.next(gb), colour, torch.tensor([0.3]), FINE)
    frame = stream.next(buffers[COARSE][0])
    sc = buffers[COARSE][1]
    with pytest.raises(NonFiniteError):
        tech.update(frame, sc, torch.tensor([float("nan")]), COARSE)
    with pytest.raises(SettingsError):
        tech.update(frame, sc, torch.tensor([-0.5]), COARSE)
    with pytest.raises(SettingsError):
        tech.update(frame, sc, torch.tensor([0.3]), 5)
    bad = sc.clone()
    bad[0, 0, 3, 3] = float("nan")
    with pytest.raises(NonFiniteError):
        tech.update(frame, bad, torch.tensor([0.3]), COARSE)
    with pytest.raises(ShapeError):
        tech.update(frame, sc[..., :3], torch.tensor([0.3]), COARSE)
    bare = FrameStream().next(GBuffer(hit=gb.hit, motion=gb.motion))
    with pytest.raises(SettingsError, match="object_id"):
        AlternateFrameDissolve().update(bare, sc, torch.tensor([0.3]), FINE)
    # after the refusals the history still belongs to the fine frame: this frame combines both
    out = tech.update(frame, sc, torch.tensor([0.3]), COARSE)
    assert torch.equal(out, _both(buffers, tech.texture, torch.tensor([0.3])))
    with pytest.raises(SettingsError):
        AlternateFrameDissolve(texture_size=0)


# ------------------------------------------------------------------------- the compiled combination pass
def _moving_levels(b=1, h=20, w=28, frames=6, dtype=torch.float32, seed=5):
    """A sequence of level buffers of two objects (ids 0, 1) over background, moving by up to 3 px a frame:
    per frame (GBuffer, colour) of the level the alternate-frame scheme renders (depths of the two levels
    differ by up to 3 %, some taps fail the depth test); NaN / inf object coordinates at a few hits."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for k in range(frames):
        hit = torch.rand(b, 1, h, w, generator=g) > 0.15
        ids = torch.where(hit, (torch.rand(b, 1, h, w, generator=g) > 0.5).to(torch.int32), -1).to(torch.int32)
        depth = 4.0 + torch.rand(b, 1, h, w, generator=g, dtype=dtype) * 0.3 + 0.1 * ids.to(dtype)
        depth = torch.where(hit, depth, torch.full_like(depth, math.inf))
        prev_depth = torch.where(hit, depth * (1 + 0.06 * (torch.rand(b, 1, h, w, generator=g, dtype=dtype) - 0.5)),
                                 torch.full_like(depth, math.inf))
        motion = (torch.rand(b, 2, h, w, generator=g, dtype=dtype) - 0.5) * 6.0 if k % 3 else \
            torch.zeros(b, 2, h, w, dtype=dtype)  # every third frame static: identity taps
        coords = (torch.rand(b, 3, h, w, generator=g, dtype=dtype) - 0.3) * 4.0
        coords[0, 0, 1, 2], coords[0, 2, 3, 4] = math.nan, math.inf
        normal = torch.tensor([0.0, 0.0, -1.0], dtype=dtype).view(1, 3, 1, 1).expand(b, 3, h, w)
        gb = GBuffer(hit=hit, depth=depth, prev_depth=prev_depth, object_id=ids, object_coordinates=coords,
                     motion=motion, normal=torch.where(hit, normal, 0.0))
        out.append((gb, torch.rand(b, 3, h, w, generator=g, dtype=dtype)))
    return out


def _run_alternate(seq, tech_kw, ts, compiled: bool, monkeypatch, share: bool = False):
    from tctorch.core import kernels

    calls = []
    real = kernels.lod_combine
    monkeypatch.setattr(kernels, "lod_combine", lambda *a, **k: calls.append(1) or real(*a, **k))
    old = kernels.set_enabled(compiled)
    try:
        tech, stream, outs = AlternateFrameDissolve(**tech_kw), FrameStream(), []
        for k, ((gb, colour), t) in enumerate(zip(seq, ts)):
            frame = stream.next(gb)
            if share:  # another technique asked for the same taps first: the pass reads them
                frame.taps(tech.settings.reproject)
            outs.append(tech.update(frame, colour, t, tech.side_for(k)))
    finally:
        kernels.set_enabled(old)
    return outs, len(calls)


LOD_KERNEL_CASES = [  # (B, settings overrides)
    (1, {}),
    (2, dict(texels_per_unit=3.0, texture_size=7)),
    (1, dict(noise=lambda uv: torch.remainder(torch.sin(uv[:, :1] * 12.9898 + uv[:, 1:] * 78.233) * 43758.5453,
                                              1.0).clamp(max=0.999))),
    (2, dict(reproject=ReprojectSettings(normal=False, object_id=False, depth_tolerance=0.05))),
    (1, dict(reproject=ReprojectSettings(filter="nearest", normal=False, depth_tolerance=0.05))),
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", range(len(LOD_KERNEL_CASES)))
def test_compiled_combination_is_the_torch_path(isa, dtype, case, monkeypatch):
    """kernels.lod_combine gives the torch combination's output bit for bit, frame after frame (its stored
    buffer included: the next frame reads it), for every ISA variant: moving and static (identity) frames,
    B = 1 and 2, taps computed in the pass or shared, the default tile at other sizes, a pluggable noise,
    bilinear taps (the default) with and without the object-id test and nearest taps, NaN / inf object
    coordinates, per-object t with one object outside its transition."""
    from tctorch.core import kernels

    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    b, kw = LOD_KERNEL_CASES[case]
    seq = _moving_levels(b=b, dtype=dtype, seed=5 + case)
    # per batch element its own t (the second one's object 1 in transition too), one row for all at frame 3
    ts = [torch.tensor([[0.1 + 0.13 * k, 0.0], [0.9 - 0.15 * k, 0.2 + 0.1 * k]][:b], dtype=dtype).clamp(0, 1)
          for k in range(len(seq))]
    ts[3] = torch.tensor([0.45, 0.8], dtype=dtype)  # one row for every batch element
    ref, n_ref = _run_alternate(seq, kw, ts, False, monkeypatch)
    for share in (False, True):  # the taps computed in the pass, or the frame's shared taps read
        got, n_got = _run_alternate(seq, kw, ts, True, monkeypatch, share)
        assert n_ref == 0 and n_got == len(seq)
        for k, (r, o) in enumerate(zip(ref, got)):
            assert o.dtype == dtype and torch.equal(o, r), f"frame {k}, shared taps {share}"
    mixed = torch.stack([(o != c).any(1) for o, (_, c) in zip(got[1:], seq[1:])])
    assert bool(mixed.any())  # the other level's buffer shows somewhere: the combination is exercised


def test_compiled_combination_falls_back_to_torch(monkeypatch):
    """Silhouette taps and gradients run the torch path (the same results as with the kernels off; the
    first frame, without history, is compiled either way)."""
    from tctorch.core import kernels

    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    seq = _moving_levels(frames=3)
    ts = [torch.tensor([0.3, 0.6])] * 3
    ref, _ = _run_alternate(seq, dict(silhouettes=True), ts, False, monkeypatch)
    got, n = _run_alternate(seq, dict(silhouettes=True), ts, True, monkeypatch)
    assert n == 1 and all(torch.equal(a, c) for a, c in zip(ref, got))
    tech, stream = AlternateFrameDissolve(), FrameStream()
    with torch.enable_grad():
        colour = seq[0][1].clone().requires_grad_(True)
        calls = []
        real = kernels.lod_combine
        monkeypatch.setattr(kernels, "lod_combine", lambda *a, **k: calls.append(1) or real(*a, **k))
        out = tech.update(stream.next(seq[0][0]), colour, ts[0], FINE)
        assert not calls and out.requires_grad


def test_alternate_objects_outside_their_transition_show_the_fresh_render():
    """An object at t = 0 is in both buffers at its one level: every frame, on either side, its pixels show
    this frame's render (never last frame's reprojected), while the object in transition mixes both."""
    seq = _moving_levels(frames=5)
    tech, stream = AlternateFrameDissolve(), FrameStream()
    mixed = False
    for k, (gb, colour) in enumerate(seq):
        out = tech.update(stream.next(gb), colour, torch.tensor([0.4, 0.0]), tech.side_for(k))
        still = (gb.object_id == 1) | ~gb.hit
        assert torch.equal(torch.where(still, out, 0.0), torch.where(still, colour, 0.0)), f"frame {k}"
        mixed |= bool(((out != colour).any(1, keepdim=True) & (gb.object_id == 0)).any())
    assert mixed

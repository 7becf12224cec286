"""tctorch.techniques.soft_shadows on analytic maps: PCSS, the per-sample test, the temporal method, bad input.

The scene is known in closed form: a square light in the plane z = 0 (world = the light view),
facing +z; a receiver plane at z = ZR; a square occluder parallel to both at z = ZB. Every shadow
map is ray-cast analytically from its eye, and the visible fraction of the light at a receiver is
the light's area minus the occluder's projection onto the light plane (a rectangle). The tests
against Embree's ray-traced truth are in tests/data_gen/test_area_shadow.py.
"""

from __future__ import annotations

import math

import pytest
import torch

from tctorch import Camera, GBuffer
from tctorch.core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from tctorch.core.frame import FrameStream
from tctorch.techniques.shadows import ShadowMap
from tctorch.techniques.soft_shadows import (
    PCSSSettings,
    RectArea,
    TemporalSoftSettings,
    TemporalSoftShadows,
    light_sample,
    moving_region,
    pcss,
    sample_visibility,
    standard_error,
)
from tctorch.utils.metrics import rmse

ZR, ZB = 4.0, 2.0  # light-view depths of the receiver plane and the occluder
HALF = 0.5  # the light's half side (world units)
OCC = (-1.0, 1.0, -1.0, 1.0)  # the occluder's x0, x1, y0, y1 at z = ZB
MAP = 96  # texels
FOV = 90.0  # degrees of the maps
H, W = 12, 40  # the receiver image


def light(half=HALF) -> RectArea:
    return RectArea((-half, -half, 0.0), (2 * half, 0.0, 0.0), (0.0, 2 * half, 0.0))


def map_from(eye, dynamic=None, occ=OCC, jitter=(0.0, 0.0), dtype=torch.float32) -> ShadowMap:
    """The analytic depth map of the scene from ``eye`` (in the light plane), looking along +z."""
    vfw = torch.eye(4, dtype=torch.float64)
    vfw[:3, 3] = -torch.as_tensor(eye, dtype=torch.float64)
    cam = Camera.from_fov(FOV, MAP, MAP, vfw).with_jitter(torch.tensor(jitter, dtype=torch.float64))
    k = cam.intrinsics[0]
    jj = torch.arange(MAP, dtype=torch.float64) + 0.5
    dx = (jj[None, :] + jitter[0] - k[0, 2]) / k[0, 0]
    dy = (jj[:, None] + jitter[1] - k[1, 2]) / k[1, 1]
    x, y = eye[0] + ZB * dx, eye[1] + ZB * dy
    inside = (x >= occ[0]) & (x <= occ[1]) & (y >= occ[2]) & (y <= occ[3])
    depth = torch.where(inside, ZB, ZR).to(dtype).view(1, 1, MAP, MAP)
    return ShadowMap(depth, cam, "spot", None, dynamic)


def receivers(h=H, w=W, x=(-3.6, 3.6), y=(-0.3, 0.3), dtype=torch.float32):
    """A ``(1, h, w)`` G-buffer of receiver-plane points (z = ZR) over ``x`` x ``y``, normals toward the light."""
    xs = torch.linspace(x[0], x[1], w, dtype=torch.float64)
    ys = torch.linspace(y[0], y[1], h, dtype=torch.float64)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    p = torch.stack((gx, gy, torch.full_like(gx, ZR)), 0)[None].to(dtype)
    n = torch.zeros_like(p)
    n[:, 2] = -1.0
    hit = torch.ones(1, 1, h, w, dtype=torch.bool)
    depth = torch.full((1, 1, h, w), ZR, dtype=dtype)
    return GBuffer(hit=hit, position=p, normal=n, geometric_normal=n, depth=depth, prev_depth=depth,
                   motion=torch.zeros(1, 2, h, w, dtype=dtype), object_id=torch.zeros(1, 1, h, w, dtype=torch.int32))


def viewer(h=H, w=W) -> Camera:
    return Camera.from_fov(60.0, w, h, torch.eye(4, dtype=torch.float64))


def analytic(points: torch.Tensor, half=HALF, occ=OCC) -> torch.Tensor:
    """The visible fraction of the light at each receiver (per-pixel loop): 1 - overlap / area."""
    out = torch.zeros(points.shape[0], 1, points.shape[2], points.shape[3], dtype=torch.float64)
    s = ZR / (ZR - ZB)  # the occluder seen from R, scaled onto the light plane
    for b in range(points.shape[0]):
        for i in range(points.shape[2]):
            for j in range(points.shape[3]):
                rx, ry = float(points[b, 0, i, j]), float(points[b, 1, i, j])
                px = sorted((rx + (occ[0] - rx) * s, rx + (occ[1] - rx) * s))
                py = sorted((ry + (occ[2] - ry) * s, ry + (occ[3] - ry) * s))
                ox = max(0.0, min(px[1], half) - max(px[0], -half))
                oy = max(0.0, min(py[1], half) - max(py[0], -half))
                out[b, 0, i, j] = 1.0 - ox * oy / (4 * half * half)
    return out


def hard_analytic(points: torch.Tensor, eye) -> torch.Tensor:
    """1 where the segment from the receiver to ``eye`` misses the occluder (per-pixel loop)."""
    out = torch.zeros(points.shape[0], 1, points.shape[2], points.shape[3], dtype=torch.float64)
    t = ZB / ZR
    for i in range(points.shape[2]):
        for j in range(points.shape[3]):
            x = eye[0] + (float(points[0, 0, i, j]) - eye[0]) * t
            y = eye[1] + (float(points[0, 1, i, j]) - eye[1]) * t
            out[0, 0, i, j] = 0.0 if OCC[0] <= x <= OCC[1] and OCC[2] <= y <= OCC[3] else 1.0
    return out


# ------------------------------------------------------------------------------------- PCSS
def test_sample_visibility_matches_the_per_pixel_reference():
    gb = receivers()
    for eye in ((0.0, 0.0, 0.0), (0.3, -0.2, 0.0)):
        vis = sample_visibility(gb, map_from(eye, jitter=(0.25, -0.125)))
        ref = hard_analytic(gb.position, eye)
        # away from the shadow's edge (one texel footprint, ZR / fx) the nearest texel decides exactly
        fx = MAP / 2 / math.tan(math.radians(FOV / 2))
        x_edge = torch.tensor([eye[0] + (e - eye[0]) * ZR / ZB for e in OCC[:2]])
        far = ((gb.position[:, :1].double() - x_edge.view(1, 2, 1, 1)).abs().amin(1, keepdim=True) > 2 * ZR / fx)
        assert torch.equal(vis.double()[far], ref[far]) and vis.dtype == torch.float32


def test_pcss_against_the_analytic_area_visibility():
    gb = receivers()
    ref = analytic(gb.position)
    res = pcss(gb, map_from((0.0, 0.0, 0.0)), light(), "PCSS-32")
    assert float(rmse(res.visibility.double(), ref)) < 0.06
    assert float(res.visibility.min()) >= 0.0 and float(res.visibility.max()) <= 1.0
    # every blocker lies at ZB: the penumbra estimate is exact where one was found
    found = torch.isfinite(res.blocker_depth)
    assert bool(found.any()) and bool((~found).any())
    expect = 2 * HALF * (ZR - ZB) / ZB
    assert torch.allclose(res.penumbra[found], torch.full_like(res.penumbra[found], expect), rtol=1e-4)
    assert torch.allclose(res.blocker_depth[found], torch.full_like(res.blocker_depth[found], ZB), rtol=1e-5)
    assert torch.equal(res.penumbra[~found], torch.zeros_like(res.penumbra[~found]))


def test_pcss_penumbra_width_against_the_analytic_value():
    # a scanline across the occluder's edge x = 1: the penumbra on the receiver spans
    # size (ZR - ZB) / ZB about x = ZR / ZB, visibility linear across it for a square light
    gb = receivers(h=1, w=401, x=(1.2, 2.8), y=(0.0, 0.0))
    vis = pcss(gb, map_from((0.0, 0.0, 0.0)), light(), "PCSS-32").visibility[0, 0, 0].double()
    x = gb.position[0, 0, 0].double()
    lo, hi = float(x[(vis >= 0.05).nonzero()[0]]), float(x[(vis >= 0.95).nonzero()[0]])
    expect = 0.9 * 2 * HALF * (ZR - ZB) / ZB
    assert abs((hi - lo) - expect) <= 0.15 * expect


def test_zero_area_light_is_a_point_light():
    gb = receivers()
    sm = map_from((0.0, 0.0, 0.0))
    res = pcss(gb, sm, light(0.0), "PCSS-16")
    assert torch.equal(res.visibility, sample_visibility(gb, sm))
    assert float(res.penumbra.abs().max()) == 0.0


def test_presets_dtypes_batches_masks():
    assert PCSSSettings.preset("PCSS-32").blocker_samples == 32 and PCSSSettings.preset("PCSS-16").filter_samples == 16
    gb = receivers()
    sm = map_from((0.0, 0.0, 0.0))
    base = pcss(gb, sm, light()).visibility
    gb64 = receivers(dtype=torch.float64)
    v64 = pcss(gb64, sm, light()).visibility
    assert v64.dtype == torch.float64 and float((v64 - base.double()).abs().mean()) < 0.02
    v16 = pcss(receivers(dtype=torch.float16), sm, light()).visibility
    assert v16.dtype == torch.float16 and bool(torch.isfinite(v16).all())
    two = GBuffer(hit=gb.hit.expand(2, -1, -1, -1), position=gb.position.expand(2, -1, -1, -1).contiguous(),
                  geometric_normal=gb.geometric_normal.expand(2, -1, -1, -1))  # expanded normals: non-contiguous
    vb = pcss(two, sm, light()).visibility
    assert vb.shape == (2, 1, H, W) and torch.equal(vb[0:1], base) and torch.equal(vb[1:2], base)
    mask = torch.zeros(1, 1, H, W, dtype=torch.bool)
    mask[..., ::2] = True
    vm = pcss(gb, sm, light(), mask=mask).visibility
    assert torch.equal(vm[mask], base[mask]) and float(vm[~mask].abs().max()) == 0.0
    gb_bg = GBuffer(hit=gb.hit & mask, position=gb.position, geometric_normal=gb.geometric_normal)
    assert float(pcss(gb_bg, sm, light()).visibility[~mask].abs().max()) == 0.0  # background: 0


def test_back_facing_receivers_and_empty_images():
    gb = receivers()
    flipped = GBuffer(hit=gb.hit, position=gb.position, geometric_normal=-gb.geometric_normal)
    sm = map_from((0.0, 0.0, 0.0))
    assert float(pcss(flipped, sm, light()).visibility.abs().max()) == 0.0
    assert float(sample_visibility(flipped, sm).abs().max()) == 0.0
    empty = receivers(h=0, w=5)
    assert pcss(empty, sm, light()).visibility.shape == (1, 1, 0, 5)
    assert sample_visibility(empty, sm).shape == (1, 1, 0, 5)


def test_bad_input():
    gb = receivers()
    sm = map_from((0.0, 0.0, 0.0))
    with pytest.raises(ShapeError):
        pcss(gb.position[:, :2], sm, light(), normals=gb.geometric_normal)
    with pytest.raises(ShapeError):
        pcss(gb.position, sm, light())  # no normals
    with pytest.raises(DTypeError):
        pcss(gb, sm, (0.0, 0.0, 0.0))
    with pytest.raises(DTypeError):
        pcss(gb, sm.depth, light())
    with pytest.raises(SettingsError):
        pcss(gb, sm, light(), "PCSS-64")
    with pytest.raises(SettingsError):
        PCSSSettings(near_fraction=1.0)
    with pytest.raises(SettingsError):
        PCSSSettings(blocker_samples=0)
    ortho = ShadowMap(sm.depth, Camera.orthographic_from_extent(4.0, MAP, MAP, torch.eye(4, dtype=torch.float64)))
    with pytest.raises(SettingsError):
        pcss(gb, ortho, light())
    bad = gb.position.clone()
    bad[0, 0, 3, 3] = math.nan
    with pytest.raises(NonFiniteError):
        pcss(GBuffer(hit=gb.hit, position=bad, geometric_normal=gb.geometric_normal), sm, light())
    # NaN at a background pixel never spreads
    hit = gb.hit.clone()
    hit[0, 0, 3, 3] = False
    out = pcss(GBuffer(hit=hit, position=bad, geometric_normal=gb.geometric_normal), sm, light()).visibility
    assert bool(torch.isfinite(out).all()) and float(out[0, 0, 3, 3]) == 0.0
    with pytest.raises(SettingsError):
        RectArea((0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    with pytest.raises(DTypeError):
        RectArea.of(object())


def test_moving_region_counts_dynamic_texels_in_the_search():
    gb = receivers()
    dyn = torch.zeros(1, 1, MAP, MAP, dtype=torch.bool)
    assert not bool(moving_region(gb, map_from((0.0, 0.0, 0.0), dyn), light()).any())
    dyn[..., MAP // 2, MAP // 2] = True  # the centre of the map: receivers near x = 0
    region = moving_region(gb, map_from((0.0, 0.0, 0.0), dyn), light())[0, 0]
    x = gb.position[0, 0]
    assert bool(region[x.abs() < 0.05].all()) and not bool(region[x.abs() > 1.9].any())
    assert not bool(moving_region(gb, map_from((0.0, 0.0, 0.0)), light()).any())  # no mask: nothing


def test_light_sample_and_standard_error():
    pts = torch.tensor([light_sample(k) for k in range(64)])
    assert float(pts.min()) >= 0.0 and float(pts.max()) < 1.0
    counts = torch.histc(pts[:, 0] * 4 + (pts[:, 1] * 4).floor() * 4, bins=16, min=0, max=16)
    assert int(counts.min()) >= 2  # low discrepancy: 64 points fill all 4 x 4 strata
    assert standard_error(torch.tensor(0.0), torch.tensor(5.0)) == 0.0


# ------------------------------------------------------------------------------- temporal
def _eye(k):
    u, v = light_sample(k)
    return ((2 * u - 1) * HALF, (2 * v - 1) * HALF, 0.0)


def _run(frames, gb=None, dyn_at=None, **kw):
    gb = receivers() if gb is None else gb
    stream, tech = FrameStream(), TemporalSoftShadows(**kw)
    cam = viewer()
    outs = []
    for k in range(frames):
        dyn = None
        if dyn_at is not None and k >= dyn_at:
            dyn = torch.zeros(1, 1, MAP, MAP, dtype=torch.bool)
            dyn[..., MAP // 2, MAP // 2] = True
        sm = map_from(_eye(k), dyn)
        outs.append(tech.update(stream.next(gb, cam, scene_static=dyn is None), sm, light()))
    return tech, outs, gb


def test_temporal_first_frame_is_pcss_and_converges():
    tech, outs, gb = _run(64)
    first = pcss(gb, map_from(_eye(0)), light()).visibility
    assert torch.equal(outs[0], first)
    ref = analytic(gb.position).float()
    e_first, e_last = float(rmse(outs[0], ref)), float(rmse(outs[-1], ref))
    assert e_last < 0.5 * e_first and e_last < 0.03
    assert float(tech.count.max()) == 64.0 and bool(torch.isfinite(outs[-1]).all())


def test_the_gate_never_and_always():
    tech, _, _ = _run(3, gate="never")
    assert not bool(tech.filtered.any())
    tech, _, gb = _run(3, gate="always")
    assert torch.equal(tech.filtered, gb.hit)
    tech, _, _ = _run(3, gate="error", error_threshold=0.0)
    assert bool(tech.filtered.any()) and torch.equal(tech.filtered, gb.hit & (tech.error > 0))
    # the filter changes the output only: the sums are those of the unfiltered run
    a, _, _ = _run(4, gate="never")
    b, _, _ = _run(4, gate="always")
    assert torch.equal(a.psi, b.psi)


def test_disocclusion_and_moving_region_fall_back_to_pcss():
    gb = receivers()
    stream, tech = FrameStream(), TemporalSoftShadows()
    cam = viewer()
    for k in range(3):
        tech.update(stream.next(gb, cam, scene_static=True), map_from(_eye(k)), light())
    # the left half of the image is a new surface now (another depth): those pixels miss the cache
    depth = gb.depth.clone()
    depth[..., : W // 2] = ZR * 0.5
    pos = gb.position.clone()
    gb2 = GBuffer(hit=gb.hit, position=pos, normal=gb.normal, geometric_normal=gb.geometric_normal, depth=depth,
                  prev_depth=depth, motion=gb.motion, object_id=gb.object_id)
    sm = map_from(_eye(3))
    out = tech.update(stream.next(gb2, cam, scene_static=True), sm, light())
    fresh = tech.fresh
    assert bool(fresh[..., : W // 2].all()) and not bool(fresh[..., W // 2:].any())
    assert torch.equal(out[fresh], pcss(gb2, sm, light()).visibility[fresh])
    tech, outs, gb = _run(5, dyn_at=3, moving_history=0)  # the paper's fallback: restart, show PCSS
    region = tech.restarted
    assert bool(region.any()) and not bool(region.all())
    sm = map_from(_eye(4), torch.zeros(1, 1, MAP, MAP, dtype=torch.bool))
    assert torch.equal(outs[-1][region], pcss(gb, sm, light()).visibility[region])
    assert float(tech.count[region].max()) == 1.0 and float(tech.count[~region].min()) == 5.0
    tech, outs, gb = _run(6, dyn_at=3, moving_history=2)  # a window of 3 samples in the region
    r2 = tech.restarted
    assert bool(r2.any()) and float(tech.count[r2].max()) <= 3.0 and float(tech.count.max()) == 6.0


def test_temporal_bad_input_and_settings():
    gb = receivers()
    stream, tech = FrameStream(), TemporalSoftShadows()
    with pytest.raises(DTypeError):
        tech.update(stream.next(gb, viewer()), gb.depth, light())
    with pytest.raises(DTypeError):
        tech.update(stream.next(gb, viewer()), map_from((0.0, 0.0, 0.0)), "light")
    with pytest.raises(ShapeError):
        tech.update(stream.next(gb, None), map_from((0.0, 0.0, 0.0)), light())  # the filter needs a camera
    out = TemporalSoftShadows(gate="never").update(FrameStream().next(gb, None), map_from((0.0, 0.0, 0.0)), light())
    assert out.shape == (1, 1, H, W)
    with pytest.raises(SettingsError):
        TemporalSoftSettings(gate="sometimes")
    with pytest.raises(SettingsError):
        TemporalSoftSettings(prior_weight=math.inf)
    with pytest.raises(SettingsError):
        TemporalSoftShadows(pcss="PCSS-16")
    t64 = TemporalSoftShadows(dtype=torch.float64)
    assert t64.update(FrameStream().next(gb, viewer()), map_from((0.0, 0.0, 0.0)), light()).dtype == torch.float64


# ------------------------------------------------------------------------------- the centre map
def test_centre_map_is_the_pcss_start():
    """With a centre map, disoccluded pixels' first value (and the restart's PCSS) is PCSS of that map."""
    gb = receivers()
    cam = viewer()
    centre = map_from((0.0, 0.0, 0.0))
    stream, tech = FrameStream(), TemporalSoftShadows()
    out0 = tech.update(stream.next(gb, cam, scene_static=True), map_from(_eye(0)), light(), centre)
    assert torch.equal(out0, pcss(gb, centre, light()).visibility)  # frame 0: every pixel is disoccluded
    # a centre map that differs from the frame's (its occluder moved): the start reads it, not the frame's map
    other = map_from((0.0, 0.0, 0.0), occ=(-0.4, 1.6, -1.0, 1.0))
    out_o = TemporalSoftShadows().update(FrameStream().next(gb, cam), map_from(_eye(0)), light(), other)
    assert torch.equal(out_o, pcss(gb, other, light()).visibility)
    assert not torch.equal(out_o, pcss(gb, map_from(_eye(0)), light()).visibility)
    for k in (1, 2):
        tech.update(stream.next(gb, cam, scene_static=True), map_from(_eye(k)), light(), centre)
    depth = gb.depth.clone()
    depth[..., : W // 2] = ZR * 0.5  # the left half is a new surface: cache misses there
    gb2 = GBuffer(hit=gb.hit, position=gb.position, normal=gb.normal, geometric_normal=gb.geometric_normal,
                  depth=depth, prev_depth=depth, motion=gb.motion, object_id=gb.object_id)
    out = tech.update(stream.next(gb2, cam, scene_static=True), map_from(_eye(3)), light(), centre)
    fresh = tech.fresh
    assert bool(fresh[..., : W // 2].all()) and not bool(fresh[..., W // 2:].any())
    assert torch.equal(out[fresh], pcss(gb2, centre, light()).visibility[fresh])
    assert float(tech.count[fresh].max()) == 1.0 and float(tech.count[~fresh].min()) == 4.0
    # the moving region restarts from PCSS of the centre map (moving_history=0: the output is that PCSS)
    stream, tech = FrameStream(), TemporalSoftShadows(moving_history=0)
    dyn = torch.zeros(1, 1, MAP, MAP, dtype=torch.bool)
    dyn[..., MAP // 2, MAP // 2] = True
    for k in range(4):
        out = tech.update(stream.next(gb, cam, scene_static=k < 3), map_from(_eye(k), dyn if k == 3 else None),
                          light(), centre)
    region = tech.restarted
    assert bool(region.any()) and not bool(region.all())
    assert torch.equal(out[region], pcss(gb, centre, light()).visibility[region])


def test_centre_map_moving_prior_weight():
    """The moving region's prior counts CENTRE_MOVING_PRIOR_WEIGHT samples with a centre map, else prior_weight."""
    from tctorch.techniques.soft_shadows import CENTRE_MOVING_PRIOR_WEIGHT

    gb, cam, centre = receivers(), viewer(), map_from((0.0, 0.0, 0.0))
    dyn = torch.zeros(1, 1, MAP, MAP, dtype=torch.bool)
    dyn[..., MAP // 2, MAP // 2] = True

    def run(use_centre=True, **kw):
        stream, tech = FrameStream(), TemporalSoftShadows(gate="never", **kw)
        for k in range(5):
            sm = map_from(_eye(k), dyn if k == 4 else None)
            tech.update(stream.next(gb, cam, scene_static=k < 4), sm, light(), centre if use_centre else None)
        return tech, sm

    for use_centre, kw, wm in ((True, {}, CENTRE_MOVING_PRIOR_WEIGHT), (True, {"moving_prior_weight": 0.5}, 0.5),
                               (False, {}, 1.0)):
        tech, sm = run(use_centre, **kw)
        est = pcss(gb, centre if use_centre else sm, light(), tech.settings.moving_pcss).visibility.double()
        r = tech.restarted
        assert bool(r.any())
        n = tech.count[r].double()
        assert float(n.max()) == 3.0  # the default window: the last 2 samples and this frame's
        # psi = (window sum + wm p) / (n + wm): the sum it implies is a sum of n binary tests
        total = tech.psi[r].double() * (n + wm) - wm * est[r]
        assert torch.allclose(total, total.round(), atol=1e-4) and bool((total > -0.5).all() & (total < n + 0.5).all())
    a, b = run()[0], run(moving_prior_weight=CENTRE_MOVING_PRIOR_WEIGHT)[0]
    assert torch.equal(a.shadow, b.shadow)
    with pytest.raises(SettingsError):
        TemporalSoftSettings(moving_prior_weight=-1.0)
    with pytest.raises(SettingsError):
        TemporalSoftSettings(moving_prior_weight=math.nan)


def test_moving_pcss_is_the_moving_region_prior():
    """The moving region's prior is PCSS with ``moving_pcss``; disoccluded pixels start from ``pcss``."""
    from tctorch.techniques.soft_shadows import DEFAULT_MOVING_PCSS

    assert (TemporalSoftSettings().moving_pcss.blocker_samples,
            TemporalSoftSettings().moving_pcss.filter_samples) == DEFAULT_MOVING_PCSS
    gb, cam, centre = receivers(), viewer(), map_from((0.0, 0.0, 0.0))
    dyn = torch.ones(1, 1, MAP, MAP, dtype=torch.bool)  # every texel moves: the region holds the penumbrae too
    coarse = PCSSSettings(blocker_samples=16, filter_samples=2)

    def run(moving):
        stream, tech = FrameStream(), TemporalSoftShadows(gate="never", moving_pcss=moving, moving_prior_weight=4.0)
        out0 = tech.update(stream.next(gb, cam, scene_static=True), map_from(_eye(0)), light(), centre)
        assert torch.equal(out0, pcss(gb, centre, light()).visibility)  # the start: settings.pcss (PCSS-16)
        for k in range(1, 5):
            tech.update(stream.next(gb, cam, scene_static=k < 4), map_from(_eye(k), dyn if k == 4 else None),
                        light(), centre)
        return tech

    tc, tf = run(coarse), run(PCSSSettings())
    r = tc.restarted
    assert bool(r.any()) and torch.equal(r, tf.restarted)
    pc, pf = (pcss(gb, centre, light(), ps).visibility.double()[r] for ps in (coarse, PCSSSettings()))
    assert not torch.equal(pc, pf)  # the two priors differ in this region
    # the same light samples, psi = (sum + w p) / (n + w): the psi difference is that of the priors used
    n = tc.count[r].double()
    assert torch.allclose(tc.psi[r].double() - tf.psi[r].double(), 4.0 * (pc - pf) / (n + 4.0), atol=1e-5)
    assert torch.equal(tc.psi[~r], tf.psi[~r])
    with pytest.raises(SettingsError, match="moving_pcss"):
        TemporalSoftSettings(moving_pcss="PCSS-16")
    with pytest.raises(SettingsError):
        TemporalSoftSettings(moving_pcss=PCSSSettings(filter_samples=0))


def test_centre_map_bad_input():
    gb, cam = receivers(), viewer()
    tech = TemporalSoftShadows()
    sm = map_from(_eye(0))
    with pytest.raises(DTypeError, match="centre_map"):
        tech.update(FrameStream().next(gb, cam), sm, light(), gb.depth)
    ortho = ShadowMap(sm.depth, Camera.orthographic_from_extent(4.0, MAP, MAP, torch.eye(4, dtype=torch.float64)))
    with pytest.raises(SettingsError, match="centre_map"):
        tech.update(FrameStream().next(gb, cam), sm, light(), ortho)
    two = ShadowMap(sm.depth.expand(2, 1, MAP, MAP).clone(), Camera.stack([sm.camera, sm.camera]), "spot")
    with pytest.raises(ShapeError, match="centre_map"):
        tech.update(FrameStream().next(gb, cam), sm, light(), two)
    assert tech.shadow is None  # the bad input raised before any state changed
    ok = tech.update(FrameStream().next(gb, cam), sm, light(), None)  # None: the frame's own map, as before
    assert torch.equal(ok, pcss(gb, sm, light()).visibility)

"""Tests of tctorch.core.reproject: taps, fetch, miss tests, motion_from_depth."""

from __future__ import annotations

import math

import pytest
import torch

from tctorch import GBuffer
from tctorch.core.camera import Camera, look_at
from tctorch.core.errors import DTypeError, SettingsError, ShapeError
from tctorch.core.reproject import (
    Reprojector,
    ReprojectSettings,
    fetch,
    identity_pair,
    is_static,
    motion_from_depth,
    native_available,
    previous_coordinates,
    reproject,
    reprojection_taps,
    set_native,
)

from analytic import AnalyticScene, Plane, Sphere, camera_at, default_scene
from conftest import assert_close

NO_TESTS = dict(depth=False, normal=False, object_id=False, background=False)


@pytest.fixture(params=["native", "torch"])
def path(request):
    """Run a test with the compiled CPU kernels and with the torch implementation."""
    if request.param == "native" and not native_available():
        pytest.skip("native kernels unavailable (no C compiler)")
    old = set_native(request.param == "native")
    yield request.param
    set_native(old)


def _scaled_scene(scale: float, offset=(0.0, 0.0, 0.0), moving=True) -> AnalyticScene:
    sc = default_scene(moving=moving)
    for ob in sc.objects:
        for f in ("point", "center", "velocity"):
            if hasattr(ob, f):
                v = [x * scale for x in getattr(ob, f)]
                if f != "velocity":
                    v = [a + b for a, b in zip(v, offset)]
                setattr(ob, f, tuple(v))
        if hasattr(ob, "radius"):
            ob.radius *= scale
    return sc


def _pair(scale=1.0, offset=(0.0, 0.0, 0.0), w=96, h=64, moving=True, dtype=torch.float32, jitter=None):
    """A moving camera over the default scene: (scene, prev cam, cur cam, prev gbuffer, cur gbuffer)."""
    sc = _scaled_scene(scale, offset, moving)
    o = torch.tensor(offset, dtype=torch.float64)
    c0 = Camera.from_fov(60.0, w, h, look_at(o + torch.tensor([0.0, -1.0, 0.0]) * scale,
                                              o + torch.tensor([0.0, 0.0, 8.0]) * scale, (0, -1, 0)))
    c1 = Camera.from_fov(60.0, w, h, look_at(o + torch.tensor([0.3, -1.1, 0.2]) * scale,
                                              o + torch.tensor([0.2, 0.0, 8.0]) * scale, (0, -1, 0)),
                         jitter=jitter)
    g0 = sc.render(c0, 0.0, dtype=dtype)
    g1 = sc.render(c1, 1.0, prev=(c0, 0.0), dtype=dtype)
    return sc, c0, c1, g0, g1


# ------------------------------------------------------------------------------- reference loop
def _reference_fetch(history, current: GBuffer, previous: GBuffer, s: ReprojectSettings):
    """Plain Python loop over pixels and taps: the obviously-right reprojection."""
    b, c, ph, pw = history.shape
    _, h, w = current.shape
    out = torch.zeros(b, c, h, w, dtype=torch.float64)
    valid = torch.zeros(b, 1, h, w, dtype=torch.bool)
    z_exp_all = current.prev_depth.double() if s.depth else None

    def slope(z, ids, bi, i, j):
        """One-sided minimum |dz| per axis over same-id finite neighbours; 0 at an extremum."""
        total = 0.0
        c = float(z[bi, 0, i, j])
        for di, dj in ((0, 1), (1, 0)):
            diffs = []
            for sgn in (1, -1):
                ii, jj = i + sgn * di, j + sgn * dj
                if not (0 <= ii < z.shape[2] and 0 <= jj < z.shape[3]):
                    diffs.append(None)
                    continue
                d = (float(z[bi, 0, ii, jj]) - c) * sgn  # forward: z[+1] - z; backward: z - z[-1]
                same = ids is None or int(ids[bi, 0, ii, jj]) == int(ids[bi, 0, i, j])
                diffs.append(d if (math.isfinite(d) and same) else None)
            f, bk = diffs
            if f is not None and bk is not None and f * bk < 0:
                continue  # an extremum: no slope along this axis
            cand = [abs(x) for x in diffs if x is not None]
            total += min(cand) if cand else 0.0
        return total

    for bi in range(b):
        for i in range(h):
            for j in range(w):
                qx = j + 0.5 + float(current.motion[bi, 0, i, j])
                qy = i + 0.5 + float(current.motion[bi, 1, i, j])
                ok_pix = True
                if s.outside and not (0 <= qx <= pw and 0 <= qy <= ph):
                    ok_pix = False
                if s.background and not bool(current.hit[bi, 0, i, j]):
                    ok_pix = False
                if s.filter == "nearest":
                    taps = [(math.floor(qx), math.floor(qy), 1.0)]
                else:
                    x0, y0 = math.floor(qx - 0.5), math.floor(qy - 0.5)
                    tx, ty = qx - 0.5 - x0, qy - 0.5 - y0
                    taps = [(x0, y0, (1 - tx) * (1 - ty)), (x0 + 1, y0, tx * (1 - ty)),
                            (x0, y0 + 1, (1 - tx) * ty), (x0 + 1, y0 + 1, tx * ty)]
                acc, wsum, occ = torch.zeros(c, dtype=torch.float64), 0.0, 0.0
                for x, y, wt in taps:
                    inb = 0 <= x < pw and 0 <= y < ph
                    if s.outside and not inb:
                        continue
                    xc, yc = min(max(x, 0), pw - 1), min(max(y, 0), ph - 1)
                    ok = True
                    if s.depth:
                        zt = float(previous.depth[bi, 0, yc, xc])
                        ze = float(z_exp_all[bi, 0, i, j])
                        f = s.depth_slope * (1.0 if s.filter == "bilinear" else 0.5)
                        cid = current.object_id if s.object_id else None
                        pid = previous.object_id if s.object_id else None
                        tap_slope = f * slope(previous.depth.double(), pid, bi, yc, xc)
                        allow = abs(ze) * s.depth_tolerance + max(f * slope(z_exp_all, cid, bi, i, j), tap_slope)
                        zok = zt == ze or abs(zt - ze) <= allow
                        # an occluder: in front beyond the allowance, or another object's tap in
                        # front beyond the relative tolerance plus that tap's own slope term
                        other = s.object_id and int(previous.object_id[bi, 0, yc, xc]) != int(
                            current.object_id[bi, 0, i, j])
                        if (not zok and zt < ze) or (other and ze - zt > abs(ze) * s.depth_tolerance + tap_slope):
                            occ += wt
                        ok = ok and zok
                    if s.normal:
                        ok = ok and float((previous.normal[bi, :, yc, xc].double()
                                           * current.normal[bi, :, i, j].double()).sum()) >= s.normal_cos
                    if s.object_id:
                        ok = ok and int(previous.object_id[bi, 0, yc, xc]) == int(current.object_id[bi, 0, i, j])
                    if s.background:
                        ok = ok and bool(previous.hit[bi, 0, yc, xc])
                    if ok:
                        acc += wt * history[bi, :, yc, xc].double()
                        wsum += wt
                thresh = s.min_weight if s.filter == "bilinear" else 0.5
                if ok_pix and wsum >= thresh and occ <= s.occluder_weight:
                    valid[bi, 0, i, j] = True
                    out[bi, :, i, j] = acc / wsum
    return out, valid


@pytest.mark.parametrize("filt", ["bilinear", "nearest"])
def test_fast_path_matches_reference_loop(filt, path):
    _, _, _, g0, g1 = _pair(w=20, h=14, dtype=torch.float64)
    hist = torch.rand(1, 3, 14, 20, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    s = ReprojectSettings(filter=filt)
    got = reproject(hist, g1, g0, s)
    ref, rvalid = _reference_fetch(hist, g1, g0, s)
    assert torch.equal(got.valid, rvalid)
    assert 0.5 < rvalid.float().mean() < 1.0  # the case exercises both hits and misses
    assert_close(got.values, ref)


def test_reference_loop_random_motion_all_tests_off_but_outside(path):
    g = torch.Generator().manual_seed(3)
    b, h, w = 2, 6, 7
    motion = (torch.rand(b, 2, h, w, generator=g, dtype=torch.float64) - 0.5) * 6
    gb = GBuffer(hit=torch.ones(b, 1, h, w, dtype=torch.bool), motion=motion)
    hist = torch.rand(b, 2, h, w, generator=g, dtype=torch.float64)
    for filt in ("bilinear", "nearest"):
        s = ReprojectSettings(filter=filt, **NO_TESTS)
        got = reproject(hist, gb, gb, s)
        ref, rv = _reference_fetch(hist, gb, gb, s)
        assert torch.equal(got.valid, rv)
        assert_close(got.values, ref)


def test_bilinear_matches_grid_sample_where_all_taps_valid(path):
    g = torch.Generator().manual_seed(0)
    h, w = 9, 11
    motion = (torch.rand(1, 2, h, w, generator=g, dtype=torch.float64) - 0.5) * 3
    gb = GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), motion=motion)
    hist = torch.rand(1, 3, h, w, generator=g, dtype=torch.float64)
    s = ReprojectSettings(**NO_TESTS)
    got = reproject(hist, gb, gb, s)
    from tctorch.core.camera import pixel_to_ndc
    q = previous_coordinates(motion).permute(0, 2, 3, 1)
    ref = torch.nn.functional.grid_sample(hist, pixel_to_ndc(q, h, w), align_corners=False, padding_mode="zeros")
    inner = (q[..., 0] > 0.5) & (q[..., 0] < w - 0.5) & (q[..., 1] > 0.5) & (q[..., 1] < h - 0.5)
    m = inner[:, None].expand_as(ref)
    assert_close(got.values[m], ref[m])


# ------------------------------------------------------------------------------- properties
def test_static_is_identity_and_all_hit():
    sc = default_scene(moving=False)
    cam = camera_at((0, -1, 0), (0, 0, 8), 48, 32)
    g0 = sc.render(cam, 0.0)
    g1 = sc.render(cam, 1.0, prev=(cam, 0.0))
    assert g1.motion.abs().max() < 1e-9
    hist = torch.rand(1, 3, 32, 48)
    r = reproject(hist, g1, g0, camera=cam, prev_camera=cam)
    assert r.taps.identity and r.values is hist
    assert bool(r.valid.all())
    r2 = reproject(hist, g1, g0, camera=cam, prev_camera=cam, out=torch.empty_like(hist))
    assert torch.equal(r2.values, hist)


def test_identity_detection_needs_equal_cameras():
    sc = default_scene(moving=False)
    cam = camera_at((0, -1, 0), (0, 0, 8), 24, 16)
    other = camera_at((0, -1, 0.1), (0, 0, 8), 24, 16)
    g = sc.render(cam, 0.0, prev=(cam, 0.0))
    assert reprojection_taps(g, g).identity
    assert not reprojection_taps(g, g, camera=cam, prev_camera=other).identity
    # same poses, the same jitter: the identity; another jitter: static, yet not the identity (below)
    assert reprojection_taps(g, g, camera=cam.with_jitter([0.25, -0.1]),
                             prev_camera=cam.with_jitter([0.25, -0.1])).identity
    assert not reprojection_taps(g, g, camera=cam, prev_camera=cam.with_jitter([0.25, -0.1])).identity


def test_jittered_still_pair_keeps_its_history_on_slopes():
    """A still camera whose jitter changed samples each pixel's surface at another point (up to a pixel
    away): the pair is static, but its taps are the general ones at zero motion (the pixel itself, weight
    1, with the slope allowance), which keep the history where the identity's slope-free depth test
    refused half of the hits (the floor and the spheres seen at an angle)."""
    sc = default_scene(moving=False)
    cam = camera_at((0, -1, 0), (0, 0, 8), 48, 32)
    a, b = cam.with_jitter([0.3, -0.2]), cam.with_jitter([-0.25, 0.35])
    ga, gb = sc.render(a, 0.0, prev=(b, 0.0)), sc.render(b, 0.0, prev=(b, 0.0))
    assert is_static(ga.motion, a, b) and not identity_pair(ga.motion, a, b)
    assert identity_pair(ga.motion, a, a) and identity_pair(ga.motion)
    hit = ga.hit
    for native in (True, False):
        old = set_native(native)
        try:
            t = reprojection_taps(ga, gb, camera=a, prev_camera=b)
            blind = reprojection_taps(ga, gb)  # no cameras: the jitter unknown, the identity
        finally:
            set_native(old)
        assert not t.identity and blind.identity
        own = torch.arange(48 * 32).view(1, 32, 48)
        assert torch.equal(t.index[:, 0][t.valid[:, 0]], own[t.valid[:, 0]])
        assert torch.equal(t.weight[:, 0][t.valid[:, 0]], torch.ones_like(t.weight[:, 0][t.valid[:, 0]]))
        assert float(t.valid[hit].float().mean()) > 0.97
        assert float(blind.valid[hit].float().mean()) < 0.6


def test_identity_path_still_runs_miss_tests():
    sc = default_scene(moving=False)
    cam = camera_at((0, -1, 0), (0, 0, 8), 24, 16)
    g0 = sc.render(cam, 0.0, prev=(cam, 0.0))
    # the previous frame saw something 20 % nearer at the top-left corner
    depth = g0.depth.clone()
    depth[..., :4, :4] *= 0.8
    oid = g0.object_id.clone()
    oid[..., 10:, 20:] = 7
    prev = GBuffer(hit=g0.hit, depth=depth, normal=g0.normal, object_id=oid)
    t = reprojection_taps(g0, prev)
    assert t.identity
    assert not t.valid[..., :4, :4].any() and not t.valid[..., 10:, 20:].any()
    assert t.valid.sum() == 24 * 16 - 16 - 24
    nt = reprojection_taps(g0, prev, ReprojectSettings(depth=False, object_id=False))
    assert nt.valid.all()


@pytest.mark.parametrize("dtype,tol_px", [(torch.float64, 1e-3), (torch.float32, 1e-2)])
@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (1e5, -1e5, 1e5)])
def test_camera_motion_matches_analytic_projection(dtype, tol_px, offset):
    """Pure camera translation + rotation: pi(p) = analytic projection into the previous camera."""
    sc, c0, c1, _, _ = _pair(offset=offset, moving=False, dtype=dtype, jitter=[0.2, -0.3])
    x, _, _, oid, hit = sc.world_points(c1, 1.0)  # float64 world points
    q_ref, z_ref = c0.world_to_pixel(x)
    depth = sc.render(c1, 1.0, dtype=dtype).depth
    motion, prev_depth = motion_from_depth(depth, c1, c0)
    assert motion.dtype == dtype and prev_depth.dtype == dtype
    q = previous_coordinates(motion) + c1.jitter.to(dtype)[:, :, None, None]
    # previous_coordinates is jitter-free: add this frame's jitter to compare with the true ray
    err = (q.double().permute(0, 2, 3, 1) - q_ref).abs().amax(-1)[hit]
    assert err.max() < tol_px, float(err.max())
    zerr = ((prev_depth.double()[:, 0] - z_ref).abs() / z_ref)[hit]
    assert zerr.max() < (1e-9 if dtype == torch.float64 else 1e-5)
    # the analytic renderer's own motion agrees too
    g1 = sc.render(c1, 1.0, prev=(c0, 0.0), dtype=dtype)
    assert ((g1.motion - motion).abs().amax(1, keepdim=True)[g1.hit]).max() < tol_px


def test_motion_from_depth_equal_cameras_is_exactly_zero_and_background():
    cam = camera_at((1e5, 0, 0), (1e5, 0, 10), 12, 8)
    depth = torch.rand(2, 1, 8, 12) * 1e3 + 1e-3
    depth[0, 0, 0, 0] = float("inf")
    m, z = motion_from_depth(depth, cam, cam)
    assert m.abs().max() == 0
    assert torch.isinf(z[0, 0, 0, 0]) and torch.isfinite(z.flatten()[1:]).all()
    assert_close(z.flatten()[1:], depth.flatten()[1:])


def test_motion_from_depth_orthographic():
    v0 = look_at((0, 0, 0), (0, 0, 1), (0, -1, 0))
    c0 = Camera.orthographic_from_extent(4.0, 16, 12, v0)
    v1 = v0.clone()
    v1[0, 3] -= 0.5  # camera moves +0.5 along x: a point was 0.5 units further right before
    c1 = Camera.orthographic_from_extent(4.0, 16, 12, v1)
    m, z = motion_from_depth(torch.full((1, 1, 12, 12 + 4), 3.0), c1, c0)
    assert_close(m[:, 0], torch.full_like(m[:, 0], 0.5 * 12 / 4.0))
    assert_close(m[:, 1], torch.zeros_like(m[:, 1]))
    assert_close(z, torch.full_like(z, 3.0))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_motion_from_depth_equals_torch(isa, dtype):
    """The fused motion_from_depth kernel (each ISA variant) and the torch code: the same background
    pixels, values to rounding (only the 3x3 product's summation order differs),
    perspective with jitter and a batch of two camera pairs, orthographic, and a camera onto itself
    (the exact zero of equal cameras: test_motion_from_depth_equal_cameras_is_exactly_zero...)."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    g = torch.Generator().manual_seed(5)
    w, h = 70, 9  # 70: a row longer than the vector loops' blocks, with a remainder
    v0 = look_at((0.0, -1.0, 0.0), (0.0, 0.0, 8.0), (0, -1, 0))
    v1 = look_at((0.4, -1.1, 0.3), (0.2, 0.1, 8.0), (0, -1, 0))
    c0 = Camera.stack([Camera.from_fov(60.0, w, h, v0), Camera.from_fov(50.0, w, h, v1)])
    c1 = Camera.stack([Camera.from_fov(60.0, w, h, v1, jitter=[0.2, -0.3]), Camera.from_fov(55.0, w, h, v0)])
    depth = (torch.rand(2, 1, h, w, generator=g, dtype=torch.float64) * 20 + 0.5).to(dtype)
    depth[0, 0, 0, :4] = torch.tensor([float("inf"), float("nan"), -1.0, 0.0], dtype=dtype)
    depth[1, 0, 3, 5] = 1e6  # a far point: the motion's rounding stays relative to the motion
    o0 = Camera.orthographic_from_extent(4.0, w, h, v0)
    o1 = Camera.orthographic_from_extent(3.0, w, h, v1)
    for cur, prev, d in ((c1, c0, depth), (o1, o0, depth[:1]), (c1, c1, depth)):
        old = set_native(True)
        ma, za = motion_from_depth(d, cur, prev)
        set_native(False)
        mb, zb = motion_from_depth(d, cur, prev)
        set_native(old)
        assert ma.dtype == mb.dtype == dtype and za.shape == zb.shape and ma.is_contiguous()
        assert torch.equal(torch.isinf(za), torch.isinf(zb))  # the same misses (background, behind the eye)
        fin = torch.isfinite(zb)
        assert_close(za[fin], zb[fin])
        assert_close(ma, mb, atol=1e-4 if dtype == torch.float32 else 1e-10, rtol=1e-5)


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e5])
def test_disocclusion_against_visibility_ground_truth(scale, path):
    """The miss mask catches the disoccluded pixels of the analytic scene at every scale."""
    sc, c0, c1, g0, g1 = _pair(scale=scale)
    x, _, _, oid, hit = sc.world_points(c1, 1.0)
    seen = sc.visible_at(sc.previous_points(x, oid, 1.0, 0.0), oid, c0, 0.0) & hit
    miss = ~reprojection_taps(g1, g0).valid[:, 0]
    dis = hit & ~seen
    assert dis.sum() > 50
    assert (miss & dis).sum() >= 0.99 * dis.sum()
    assert (miss & seen).sum() < 0.01 * seen.sum()


def test_each_test_switches_off(path):
    sc, c0, c1, g0, g1 = _pair(w=48, h=32)
    full = reprojection_taps(g1, g0).valid
    # switching a test off never adds misses (object_id is left out: with it, the depth slope
    # also ignores neighbours of other objects, which can shrink the depth allowance)
    for name in ("depth", "normal", "background", "outside"):
        off = reprojection_taps(g1, g0, ReprojectSettings(**{name: False})).valid
        assert (off | ~full).all(), name
    # each test catches something on its own
    base = ReprojectSettings(depth=False, normal=False, object_id=False, background=False, outside=False)
    none = reprojection_taps(g1, g0, base).valid
    assert none.all()
    from dataclasses import replace
    for name in ("depth", "object_id", "outside"):
        one = reprojection_taps(g1, g0, replace(base, **{name: True})).valid
        assert (~one).sum() > 0, name


def test_outside_miss_and_clamp(path):
    h, w = 5, 6
    motion = torch.zeros(1, 2, h, w)
    motion[:, 0] = 10.0  # everything comes from beyond the right edge
    gb = GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), motion=motion)
    hist = torch.arange(h * w, dtype=torch.float32).reshape(1, 1, h, w)
    r = reproject(hist, gb, gb, ReprojectSettings(**NO_TESTS))
    assert not r.valid.any() and not r.values.any()
    r2 = reproject(hist, gb, gb, ReprojectSettings(outside=False, **NO_TESTS))
    assert r2.valid.all()
    assert_close(r2.values, hist[..., -1:].expand_as(hist))  # clamped to the last column


def test_normal_test(path):
    h, w = 4, 4
    n = torch.zeros(1, 3, h, w)
    n[:, 2] = 1.0
    n2 = n.clone()
    n2[:, :, :2] = torch.tensor([0.0, 1.0, 0.0])[None, :, None, None]  # top half turned 90 deg
    cur = GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), normal=n, motion=torch.full((1, 2, h, w), 1e-3))
    prev = GBuffer(hit=cur.hit, normal=n2)
    v = reprojection_taps(cur, prev, ReprojectSettings(depth=False, object_id=False, filter="nearest")).valid
    assert not v[..., :2, :].any() and v[..., 2:, :].all()


def test_background_never_nan_and_misses(path):
    sc, c0, c1, g0, g1 = _pair(w=48, h=32)
    sky = AnalyticScene([Sphere((0.0, 0.0, 8.0), 1.0, 0)])
    g0 = sky.render(c0, 0.0)
    g1 = sky.render(c1, 1.0, prev=(c0, 0.0))
    assert (~g1.hit).any()
    hist = torch.rand(1, 3, 32, 48)
    hist[~g0.hit.expand_as(hist)] = float("nan")
    r = reproject(hist, g1, g0)
    assert torch.isfinite(r.values).all()
    assert not (r.valid & ~g1.hit).any()


def test_nan_history_does_not_leak_into_misses_or_neighbours(path):
    _, _, _, g0, g1 = _pair(w=32, h=24)
    hist = torch.rand(1, 3, 24, 32)
    t = reprojection_taps(g1, g0)
    # poison every previous pixel that no hit reads with positive weight
    read = torch.zeros(24 * 32, dtype=torch.bool)
    read[t.index[t.weight > 0]] = True
    hist.view(1, 3, -1)[:, :, ~read] = float("inf")
    hist.view(1, 3, -1)[:, 0, ~read] = float("nan")
    v = fetch(hist, t)
    assert torch.isfinite(v).all()
    assert (v[~t.valid.expand_as(v)] == 0).all()


def test_scale_invariance_of_the_mask():
    masks = []
    for scale in (1e-3, 1.0, 1e5):
        _, _, _, g0, g1 = _pair(scale=scale, w=48, h=32)
        masks.append(reprojection_taps(g1, g0).valid)
    assert torch.equal(masks[0], masks[1]) and torch.equal(masks[1], masks[2])


def test_depth_tolerance_grazing_plane_hits():
    """A floor seen at a grazing angle under camera motion: the slope allowance keeps it a hit."""
    sc = AnalyticScene([Plane((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0)])
    c0 = camera_at((0, 0.9, 0), (0, 0.95, 10), 48, 32)  # 0.1 above the floor, nearly parallel
    c1 = camera_at((0.05, 0.9, 0.3), (0.05, 0.95, 10.3), 48, 32)
    g0 = sc.render(c0, 0.0)
    g1 = sc.render(c1, 1.0, prev=(c0, 0.0))
    v = reprojection_taps(g1, g0).valid
    inside = previous_coordinates(g1.motion)
    ok = g1.hit & (inside[:, :1] > 1) & (inside[:, :1] < 47) & (inside[:, 1:] > 1) & (inside[:, 1:] < 31)
    assert v[ok].float().mean() > 0.99
    strict = reprojection_taps(g1, g0, ReprojectSettings(depth_slope=0.0, depth_tolerance=1e-4)).valid
    assert strict[ok].float().mean() < v[ok].float().mean()


def _edge_row(b_slope: float):
    """One row, motion +1.25 px: pixel 2 reads tap 3 (weight 0.75, object 0: a steep surface at its
    expected depth) and tap 4 (weight 0.25, object 1, 0.5 in front of the point: beyond the 1 %
    tolerance, within the slope-widened allowance of the steep object 0). Object 1 rises toward
    the eye by ``b_slope`` per pixel away from object 0."""
    w = 8
    ze = 10.0 + 0.5 * (torch.arange(w, dtype=torch.float64) + 1.25)  # object 0's depth at pi(p)
    zp = 10.0 + 0.5 * torch.arange(w, dtype=torch.float64)
    zp[4:] = float(ze[2]) - 0.5 - b_slope * torch.arange(w - 4, dtype=torch.float64)
    ids = torch.zeros(1, 1, 1, w, dtype=torch.int32)
    pid = ids.clone()
    pid[..., 4:] = 1
    hit = torch.ones(1, 1, 1, w, dtype=torch.bool)
    motion = torch.zeros(1, 2, 1, w, dtype=torch.float64)
    motion[:, 0] = 1.25
    cur = GBuffer(hit=hit, motion=motion, prev_depth=ze.view(1, 1, 1, w), object_id=ids)
    prev = GBuffer(hit=hit, depth=zp.view(1, 1, 1, w), object_id=pid)
    return cur, prev


def test_another_objects_edge_in_front_is_an_occluder(path):
    """Another object's tap in front by more than the tolerance plus ITS OWN slope term occludes,
    however steep the point's own surface (whose slope widens the depth test)."""
    s = ReprojectSettings(normal=False)
    cur, prev = _edge_row(0.0)  # object 1 flat: a silhouette 0.5 in front of the point
    v = reprojection_taps(cur, prev, s).valid
    assert not v[0, 0, 0, 2]
    assert v[0, 0, 0, 1]  # all its taps on object 0
    # without the id test the same tap passes the slope-widened depth test: a hit
    assert reprojection_taps(cur, prev, ReprojectSettings(normal=False, object_id=False)).valid[0, 0, 0, 2]
    # object 1 rising toward the eye by 0.5 per pixel: its own slope spans the gap (a contact
    # crease, not an edge in front), so the point stays a hit
    cur, prev = _edge_row(0.5)
    assert reprojection_taps(cur, prev, s).valid[0, 0, 0, 2]
    # the occluder weight decides: 0.25 of the weight in front is tolerated when allowed
    cur, prev = _edge_row(0.0)
    assert reprojection_taps(cur, prev, ReprojectSettings(normal=False, occluder_weight=0.3)).valid[0, 0, 0, 2]


# ------------------------------------------------------------------------------- batch, dtypes, layout
@pytest.mark.parametrize("b", [1, 2, 3])
def test_batched_equals_per_element(b, path):
    _, _, _, g0, g1 = _pair(w=24, h=16)
    g = torch.Generator().manual_seed(b)
    m = [g1.motion * (1 + 0.5 * k) for k in range(b)]
    cur = GBuffer.cat([GBuffer(**{**g1.layers(), "motion": mk}) for mk in m])
    prev = GBuffer.cat([g0] * b)
    hist = torch.rand(b, 2, 16, 24, generator=g)
    r = reproject(hist, cur, prev)
    for k in range(b):
        rk = reproject(hist[k:k + 1], cur[k], prev[k])
        assert torch.equal(r.valid[k:k + 1], rk.valid)
        assert_close(r.values[k:k + 1], rk.values)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_dtypes(dtype, path):
    _, _, _, g0, g1 = _pair(w=24, h=16)
    g0d, g1d = g0.to(dtype=dtype), g1.to(dtype=dtype)
    hist = torch.rand(1, 3, 16, 24).to(dtype)
    r = reproject(hist, g1d, g0d)
    assert r.values.dtype == dtype and torch.isfinite(r.values).all()
    ref = reproject(hist.double(), g1, g0)
    agree = (r.valid == ref.valid).float().mean()
    assert agree > (0.97 if dtype in (torch.float16, torch.bfloat16) else 0.999)
    both = (r.valid & ref.valid).expand_as(hist)
    atol = {torch.float16: 5e-3, torch.bfloat16: 3e-2}.get(dtype, 1e-5)
    assert (r.values.double() - ref.values)[both].abs().max() < atol


def test_non_contiguous_inputs(path):
    _, _, _, g0, g1 = _pair(w=24, h=16)
    nc = {k: (v.transpose(2, 3).contiguous().transpose(2, 3)) for k, v in g1.layers().items()}
    g1n = GBuffer(**nc)
    assert not g1n.motion.is_contiguous()
    hist = torch.rand(1, 16, 24, 3).permute(0, 3, 1, 2)
    r = reproject(hist, g1n, g0)
    r2 = reproject(hist.contiguous(), g1, g0)
    assert torch.equal(r.valid, r2.valid)
    assert_close(r.values, r2.values)


def test_empty_batch_and_zero_size(path):
    for b, h, w in [(0, 4, 5), (1, 0, 5), (2, 3, 0)]:
        gb = GBuffer(hit=torch.ones(b, 1, h, w, dtype=torch.bool), motion=torch.zeros(b, 2, h, w),
                     depth=torch.ones(b, 1, h, w), prev_depth=torch.ones(b, 1, h, w),
                     normal=torch.ones(b, 3, h, w), object_id=torch.zeros(b, 1, h, w, dtype=torch.int32))
        r = reproject(torch.zeros(b, 3, h, w), gb, gb)
        assert r.values.shape == (b, 3, h, w) and r.valid.shape == (b, 1, h, w)
    m, z = motion_from_depth(torch.ones(0, 1, 8, 12), Camera.from_fov(50, 12, 8), Camera.from_fov(50, 12, 8))
    assert m.shape == (0, 2, 8, 12) and z.shape == (0, 1, 8, 12)


# ------------------------------------------------------------------------------- gradients
def test_gradcheck_history_and_motion():
    g = torch.Generator().manual_seed(5)
    h, w = 4, 5
    motion = ((torch.rand(1, 2, h, w, generator=g, dtype=torch.float64) - 0.5) * 2).requires_grad_()
    hist = torch.rand(1, 2, h, w, generator=g, dtype=torch.float64, requires_grad=True)
    s = ReprojectSettings(outside=False, **NO_TESTS)

    def f(hh, mm):
        gb = GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), motion=mm)
        return reproject(hh, gb, gb, s).values

    assert torch.autograd.gradcheck(f, (hist, motion))


def test_gradcheck_history_with_misses():
    _, _, _, g0, g1 = _pair(w=10, h=8, dtype=torch.float64)
    hist = torch.rand(1, 2, 8, 10, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda hh: reproject(hh, g1, g0).values, (hist,))


# ------------------------------------------------------------------------------- bad input, module
def test_bad_input():
    _, _, _, g0, g1 = _pair(w=12, h=8)
    hist = torch.rand(1, 3, 8, 12)
    with pytest.raises(SettingsError):
        ReprojectSettings(filter="bicubic")
    with pytest.raises(SettingsError):
        ReprojectSettings(normal_cos=2.0)
    with pytest.raises(SettingsError):
        ReprojectSettings(depth="yes")
    with pytest.raises(SettingsError):  # missing layer for an enabled test
        reprojection_taps(GBuffer(hit=g1.hit, motion=g1.motion), g0)
    with pytest.raises(SettingsError):  # no motion
        reprojection_taps(GBuffer(hit=g1.hit), g0)
    with pytest.raises(ShapeError):  # batch mismatch
        reprojection_taps(g1, GBuffer.cat([g0, g0]))
    with pytest.raises(ShapeError):
        reproject(torch.rand(1, 3, 7, 12), g1, g0)
    with pytest.raises(DTypeError):
        reproject(hist.long(), g1, g0)
    with pytest.raises(DTypeError):
        reproject(hist, g1.layers(), g0)
    with pytest.raises(ShapeError):
        reproject(hist, g1, g0, out=torch.empty(1, 2, 8, 12))
    with pytest.raises(ShapeError):
        motion_from_depth(torch.ones(1, 8, 12), Camera.from_fov(50, 12, 8), Camera.from_fov(50, 12, 8))
    with pytest.raises(ShapeError):
        motion_from_depth(torch.ones(1, 1, 8, 12), Camera.from_fov(50, 13, 8), Camera.from_fov(50, 12, 8))
    with pytest.raises(DTypeError):
        motion_from_depth(torch.ones(1, 1, 8, 12, dtype=torch.int32), Camera.from_fov(50, 12, 8),
                          Camera.from_fov(50, 12, 8))


def test_device_mismatch_is_an_error():
    _, _, _, g0, g1 = _pair(w=12, h=8)
    from tctorch.core.errors import DeviceError
    with pytest.raises(DeviceError):
        fetch(torch.rand(1, 3, 8, 12, device="meta"), reprojection_taps(g1, g0))
    meta_prev = GBuffer(**{k: v.to("meta") for k, v in g0.layers().items()})
    with pytest.raises(DeviceError):
        reprojection_taps(g1, meta_prev)


def test_nan_motion_is_a_miss(path):
    _, _, _, g0, g1 = _pair(w=12, h=8)
    m = g1.motion.clone()
    m[0, 0, 2, 3] = float("nan")
    m[0, 1, 4, 5] = float("inf")
    r = reproject(torch.rand(1, 3, 8, 12), GBuffer(**{**g1.layers(), "motion": m}), g0)
    assert not r.valid[0, 0, 2, 3] and not r.valid[0, 0, 4, 5]
    assert torch.isfinite(r.values).all()


def test_module_equals_function():
    _, _, _, g0, g1 = _pair(w=12, h=8)
    hist = torch.rand(1, 3, 8, 12)
    s = ReprojectSettings(filter="nearest", depth_tolerance=0.02)
    mod = Reprojector(s)
    a, b = mod(hist, g1, g0), reproject(hist, g1, g0, s)
    assert torch.equal(a.values, b.values) and torch.equal(a.valid, b.valid)
    assert Reprojector(filter="nearest", depth_tolerance=0.02).settings == s
    with pytest.raises(SettingsError):
        Reprojector(bogus=1)


def test_native_equals_torch_on_random_scenes(isa):
    """The compiled kernels (each ISA variant) and the torch code agree: same mask, values to rounding."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    g = torch.Generator().manual_seed(11)
    for trial in range(3):
        _, _, _, g0, g1 = _pair(w=40, h=30, dtype=torch.float32 if trial else torch.float64)
        noise = (torch.rand(g1.motion.shape, generator=g) - 0.5).to(g1.motion.dtype) * trial
        cur = GBuffer(**{**g1.layers(), "motion": g1.motion + noise})
        hist = torch.rand(1, 4, 30, 40, generator=g).to(g1.motion.dtype)
        for s in (ReprojectSettings(), ReprojectSettings(filter="nearest"), ReprojectSettings(outside=False),
                  ReprojectSettings(depth_slope=0.0, occluder_weight=1.0)):
            old = set_native(True)
            a = reproject(hist, cur, g0, s)
            set_native(False)
            b = reproject(hist, cur, g0, s)
            set_native(old)
            assert torch.equal(a.valid, b.valid)
            assert torch.equal(a.taps.index, b.taps.index)
            assert_close(a.taps.weight, b.taps.weight)
            assert_close(a.values, b.values)


def test_native_slope_map_equals_torch_and_carries_hits(isa):
    """The compiled depth-slope map equals ``_depth_slope`` bit for bit (interior and border
    columns, chunk edges, non-finite depths, with and without ids); with ``hit`` its sign bit is
    set exactly at the misses and its magnitude is unchanged."""
    if not native_available():
        pytest.skip("native kernels unavailable")
    from tctorch.core import kernels as nat
    from tctorch.core.reproject import _depth_slope
    g = torch.Generator().manual_seed(5)
    for (b, h, w) in ((1, 1, 1), (1, 2, 2), (2, 3, 1), (1, 5, 130), (2, 7, 64), (1, 1, 65)):
        for dtype in (torch.float32, torch.float64):
            z = (torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) * 4 + 1).to(dtype)
            z[torch.rand(z.shape, generator=g) < 0.1] = float("inf")
            z[torch.rand(z.shape, generator=g) < 0.05] = float("nan")
            z[torch.rand(z.shape, generator=g) < 0.1] = 2.0  # ties: equal neighbours
            ids = torch.randint(0, 3, (b, 1, h, w), generator=g, dtype=torch.int32)
            hit = torch.rand(z.shape, generator=g) < 0.7
            for i in (None, ids):
                ref = 1.5 * _depth_slope(z, i)
                out = nat.slope_map(z, i, 1.5, torch.empty_like(z))
                assert torch.equal(out, ref)
                packed = nat.slope_map(z, i, 1.5, torch.empty_like(z), hit=hit)
                assert torch.equal(packed.abs(), ref) and torch.equal(packed.signbit(), ~hit)


def test_static_motion_scan_equals_max_abs(isa):
    """The compiled static-frame scan (stops at the first moving block) decides as
    ``max |motion| <= STATIC_MOTION_TOLERANCE`` does, wherever the moving or NaN value lies."""
    from tctorch.core.reproject import STATIC_MOTION_TOLERANCE, _max_abs, is_static
    tol = STATIC_MOTION_TOLERANCE
    for dtype in (torch.float32, torch.float64):
        for pos in (0, 1023, 1024, 5000, 2 * 60 * 50 - 1):
            for value in (0.0, tol, -tol, 2 * tol, -2 * tol, float("nan"), float("inf")):
                m = torch.full((1, 2, 60, 50), tol / 2, dtype=dtype)
                m.view(-1)[pos] = value
                assert is_static(m) == (_max_abs(m) <= tol), (dtype, pos, value)
        assert is_static(torch.zeros(1, 2, 60, 50, dtype=dtype).transpose(2, 3))  # non-contiguous: torch path


def test_identity_taps_kernel_equals_torch(isa):
    """A static frame's miss tests in one compiled pass (the taps kernel writing the valid plane alone)
    decide as the torch tests do, pixel for pixel: depths within and beyond the tolerance, equal depths,
    NaN / inf depths, turned normals, other ids, background in either frame, each test on or off, a batch
    of two, float32 and float64."""
    g = torch.Generator().manual_seed(11)
    b, h, w = 2, 13, 37  # rows not a multiple of any chunk
    for dtype in (torch.float32, torch.float64):
        z = (torch.rand(b, 1, h, w, generator=g, dtype=dtype) * 9 + 1)
        ratio = 1 + (torch.rand(b, 1, h, w, generator=g, dtype=dtype) - 0.5) * 0.05  # around the 1 % tolerance
        ze = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.2, z, z * ratio)
        ze.view(-1)[:3] = torch.tensor([float("nan"), float("inf"), -float("inf")], dtype=dtype)
        n = torch.nn.functional.normalize(torch.randn(b, 3, h, w, generator=g, dtype=dtype), dim=1)
        pn = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.2, -n, n)
        ids = torch.randint(0, 3, (b, 1, h, w), generator=g, dtype=torch.int32)
        pids = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.1, ids + 1, ids)
        hit, phit = (torch.rand(b, 1, h, w, generator=g) < 0.9 for _ in range(2))
        cur = GBuffer(hit=hit, depth=z, prev_depth=ze, normal=n, object_id=ids,
                      motion=torch.zeros(b, 2, h, w, dtype=dtype))
        prev = GBuffer(hit=phit, depth=z, normal=pn, object_id=pids)
        for kw in ({}, dict(normal=False), dict(depth=False, object_id=False), dict(background=False),
                   NO_TESTS):
            s = ReprojectSettings(**kw)
            got = reprojection_taps(cur, prev, s)
            old = set_native(False)
            want = reprojection_taps(cur, prev, s)
            set_native(old)
            assert got.identity and want.identity
            assert torch.equal(got.valid, want.valid), (dtype, kw)
            assert torch.equal(got.coords, want.coords)
            assert 0 < int(want.valid.sum()) < want.valid.numel() or kw == NO_TESTS

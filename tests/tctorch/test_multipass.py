"""Tests of tctorch.techniques.multipass (stereo, motion blur, depth of field via the reprojection cache) and
of the thin-lens helpers in tctorch.core.camera, on the exact analytic ray caster of tests/tctorch."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from tctorch import Camera, GBuffer
from tctorch.core.camera import thin_lens_offsets
from tctorch.core.errors import DTypeError, SettingsError, ShapeError
from tctorch.core.reproject import ReprojectSettings
from tctorch.techniques.multipass import (
    EYE_LAYER,
    MultipassSettings,
    brute_force,
    depth_of_field,
    error_image,
    hit_mask_image,
    lens_cameras,
    motion_blur,
    reuse_view,
    shade_view,
    shutter_times,
    stereo,
    stereo_camera,
)

from analytic import camera_at, default_scene
from conftest import assert_close

W, H = 48, 32
LIGHT = (-0.3, -1.0, -0.5)  # toward the light, y-down world of the analytic scene
BASELINE = 0.25  # world units between the eyes: a few pixels of disparity at the spheres
SMOOTH_TOL = 2e-3  # bilinear fetch of a shading with ~0.02/px gradient: second-order error per px
FOCUS = 6.0  # depth of the moving sphere: in focus


class SplitShader:
    """Lambert with a smooth procedural albedo (view-independent) + Blinn-Phong (view-dependent)."""

    layers = ("position", "normal", "object_id")

    def __init__(self, freq=0.6, shininess=24.0, specular=0.6, dtype=torch.float32):
        self.freq, self.shininess, self.specular = freq, shininess, specular
        self.light = torch.tensor(LIGHT, dtype=torch.float64)
        self.light = self.light / self.light.norm()
        self.calls = []

    def view_independent(self, rows, pix):
        self.calls.append(("vi", pix.shape[0]))
        p, n = rows["position"], rows["normal"]
        albedo = 0.5 + 0.3 * torch.sin(self.freq * p + torch.tensor([0.0, 1.0, 2.0], dtype=p.dtype))
        lam = (n * self.light.to(p.dtype)).sum(1, keepdim=True).clamp_min(0.0)
        return albedo * (0.2 + 0.8 * lam)

    def view_dependent(self, rows, pix):
        self.calls.append(("vd", pix.shape[0]))
        p, n, eye = rows["position"], rows["normal"], rows[EYE_LAYER]
        v = eye - p
        v = v / v.norm(dim=1, keepdim=True)
        h = v + self.light.to(p.dtype)
        h = h / h.norm(dim=1, keepdim=True)
        s = self.specular * (n * h).sum(1, keepdim=True).clamp_min(0.0) ** self.shininess
        return s.expand(-1, 3)

    def __call__(self, rows, pix):
        return self.view_independent(rows, pix) + self.view_dependent(rows, pix)


def per_object(rows, pix):
    """Constant per object: nearest and bilinear fetches are exact on it."""
    i = rows["object_id"].to(rows["position"].dtype)
    return torch.cat((0.1 + 0.2 * i, 1.0 - 0.15 * i, 0.5 + 0.0 * i), 1)


def _scene(moving=True):
    return default_scene(moving=moving)


def _cams(baseline=BASELINE, w=W, h=H):
    left = camera_at((0, -1, 0), (0, 0, 8), w, h)
    return left, stereo_camera(left, baseline)


def _eyes(baseline=BASELINE, dtype=torch.float32, w=W, h=H, with_motion=True):
    sc = _scene(moving=False)
    cl, cr = _cams(baseline, w, h)
    gl = sc.render(cl, 0.0, prev=(cl, 0.0), dtype=dtype)
    gr = sc.render(cr, 0.0, prev=(cl, 0.0), dtype=dtype)
    if not with_motion:
        gr = replace(gr, motion=None, prev_depth=None)
    return sc, cl, cr, gl, gr


# ------------------------------------------------------------------------------ thin lens, schedules
def test_thin_lens_offsets_cover_the_disc():
    o = thin_lens_offsets(20, 0.3)
    assert o.shape == (20, 2) and o.dtype == torch.float64
    r = o.norm(dim=1)
    assert float(r.max()) <= 0.3 and float(r.min()) > 0
    assert float(o.mean(0).norm()) < 0.05  # balanced around the centre
    assert torch.equal(thin_lens_offsets(5, 0.0), torch.zeros(5, 2, dtype=torch.float64))
    for bad in (0, -1, 2.5, True):
        with pytest.raises(SettingsError):
            thin_lens_offsets(bad, 0.1)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(SettingsError):
            thin_lens_offsets(4, bad)


def test_with_lens_offset_keeps_the_focus_plane():
    cam = camera_at((0.3, -1, 0.2), (0, 0, 8), W, H)
    cams = cam.with_lens_offset(thin_lens_offsets(7, 0.4), FOCUS)
    assert len(cams) == 7
    # a point at depth FOCUS in the centre view projects to the same pixel through every sample
    xy = torch.tensor([[[10.5, 7.5], [30.0, 20.0]]], dtype=torch.float64)
    pv = cam.pixel_to_view(xy, torch.full((1, 2), FOCUS, dtype=torch.float64))
    pw = (cam.world_from_view[0, :3, :3] @ pv[0].T).T + cam.world_from_view[0, :3, 3]
    q, _ = cams.world_to_pixel(pw[None].expand(7, -1, -1))
    assert_close(q, xy.expand(7, -1, -1), scale=1e3)
    # a point off the focus plane spreads over a circle of confusion
    pv2 = cam.pixel_to_view(xy, torch.full((1, 2), 2.0 * FOCUS, dtype=torch.float64))
    pw2 = (cam.world_from_view[0, :3, :3] @ pv2[0].T).T + cam.world_from_view[0, :3, 3]
    q2, _ = cams.world_to_pixel(pw2[None].expand(7, -1, -1))
    assert float((q2 - xy).norm(dim=-1).max()) > 0.5
    # eyes move on the lens plane, orientation unchanged
    d = cams.position - cam.position
    assert_close((d @ cam.view_from_world[0, 2, :3]).abs().max(), 0.0, dtype=torch.float64, scale=1e3)
    assert torch.equal(cams.view_from_world[:, :3, :3], cam.view_from_world[:, :3, :3].expand(7, -1, -1))


def test_with_lens_offset_identity_and_errors():
    cam = camera_at((0, -1, 0), (0, 0, 8), W, H)
    same = cam.with_lens_offset((0.0, 0.0), FOCUS)
    assert torch.equal(same.intrinsics, cam.intrinsics) and torch.equal(same.view_from_world, cam.view_from_world)
    par = cam.with_lens_offset((0.5, 0.0), math.inf)
    assert torch.equal(par.intrinsics, cam.intrinsics)  # no shear: a parallel translation
    assert_close(par.position - cam.position, 0.5 * cam.world_from_view[:, :3, 0], dtype=torch.float64)
    with pytest.raises(SettingsError):
        cam.with_lens_offset((0.1, 0.0), 0.0)
    with pytest.raises(ShapeError):
        Camera.stack([cam, cam]).with_lens_offset(torch.zeros(3, 2), FOCUS)
    ortho = Camera.orthographic_from_extent(2.0, W, H)
    with pytest.raises(SettingsError):
        ortho.with_lens_offset((0.1, 0.0), FOCUS)


def test_schedules():
    assert shutter_times(3, 2.0, 0.3) == pytest.approx([1.9, 2.0, 2.1])
    assert shutter_times(6, 1.0, 0.0) == [1.0] * 6
    with pytest.raises(SettingsError):
        shutter_times(0, 1.0, 0.1)
    with pytest.raises(SettingsError):
        shutter_times(3, 1.0, -0.1)
    cam = camera_at((0, -1, 0), (0, 0, 8), W, H)
    cams = lens_cameras(cam, 9, 0.2, FOCUS)
    assert len(cams) == 9 and all(len(c) == 1 for c in cams)
    with pytest.raises(DTypeError):
        lens_cameras("cam", 4, 0.1, FOCUS)
    right = stereo_camera(cam, 0.1)
    assert_close((right.position - cam.position).norm(), 0.1, dtype=torch.float64)
    with pytest.raises(SettingsError):
        stereo_camera(cam, float("nan"))


# ------------------------------------------------------------------------------ shade_view
def test_shade_view_background_and_rows():
    sc, cl, _, gl, _ = _eyes()
    seen = {}

    def shader(rows, pix):
        seen.update(rows)
        seen["pix"] = pix
        return rows["depth"].expand(-1, 3)

    s = MultipassSettings(background=0.25, layers=("depth",))
    img = shade_view(shader, gl, cl, s)
    fg = gl.hit.expand(-1, 3, -1, -1)
    assert torch.equal(img[fg], gl.depth.expand(-1, 3, -1, -1)[fg])
    assert (img[~fg] == 0.25).all()
    assert set(seen) == {"depth", EYE_LAYER, "pix"}
    assert seen["pix"].shape[0] == int(gl.hit.sum())
    assert_close(seen[EYE_LAYER], cl.position.to(torch.float32).expand(seen["pix"].shape[0], 3))


# ------------------------------------------------------------------------------ the zero cases
@pytest.mark.parametrize("mode", ["full", "split"])
@pytest.mark.parametrize("with_motion", [True, False])
def test_zero_baseline_is_exactly_the_single_view(mode, with_motion):
    sh = SplitShader()
    _, cl, cr, gl, gr = _eyes(baseline=0.0, with_motion=with_motion)
    r = stereo(sh, gl, gr, cl, cr, MultipassSettings(mode=mode))
    assert torch.equal(r.right, r.left)
    assert torch.equal(r.left, shade_view(sh, gl, cl))
    assert r.hit_rate == 1.0 and not r.reshaded.any()


@pytest.mark.parametrize("filt", ["nearest", "bilinear"])
def test_zero_shutter_is_exactly_the_single_view(filt):
    sc = _scene(moving=True)
    cam = camera_at((0, -1, 0), (0, 0, 8), W, H)
    t = 1.0
    mid = sc.render(cam, t, prev=(cam, t))
    times = shutter_times(6, t, 0.0)
    samples = [sc.render(cam, ti, prev=(cam, t)) for ti in times]
    sh = SplitShader()
    s = MultipassSettings(reproject=ReprojectSettings(filter=filt))
    r = motion_blur(sh, mid, cam, samples, [cam] * 6, s)
    assert torch.equal(r.image, shade_view(sh, mid, cam))
    assert r.hit_rate == 1.0 and r.shaded_pixels == int(mid.hit.sum())
    bf = brute_force(sh, samples, [cam] * 6)
    assert torch.equal(bf.image, r.image)


def test_zero_aperture_is_exactly_the_single_view():
    sc = _scene(moving=False)
    cam = camera_at((0, -1, 0), (0, 0, 8), W, H)
    cams = lens_cameras(cam, 4, 0.0, FOCUS)
    centre = sc.render(cam, 0.0)
    samples = [sc.render(c, 0.0) for c in cams]  # no motion: camera-only motion from depth
    sh = SplitShader()
    r = depth_of_field(sh, centre, cam, samples, cams)
    assert torch.equal(r.image, shade_view(sh, centre, cam))
    assert r.hit_rate == 1.0


# ------------------------------------------------------------------------------ misses = disocclusion
@pytest.mark.parametrize("with_motion", [True, False])
def test_stereo_miss_mask_is_the_disocclusion(with_motion):
    """Right-eye misses vs ground truth: right-view surface points traced from the left eye."""
    sc, cl, cr, gl, gr = _eyes(with_motion=with_motion, w=96, h=64)
    x, _, _, oid, hit = sc.world_points(cr, 0.0)
    seen = sc.visible_at(x, oid, cl, 0.0) & hit
    dis = hit & ~seen
    r = stereo(per_object, gl, gr, cl, cr, MultipassSettings(layers=("object_id", "position")))
    miss = (gr.hit & ~r.valid)[:, 0]
    assert int(dis.sum()) > 30  # the pair really disoccludes something
    assert (miss & dis).sum() >= 0.99 * dis.sum()
    assert (miss & seen).sum() < 0.01 * seen.sum()
    assert torch.equal(r.reshaded, gr.hit & ~r.valid)
    assert 0.8 < r.hit_rate < 1.0


def test_motion_blur_misses_follow_object_motion():
    """Per-object motion: the moving sphere's trail is missed, static geometry behind it reprojects."""
    sc = _scene(moving=True)
    cam = camera_at((0, -1, 0), (0, 0, 8), 96, 64)
    t, shutter = 1.0, 1.5
    mid = sc.render(cam, t, prev=(cam, t))
    for ti in shutter_times(3, t, shutter):
        g = sc.render(cam, ti, prev=(cam, t))
        x, _, _, oid, hit = sc.world_points(cam, ti)
        seen = sc.visible_at(sc.previous_points(x, oid, ti, t), oid, cam, t) & hit
        r = reuse_view(per_object, g, cam, mid, cam, shade_view(per_object, mid, cam,
                                                                 MultipassSettings(layers=("object_id", "position"))),
                       MultipassSettings(layers=("object_id", "position")))
        miss = (g.hit & ~r.valid)[:, 0]
        dis = hit & ~seen
        assert (miss & dis).sum() >= 0.99 * dis.sum()
        assert (miss & seen).sum() < 0.01 * seen.sum()
        if ti != t:
            assert dis.sum() > 10


# ------------------------------------------------------------------------------ cached == brute force
def test_view_independent_nearest_exact_on_hits():
    """Per-object constant shading, nearest fetch: the cached right eye equals brute force on every hit."""
    _, cl, cr, gl, gr = _eyes()
    s = MultipassSettings(reproject=ReprojectSettings(filter="nearest"), layers=("object_id", "position"))
    r = stereo(per_object, gl, gr, cl, cr, s)
    ref = shade_view(per_object, gr, cr, s)
    assert torch.equal(r.right, ref)  # hits fetched exactly, misses reshaded


def inverse_depth_shader(camera):
    """``1 / z`` of the world point in ``camera``'s view: affine in that camera's pixel coordinates
    on every plane, so a bilinear fetch from ``camera``'s image reproduces it exactly there."""
    m = camera.view_from_world[0]

    def shader(rows, pix):
        p = rows["position"].to(torch.float64)
        z = p @ m[2, :3] + m[2, 3]
        return (torch.stack((1.0 / z, 2.0 / z, 0.5 + 0.0 * z), 1)).to(rows["position"].dtype)
    return shader


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_view_independent_bilinear_exact_where_affine(dtype):
    """Bilinear fetch: cached == brute force at every hit on the planes, where the shading (1/z
    of the left view) is affine in the left image; on the small spheres and elsewhere only close."""
    _, cl, cr, gl, gr = _eyes(dtype=dtype)
    sh = inverse_depth_shader(cl)
    s = MultipassSettings(layers=("position",))
    r = stereo(sh, gl, gr, cl, cr, s)
    ref = shade_view(sh, gr, cr, s)
    assert r.right.dtype == dtype
    planes = r.valid & (gr.object_id <= 1)
    assert planes.sum() > 0.8 * gr.hit.sum()
    m = planes.expand_as(ref)
    assert_close(r.right[m], ref[m], scale=100)  # rounding of 1/z in float32, times 4 taps
    miss = ~r.valid.expand_as(ref)
    assert torch.equal(r.right[miss], ref[miss])  # misses are reshaded: brute force itself
    # a smooth procedural shading: close on average (bilinear resampling blur only)
    sm = SplitShader(specular=0.0, freq=0.2)
    e = (stereo(sm.view_independent, gl, gr, cl, cr).right - shade_view(sm.view_independent, gr, cr)).abs()
    assert e[r.valid.expand_as(e)].mean() < 1e-3


def test_split_mode_fixes_the_view_dependent_error():
    sh = SplitShader(specular=0.8, shininess=8.0)
    _, cl, cr, gl, gr = _eyes(baseline=1.0)
    ref = shade_view(sh, gr, cr)
    full = stereo(sh, gl, gr, cl, cr, MultipassSettings(mode="full"))
    split = stereo(sh, gl, gr, cl, cr, MultipassSettings(mode="split"))
    assert torch.equal(full.valid, split.valid)
    hits = split.valid.expand_as(ref)
    # split = cached view-independent part + the view-dependent part of the right eye itself
    vi = stereo(sh.view_independent, gl, gr, cl, cr).right
    vd = shade_view(sh.view_dependent, gr, cr)
    assert_close(split.right, vi + vd, scale=10)
    # so its error is the resampling error of the diffuse part only; full mode keeps the left
    # eye's highlights and errs much more
    e_split = (split.right - ref)[hits].abs().mean()
    e_full = (full.right - ref)[hits].abs().mean()
    assert e_split < 0.25 * e_full
    assert_close(split.left, shade_view(sh, gl, cl), scale=10)
    # split shades: vi on the left eye's foreground + the misses, vd on both eyes' foreground
    sh.calls.clear()
    stereo(sh, gl, gr, cl, cr, MultipassSettings(mode="split"))
    vi = sum(n for k, n in sh.calls if k == "vi")
    vd = sum(n for k, n in sh.calls if k == "vd")
    assert vi == int(gl.hit.sum()) + int(split.reshaded.sum())
    assert vd == int(gl.hit.sum()) + int(gr.hit.sum())


def test_shader_called_only_on_misses():
    sh = SplitShader()
    _, cl, cr, gl, gr = _eyes()
    sh.calls.clear()
    r = stereo(sh.view_independent, gl, gr, cl, cr)
    assert [n for _, n in sh.calls] == [int(gl.hit.sum()), int(r.reshaded.sum())]


def _interior(object_id, radius=2):
    """``(B, 1, H, W)`` bool: the ``(2 radius + 1)^2`` neighbourhood lies inside the image on one
    object, so all four bilinear taps of a sub-pixel-disparity fetch are on that object (partial
    taps are renormalised and reproduce an affine shading only approximately)."""
    import torch.nn.functional as F
    o = object_id.double()
    k = 2 * radius + 1
    hi = F.max_pool2d(F.pad(o, (radius,) * 4, value=1e9), k, 1)
    lo = -F.max_pool2d(F.pad(-o, (radius,) * 4, value=1e9), k, 1)
    return hi == lo


def _check_blend(cached, bf, samples, source_cam, run):
    """Exact on the planes wherever every sub-view hits there (affine 1/z shading), close elsewhere."""
    planes = torch.stack([r & _interior(g.object_id) & (g.object_id <= 1)
                          for r, g in zip(cached.valid, samples)]).all(0)
    assert planes.sum() > 0.5 * samples[0].hit.sum()
    sh = inverse_depth_shader(source_cam)
    s = MultipassSettings(layers=("position",))
    c1, b1 = run(sh, s)
    m = planes.expand_as(c1.image)
    assert_close(c1.image[m], b1.image[m], scale=100)
    assert (cached.image - bf.image).abs().mean() < 2e-3


def test_one_shader_call_for_all_sub_views():
    """The misses of all N sub-views are shaded in one call (the shader's per-call cost once)."""
    sc = _scene(moving=True)
    cam = camera_at((0, -1, 0), (0, 0, 8), W, H)
    mid = sc.render(cam, 1.0, prev=(cam, 1.0))
    times = shutter_times(5, 1.0, 1.0)
    samples = [sc.render(cam, t, prev=(cam, 1.0)) for t in times]
    sh = SplitShader()
    r = motion_blur(sh.view_independent, mid, cam, samples, [cam] * 5)
    assert [n for _, n in sh.calls] == [int(mid.hit.sum()), int(r.reshaded.sum())]
    sh.calls.clear()
    r = motion_blur(sh, mid, cam, samples, [cam] * 5, MultipassSettings(mode="split"))
    assert [k for k, _ in sh.calls] == ["vi", "vi", "vd"]
    assert sh.calls[2][1] == sum(int(g.hit.sum()) for g in samples)
    sh.calls.clear()
    brute_force(sh.view_independent, samples, [cam] * 5)
    assert [n for _, n in sh.calls] == [sum(int(g.hit.sum()) for g in samples)]


def test_motion_blur_cached_vs_brute_force():
    sc = _scene(moving=True)
    cam = camera_at((0, -1, 0), (0, 0, 8), W, H)
    t = 1.0
    times = shutter_times(4, t, 0.8)
    cams = [camera_at((0.1 * (ti - t), -1, 0), (0, 0, 8), W, H) for ti in times]  # camera moves too
    mid = sc.render(cam, t, prev=(cam, t))
    samples = [sc.render(c, ti, prev=(cam, t)) for c, ti in zip(cams, times)]
    sh = SplitShader(specular=0.0, freq=0.2)

    def run(shader, s=None):
        return motion_blur(shader, mid, cam, samples, cams, s), brute_force(shader, samples, cams, s)

    cached, bf = run(sh)
    assert cached.valid.shape == (4, 1, 1, H, W)
    _check_blend(cached, bf, samples, cam, run)
    assert cached.shaded_pixels < 0.5 * bf.shaded_pixels
    assert bf.shaded_pixels == sum(int(g.hit.sum()) for g in samples)
    assert 0.8 < cached.hit_rate < 1.0 and bf.hit_rate == 0.0
    # the moving sphere really moved between the time samples
    assert not torch.equal(samples[0].object_id, samples[-1].object_id)


def test_depth_of_field_cached_vs_brute_force():
    sc = _scene(moving=False)
    cam = camera_at((0, -1, 0), (0, 0, 8), W, H)
    cams = lens_cameras(cam, 5, 0.15, FOCUS)
    centre = sc.render(cam, 0.0)
    samples = [sc.render(c, 0.0, prev=(cam, 0.0)) for c in cams]
    sh = SplitShader(specular=0.0, freq=0.2)

    def run(shader, s=None):
        return depth_of_field(shader, centre, cam, samples, cams, s), brute_force(shader, samples, cams, s)

    cached, bf = run(sh)
    _check_blend(cached, bf, samples, cam, run)
    # and the blur is real: the image differs from the pinhole view off the focus plane
    assert (bf.image - shade_view(sh, centre, cam)).abs().max() > 0.02


# ------------------------------------------------------------------------------ batches, layout, grads
def test_batch_of_two_equals_two_calls():
    sh = SplitShader()
    _, cl, cr, gl, gr = _eyes()
    _, cl2, cr2, gl2, gr2 = _eyes(baseline=0.5)
    r1 = stereo(sh, gl, gr, cl, cr, MultipassSettings(mode="split"))
    r2 = stereo(sh, gl2, gr2, cl2, cr2, MultipassSettings(mode="split"))
    rb = stereo(sh, GBuffer.cat([gl, gl2]), GBuffer.cat([gr, gr2]), Camera.stack([cl, cl2]),
                Camera.stack([cr, cr2]), MultipassSettings(mode="split"))
    assert_close(rb.right, torch.cat([r1.right, r2.right]))
    assert torch.equal(rb.valid, torch.cat([r1.valid, r2.valid]))


def test_non_contiguous_layers():
    sh = SplitShader()
    _, cl, cr, gl, gr = _eyes()

    def nc(g):
        return GBuffer(**{k: v.transpose(2, 3).contiguous().transpose(2, 3) if v.dim() == 4 else v
                          for k, v in g.items()})

    a = stereo(sh, gl, gr, cl, cr, MultipassSettings(mode="split"))
    b = stereo(sh, nc(gl), nc(gr), cl, cr, MultipassSettings(mode="split"))
    assert not nc(gl).normal.is_contiguous()
    assert_close(b.right, a.right)


def test_gradcheck_through_the_cache():
    """Gradients flow to shader parameters through both the fetched and the reshaded pixels."""
    _, cl, cr, gl, gr = _eyes(dtype=torch.float64, w=12, h=8)

    def run(gain):
        def shader(rows, pix):
            return rows["position"] * gain + rows["normal"] * gain ** 2
        return stereo(shader, gl, gr, cl, cr, MultipassSettings(layers=("position", "normal"))).right

    g = torch.tensor([0.7], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(run, (g,))


# ------------------------------------------------------------------------------ pictures
def test_error_and_mask_images():
    a = torch.zeros(2, 3, 4, 5)
    b = a.clone()
    b[0, :, 1, 2] = 0.05
    b[1, :, 0, 0] = 1.0
    e = error_image(a, b)
    assert e.shape == (2, 1, 4, 5)
    assert_close(e[0, 0, 1, 2], 0.05 * 8)
    assert e[1, 0, 0, 0] == 1.0 and e.sum() == pytest.approx(1.4)
    valid = torch.zeros(1, 1, 2, 2, dtype=torch.bool)
    valid[0, 0, 0, 0] = True
    hit = torch.ones(1, 1, 2, 2, dtype=torch.bool)
    hit[0, 0, 1, 1] = False
    m = hit_mask_image(valid, hit)
    assert m[0, :, 0, 0].tolist() == [0.0, 1.0, 0.0]
    assert m[0, :, 0, 1].tolist() == [1.0, 0.0, 0.0]
    assert m[0, :, 1, 1].tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ShapeError):
        error_image(a, b[:1])
    with pytest.raises(DTypeError):
        hit_mask_image(valid.float(), hit)


# ------------------------------------------------------------------------------ bad input
def test_bad_input():
    sh = SplitShader()
    sc, cl, cr, gl, gr = _eyes()
    small = sc.render(camera_at((0, -1, 0), (0, 0, 8), 24, 16), 0.0)
    small_cam = camera_at((0, -1, 0), (0, 0, 8), 24, 16)
    with pytest.raises(ShapeError):  # views of different sizes
        stereo(sh, gl, small, cl, small_cam)
    with pytest.raises(ShapeError):  # camera size vs G-buffer size
        stereo(sh, gl, gr, cl, small_cam)
    with pytest.raises(ShapeError):  # batch mismatch
        stereo(sh, GBuffer.cat([gl, gl]), gr, Camera.stack([cl, cl]), cr)
    with pytest.raises(DTypeError):  # dtype mismatch between views
        stereo(sh, gl, gr.to(dtype=torch.float64), cl, cr)
    with pytest.raises(SettingsError):  # N = 0 samples
        motion_blur(sh, gl, cl, [], [])
    with pytest.raises(SettingsError):
        depth_of_field(sh, gl, cl, [], [])
    with pytest.raises(SettingsError):
        brute_force(sh, [], [])
    with pytest.raises(ShapeError):  # cameras vs samples
        motion_blur(sh, gl, cl, [gr, gr], [cr])
    with pytest.raises(DTypeError):
        motion_blur(sh, gl, cl, gr, [cr])
    with pytest.raises(DTypeError):
        stereo("not a shader", gl, gr, cl, cr)
    with pytest.raises(SettingsError):  # split mode needs the two parts
        stereo(sh.view_independent, gl, gr, cl, cr, MultipassSettings(mode="split"))
    with pytest.raises(DTypeError):
        stereo(sh, gl, gr, cl, cr, settings={"mode": "full"})
    with pytest.raises(SettingsError):
        MultipassSettings(mode="both")
    with pytest.raises(SettingsError):
        MultipassSettings(channels=0)
    with pytest.raises(SettingsError):
        MultipassSettings(background=float("nan"))
    with pytest.raises(SettingsError):  # a layer the G-buffer lacks
        stereo(sh, gl, gr, cl, cr, MultipassSettings(layers=("albedo",)))
    with pytest.raises(SettingsError):  # motion without prev_depth
        stereo(sh, gl, replace(gr, prev_depth=None), cl, cr)
    with pytest.raises(ShapeError):  # the shader returns the wrong channel count
        stereo(lambda r, p: r["position"][:, :2], gl, gr, cl, cr)
    with pytest.raises(ShapeError):
        reuse_view(sh, gr, cr, gl, cl, torch.zeros(1, 3, 5, 5))
    with pytest.raises(DTypeError):
        stereo(sh, gl, gr, cl, "camera")


def test_empty_batch_and_non_finite_motion():
    """B = 0 gives empty images (hit rate 1: nothing to miss); NaN/Inf motion is a miss, reshaded."""
    sh = SplitShader()
    _, cl, cr, gl, gr = _eyes()
    r = stereo(sh, gl[0:0], gr[0:0], cl, cr)
    assert r.right.shape == (0, 3, H, W) and r.hit_rate == 1.0
    m = motion_blur(sh, gl[0:0], cl, [gr[0:0]] * 3, [cr] * 3)
    assert m.image.shape == (0, 3, H, W) and m.valid.shape == (3, 0, 1, H, W)
    assert brute_force(sh, [gr[0:0]] * 2, [cr] * 2).image.shape == (0, 3, H, W)
    motion = gr.motion.clone()
    motion[0, 0, 5, 5] = float("nan")
    motion[0, 1, 6, 7] = float("inf")
    bad = replace(gr, motion=motion)
    rb = stereo(sh, gl, bad, cl, cr)
    assert torch.isfinite(rb.right).all()
    assert not rb.valid[0, 0, 5, 5] and not rb.valid[0, 0, 6, 7]
    assert_close(rb.right[0, :, 5, 5], shade_view(sh, gr, cr)[0, :, 5, 5])

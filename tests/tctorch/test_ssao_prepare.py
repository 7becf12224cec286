"""SSAO's compiled frame preparation (tctorch/core/csrc/prepare_body.h): every SSAOFrame field is the torch
path's bits, for every ISA variant, float32 / float64 depth, B = 1 and 2 (different hit counts: padding),
given and estimated normals, perspective (jittered) and orthographic cameras, background-only and all-hit
images, NaN / infinite normals; the torch path, restated as fixed-order elementwise chains, agrees with
the old formulation (bmm, linalg.solve, sums over dim 0) within rounding; ssao() and TemporalSSAO are
unchanged by the kernels."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from test_ssao import _one_thread  # noqa: F401 (an autouse fixture)
from test_tssao import Feed
from test_tssao_kernels import _built, _scene  # noqa: F401 (_built: an autouse fixture)

from tctorch import Camera
from tctorch.core import kernels
from tctorch.core.camera import look_at, orthonormal_basis
from tctorch.techniques import ssao as ssao_module
from tctorch.techniques.ssao import (
    SSAOFrame,
    _face_eye,
    compact_rows,
    pixel_from_view,
    prepare_frame,
    rotation_angles,
    ssao,
    view_normals,
)
from tctorch.techniques.tssao import TemporalSSAO

from analytic import camera_at

W, H = 32, 24
TENSOR_FIELDS = [f.name for f in dataclasses.fields(SSAOFrame) if f.name not in ("camera", "height", "width")]


def _camera(b: int, orthographic: bool) -> Camera:
    if orthographic:
        cams = [Camera.orthographic_from_extent(5.0, W, H, look_at((o, -1.5, 8.0), (o, 0.5, 11.5), (0, -1, 0)),
                                                jitter=(0.1, 0.2)) for o in (0.0, 0.3)[:b]]
    else:
        cams = [camera_at((0.0, -1.5, 8.0), (0.0, 0.5, 11.5), width=W, height=H, jitter=(0.2, -0.3)),
                camera_at((0.3, -1.2, 8.0), (0.1, 0.5, 11.5), width=W, height=H, jitter=(-0.4, 0.1))][:b]
    return cams[0] if b == 1 else Camera.stack(cams)


def _inputs(b: int, orthographic: bool, dtype, hole: bool = True):
    """``(depth, camera, normal)``: the analytic scene; ``hole``: a patch of background in the first view (so
    that B = 2 has two hit counts) besides the sky the cameras see."""
    cam = _camera(b, orthographic)
    gb = _scene().render(cam, 0.0, dtype=dtype)
    depth, normal = gb.depth.clone(), gb.normal.clone()
    if hole:
        depth[0, 0, 3:7, 5:11] = math.inf
    return depth, cam, normal


def _both(depth, cam, normal, tile=4):
    """The frame by the torch path and by the kernel (with the number of kernel calls)."""
    old = kernels.set_enabled(False)
    try:
        ref = prepare_frame(depth, cam, normal, tile)
    finally:
        kernels.set_enabled(old)
    calls = []
    real = kernels.ssao_prepare_frame

    def spy(*a, **k):
        calls.append(1)
        return real(*a, **k)

    kernels.ssao_prepare_frame = spy
    try:
        got = prepare_frame(depth, cam, normal, tile)
    finally:
        kernels.ssao_prepare_frame = real
    return ref, got, len(calls)


def _assert_same(ref: SSAOFrame, got: SSAOFrame, nan_ok: bool = False):
    assert (ref.height, ref.width) == (got.height, got.width)
    for name in TENSOR_FIELDS + ["planes_interleaved"]:
        x, y = getattr(ref, name), getattr(got, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        if nan_ok:  # NaN where the torch path has NaN, the same bits elsewhere
            assert torch.equal(torch.isnan(x), torch.isnan(y)), name
            x, y = torch.nan_to_num(x, nan=0.0), torch.nan_to_num(y, nan=0.0)
        assert torch.equal(x, y), name


CASES = [(1, False, True), (2, False, True), (1, True, True), (2, True, True), (2, False, False), (2, True, False)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", range(len(CASES)))
def test_compiled_frame_is_the_torch_frame(isa, dtype, case):
    """Every field equal (torch.equal) to the torch path's: B = 1 / 2 with different hit counts (padding),
    perspective and orthographic jittered cameras, given (world) and estimated normals."""
    b, ortho, given = CASES[case]
    depth, cam, normal = _inputs(b, ortho, dtype)
    ref, got, calls = _both(depth, cam, normal if given else None)
    assert calls == 1
    assert got.points.dtype == dtype and bool(got.valid.any())
    if b == 2:
        counts = got.valid.sum(1)
        assert int(counts[0]) < int(counts[1])  # the hole: padding in the first row
    _assert_same(ref, got)


@pytest.mark.parametrize("tile", [1, 3, 4])
def test_tile_sizes(tile):
    depth, cam, normal = _inputs(2, False, torch.float32)
    ref, got, calls = _both(depth, cam, normal, tile)
    assert calls == 1
    _assert_same(ref, got)


def test_half_depth_computes_in_float32():
    depth, cam, normal = _inputs(1, False, torch.float32)
    ref, got, calls = _both(depth.half(), cam, normal.double())
    assert calls == 1 and got.points.dtype == torch.float32
    _assert_same(ref, got)


@pytest.mark.parametrize("ortho", [False, True])
@pytest.mark.parametrize("kind", ["background", "all_hit"])
def test_background_only_and_all_hit(kind, ortho):
    """No hit pixel (N = 0: empty lists, zero planes) and every pixel hit (no background at all)."""
    cam = _camera(2, ortho)
    if kind == "background":
        depth = torch.full((2, 1, H, W), math.inf)
    else:
        depth = 5.0 + torch.rand(2, 1, H, W, generator=torch.Generator().manual_seed(0))
    normal = torch.nn.functional.normalize(torch.randn(2, 3, H, W, generator=torch.Generator().manual_seed(1)), dim=1)
    for nrm in (normal, None):
        ref, got, calls = _both(depth, cam, nrm)
        assert calls == 1
        _assert_same(ref, got)
        if kind == "background":
            assert got.index.shape == (2, 0) and float(got.planes.abs().max()) == 0.0
        else:
            assert bool(got.valid.all())


@pytest.mark.parametrize("ortho", [False, True])
def test_bad_normals(isa, ortho):
    """NaN, +-inf, zero and huge world normals at single pixels: the kernel gives the torch path's result
    (nan_to_num, then the fallback toward the eye where the length is degenerate; NaN only where the
    torch path makes one), and every other pixel's entries stay finite."""
    depth, cam, normal = _inputs(2, ortho, torch.float32)
    hit = torch.isfinite(depth[:, 0])
    pix = [tuple(p) for p in hit.nonzero()[:: max(1, int(hit.sum()) // 7)][:6].tolist()]
    vals = [(math.nan, 0.0, 0.0), (math.inf, 0.0, 0.0), (0.0, 0.0, 0.0), (-math.inf, math.inf, 1.0),
            (math.nan, math.nan, math.nan), (3e38, 3e38, 3e38)]
    for (bb, i, j), v in zip(pix, vals):
        normal[bb, :, i, j] = torch.tensor(v)
    ref, got, calls = _both(depth, cam, normal)
    assert calls == 1
    _assert_same(ref, got, nan_ok=True)
    flat = [(bb, i * W + j) for bb, i, j in pix]
    other = got.valid.clone()
    for bb, q in flat:
        other[bb] &= got.index[bb] != q
    for name in ("points", "basis", "hpoints", "hbasis"):
        assert bool(torch.isfinite(getattr(got, name)[..., other]).all()), name
    # the planes of the other hit pixels are finite too
    pl = got.planes.reshape(4, 2, H + 2, W + 2)[:, :, 1:-1, 1:-1]
    mask = hit.clone()
    for bb, i, j in pix:
        mask[bb, i, j] = False
    assert bool(torch.isfinite(pl[:, mask]).all())


def test_falls_back_to_torch(monkeypatch):
    """Kernels switched off: the torch path (no kernel call), the same frame."""
    depth, cam, normal = _inputs(1, False, torch.float32)
    calls = []
    real = kernels.ssao_prepare_points
    monkeypatch.setattr(kernels, "ssao_prepare_points", lambda *a, **k: calls.append(1) or real(*a, **k))
    base = prepare_frame(depth, cam, normal)
    assert calls == [1]
    old = kernels.set_enabled(False)
    try:
        off = prepare_frame(depth, cam, normal)
    finally:
        kernels.set_enabled(old)
    assert calls == [1]
    _assert_same(base, off)


def test_bad_input_raises():
    depth, cam, normal = _inputs(1, False, torch.float32)
    from tctorch.core.errors import NonFiniteError, SettingsError, ShapeError
    with pytest.raises(ShapeError):
        prepare_frame(depth, cam, normal[:, :2])
    bad = depth.clone()
    bad[0, 0, 0, 0] = math.nan
    with pytest.raises(NonFiniteError):
        prepare_frame(bad, cam, normal)
    with pytest.raises(SettingsError):
        prepare_frame(depth, cam, normal, tile=0)


# --------------------------------------------------------------------------- the old formulation
def _old_prepare_frame(depth, camera, normal=None, tile=4):
    """prepare_frame as it was before the restatement (bmm, linalg.solve, sums over dim 0, torch's cos /
    sin over the whole list): the obviously-correct reference of the restated torch path."""
    b, _, h, w = depth.shape
    camera = ssao_module.check_camera(camera, {"B": b, "H": h, "W": w})
    cdt = ssao_module._compute_dtype(depth.dtype)
    z_img = depth[:, 0].to(cdt)
    hit = torch.isfinite(z_img)
    index, valid = compact_rows(hit.reshape(b, h * w))
    bidx = torch.arange(b)[:, None]
    z = torch.where(valid, torch.gather(z_img.reshape(b, -1), 1, index), 1.0)
    row = torch.div(index, w, rounding_mode="floor")
    col = index - row * w
    xy = torch.stack((col.to(cdt) + 0.5, row.to(cdt) + 0.5), -1) + camera.jitter.to(cdt)[:, None, :]
    p = camera.pixel_to_view(xy, z).permute(2, 0, 1)

    def face_eye(n):
        toward = -p
        if camera.orthographic:
            toward = torch.zeros_like(p)
            toward[2] = -1.0
        n = torch.where((n * toward).sum(0) < 0, -n, n)
        ln = (n * n).sum(0)
        fallback = toward / torch.linalg.vector_norm(toward, dim=0)
        return torch.where(ln > ssao_module.NORMAL_EPS, n / torch.sqrt(ln.clamp(min=1e-30)), fallback)

    if normal is None:
        nrm = view_normals(depth, camera).reshape(b, h * w, 3)[bidx, index].permute(2, 0, 1)
    else:
        nw = torch.gather(normal.reshape(b, 3, -1).to(cdt), 2, index[:, None].expand(b, 3, -1))
        rot = camera.view_from_world[:, :3, :3].to(cdt)
        nrm = face_eye(torch.bmm(rot, torch.nan_to_num(nw)).permute(1, 0, 2))
    a, t = pixel_from_view(camera, cdt)
    m = torch.linalg.solve(a.transpose(1, 2), nrm.permute(1, 0, 2))
    dd = (nrm * p).sum(0) + (m * t[:, :, None]).sum(1)
    vals = torch.cat((m.permute(1, 0, 2), dd[None]), 0)
    planes = torch.zeros(4, b, h, w, dtype=cdt)
    planes.masked_scatter_(hit, vals[:, valid] if b > 1 else vals)
    planes = torch.nn.functional.pad(planes, (1, 1, 1, 1)).reshape(4, -1)
    t1, t2 = orthonormal_basis(nrm, dim=0)
    ang = rotation_angles(h, w, tile, cdt).reshape(-1)[index]
    ca, sa = torch.cos(ang), torch.sin(ang)
    basis = torch.stack((ca * t1 + sa * t2, ca * t2 - sa * t1, nrm))
    hp = torch.bmm(a, p.permute(1, 0, 2)).permute(1, 0, 2) + t.T[:, :, None]
    hb = torch.stack([torch.bmm(a, basis[i].permute(1, 0, 2)).permute(1, 0, 2) for i in range(3)])
    return dict(planes=planes, index=index, valid=valid, points=p, basis=basis, hpoints=hp, hbasis=hb,
                image_depth=torch.where(hit, z_img, 0.0).reshape(-1), hit=hit)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", range(len(CASES)))
def test_restated_torch_path_agrees_with_old_formulation(dtype, case):
    """The torch path (fixed-order chains, A^-T inverted once) is the old formulation up to rounding: a
    few units in the last place of the values' scale (relative 1e-5 in float32, 1e-12 in float64); the
    lists, masks and depth image are identical."""
    b, ortho, given = CASES[case]
    depth, cam, normal = _inputs(b, ortho, dtype)
    old = kernels.set_enabled(False)
    try:
        new = prepare_frame(depth, cam, normal if given else None)
    finally:
        kernels.set_enabled(old)
    ref = _old_prepare_frame(depth, cam, normal if given else None)
    rtol = 1e-5 if dtype == torch.float32 else 1e-12
    for name, x in ref.items():
        y = getattr(new, name)
        if not x.is_floating_point() or name == "image_depth":
            assert torch.equal(x, y), name
            continue
        scale = float(x.abs().max())
        err = float((x - y).abs().max())
        assert err <= rtol * scale, (name, err, scale)


def test_face_eye_fixed_order_agrees_with_sums():
    """_face_eye (fixed-order dots) against the sums over dim 0 it replaced, on random normals."""
    g = torch.Generator().manual_seed(3)
    n, p = torch.randn(3, 2, 500, generator=g), torch.randn(3, 2, 500, generator=g)
    p[2] = p[2].abs() + 1.0
    got = _face_eye(n, p, False)
    toward = -p
    ref = torch.where((n * toward).sum(0) < 0, -n, n)
    ref = ref / torch.linalg.vector_norm(ref, dim=0)
    assert float((got - ref).abs().max()) < 1e-6


# --------------------------------------------------------------------------- the techniques
@pytest.mark.parametrize("ortho", [False, True])
def test_ssao_equal_with_kernels_on_and_off(ortho):
    depth, cam, normal = _inputs(2, ortho, torch.float32)
    out = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            out.append([ssao(depth, cam, nrm, samples=8, radius=1.0) for nrm in (normal, None)])
        finally:
            kernels.set_enabled(old)
    for x, y in zip(*out):
        assert torch.equal(x, y)
    assert float(out[1][0].max()) > 0.0


def test_temporal_ssao_equal_with_kernels_on_and_off():
    sc = _scene()
    frames = []
    for f in range(3):
        cam = camera_at((0.05 * f, -1.5, 8.0), (0.0, 0.5, 11.5), width=W, height=H, jitter=(0.2, -0.3))
        prev = camera_at((0.05 * max(f - 1, 0), -1.5, 8.0), (0.0, 0.5, 11.5), width=W, height=H, jitter=(0.2, -0.3))
        frames.append((sc.render(cam, 0.0, prev=(prev, 0.0)), cam))
    out = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            t = Feed(TemporalSSAO(samples=4, radius=1.0, normal="shading"))
            out.append([(t(g, c), t.samples) for g, c in frames])
        finally:
            kernels.set_enabled(old)
    for (a0, s0), (a1, s1) in zip(*out):
        assert torch.equal(a0, a1) and torch.equal(s0, s1)


def test_bands_on_two_threads_are_one_thread():
    """The compiled passes split the rows into bands on torch's threads: the same frame as one thread."""
    cams = [camera_at((0.1 * k, -1.5, 8.0), (0.0, 0.5, 11.5), width=40, height=96, jitter=(0.2, -0.1)) for k in (0, 1)]
    cam = Camera.stack(cams)
    gb = _scene().render(cam, 0.0)
    frames = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        try:
            frames.append(prepare_frame(gb.depth, cam, gb.normal))
        finally:
            torch.set_num_threads(1)
    _assert_same(*frames)
    old = kernels.set_enabled(False)
    try:
        _assert_same(prepare_frame(gb.depth, cam, gb.normal), frames[1])
    finally:
        kernels.set_enabled(old)


def test_non_contiguous_inputs():
    """Depth and normals given as strided views (a channels-last normal layer, a depth slice of a wider
    buffer): the same frame as from contiguous copies, on both paths."""
    depth, cam, normal = _inputs(2, False, torch.float32)
    wide = torch.cat((depth, depth), 1)[:, 1:]  # (B, 1, H, W), a view with a channel stride of 2 H W
    nhwc = normal.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)  # channels-last strides
    assert not wide.is_contiguous() and not nhwc.is_contiguous()
    ref, got, calls = _both(wide, cam, nhwc)
    assert calls == 1
    _assert_same(ref, got)
    _assert_same(got, _both(depth, cam, normal)[1])


@pytest.mark.parametrize("ortho", [False, True])
def test_per_pixel_properties(ortho):
    """A per-pixel loop over a tiny image (the compiled frame): each entry's point projects back to its
    jittered pixel centre at its depth, its frame (t1, t2, n) is right-handed orthonormal with n facing the
    eye, its tangent plane passes through h(P), the plane image holds it at the padded pixel, and hbasis is
    A basis."""
    depth, cam, normal = _inputs(1, ortho, torch.float64)
    depth, normal = depth[..., 8:14, 10:18].contiguous(), normal[..., 8:14, 10:18].contiguous()
    k = cam.intrinsics.clone()
    k[:, :2, 2] -= torch.tensor([10.0, 8.0], dtype=torch.float64)  # the crop's principal point
    cam = Camera(k, cam.view_from_world, 8, 6, cam.jitter, orthographic=ortho)
    fr = prepare_frame(depth, cam, normal)
    jx, jy = cam.jitter[0].tolist()
    planes = fr.planes.reshape(4, 6 + 2, 8 + 2)
    a = fr.a[0]
    assert int(fr.valid.sum()) == int(torch.isfinite(depth).sum()) > 10
    for e in range(fr.index.shape[1]):
        q = int(fr.index[0, e])
        i, j = divmod(q, 8)
        p = fr.points[:, 0, e]
        uv, z = cam.view_to_pixel(p[None, None])
        assert abs(float(uv[0, 0, 0]) - (j + 0.5 + jx)) < 1e-9 and abs(float(uv[0, 0, 1]) - (i + 0.5 + jy)) < 1e-9
        assert abs(float(z[0, 0]) - float(depth[0, 0, i, j])) < 1e-12
        t1, t2, n = (fr.basis[r, :, 0, e] for r in range(3))
        for u, v, want in ((t1, t1, 1.0), (t2, t2, 1.0), (n, n, 1.0), (t1, t2, 0.0), (t1, n, 0.0), (t2, n, 0.0)):
            assert abs(float(u @ v) - want) < 1e-12
        assert torch.allclose(torch.linalg.cross(t1, t2), n, atol=1e-12)
        toward = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64) if ortho else -p
        assert float(n @ toward) >= 0.0
        m, d = planes[:3, i + 1, j + 1], planes[3, i + 1, j + 1]
        hp = fr.hpoints[:, 0, e]
        assert torch.allclose(a @ p + fr.t[0], hp, rtol=1e-12, atol=1e-9)
        assert abs(float(m @ hp - d)) <= 1e-9 * (1.0 + abs(float(d)))
        for r in range(3):
            assert torch.allclose(a @ fr.basis[r, :, 0, e], fr.hbasis[r, :, 0, e], rtol=1e-12, atol=1e-9)

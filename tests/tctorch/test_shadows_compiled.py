"""The compiled shadow-map test (``shadow_test`` in tctorch/core/csrc/shadows_body.h, ``kernels.shadow_test``).

The torch path (``shadows._test_one``) is its reference: restated with fixed-order dot products and transform
(``_dot3``, ``_project``) and correctly rounded float32 roots (``_root``), it agrees with the old formulation
(``Camera.world_to_pixel``'s matmul, ``sum(-1)``, ``vector_norm``, torch's root) within rounding, and the kernel
gives its bits: every ISA variant, float32 and float64, B = 1 and 2, maps of batch 1 and B, orthographic and
perspective maps, a cone, PCF 0 and > 0, the normal-offset bias on and off, receivers without normals, outside
the map, behind the light, facing away, background pixels and NaN / inf points; also on gathered rows (the
settled path of PixelCorrectShadows), for a cube map's faces, and through PixelCorrectShadows' static frames
(the same outputs and settled state as the torch path).
"""

from __future__ import annotations

import math

import pytest
import torch
from test_shadows import floor_gbuffer, occluder_map, run_static, settled_floor

from tctorch import Camera, GBuffer
from tctorch.core import kernels
from tctorch.core.camera import look_at
from tctorch.core.frame import FrameStream
from tctorch.techniques import shadows
from tctorch.techniques.shadows import (
    PixelCorrectShadows,
    ShadowBias,
    ShadowMap,
    map_jitter,
    point_light_visibility,
    shadow_test,
)

H, W = 12, 16  # receiver pixels
HS, WS = 24, 20  # texels


@pytest.fixture
def _built():
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")


def _light(kind: str, b: int, dtype, seed: int = 0) -> ShadowMap:
    """A light above a bumpy floor, looking down at a slant (``"spot"``: perspective, with a 35 degree cone;
    ``"frustum"``: perspective without one), its map a random depth field of batch ``b``, jittered."""
    g = torch.Generator().manual_seed(seed)
    eye = (1.5, 9.0, -2.0)
    pose = look_at(eye, (0.0, 0.0, 0.5), up=(0.2, 0.1, -1.0))  # no zero in the transform: every term rounds
    if kind == "directional":
        cam = Camera.orthographic_from_extent(9.0, WS, HS, pose)
    else:
        cam = Camera.from_fov(80.0, WS, HS, pose)
    cam = cam.with_jitter((0.31, -0.17))
    base = 9.6 if kind == "directional" else 9.8
    depth = base + 1.5 * torch.rand(b, 1, HS, WS, generator=g, dtype=torch.float64)
    depth[:, :, 3:7, 4:9] -= 3.0  # an occluder
    depth[:, :, -2:, -3:] = math.inf  # texels that see no geometry
    if b > 1:
        cam = Camera(cam.intrinsics.expand(b, 3, 3), cam.view_from_world.expand(b, 4, 4), cam.width, cam.height,
                     orthographic=cam.orthographic,
                     jitter=cam.jitter.expand(b, 2) + torch.tensor([[0.0, 0.0], [-0.5, 0.6]], dtype=torch.float64))
    return ShadowMap(depth.to(dtype), cam, "directional" if kind == "directional" else "spot",
                     35.0 if kind == "spot" else None)


def _receivers(b: int, dtype, seed: int = 1, bad: bool = True):
    """``(points (b, 3, H, W), normals, hit)``: a bumpy floor with tilted unit normals, some pixels facing away,
    outside the map, behind the light, background, and (``bad``) NaN / inf coordinates."""
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(b, 1, H, W, generator=g, dtype=torch.float64) - 0.5) * 9.0
    z = (torch.rand(b, 1, H, W, generator=g, dtype=torch.float64) - 0.5) * 9.0
    y = 0.4 * torch.rand(b, 1, H, W, generator=g, dtype=torch.float64)
    p = torch.cat((x, y, z), 1)
    n = torch.randn(b, 3, H, W, generator=g, dtype=torch.float64) * 0.3
    n[:, 1] += 1.0
    n[:, :, 0, :3] *= -1.0  # facing away
    n = n / torch.linalg.vector_norm(n, dim=1, keepdim=True)
    p[:, 0, 1, :3] = 40.0  # beyond the map
    p[:, 1, 2, :2] = 30.0  # above (behind) the light
    p[:, :, 2, 2] = torch.tensor([1.5, 9.0, -2.0], dtype=torch.float64)  # at the light's eye
    if bad:
        p[:, 0, 3, 0] = math.nan
        p[:, 1, 3, 1] = math.inf
        p[:, 2, 3, 2] = -math.inf
        n[:, 1, 3, 3] = math.nan
    hit = torch.ones(b, 1, H, W, dtype=torch.bool)
    hit[:, :, 4, :4] = False
    return p.to(dtype), n.to(dtype), hit


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal values, dtypes and shapes, NaN where the other has NaN."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if not a.is_floating_point():
        return torch.equal(a, b)
    return torch.equal(a.isnan(), b.isnan()) and torch.equal(torch.nan_to_num(a, 0.0), torch.nan_to_num(b, 0.0))


def _torch_path(fn, *args, **kw):
    old = kernels.set_enabled(False)
    try:
        return fn(*args, **kw)
    finally:
        kernels.set_enabled(old)


def _spy(monkeypatch) -> list:
    """Count the calls of the compiled test (so a test knows it ran)."""
    calls = []
    real = kernels.shadow_test

    def spy(*a, **k):
        calls.append(k.get("stage", 0))
        return real(*a, **k)

    monkeypatch.setattr(kernels, "shadow_test", spy)
    return calls


CASES = [  # (light kind, pcf, normal-offset bias, normals)
    ("directional", 0, 0.0, True), ("directional", 2, 0.0, True), ("directional", 3, 0.7, True),
    ("directional", 0, 0.0, False), ("spot", 0, 0.0, True), ("spot", 1, 0.6, True), ("frustum", 0, 0.8, True),
    ("frustum", 2, 0.0, False),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}-pcf{c[1]}-n{c[2]}-{'nrm' if c[3] else 'none'}")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("b, bm", [(1, 1), (2, 1), (2, 2)])
def test_compiled_test_is_the_torch_path(_built, isa, dtype, case, b, bm, monkeypatch):
    kind, pcf, normal, with_normals = case
    p, n, hit = _receivers(b, dtype)
    sm = _light(kind, bm, dtype)
    bias = ShadowBias(normal=normal)
    nrm = n if with_normals else None
    ref = _torch_path(shadow_test, p, sm, bias, nrm, pcf, hit)
    calls = _spy(monkeypatch)
    got = shadow_test(p, sm, bias, nrm, pcf, hit)
    assert calls and calls[-1] == 0
    assert calls.count(1) == int(dtype == torch.float64 and kind != "directional")  # the staged float64 roots
    for name, a, r in zip(got._fields, got, ref, strict=True):
        assert _same(a, r), name
    # the case did real work: lit, shadowed, outside and inside receivers, and finite outputs for finite inputs
    vis = got.visibility[got.inside]
    assert bool((vis < 1).any()) and bool((vis > 0).any()) and bool((~got.inside & hit).any())
    finite = torch.isfinite(p).all(1, keepdim=True) & torch.isfinite(n).all(1, keepdim=True)
    for t in (got.visibility, got.offset, got.depth):
        assert bool(torch.isfinite(t[finite.expand_as(t)]).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_test_of_several_lights_and_a_gbuffer(_built, isa, dtype, monkeypatch):
    """Three lights at once (channels), from a G-buffer (its geometric normals and hit)."""
    p, n, hit = _receivers(2, dtype)
    gb = GBuffer(hit=hit, position=p, geometric_normal=n)
    maps = [_light("directional", 1, dtype), _light("spot", 2, dtype, seed=3), _light("frustum", 1, dtype, seed=4)]
    ref = _torch_path(shadow_test, gb, maps, pcf=1)
    calls = _spy(monkeypatch)
    got = shadow_test(gb, maps, pcf=1)
    assert calls.count(0) == 3
    assert got.visibility.shape == (2, 3, H, W) and got.offset.shape == (2, 6, H, W)
    for name, a, r in zip(got._fields, got, ref, strict=True):
        assert _same(a, r), name


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_test_of_gathered_rows(_built, isa, dtype):
    """``_test_maps`` on rows of flat pixel indices (padded per batch element, as the settled path builds them)
    is the torch test of the gathered receivers, and the full test at those pixels."""
    p, n, hit = _receivers(2, dtype)
    sm = _light("spot", 1, dtype)
    g = torch.Generator().manual_seed(9)
    rows = torch.stack([torch.randperm(H * W, generator=g)[:37].sort().values for _ in range(2)])
    rows[1, 30:] = rows[1, 0]
    bias = ShadowBias(normal=0.5)
    got = shadows._test_maps(p, n, hit, [sm], bias, 0, rows)
    ref = _torch_path(shadows._test_maps, p, n, hit, [sm], bias, 0, rows)
    full = shadow_test(p, sm, bias, n, 0, hit)
    for name, a, r, f in zip(got._fields, got, ref, full, strict=True):
        assert a.shape[-2:] == (1, 37)
        assert _same(a, r), name
        assert _same(a, shadows._rows(f, rows)), name


def test_cube_map_faces_compiled_are_the_torch_path(_built, isa):
    """A point light's six faces (six compiled tests; the face choice stays in torch)."""
    p, n, hit = _receivers(1, torch.float32, bad=False)
    eye = (0.5, 3.0, 0.2)
    axes = [((1, 0, 0), (0, -1, 0)), ((-1, 0, 0), (0, -1, 0)), ((0, 1, 0), (0, 0, 1)), ((0, -1, 0), (0, 0, -1)),
            ((0, 0, 1), (0, -1, 0)), ((0, 0, -1), (0, -1, 0))]
    g = torch.Generator().manual_seed(2)
    faces = []
    for fwd, up in axes:
        pose = look_at(eye, tuple(e + f for e, f in zip(eye, fwd)), up=up)
        depth = 2.0 + 4.0 * torch.rand(1, 1, 16, 16, generator=g)
        faces.append(ShadowMap(depth, Camera.from_fov(90.0, 16, 16, pose), "spot"))
    ref = _torch_path(point_light_visibility, p, faces, normals=n, hit=hit)
    got = point_light_visibility(p, faces, normals=n, hit=hit)
    assert torch.equal(got, ref) and bool((got == 0).any()) and bool((got == 1).any())


def _old_formulation(monkeypatch, cam: Camera):
    """The test as it was before the restatement: the camera's matmul projection, ``sum(-1)``, torch's root."""
    monkeypatch.setattr(shadows, "_project", lambda params, ortho, p: cam.world_to_pixel(p))
    monkeypatch.setattr(shadows, "_dot3", lambda a, b: (a * b).sum(-1))
    monkeypatch.setattr(shadows, "_root", torch.sqrt)


@pytest.mark.parametrize("kind", ["directional", "spot"])
def test_restated_reference_is_the_old_formulation_within_rounding(kind, monkeypatch):
    """float32, torch path: the restated test against the old formulation: the continuous outputs within a
    few ulp of their size (a 3-term sum, a root, a 3x4 transform), the decisions equal but at receivers
    within that rounding of a decision boundary (none here: the points are random)."""
    p, n, hit = _receivers(2, torch.float32, bad=False)
    sm = _light(kind, 1, torch.float32)
    bias = ShadowBias(normal=0.4)
    new = _torch_path(shadow_test, p, sm, bias, n, 2, hit)
    _old_formulation(monkeypatch, sm.camera)
    old = _torch_path(shadow_test, p, sm, bias, n, 2, hit)
    assert torch.equal(new.inside, old.inside) and torch.equal(new.texel, old.texel)
    assert torch.equal(new.facing, old.facing)
    eps = torch.finfo(torch.float32).eps
    for name in ("offset", "bias", "footprint", "depth", "visibility"):
        a, r = getattr(new, name), getattr(old, name)
        scale = {"offset": float(max(HS, WS)), "visibility": 1.0}.get(name, 1.0)
        bound = 64 * eps * (scale + r.abs())
        assert bool(((a - r).abs() <= bound).all()), name
    # the restated projection itself: Camera.world_to_pixel's to a few ulp of the coordinates' size
    params = shadows._camera_params(sm.camera, torch.float64)
    pts = p.permute(0, 2, 3, 1).double()
    q, z = shadows._project(params, sm.camera.orthographic, pts)
    q_old, z_old = sm.camera.world_to_pixel(pts)
    for a, r in ((q, q_old), (z, z_old)):  # the receiver at the eye projects to 0 / 0 in both
        torch.testing.assert_close(a, r, rtol=0.0, atol=1e-12, equal_nan=True)


def test_roots_are_correctly_rounded():
    """``_root`` of float32 is the correctly rounded root (the double root rounded once more: the kernel's)."""
    x = torch.rand(100000, generator=torch.Generator().manual_seed(3)) * 4.0
    r = shadows._root(x)
    # correctly rounded: r^2 brackets x between its neighbours' squares (exact in float64)
    lo, hi = torch.nextafter(r, torch.zeros(())).double(), torch.nextafter(r, torch.full((), 9.0)).double()
    mid_lo, mid_hi = ((lo + r.double()) / 2) ** 2, ((hi + r.double()) / 2) ** 2
    assert bool(((mid_lo <= x.double()) & (x.double() <= mid_hi)).all())


def test_settled_static_frames_compiled_are_the_torch_path(_built, isa, monkeypatch):
    """PixelCorrectShadows over static frames (settled pixels, refresh, rule a and b): the same outputs, samples
    and settled state with the compiled test, selection and settled update as with the torch path, frame by
    frame."""
    calls = []
    for name in ("shadow_settle_rows", "shadow_settle_update"):
        real = getattr(kernels, name)
        monkeypatch.setattr(kernels, name, lambda *a, _real=real, _name=name: calls.append(_name) or _real(*a))
    gb, _ = settled_floor(map_jitter(1), h=10, w=12, dtype=torch.float32)
    runs = []
    for native_on in (False, True):
        old = kernels.set_enabled(native_on)
        try:
            stream, pcs, got = FrameStream(), PixelCorrectShadows(settle_frames=2, settle_distance=0.0625), []
            for k in range(9):
                out = pcs.update(stream.next(gb, scene_static=True), occluder_map(map_jitter(k), dtype=torch.float32))
                got.append([out.clone()] + [None if t is None else t.clone() for t in
                                            (pcs.sample, pcs.distance, pcs.kept, pcs.agree, pcs.settled, pcs.tested)]
                           + [pcs.reused])
            runs.append(got)
        finally:
            kernels.set_enabled(old)
    for fa, fb in zip(*runs, strict=True):
        for a, b in zip(fa, fb, strict=True):
            assert (a is None and b is None) or (isinstance(a, int) and a == b) or _same(a, b)
    assert runs[1][-1][-1] > 0 and runs[1][-1][6] is not None  # later frames kept settled pixels untested
    assert calls.count("shadow_settle_rows") == 8 and calls.count("shadow_settle_update") >= 4  # frames 1-8


def test_settled_batch_of_two_compiled_is_the_torch_path(_built):
    """A batch of two static frames whose elements have different numbers of pixels to test."""
    gb1, _ = settled_floor(map_jitter(1), h=8, w=10, dtype=torch.float64)
    gb2, _ = settled_floor(map_jitter(2), h=8, w=10, seed=3, dtype=torch.float64)
    gb = floor_gbuffer(torch.cat([gb1.position, gb2.position]), torch.cat([gb1.geometric_normal, gb2.geometric_normal]))
    counts = []

    def run():
        outs, pcs = run_static(gb, [map_jitter(k) for k in range(8)], settle_frames=2)
        counts.append(pcs.tested.sum((1, 2, 3)).tolist())
        return outs + [pcs.sample, pcs.agree, pcs.settled, pcs.reused]

    ref = _torch_path(run)
    got = run()
    assert all(torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b for a, b in zip(got, ref, strict=True))
    assert got[-1] > 0 and counts[0] == counts[1] and counts[0][0] != counts[0][1]


def test_axis_and_eye_are_the_inverse_view_for_every_view():
    """The remembered light axis and eye are columns 2 and 3 of ``world_from_view`` of each camera (first
    calls, remembered calls, more views than are remembered, a batch of two)."""
    cams = [_light(kind, b, torch.float32, seed=k).camera for k, (kind, b) in
            enumerate([("directional", 1), ("spot", 2), ("frustum", 1)])]
    cams += [c.with_jitter((0.1 * k, -0.2)) for k, c in enumerate(cams)]  # the same views, other jitters
    moved = [Camera.from_fov(60.0, 8, 8, look_at((float(k), 5.0, 1.0), (0.0, 0.0, 0.0))) for k in range(12)]
    for cam in cams + moved + cams:
        wfv = cam.world_from_view
        assert torch.equal(shadows._axis_and_eye(cam), torch.cat((wfv[:, :3, 2], wfv[:, :3, 3]), 1))
    assert len(shadows._AXIS_EYE) <= shadows.AXIS_EYE_VIEWS


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bool, torch.uint8])
def test_compiled_equal_is_torch_equal(_built, dtype):
    """``kernels.shadow_equal`` (the static check's layer comparison) against ``torch.equal``: equal tensors,
    one element changed (first, last, beyond a block), NaN (never equal) and signed zeros (equal floats)."""
    g = torch.Generator().manual_seed(4)
    a = (torch.rand(2, 3, 50, 41, generator=g) * 3).to(dtype)
    cases = []
    for k in (0, 1500, a.numel() - 1):
        b = a.clone()
        b.view(-1)[k] = (b.view(-1)[k] == 0).to(dtype) if dtype == torch.bool else b.view(-1)[k] + 1
        cases.append((a, b))
    cases.append((a, a.clone()))
    if dtype.is_floating_point:
        z = a.clone()
        z.view(-1)[7] = 0.0
        nz = z.clone()
        nz.view(-1)[7] = -0.0
        nan = a.clone()
        nan.view(-1)[9] = math.nan
        cases += [(z, nz), (nan, nan.clone())]
    for x, y in cases:
        assert shadows._equal(x, y) == torch.equal(x, y)
    assert shadows._equal(a, a.clone()) and not shadows._equal(*cases[1])

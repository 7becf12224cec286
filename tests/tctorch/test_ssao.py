"""Tests of tctorch.techniques.ssao: SSAO against analytic AO and a slow per-pixel loop (TSSAO: test_tssao.py)."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.integrate import quad

from tctorch import Camera
from tctorch.core.camera import look_at
from tctorch.core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from tctorch.techniques.ssao import (
    DEPTH_EPS,
    SSAO,
    SSAOSettings,
    pixel_from_view,
    rotation_angles,
    sample_kernel,
    ssao,
    view_normals,
    view_positions,
)

from analytic import AnalyticScene, Plane, Sphere, camera_at
from conftest import assert_close

# tolerances of the analytic comparisons (AO units, in [0, 1])
CORNER_TOL_256 = 0.03  # 256 Halton samples: QMC error ~1/256 plus the pixel's distance spread
CORNER_TOL_32 = 0.08  # 32 samples: ~0.5/sqrt(32) = 0.09 worst case for iid, Halton does better
CORNER_MEAN_TOL = 0.02  # mean signed error over the corner pixels (bias, not noise)




@pytest.fixture(autouse=True)
def _one_thread():
    """These tests run many small-tensor ops: on a shared, loaded 2-core box two OpenMP threads
    made them ~10x slower than one (measured); the results do not depend on the thread count."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------------------------ scenes
def corner_scene() -> AnalyticScene:
    """A floor (y = 1, y down) meeting a wall (z = 12): a concave 90 degree corner."""
    return AnalyticScene([Plane((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0),
                          Plane((0.0, 0.0, 12.0), (0.0, 0.0, -1.0), 1)])


def corner_view(w=64, h=48, orthographic=False):
    sc = corner_scene()
    if orthographic:
        v = look_at((0.0, -1.5, 8.5), (0.0, 1.0, 11.5), up=(0.0, -1.0, 0.0))
        cam = Camera.orthographic_from_extent(4.0, w, h, v)
    else:
        cam = camera_at((0.0, -1.5, 8.5), (0.0, 1.0, 11.5), width=w, height=h)
    return sc, cam, sc.render(cam, 0.0)


def corner_ao(c: float, variant: str = "hemisphere", radial: str = "shell") -> float:
    """AO of a floor point at distance ``c * R`` from the wall, as the module docstring defines it.

    Hemisphere: ``(1/pi) int cos (1 - F(d)) dw`` = ``(1/pi) int_{x > c} (1 - F(c/x)) 2 sqrt(1 - x^2) dx``
    (Nusselt: the projected disc), ``(acos c - c sqrt(1 - c^2)) / pi`` for the shell. Sphere: the
    uniformly weighted upper hemisphere, ``1/2 int_c^1 (1 - F(c/x)) dx`` (``(1 - c) / 2`` shell).
    """
    if c >= 1.0:
        return 0.0
    f = {"shell": lambda q: 0.0, "uniform": lambda q: q, "volume": lambda q: q ** 3}[radial]
    if variant == "hemisphere":
        return quad(lambda x: (1.0 - f(c / x)) * 2.0 * math.sqrt(1.0 - x * x), c, 1.0)[0] / math.pi
    return 0.5 * quad(lambda x: 1.0 - f(c / x), c, 1.0)[0]


def test_corner_formula_closed_forms():
    for c in (0.0, 0.3, 0.7):
        assert corner_ao(c) == pytest.approx((math.acos(c) - c * math.sqrt(1 - c * c)) / math.pi, abs=1e-9)
        assert corner_ao(c, "sphere") == pytest.approx((1 - c) / 2, abs=1e-9)
    assert corner_ao(0.0) == pytest.approx(0.5)
    assert corner_ao(1.0) == 0.0


def _corner_pixels(gb, radius, column=None):
    """Floor pixels of one image column within the radius of the wall: [(row, col, c = a / R)]."""
    pos, oid = gb.position[0].double(), gb.object_id[0, 0]
    w = oid.shape[1]
    col = w // 2 if column is None else column
    out = []
    for i in range(oid.shape[0]):
        if oid[i, col] == 0:
            a = 12.0 - float(pos[2, i, col])
            if 0.2 * radius < a < 1.3 * radius:  # 2+ pixels from the corner line
                out.append((i, col, a / radius))
    return out


# ------------------------------------------------------------------------------- slow reference
def slow_ssao(depth, normal, cam: Camera, pixels, settings: SSAOSettings, frame=0):
    """Plain loops over pixels, samples and steps: the Crytek test with the nearest pixel's tangent plane."""
    s = settings
    b, _, h, w = depth.shape
    kern = sample_kernel(s.samples, s.variant, s.radial, frame, torch.float64)
    ang = rotation_angles(h, w, s.tile, torch.float64)
    rot = cam.view_from_world[0, :3, :3]
    jit = cam.jitter[0]
    z = depth[0, 0].double()
    nw = normal[0].double()

    def point(i, j):
        xy = torch.tensor([[[j + 0.5 + jit[0], i + 0.5 + jit[1]]]], dtype=torch.float64)
        return cam.pixel_to_view(xy, z[i, j].reshape(1, 1))[0, 0]

    def nrm(i, j, p):
        n = rot @ nw[:, i, j]
        eye_dir = -p if not cam.orthographic else torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
        return -n if float(n @ eye_dir) < 0 else n

    out = {}
    for i, j in pixels:
        p = point(i, j)
        n = nrm(i, j, p)
        sign = 1.0 if n[2] >= 0 else -1.0
        a_ = -1.0 / (sign + n[2])
        b_ = n[0] * n[1] * a_
        t1 = torch.stack((1 + sign * n[0] ** 2 * a_, sign * b_, -sign * n[0]))
        t2 = torch.stack((b_, sign + n[1] ** 2 * a_, -n[1]))
        ca, sa = math.cos(float(ang[i, j])), math.sin(float(ang[i, j]))
        e1, e2 = ca * t1 + sa * t2, ca * t2 - sa * t1
        def behind(smp, n=n, p=p):
            uv, zs = cam.view_to_pixel(smp.reshape(1, 1, 3))
            u, v = float(uv[0, 0, 0] - jit[0]), float(uv[0, 0, 1] - jit[1])
            if not (0 <= u < w and 0 <= v < h) or (not cam.orthographic and float(zs) <= 0):
                return False
            qi, qj = int(math.floor(v)), int(math.floor(u))
            if not math.isfinite(float(z[qi, qj])):
                return False
            q = point(qi, qj)
            nq = nrm(qi, qj, q)
            if cam.orthographic:  # ray (s_x, s_y, 0) + t e_z
                if float(nq[2]) >= 0:
                    return False
                zsurf = float(smp[2] + (nq @ q - nq @ smp) / nq[2])
                occ_pt = torch.stack((smp[0], smp[1], torch.tensor(zsurf, dtype=torch.float64)))
            else:  # ray t * s
                den = float(nq @ smp)
                if den >= 0 or float(nq @ q) >= 0:
                    return False
                lam = float(nq @ q) / den
                zsurf = lam * float(smp[2])
                occ_pt = lam * smp
            height = float(n @ (occ_pt - p))
            gap = float(smp[2]) - zsurf
            return gap > s.bias * s.radius + DEPTH_EPS * float(smp[2]) and height < s.range_check * s.radius

        count = 0
        for k in kern:
            off = s.radius * (k[0] * e1 + k[1] * e2 + k[2] * n)
            count += any(behind(p + off * m / s.steps) for m in range(1, s.steps + 1))
        f = count / s.samples
        out[(i, j)] = max(0.0, 2 * f - 1) if s.variant == "sphere" else f
    return out


# ------------------------------------------------------------------------------------ SSAO
def test_smoke_and_shapes_over_batches():
    cam = Camera.from_fov(60.0, 10, 8)
    for b in (1, 2, 3):
        out = ssao(torch.full((b, 1, 8, 10), 4.0), cam, samples=8)
        assert out.shape == (b, 1, 8, 10) and out.dtype == torch.float32
        assert torch.isfinite(out).all()
    assert ssao(torch.zeros(0, 1, 8, 10), cam).shape == (0, 1, 8, 10)


@pytest.mark.parametrize("variant", ["hemisphere", "sphere"])
@pytest.mark.parametrize("orthographic", [False, True])
def test_open_plane_is_unoccluded(variant, orthographic):
    """A tilted infinite plane: AO exactly 0 (tangent planes are exact; antipodal pairs)."""
    sc = AnalyticScene([Plane((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0)])
    if orthographic:
        cam = Camera.orthographic_from_extent(3.0, 40, 30, look_at((0.0, -2.0, 0.0), (0.0, 1.0, 9.0), (0, -1, 0)))
    else:
        cam = camera_at((0.3, -2.0, 0.0), (0.0, 1.0, 9.0), width=40, height=30)
    gb = sc.render(cam, 0.0)
    assert gb.hit.any() and (orthographic or not gb.hit.all())  # perspective: the horizon in view
    for radial in ("shell", "uniform", "volume"):
        for bias in (0.0, 0.01):
            ao = ssao(gb.depth, cam, gb.normal, samples=16, radius=0.7, variant=variant, radial=radial, bias=bias)
            assert float(ao.abs().max()) == 0.0, (radial, bias)


def test_corner_matches_analytic_hemisphere():
    sc, cam, gb = corner_view()
    r = 1.0
    pix = _corner_pixels(gb, r)
    assert len(pix) >= 6
    for radial in ("shell", "uniform", "volume"):
        ao256 = ssao(gb.depth, cam, gb.normal, samples=256, radius=r, radial=radial)[0, 0]
        ao32 = ssao(gb.depth, cam, gb.normal, samples=32, radius=r, radial=radial)[0, 0]
        errs = []
        for i, j, c in pix:
            want = corner_ao(c, "hemisphere", radial)
            assert abs(float(ao256[i, j]) - want) < CORNER_TOL_256, (radial, i, c)
            assert abs(float(ao32[i, j]) - want) < CORNER_TOL_32, (radial, i, c)
            errs.append(float(ao256[i, j]) - want)
        assert abs(sum(errs) / len(errs)) < CORNER_MEAN_TOL
    # the wall far above the floor and the floor far from the wall are open
    far = (gb.object_id[0, 0] == 0) & (gb.position[0, 2] < 12.0 - 1.05 * r)
    ao = ssao(gb.depth, cam, gb.normal, samples=32, radius=r)[0, 0]
    assert float(ao[far].max()) == 0.0


def test_corner_matches_analytic_sphere():
    sc, cam, gb = corner_view()
    r = 1.0
    ao = ssao(gb.depth, cam, gb.normal, samples=256, radius=r, variant="sphere", bias=0.0)[0, 0]
    for i, j, c in _corner_pixels(gb, r):
        assert abs(float(ao[i, j]) - corner_ao(c, "sphere")) < CORNER_TOL_256, (i, c)


def test_floating_sphere_needs_marching():
    """A small sphere above the floor: cosine-weighted AO is the form factor (rho / D)^2 cos(theta).

    One point sample per direction at the radius (``steps=1``) misses a thin occluder that the
    sample passed through (the far point is not behind anything); marching four steps finds it.
    """
    rho, hgt, dz = 0.3, 0.45, 0.45
    sc = AnalyticScene([Plane((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0), Sphere((0.0, 1.0 - hgt, 10.0 + dz), rho, 1)])
    cam = camera_at((0.0, -1.5, 6.0), (0.0, 1.0, 10.0), width=96, height=72)
    gb = sc.render(cam, 0.0)
    pos = gb.position[0].double()
    d2 = torch.where(gb.object_id[0, 0] == 0, pos[0] ** 2 + (pos[2] - 10.0) ** 2, math.inf)
    i, j = divmod(int(d2.argmin()), 96)
    v = torch.tensor([0.0, 1.0 - hgt, 10.0 + dz], dtype=torch.float64) - pos[:, i, j]
    exact = float((rho / v.norm()) ** 2 * (-v[1] / v.norm()))
    assert float((v.norm() ** 2 - rho ** 2).sqrt()) < 1.0  # every hit is within the radius
    ao4 = float(ssao(gb.depth, cam, gb.normal, samples=512, steps=4, radius=1.0)[0, 0, i, j])
    ao1 = float(ssao(gb.depth, cam, gb.normal, samples=512, steps=1, radius=1.0)[0, 0, i, j])
    assert abs(ao4 - exact) < CORNER_TOL_256
    assert ao1 < 0.5 * exact


def test_corner_orthographic():
    sc, cam, gb = corner_view(orthographic=True)
    ao = ssao(gb.depth, cam, gb.normal, samples=256, radius=1.0)[0, 0]
    pix = _corner_pixels(gb, 1.0)
    assert len(pix) >= 4
    for i, j, c in pix:
        assert abs(float(ao[i, j]) - corner_ao(c)) < CORNER_TOL_256, (i, c)


@pytest.mark.parametrize("variant,orthographic,steps", [("hemisphere", False, 3), ("sphere", False, 1),
                                                        ("hemisphere", True, 2)])
def test_fast_path_equals_slow_loop(variant, orthographic, steps):
    sc = AnalyticScene([Plane((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0), Plane((0.0, 0.0, 12.0), (0.0, 0.0, -1.0), 1),
                        Sphere((0.4, 0.3, 10.8), 0.7, 2)])
    if orthographic:
        cam = Camera.orthographic_from_extent(5.0, 24, 18, look_at((0.0, -1.5, 8.0), (0.0, 0.5, 11.5), (0, -1, 0)))
    else:
        cam = camera_at((0.0, -1.5, 8.0), (0.0, 0.5, 11.5), width=24, height=18, jitter=(0.2, -0.3))
    gb = sc.render(cam, 0.0, dtype=torch.float64)
    s = SSAOSettings(samples=12, radius=0.8, variant=variant, radial="uniform", steps=steps)
    fast = ssao(gb.depth, cam, gb.normal, s, frame=3)[0, 0]
    pix = [(i, j) for i in range(0, 18, 3) for j in range(1, 24, 4) if bool(gb.hit[0, 0, i, j])]
    slow = slow_ssao(gb.depth, gb.normal, cam, pix, s, frame=3)
    assert any(v > 0 for v in slow.values()) and any(v == 0 for v in slow.values())
    for (i, j), v in slow.items():
        assert float(fast[i, j]) == pytest.approx(v, abs=1e-12), (i, j)


def test_projection_fold_matches_camera():
    cam = camera_at((0.1, -1.0, 0.0), (0.0, 0.5, 6.0), width=20, height=10, jitter=(0.25, -0.1))
    cam = Camera.stack([cam, camera_at((0.0, -1.0, 0.0), (0.3, 0.5, 6.0), width=20, height=10)])
    pts = torch.randn(2, 7, 3, dtype=torch.float64) + torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64)
    for c in (cam, Camera.orthographic_from_extent(3.0, 20, 10, cam.view_from_world)):
        a, t = pixel_from_view(c, torch.float64)
        h = pts @ a.transpose(1, 2) + t[:, None]
        uv, z = c.view_to_pixel(pts)
        hz = h[..., 2:] if not c.orthographic else torch.ones_like(h[..., 2:])
        assert_close(h[..., :2] / hz - 1.0 + c.jitter[:, None], uv)
        assert_close(h[..., 2], z)


def test_background_pixels_zero_and_no_nan():
    sc = AnalyticScene([Sphere((0.0, 0.0, 5.0), 1.0, 0)])
    cam = camera_at((0.0, 0.0, 0.0), (0.0, 0.0, 5.0), width=32, height=24)
    gb = sc.render(cam, 0.0)
    for variant in ("hemisphere", "sphere"):
        for normal in (gb.normal, None):
            ao = ssao(gb.depth, cam, normal, samples=8, radius=0.5, variant=variant)
            assert torch.isfinite(ao).all()
            assert float(ao[~gb.hit].abs().max()) == 0.0
            assert float(ao.min()) >= 0.0 and float(ao.max()) <= 1.0
    # a convex sphere alone is (nearly) unoccluded with the hemisphere kernel
    assert float(ssao(gb.depth, cam, gb.normal, samples=16, radius=0.3).max()) < 0.2
    # all background
    ao = ssao(torch.full((1, 1, 24, 32), math.inf), cam)
    assert float(ao.abs().max()) == 0.0


def test_estimated_normals_on_planes():
    sc, cam, gb = corner_view()
    n_est = view_normals(gb.depth, cam)
    n_true = view_normals(gb.depth, cam, gb.normal)
    # away from the corner line the one-sided differences lie in one plane: exact normals
    pos = gb.position[0]
    interior = gb.hit[0, 0] & ((pos[2] < 11.5) | (pos[1] < 0.5))
    interior[0], interior[-1], interior[:, 0], interior[:, -1] = False, False, False, False
    assert_close(n_est[0][interior], n_true[0][interior], scale=100.0)
    assert_close((n_true ** 2).sum(-1)[gb.hit[:, 0]], torch.ones(int(gb.hit.sum())), scale=10.0)
    ao_est = ssao(gb.depth, cam, None, samples=64, radius=1.0)[0, 0]
    ao_true = ssao(gb.depth, cam, gb.normal, samples=64, radius=1.0)[0, 0]
    assert float((ao_est - ao_true)[interior].abs().max()) < 0.05


def test_view_positions_match_gbuffer():
    sc, cam, gb = corner_view()
    p, hit = view_positions(gb.depth, cam)
    assert torch.equal(hit, gb.hit[:, 0])
    from tctorch.core.camera import transform_points
    pv = transform_points(cam.view_from_world, gb.position.permute(0, 2, 3, 1).double())
    assert_close(p[hit], pv[hit].float(), scale=100.0)
    sc = AnalyticScene([Sphere((0.0, 0.0, 5.0), 1.0, 0)])
    gb = sc.render(cam, 0.0)
    p, hit = view_positions(gb.depth, cam)
    assert (~hit).any() and float(p[~hit].abs().max()) == 0.0


def test_batch_equals_single_frames():
    sc, cam0, gb0 = corner_view()
    cam1 = camera_at((0.4, -1.2, 8.0), (0.0, 1.0, 11.5), width=64, height=48)
    gb1 = sc.render(cam1, 0.0)
    cams = Camera.stack([cam0, cam1])
    depth = torch.cat([gb0.depth, gb1.depth])
    normal = torch.cat([gb0.normal, gb1.normal])
    both = ssao(depth, cams, normal, samples=8, radius=1.0)
    assert torch.equal(both[:1], ssao(gb0.depth, cam0, gb0.normal, samples=8, radius=1.0))
    assert torch.equal(both[1:], ssao(gb1.depth, cam1, gb1.normal, samples=8, radius=1.0))
    # one camera broadcast over the batch
    two = ssao(torch.cat([gb0.depth, gb0.depth]), cam0, torch.cat([gb0.normal, gb0.normal]), samples=8)
    assert torch.equal(two[0], two[1])


def test_non_contiguous_and_dtypes():
    sc, cam, gb = corner_view()
    ref = ssao(gb.depth, cam, gb.normal, samples=8)
    big = torch.stack([gb.depth, gb.depth], -1)[..., 1]  # a strided view: non-contiguous
    nbig = gb.normal.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)  # channels-last strides
    assert not big.is_contiguous() and not nbig.is_contiguous()
    assert torch.equal(ssao(big, cam, nbig, samples=8), ref)
    out64 = ssao(gb.depth.double(), cam, gb.normal.double(), samples=8)
    assert out64.dtype == torch.float64
    assert float((out64 - ref.double()).abs().mean()) < 0.01  # rounding may flip a few samples
    out16 = ssao(gb.depth.half(), cam, gb.normal.half(), samples=8)
    assert out16.dtype == torch.float16 and torch.isfinite(out16).all()
    assert float((out16.float() - ref).abs().mean()) < 0.05


def test_not_differentiable_by_design():
    """AO of a depth buffer is piecewise constant in depth: no gradient is offered."""
    sc, cam, gb = corner_view(16, 12)
    d = gb.depth.double().clone().requires_grad_(True)
    out = ssao(d, cam, gb.normal.double(), samples=8)
    assert not out.requires_grad


def test_module_equals_function():
    sc, cam, gb = corner_view(32, 24)
    s = SSAOSettings(samples=12, radius=0.9, variant="sphere", radial="volume")
    m = SSAO(s)
    assert torch.equal(m(gb.depth, cam, gb.normal, frame=2), ssao(gb.depth, cam, gb.normal, s, frame=2))
    assert torch.equal(SSAO(samples=12)(gb.depth, cam), ssao(gb.depth, cam, samples=12))
    assert "samples=12" in repr(m)


def test_frames_draw_new_samples_and_tiles_rotate():
    k0, k1 = sample_kernel(8, frame=0), sample_kernel(8, frame=1)
    assert not torch.allclose(k0, k1)
    ang = rotation_angles(8, 8)
    assert len(torch.unique(ang[:4, :4])) == 16 and torch.equal(ang[:4, :4], ang[4:, 4:])
    assert float(rotation_angles(5, 7, tile=1).abs().max()) == 0.0
    assert len(torch.unique(rotation_angles(6, 6, tile=3)[:3, :3])) == 9
    sc, cam, gb = corner_view(32, 24)
    assert not torch.equal(ssao(gb.depth, cam, gb.normal, frame=0), ssao(gb.depth, cam, gb.normal, frame=1))


def test_sample_kernels():
    k = sample_kernel(4096, "hemisphere", "shell", dtype=torch.float64)
    assert_close(k.norm(dim=-1), torch.ones(4096, dtype=torch.float64))
    assert float(k[:, 2].min()) > 0
    assert float(k[:, 2].mean()) == pytest.approx(2.0 / 3.0, abs=2e-3)  # cosine-weighted: E[cos] = 2/3
    u = sample_kernel(4096, "hemisphere", "uniform", dtype=torch.float64).norm(dim=-1)
    assert float(u.mean()) == pytest.approx(0.5, abs=2e-3)
    v = sample_kernel(4096, "hemisphere", "volume", dtype=torch.float64).norm(dim=-1)
    assert float((v ** 3).mean()) == pytest.approx(0.5, abs=2e-3)  # uniform in the ball: r^3 uniform
    s = sample_kernel(16, "sphere", "volume")
    assert torch.equal(s[:8], -s[8:])
    full = sample_kernel(4096, "sphere", "shell", dtype=torch.float64)
    assert_close(full.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-12, rtol=0)
    assert float(full[:2048, 2].mean()) == pytest.approx(0.0, abs=5e-3)  # uniform on the sphere


def test_bad_input():
    cam = Camera.from_fov(60.0, 8, 6)
    good = torch.full((1, 1, 6, 8), 3.0)
    with pytest.raises(ShapeError):
        ssao(torch.full((1, 6, 8), 3.0), cam)
    with pytest.raises(ShapeError):
        ssao(torch.full((1, 2, 6, 8), 3.0), cam)
    with pytest.raises(ShapeError):
        ssao(torch.full((1, 1, 5, 8), 3.0), cam)  # camera size differs
    with pytest.raises(ShapeError):
        ssao(torch.full((3, 1, 6, 8), 3.0), Camera.stack([cam, cam]))
    with pytest.raises(DTypeError):
        ssao(torch.full((1, 1, 6, 8), 3, dtype=torch.int32), cam)
    with pytest.raises(DTypeError):
        ssao(good, "camera")
    with pytest.raises(DTypeError):
        ssao([[3.0]], cam)
    for bad in (math.nan, -1.0, 0.0, -math.inf):
        d = good.clone()
        d[0, 0, 2, 3] = bad
        with pytest.raises(NonFiniteError):
            ssao(d, cam)
    with pytest.raises(ShapeError):
        ssao(good, cam, torch.zeros(1, 3, 6, 7))
    with pytest.raises(DTypeError):
        ssao(good, cam, torch.zeros(1, 3, 6, 8, dtype=torch.int64))
    for kw in (dict(samples=0), dict(samples=2.5), dict(samples=True), dict(samples=7, variant="sphere"),
               dict(radius=0.0), dict(radius=math.inf), dict(radius=math.nan), dict(variant="cone"),
               dict(radial="gauss"), dict(bias=-0.1), dict(bias=2.0), dict(range_check=0.0), dict(tile=0),
               dict(colour=1)):
        with pytest.raises(SettingsError):
            ssao(good, cam, **kw)
    with pytest.raises(SettingsError):
        ssao(good, cam, frame=-1)
    with pytest.raises(SettingsError):
        ssao(good, cam, settings={"samples": 8})


# ------------------------------------------------------------------------ the compiled sampler
def _kernel_scene(b: int, orthographic: bool, dtype):
    """The corner with a sphere, 24 x 18 (B = 2: two cameras), rendered in ``dtype``."""
    sc = AnalyticScene([Plane((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), 0), Plane((0.0, 0.0, 12.0), (0.0, 0.0, -1.0), 1),
                        Sphere((0.4, 0.3, 10.8), 0.7, 2)])
    if orthographic:
        views = [look_at((0.0, -1.5, 8.0), (0.0, 0.5, 11.5), (0, -1, 0)),
                 look_at((0.3, -1.2, 8.0), (0.0, 0.5, 11.5), (0, -1, 0))][:b]
        cams = [Camera.orthographic_from_extent(5.0, 24, 18, v) for v in views]
    else:
        cams = [camera_at((0.0, -1.5, 8.0), (0.0, 0.5, 11.5), width=24, height=18, jitter=(0.2, -0.3)),
                camera_at((0.3, -1.2, 8.0), (0.1, 0.5, 11.5), width=24, height=18)][:b]
    gbs = [sc.render(c, 0.0, dtype=dtype) for c in cams]
    depth = torch.cat([g.depth for g in gbs])
    normal = torch.cat([g.normal for g in gbs])
    return depth, normal, (cams[0] if b == 1 else Camera.stack(cams))


def _both_paths(fn, monkeypatch):
    """``(torch path result, compiled result, compiled calls)`` of ``fn()``."""
    from tctorch.core import kernels

    calls = []
    real = kernels.ssao_occluded

    def spy(*a, **k):
        calls.append(real(*a, **k))
        return calls[-1]

    monkeypatch.setattr(kernels, "ssao_occluded", spy)
    old = kernels.set_enabled(False)
    try:
        ref = fn()
    finally:
        kernels.set_enabled(old)
    assert not calls
    return ref, fn(), calls


KERNEL_CASES = [  # (B, orthographic, normals given, settings)
    (1, False, True, dict(samples=12, radius=0.8, steps=4)),
    (2, False, False, dict(samples=8, radius=0.6, variant="sphere", radial="uniform", steps=3, bias=0.02)),
    (1, True, True, dict(samples=10, radius=0.9, radial="volume", steps=2, range_check=0.5, tile=3)),
    (2, True, False, dict(samples=6, radius=1.2, variant="sphere", radial="shell", steps=1, tile=1)),
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", range(len(KERNEL_CASES)))
def test_compiled_sampler_is_the_torch_path(isa, dtype, case, monkeypatch):
    """The compiled sampling loop (tctorch.core.kernels.ssao_occluded) gives the torch loop's occluded
    counts bit for bit, and ssao() the same AO, for every ISA variant: perspective (with jitter) and
    orthographic cameras, given and estimated normals, B = 1 and 2, both kernels and all radial laws."""
    from tctorch.core import kernels
    from tctorch.techniques.ssao import occluded, prepare_frame

    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    b, ortho, with_normals, kw = KERNEL_CASES[case]
    depth, normal, cam = _kernel_scene(b, ortho, dtype)
    normal = normal if with_normals else None
    s = SSAOSettings(**kw)
    fr = prepare_frame(depth, cam, normal, s.tile)
    kern = sample_kernel(s.samples, s.variant, s.radial, 2, torch.float64)
    ref, got, calls = _both_paths(lambda: occluded(fr, kern, s), monkeypatch)
    assert calls == [True] and got.dtype == dtype
    assert torch.equal(got, ref)
    assert len(torch.unique(ref[fr.valid])) > 2  # the counts differ from pixel to pixel
    ref_ao, got_ao, calls = _both_paths(lambda: ssao(depth, cam, normal, s, frame=2), monkeypatch)
    assert calls == [True] and torch.equal(got_ao, ref_ao)


def test_compiled_sampler_bad_input(monkeypatch):
    """Background (+inf), all-background and NaN / inf sample coordinates: the compiled sampler does what
    the torch loop does (a NaN coordinate: the torch loop runs and raises its own error)."""
    from dataclasses import replace

    from tctorch.core import kernels
    from tctorch.techniques.ssao import occluded, prepare_frame

    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    depth, normal, cam = _kernel_scene(2, False, torch.float32)
    depth[0, 0, 3:7, 5:11] = math.inf  # a hole of background
    s = SSAOSettings(samples=6, radius=0.8)
    ref, got, calls = _both_paths(lambda: ssao(depth, cam, normal, s), monkeypatch)
    assert calls == [True] and torch.equal(got, ref) and float(got[0, 0, 3:7, 5:11].abs().max()) == 0.0
    empty = torch.full_like(depth, math.inf)
    ref, got, calls = _both_paths(lambda: ssao(empty, cam, normal, s), monkeypatch)
    assert calls == [True] and torch.equal(got, ref) and float(got.abs().max()) == 0.0
    with pytest.raises(NonFiniteError):  # NaN depth: rejected before any sampling, on both paths
        depth_nan = depth.clone()
        depth_nan[0, 0, 0, 0] = math.nan
        ssao(depth_nan, cam, normal, s)
    fr = prepare_frame(depth, cam, normal, s.tile)
    kern = sample_kernel(s.samples, dtype=torch.float64)
    hp = fr.hpoints.clone()
    hp[0, 0, :3] = math.inf  # u = inf: clamped into the border, open
    hp[1, 1, 4] = -math.inf
    hp[2, 0, 5] = math.inf  # h_z = inf: (u, v) = 0 (or NaN where h_x is inf as well)
    inf_frame = replace(fr, hpoints=hp)
    ref, got, calls = _both_paths(lambda: occluded(inf_frame, kern, s), monkeypatch)
    assert calls == [True] and torch.equal(got, ref)
    hp = fr.hpoints.clone()
    hp[0, 1, 2] = math.nan
    nan_frame = replace(fr, hpoints=hp)
    errors = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            with pytest.raises(Exception) as info:
                occluded(nan_frame, kern, s)
            errors.append(type(info.value))
        finally:
            kernels.set_enabled(old)
    assert errors[0] is errors[1]


def test_compiled_sampler_falls_back_to_torch(monkeypatch):
    """The torch loop runs where the kernel must not: gradients recorded, kernels switched off, entries
    not in prepare_frame's order; the results stay those of the torch loop."""
    from dataclasses import replace

    from tctorch.core import kernels
    from tctorch.techniques.ssao import _add_alpha_fused, occluded, prepare_frame

    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    assert _add_alpha_fused(torch.float32) in (True, False) and _add_alpha_fused(torch.float64) in (True, False)
    depth, normal, cam = _kernel_scene(1, False, torch.float64)
    s = SSAOSettings(samples=4, radius=0.8)
    fr = prepare_frame(depth, cam, normal, s.tile)
    kern = sample_kernel(s.samples, dtype=torch.float64)
    ref, _, _ = _both_paths(lambda: occluded(fr, kern, s), monkeypatch)
    grad_frame = replace(fr, hpoints=fr.hpoints.clone().requires_grad_(True))
    shuffled = replace(fr, index=fr.index.flip(1))
    calls = []
    monkeypatch.setattr(kernels, "ssao_occluded", lambda *a, **k: calls.append(1))
    for frame in (grad_frame, shuffled):
        with torch.no_grad() if frame is shuffled else torch.enable_grad():
            assert torch.equal(occluded(frame, kern, s), ref)
    assert not calls


def test_batch_of_unequal_hit_counts_keeps_the_first_pixel():
    """Elements with fewer hit pixels than the batch's largest carry padding entries that name pixel 0: its AO
    (a hit there) is the element's own, as alone, not the padding's 0 (kernels on and off)."""
    from tctorch.core import kernels

    g = torch.Generator().manual_seed(0)
    cam = Camera.from_fov(60.0, 16, 12)
    z = 3.0 + torch.rand(2, 1, 12, 16, generator=g)
    z[1, :, -3:, :] = float("inf")  # element 1: 48 fewer hit pixels, pixel 0 a hit
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            both = ssao(z, cam, samples=16)
            alone = [ssao(z[k:k + 1], cam, samples=16) for k in range(2)]
        finally:
            kernels.set_enabled(old)
        assert float(alone[1][0, 0, 0, 0]) > 0  # the pixel the padding named is occluded
        assert torch.equal(both, torch.cat(alone))

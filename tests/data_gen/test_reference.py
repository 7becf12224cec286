"""Ray-traced ground truth (data_gen.reference) against analytic values and numeric integrals.

The G-buffers here are built by hand from chosen surface points and normals (a ``(1, C, 1, P)``
image of ``P`` sample points), so every expected value is known exactly; one test renders a real
G-buffer to check the alignment with a Renderer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy import integrate

import tctorch.core.camera
from data_gen.raycast import Renderer
from data_gen.reference import (
    ambient_occlusion,
    area_shadow,
    cosine_hemisphere,
    fibonacci_lattice,
    hard_shadow,
    orthonormal_basis,
)
from data_gen.scene import CameraPath, DirectionalLight, PointLight, RectLight, Scene, SceneObject, SpotLight
from tctorch import GBuffer
from tctorch.core.errors import NonFiniteError, SettingsError, ShapeError

# Monte-Carlo tolerances: the module promises a per-pixel RMS error <= 0.5/sqrt(n); averages over
# P pixels with independent rotations shrink it by sqrt(P). 4 sigma of that bound keeps the
# (deterministic, seeded) tests far from flaky while still failing on any real bias.
SIGMAS = 4.0
TESSELLATION_MARGIN = 0.03  # relative: an icosphere (subdiv 4) deviates < 0.2% from its sphere; shadow
#                             edges within 3% of the analytic radius are not tested


def quad(corner, eu, ev) -> trimesh.Trimesh:
    c, u, v = (np.asarray(x, float) for x in (corner, eu, ev))
    return trimesh.Trimesh(np.stack([c, c + u, c + u + v, c + v]), [[0, 1, 2], [0, 2, 3]], process=False)


def make_scene(*meshes, lights=()) -> Scene:
    objs = [SceneObject(f"m{i}", m) for i, m in enumerate(meshes)]
    return Scene(objs, CameraPath(eye=(0.0, 5.0, 5.0)), lights=list(lights))


def points_gbuffer(points, normals, shading=None) -> GBuffer:
    """A (1, C, 1, P) G-buffer of P hit pixels at ``points`` with geometric ``normals``."""
    p = torch.as_tensor(np.asarray(points, float), dtype=torch.float32)
    n = torch.as_tensor(np.asarray(normals, float), dtype=torch.float32).expand_as(p)
    s = n if shading is None else torch.as_tensor(np.asarray(shading, float), dtype=torch.float32).expand_as(p)
    def img(x):
        return x.T[None, :, None, :].contiguous()

    return GBuffer(hit=torch.ones(1, 1, 1, len(p), dtype=torch.bool), position=img(p), normal=img(s),
                   geometric_normal=img(n))


FLOOR = quad((-200, 0, -200), (0, 0, 400), (400, 0, 0))  # y = 0, normal +y (u x v = +z x +x = +y)
WALL_L = 200.0  # the wall x = 0, 0 <= y <= WALL_L, |z| <= WALL_L
WALL = quad((0, 0, -WALL_L), (0, WALL_L, 0), (0, 0, 2 * WALL_L))


def corner_ao_numeric(d: float, max_distance: float = math.inf, wall: float = WALL_L) -> float:
    """Cosine-weighted fraction of the hemisphere (floor point at x = d) that meets the finite wall.

    Malley: cosine-weighted directions are uniform (x, z) on the unit disk with y = sqrt(1 - x^2 -
    z^2). The ray toward x < 0 meets the wall plane at t = d / |x| (unit direction), where its
    height is y d / |x| and its lateral offset z d / |x|; it counts if both are within the wall
    and t <= max_distance. For fixed x the admissible z set is |z| in [zy, min(c, zl)].
    """
    def measure(x):
        ax = -x
        if ax * max_distance < d:
            return 0.0
        c = math.sqrt(max(0.0, 1.0 - x * x))
        zl = wall * ax / d
        zy = math.sqrt(max(0.0, 1.0 - x * x - (wall * ax / d) ** 2))
        return 2.0 * max(0.0, min(c, zl) - zy)

    lo = -1.0
    hi = -d / max_distance if math.isfinite(max_distance) else 0.0
    val, _ = integrate.quad(measure, lo, hi, limit=200, points=[-d / wall] if d / wall < 1 else None)
    return val / math.pi


def corner_ao_closed_form(d: float, max_distance: float) -> float:
    """Infinite wall: the disk segment x <= -a, a = d / max_distance, over pi."""
    a = d / max_distance
    return 0.0 if a >= 1 else (math.acos(a) - a * math.sqrt(1 - a * a)) / math.pi


@pytest.fixture(scope="module")
def corner():
    return Renderer(make_scene(FLOOR, WALL), threads=2)


# ------------------------------------------------------------------------------------- sampling
def test_sampling_helpers():
    u = fibonacci_lattice(64)
    assert u.shape == (64, 2) and float(u.min()) >= 0 and float(u.max()) < 1
    # one point per row of a 64-row grid
    assert sorted((u[:, 0] * 64).floor().long().tolist()) == list(range(64))
    d = cosine_hemisphere(fibonacci_lattice(4096))
    torch.testing.assert_close(torch.linalg.norm(d, dim=-1), torch.ones(4096, dtype=torch.float64))
    # E[cos theta] under the cosine pdf is 2/3
    assert abs(float(d[:, 2].mean()) - 2.0 / 3.0) < 1e-3
    # the tangent frame is tctorch's (its properties: tests/tctorch/test_camera.py), not a copy
    assert orthonormal_basis is tctorch.core.camera.orthonormal_basis


# ------------------------------------------------------------------------------------ AO values
def test_ao_open_plane_is_zero():
    r = Renderer(make_scene(FLOOR), threads=2)
    pts = [(x, 0.0, z) for x in (-3.0, 0.0, 5.0) for z in (-1.0, 2.0)]
    for normal in ("geometric", "shading"):
        ao = ambient_occlusion(r, points_gbuffer(pts, (0, 1, 0)), 0.0, rays=64, normal=normal)
        assert ao.shape == (1, 1, 1, 6) and ao.dtype == torch.float32
        assert float(ao.abs().max()) == 0.0


def test_ao_closed_box_is_one():
    box = trimesh.creation.box(extents=(4.0, 2.0, 4.0))  # y in [-1, 1]
    r = Renderer(make_scene(box), threads=2)
    pts = [(x, -1.0, z) for x in (-1.5, 0.0, 1.0) for z in (-1.0, 0.5)]
    ao = ambient_occlusion(r, points_gbuffer(pts, (0, 1, 0)), 0.0, rays=64)
    assert float(ao.min()) == 1.0
    # a finite max distance shorter than the box lets most rays escape unblocked
    ao_short = ambient_occlusion(r, points_gbuffer(pts, (0, 1, 0)), 0.0, rays=64, max_distance=0.5)
    assert float(ao_short.max()) < 1.0


def test_ao_corner_unbounded_is_one_half(corner):
    # Infinite wall, unbounded distance: every ray toward the wall's side hits it, and by
    # symmetry half of the cosine-weighted hemisphere points that way: 0.5 for every d.
    rays, pixels = 256, 32
    for d in (0.25, 1.0, 3.0):
        exact = corner_ao_numeric(d)
        assert abs(exact - 0.5) < 2 * d / WALL_L  # the finite wall misses only O(d / L)
        ao = ambient_occlusion(corner, points_gbuffer([(d, 0.0, 0.0)] * pixels, (0, 1, 0)), 0.0,
                               rays=rays, seed=3)
        tol = SIGMAS * 0.5 / math.sqrt(rays * pixels)
        assert abs(float(ao.mean()) - exact) < tol, (d, float(ao.mean()), exact)


def test_ao_corner_bounded_distance(corner):
    rays, pixels, rmax = 256, 32, 2.0
    for d in (0.2, 1.0, 1.6):
        closed = corner_ao_closed_form(d, rmax)
        numeric = corner_ao_numeric(d, rmax)
        assert abs(closed - numeric) < 1e-6  # the wall is much larger than max_distance
        ao = ambient_occlusion(corner, points_gbuffer([(d, 0.0, 0.0)] * pixels, (0, 1, 0)), 0.0,
                               rays=rays, max_distance=rmax, seed=1)
        tol = SIGMAS * 0.5 / math.sqrt(rays * pixels)
        assert abs(float(ao.mean()) - closed) < tol, (d, float(ao.mean()), closed)
    # beyond max_distance from the wall: nothing occludes
    ao = ambient_occlusion(corner, points_gbuffer([(2.5, 0.0, 0.0)] * 4, (0, 1, 0)), 0.0, rays=64,
                           max_distance=rmax)
    assert float(ao.max()) == 0.0


def test_ao_converges_like_inverse_sqrt(corner):
    """RMS error vs the analytic value and vs a high-ray-count result shrinks ~1/sqrt(rays)."""
    rmax = 2.0
    ds = np.linspace(0.05, 1.95, 48)
    gb = points_gbuffer([(d, 0.0, 0.0) for d in ds], (0, 1, 0))
    exact = torch.tensor([corner_ao_closed_form(d, rmax) for d in ds])
    high = ambient_occlusion(corner, gb, 0.0, rays=4096, max_distance=rmax, seed=7)[0, 0, 0].double()
    assert float((high - exact).abs().max()) < SIGMAS * 0.5 / math.sqrt(4096)
    counts = [4, 16, 64, 256]
    err_exact, err_high = [], []
    for n in counts:
        ao = ambient_occlusion(corner, gb, 0.0, rays=n, max_distance=rmax, seed=11)[0, 0, 0].double()
        err_exact.append(float(((ao - exact) ** 2).mean().sqrt()))
        err_high.append(float(((ao - high) ** 2).mean().sqrt()))
        assert err_exact[-1] <= 0.5 / math.sqrt(n), (n, err_exact[-1])  # the documented bound
    for errs in (err_exact, err_high):
        slope = np.polyfit(np.log(counts), np.log(errs), 1)[0]
        assert slope < -0.4, (slope, errs)


def test_ao_is_deterministic_and_chunking_invariant(corner):
    gb = points_gbuffer([(d, 0.0, 0.1 * d) for d in np.linspace(0.1, 3.0, 40)], (0, 1, 0))
    a = ambient_occlusion(corner, gb, 0.0, rays=32, max_distance=2.0, seed=5)
    b = ambient_occlusion(corner, gb, 0.0, rays=32, max_distance=2.0, seed=5, max_rays=100)
    c = ambient_occlusion(corner, gb, 0.0, rays=32, max_distance=2.0, seed=6)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_ao_shading_normal_below_horizon_counts_as_blocked():
    # A shading normal tilted 45 degrees on an open plane: the rays below the true surface are
    # blocked by it; the blocked fraction of the cosine lobe follows from the Malley picture.
    r = Renderer(make_scene(FLOOR), threads=2)
    a = math.radians(45.0)
    ns = (math.sin(a), math.cos(a), 0.0)
    pixels, rays = 32, 256
    gb = points_gbuffer([(0.0, 0.0, 0.0)] * pixels, (0, 1, 0), shading=[ns] * pixels)
    ao = ambient_occlusion(r, gb, 0.0, rays=rays, normal="shading", seed=2)
    # y-component of a direction (u, v, w) in the frame (t, s, n') with t in the xy-plane:
    # y = u t_y + w cos a, t = (cos a, -sin a, 0) => y = w cos a - u sin a < 0 <=> u > w (a = 45)
    # Uniform (u, v) on the disk, w = sqrt(1 - u^2 - v^2): u > w <=> u > sqrt(1 - u^2 - v^2)
    # For fixed u the admissible v satisfy v^2 > 1 - 2 u^2 within the chord |v| < sqrt(1 - u^2).
    def chord(u):
        return 2.0 * (math.sqrt(1 - u * u) - math.sqrt(max(0.0, 1 - 2 * u * u)))

    expected = integrate.quad(chord, 0.0, 1.0, points=[math.sqrt(0.5)])[0] / math.pi
    tol = SIGMAS * 0.5 / math.sqrt(rays * pixels)
    assert abs(float(ao.mean()) - expected) < tol, (float(ao.mean()), expected)
    geo = ambient_occlusion(r, gb, 0.0, rays=rays, normal="geometric")
    assert float(geo.max()) == 0.0


# -------------------------------------------------------------------------------- hard shadows
SPHERE_R, SPHERE_Y, LIGHT_Y = 1.0, 2.0, 6.0


@pytest.fixture(scope="module")
def sphere_over_plane():
    s = trimesh.creation.icosphere(subdivisions=4, radius=SPHERE_R)
    s.apply_translation((0.0, SPHERE_Y, 0.0))
    return Renderer(make_scene(FLOOR, s), threads=2)


def _plane_grid(extent: float, n: int):
    xs = np.linspace(-extent, extent, n)
    return np.array([(x, 0.0, z) for x in xs for z in xs])


def test_hard_shadow_point_light_matches_shadow_disk(sphere_over_plane):
    light = PointLight((0.0, LIGHT_Y, 0.0))
    # cone from the light tangent to the sphere: sin(alpha) = R / (H - h); disk radius H tan(alpha)
    alpha = math.asin(SPHERE_R / (LIGHT_Y - SPHERE_Y))
    rho = LIGHT_Y * math.tan(alpha)
    pts = _plane_grid(2.5 * rho, 41)
    radial = np.hypot(pts[:, 0], pts[:, 2])
    vis = hard_shadow(sphere_over_plane, points_gbuffer(pts, (0, 1, 0)), light, 0.0)[0, 0, 0].numpy()
    assert set(np.unique(vis)) <= {0.0, 1.0}
    sure = np.abs(radial - rho) > TESSELLATION_MARGIN * rho
    np.testing.assert_array_equal(vis[sure], (radial[sure] > rho).astype(np.float32))
    # facing away from the light: shadowed by itself
    down = hard_shadow(sphere_over_plane, points_gbuffer(pts[:5], (0, -1, 0)), light, 0.0)
    assert float(down.max()) == 0.0


def test_hard_shadow_directional_and_spot(sphere_over_plane):
    pts = _plane_grid(2.5, 41)
    radial = np.hypot(pts[:, 0], pts[:, 2])
    gb = points_gbuffer(pts, (0, 1, 0))
    vis = hard_shadow(sphere_over_plane, gb, DirectionalLight((0.0, -1.0, 0.0)), 0.0)[0, 0, 0].numpy()
    sure = np.abs(radial - SPHERE_R) > TESSELLATION_MARGIN * SPHERE_R
    np.testing.assert_array_equal(vis[sure], (radial[sure] > SPHERE_R).astype(np.float32))
    # a spot light straight down with a 30 degree cone lights the disk of radius H tan(30) only
    spot = SpotLight((0.0, LIGHT_Y, 0.0), (0.0, -1.0, 0.0), cone_angle=30.0)
    pts = _plane_grid(6.0, 31)
    radial = np.hypot(pts[:, 0], pts[:, 2])
    gb = points_gbuffer(pts, (0, 1, 0))
    vs = hard_shadow(sphere_over_plane, gb, spot, 0.0)[0, 0, 0].numpy()
    vp = hard_shadow(sphere_over_plane, gb, PointLight((0.0, LIGHT_Y, 0.0)), 0.0)[0, 0, 0].numpy()
    cone_r = LIGHT_Y * math.tan(math.radians(30.0))
    inside = radial < cone_r * (1 - 1e-3)
    outside = radial > cone_r * (1 + 1e-3)
    np.testing.assert_array_equal(vs[inside], vp[inside])
    assert float(vs[outside].max()) == 0.0 and float(vp[outside].min()) == 1.0
    no_cone = hard_shadow(sphere_over_plane, gb, spot, 0.0, cone=False)[0, 0, 0].numpy()
    np.testing.assert_array_equal(no_cone, vp)


# -------------------------------------------------------------------------------- area shadows
def square_blocker_visible_fraction(p, light_y, side, block_y, bside):
    """Exact visible fraction of a square light (side ``side`` at y = light_y, centred on the y
    axis) seen from floor point ``p`` past a parallel square blocker (side ``bside`` at
    y = block_y, centred): the blocker's shadow on the light plane, projected from p, is the
    square of side bside * light_y / block_y centred at p + (0 - p) * light_y / block_y."""
    k = light_y / block_y
    frac = 1.0
    for c in (p[0], p[2]):
        centre = c + (0.0 - c) * k
        lo, hi = max(-side / 2, centre - bside * k / 2), min(side / 2, centre + bside * k / 2)
        frac *= max(0.0, hi - lo) / side
    return 1.0 - frac


def test_area_shadow_matches_exact_fraction():
    side, light_y, bside, block_y = 2.0, 4.0, 1.0, 2.0
    blocker = quad((-bside / 2, block_y, -bside / 2), (0, 0, bside), (bside, 0, 0))
    light = RectLight((-side / 2, light_y, -side / 2), (side, 0, 0), (0, 0, side))  # faces -y
    r = Renderer(make_scene(FLOOR, blocker, lights=[light]), threads=2)
    pts = _plane_grid(2.0, 15)
    exact = np.array([square_blocker_visible_fraction(p, light_y, side, block_y, bside) for p in pts])
    assert exact.min() == 0.0 and exact.max() == 1.0 and ((exact > 0.05) & (exact < 0.95)).sum() > 50
    samples = 256
    vis = area_shadow(r, points_gbuffer(pts, (0, 1, 0)), light, 0.0, samples=samples, seed=4)[0, 0, 0]
    err = vis.double().numpy() - exact
    assert np.abs(err).max() <= SIGMAS * 0.5 / math.sqrt(samples)
    assert np.sqrt((err ** 2).mean()) <= 0.5 / math.sqrt(samples)
    # convergence: more samples, smaller error
    coarse = area_shadow(r, points_gbuffer(pts, (0, 1, 0)), light, 0.0, samples=16, seed=4)[0, 0, 0]
    assert np.sqrt(((coarse.double().numpy() - exact) ** 2).mean()) > np.sqrt((err ** 2).mean())


def test_area_shadow_numeric_integral_sphere(sphere_over_plane):
    # A square light above the sphere: visible fraction by a fine numerical integration over the
    # light (a 400 x 400 midpoint grid, analytic ray-sphere test) vs the stratified estimate.
    side = 2.0
    light = RectLight((-side / 2, LIGHT_Y, -side / 2), (side, 0, 0), (0, 0, side))
    pts = np.array([(x, 0.0, 0.3 * x) for x in np.linspace(0.0, 2.5, 12)])
    g = (np.arange(400) + 0.5) / 400
    lx, lz = np.meshgrid(-side / 2 + side * g, -side / 2 + side * g)
    lp = np.stack([lx.ravel(), np.full(lx.size, LIGHT_Y), lz.ravel()], 1)
    c = np.array([0.0, SPHERE_Y, 0.0])
    expected = []
    for p in pts:
        d = lp - p
        dist = np.linalg.norm(d, axis=1)
        d = d / dist[:, None]
        b = ((c - p)[None] * d).sum(1)  # the sphere lies between the floor and the light: b > 0
        disc = b * b - (((c - p) ** 2).sum() - SPHERE_R ** 2)
        expected.append(1.0 - np.mean((disc > 0) & (b > 0)))
    expected = np.array(expected)
    vis = area_shadow(sphere_over_plane, points_gbuffer(pts, (0, 1, 0)), light, 0.0, samples=1024)[0, 0, 0]
    assert np.abs(vis.double().numpy() - expected).max() < SIGMAS * 0.5 / math.sqrt(1024) + TESSELLATION_MARGIN / 3


# --------------------------------------------------------------------- real G-buffer and errors
def test_background_and_batch_with_rendered_gbuffer():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    scene = make_scene(FLOOR, box)
    r = Renderer(scene, threads=2)
    cam = scene.camera(0, 24, 16)
    o, d = cam.rays_world()
    hits = r.trace(o.reshape(-1, 3), d.reshape(-1, 3), 0.0)
    hit = hits.hit.reshape(1, 1, 16, 24)
    pos = hits.position.reshape(1, 16, 24, 3).permute(0, 3, 1, 2)
    gn = hits.geometric_normal
    gn = torch.where(((gn * d.reshape(-1, 3)).sum(-1) > 0)[:, None], -gn, gn)
    gn = gn.reshape(1, 16, 24, 3).permute(0, 3, 1, 2)
    hit[..., :3] = False  # pretend a few background pixels
    pos = pos * hit
    gn = gn * hit
    gb = GBuffer.cat([GBuffer(hit=hit, position=pos, geometric_normal=gn, normal=gn)] * 2)
    ao = ambient_occlusion(r, gb, [0.0, 0.0], rays=16, max_distance=1.0)
    assert ao.shape == (2, 1, 16, 24)
    assert float(ao[~gb.hit].abs().max()) == 0.0
    assert float(ao.min()) >= 0 and float(ao.max()) <= 1 and float(ao.max()) > 0  # box meets floor
    assert not torch.equal(ao[0], ao[1])  # independent rotations per frame
    sh = hard_shadow(r, gb, PointLight((2.0, 4.0, 1.0)), 0.0)
    assert float(sh[~gb.hit].abs().max()) == 0.0 and 0 < float(sh[gb.hit].mean()) < 1


def test_batch_dtype_and_noncontiguous_layers(sphere_over_plane):
    light = PointLight((0.5, LIGHT_Y, 0.2))
    frames = [points_gbuffer(_plane_grid(2.0 + f, 9), (0, 1, 0)) for f in range(3)]
    batch = GBuffer.cat(frames)
    single = torch.cat([hard_shadow(sphere_over_plane, g, light, 0.0) for g in frames])
    assert torch.equal(hard_shadow(sphere_over_plane, batch, light, [0.0, 0.0, 0.0]), single)
    assert torch.equal(hard_shadow(sphere_over_plane, batch.to(dtype=torch.float64), light, 0.0), single)
    # layers as non-contiguous views (channels-last storage) give the same bits
    nc = GBuffer(hit=batch.hit, position=batch.position.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2),
                 normal=batch.normal[:, :, :, :].transpose(2, 3).contiguous().transpose(2, 3),
                 geometric_normal=batch.geometric_normal.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2))
    assert not nc.position.is_contiguous()
    assert torch.equal(hard_shadow(sphere_over_plane, nc, light, 0.0), single)
    ao = ambient_occlusion(sphere_over_plane, batch, 0.0, rays=8, max_distance=2.0)
    assert torch.equal(ambient_occlusion(sphere_over_plane, nc, 0.0, rays=8, max_distance=2.0), ao)
    rect = RectLight((-1, LIGHT_Y, -1), (2, 0, 0), (0, 0, 2))
    a = area_shadow(sphere_over_plane, batch, rect, 0.0, samples=4)
    assert a.shape == (3, 1, 1, 81) and torch.equal(area_shadow(sphere_over_plane, nc, rect, 0.0, samples=4), a)


def test_bad_input(corner):
    gb = points_gbuffer([(1.0, 0.0, 0.0)], (0, 1, 0))
    with pytest.raises(SettingsError):
        ambient_occlusion(corner, gb, 0.0, rays=0)
    with pytest.raises(SettingsError):
        ambient_occlusion(corner, gb, 0.0, max_distance=0.0)
    with pytest.raises(SettingsError):
        ambient_occlusion(corner, gb, 0.0, normal="bent")
    with pytest.raises(ShapeError):
        ambient_occlusion(corner, gb, [0.0, 1.0])
    with pytest.raises(ShapeError):
        ambient_occlusion(corner, GBuffer(hit=gb.hit), 0.0)
    nan = GBuffer(hit=gb.hit, position=torch.full_like(gb.position, math.nan), normal=gb.normal)
    with pytest.raises(NonFiniteError):
        ambient_occlusion(corner, nan, 0.0)
    light = RectLight((0, 3, 0), (1, 0, 0), (0, 0, 1))
    with pytest.raises(SettingsError):
        area_shadow(corner, gb, light, 0.0, samples=10)
    with pytest.raises(SettingsError):
        hard_shadow(corner, gb, light, 0.0)
    with pytest.raises(SettingsError):
        area_shadow(corner, gb, PointLight((0, 1, 0)), 0.0)
    empty = GBuffer(hit=torch.zeros(1, 1, 2, 2, dtype=torch.bool), position=torch.zeros(1, 3, 2, 2),
                    normal=torch.zeros(1, 3, 2, 2))
    assert float(ambient_occlusion(corner, empty, 0.0).abs().max()) == 0.0

"""Shadow maps (tctorch.techniques.shadows) against the ray-traced truth on an analytic scene.

A box floats over a floor; its shadow on the floor under a directional or spot light is the convex
hull of its corners projected along the light rays, so the distance of every floor pixel from the
shadow edge is known exactly. The maps come from ``Renderer.shadow_map`` (jittered or not) and the
truth from ``data_gen.reference.hard_shadow`` on the same G-buffer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import ConvexHull

from data_gen.raycast import Renderer
from data_gen.reference import hard_shadow
from data_gen.scene import CameraPath, DirectionalLight, PointLight, RectLight, Scene, SceneObject, SpotLight
from tctorch import GBuffer
from tctorch.core.errors import DTypeError, SettingsError
from tctorch.core.frame import FrameStream
from tctorch.techniques.shadows import PixelCorrectShadows, ShadowMap, map_jitter, point_light_visibility, shadow_test
from tctorch.utils.metrics import edge_band, mean_abs_error, misclassified_fraction

FLOOR_HALF = 4.0  # the floor is the square |x|, |z| <= 4 at y = 0
BOX_CENTRE, BOX_EXTENTS = (0.0, 2.0, 0.0), (2.0, 0.5, 2.0)
IMAGE = (96, 128)  # (H, W) of the camera's G-buffer
EYE, TARGET = (0.0, 7.0, 5.0), (0.0, 0.0, 0.0)
SUN = DirectionalLight((0.3, -1.0, 0.2))
SPOT = SpotLight((0.4, 6.0, 0.3), (0.0, -1.0, 0.0), cone_angle=40.0)
EDGE_SLACK = 1.0  # texel footprints: how far from the exact shadow edge a misclassified pixel may be


def quad(corner, eu, ev) -> trimesh.Trimesh:
    c, u, v = (np.asarray(x, float) for x in (corner, eu, ev))
    return trimesh.Trimesh(np.stack([c, c + u, c + u + v, c + v]), [[0, 1, 2], [0, 2, 3]], process=False)


def floor_mesh() -> trimesh.Trimesh:
    h = FLOOR_HALF
    return quad((-h, 0, -h), (0, 0, 2 * h), (2 * h, 0, 0))  # normal +y


def box_mesh(centre=BOX_CENTRE) -> trimesh.Trimesh:
    b = trimesh.creation.box(extents=BOX_EXTENTS)
    b.apply_translation(centre)
    return b


@pytest.fixture(scope="module")
def box_scene():
    scene = Scene([SceneObject("floor", floor_mesh()), SceneObject("box", box_mesh())],
                  CameraPath(eye=EYE, target=TARGET))
    r = Renderer(scene, threads=2)
    cam = scene.camera(0, IMAGE[1], IMAGE[0])
    return r, cam, r.render(cam, 0.0)


def shadow_polygon(light) -> np.ndarray:
    """``(K, 2)`` (x, z) vertices of the box's exact shadow on the floor, counter-clockwise."""
    c = np.asarray(BOX_CENTRE)
    e = np.asarray(BOX_EXTENTS) / 2
    corners = np.array([c + e * s for s in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T])
    if isinstance(light, DirectionalLight):
        d = light.direction
        on_floor = corners - d * (corners[:, 1:2] / d[1])
    else:
        p = light.position
        on_floor = p + (corners - p) * (p[1] / (p[1] - corners[:, 1:2]))
    xz = on_floor[:, [0, 2]]
    return xz[ConvexHull(xz).vertices]


def edge_distance(points_xz: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of every ``(N, 2)`` point to the boundary of a convex polygon."""
    best = np.full(len(points_xz), np.inf)
    for a, b in zip(poly, np.roll(poly, -1, 0)):
        ab = b - a
        t = np.clip(((points_xz - a) @ ab) / (ab @ ab), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points_xz - (a + t[:, None] * ab), axis=1))
    return best


def footprint_on_floor(sm: ShadowMap, points: torch.Tensor, light) -> np.ndarray:
    """World size on the floor of one map texel at each ``(N, 3)`` floor point (the edge tolerance unit)."""
    cam = sm.camera
    fx = float(cam.intrinsics[0, 0, 0])
    _, z = cam.world_to_pixel(points[None].double())
    w = (1.0 / fx) * torch.ones_like(z[0]) if cam.orthographic else z[0] / fx
    axis = cam.world_from_view[0, :3, 2].numpy()
    return w.numpy() / abs(axis[1])  # the image plane tilted onto the floor (normal +y)


@pytest.mark.parametrize("light", [SUN, SPOT], ids=["directional", "spot"])
@pytest.mark.parametrize("jitter", [(0.0, 0.0), (0.31, -0.27)], ids=["centred", "jittered"])
def test_shadow_test_matches_ray_traced_truth(box_scene, light, jitter):
    r, cam, gb = box_scene
    sm = r.shadow_map(light, 0.0, 64, jitter=jitter)
    test = shadow_test(gb, sm)
    truth = hard_shadow(r, gb, light, 0.0)
    vis = test.visibility
    assert vis.shape == truth.shape and set(vis.unique().tolist()) <= {0.0, 1.0}
    floor = (gb.object_id == 0) & gb.hit
    pts = gb.position.permute(0, 2, 3, 1)[floor[:, 0]]
    poly = shadow_polygon(light)
    dist = edge_distance(pts[:, [0, 2]].double().numpy(), poly)
    slack = EDGE_SLACK * footprint_on_floor(sm, pts, light)
    wrong = (vis != truth)[floor].numpy()
    assert (dist[wrong] < slack[wrong]).all(), (dist[wrong] / slack[wrong]).max()
    # the shadow is there, and the truth agrees with the polygon away from its edge
    shadowed = (truth == 0)[floor].numpy()
    assert shadowed.sum() > 100
    # the box's top faces the light: no acne on it
    top = (gb.object_id == 1) & (gb.geometric_normal[:, 1:2] > 0.99) & test.inside
    assert bool(top.any()) and float(vis[top].min()) == 1.0


@pytest.mark.parametrize("jitter", [(0.0, 0.0), (0.31, -0.27)], ids=["centred", "jittered"])
def test_point_light_cube_map_matches_ray_traced_truth(box_scene, jitter):
    """A point light low over the box: its shadow on the floor spans the cube map's side faces too."""
    r, cam, gb = box_scene
    light = PointLight((0.4, 3.5, 0.3))
    faces = r.cube_shadow_maps(light, 0.0, 48, jitter=jitter)
    assert len(faces) == 6 and r.cube_shadow_maps(light, 0.0, 48, jitter=jitter)[3] is faces[3]  # cached
    vis = point_light_visibility(gb, faces)
    truth = hard_shadow(r, gb, light, 0.0)
    assert vis.shape == truth.shape and set(vis.unique().tolist()) <= {0.0, 1.0}
    per_face = shadow_test(gb, faces).inside
    assert int(per_face.any(1).sum()) == int(gb.hit.sum())  # every receiver lies in some face
    assert int((per_face.sum((0, 2, 3)) > 0).sum()) >= 3  # the floor and the box reach over several faces
    floor = (gb.object_id == 0) & gb.hit
    pts = gb.position.permute(0, 2, 3, 1)[floor[:, 0]].double()
    dist = edge_distance(pts[:, [0, 2]].numpy(), shadow_polygon(light))
    # a texel spans at most 1 / fx radians of a 90 degree face: at distance d, d / fx across the ray, and
    # d / (fx |dir_y|) on the floor
    ray = pts - torch.tensor(light.position)
    d = torch.linalg.vector_norm(ray, dim=1)
    fx = float(faces[0].camera.intrinsics[0, 0, 0])
    slack = (EDGE_SLACK * d / fx / (ray[:, 1].abs() / d)).numpy()
    wrong = (vis != truth)[floor].numpy()
    assert (dist[wrong] < slack[wrong]).all(), (dist[wrong] / slack[wrong]).max()
    assert (truth == 0)[floor].sum() > 100 and (truth == 1)[floor].sum() > 100
    with pytest.raises(SettingsError, match="PointLight"):
        r.cube_shadow_maps(SUN, 0.0, 48)
    with pytest.raises(SettingsError):
        r.cube_shadow_maps(light, 0.0, (48, 64))
    with pytest.raises(DTypeError):
        point_light_visibility(gb, faces[:5])
    with pytest.raises(SettingsError, match="cone"):
        point_light_visibility(gb, [r.shadow_map(SPOT, 0.0, 16)] * 6)


@pytest.mark.parametrize("angle", [0.0, 30.0, 60.0, 80.0])
def test_no_acne_on_a_lit_plane(angle):
    """A plane lit at up to 80 degrees from its normal is lit everywhere with the default bias."""
    r = Renderer(Scene([SceneObject("floor", floor_mesh())], CameraPath(eye=EYE, target=TARGET)), threads=2)
    a = math.radians(angle)
    gen = torch.Generator().manual_seed(1)
    xz = (torch.rand(20000, 2, generator=gen, dtype=torch.float64) * 2 - 1) * 0.9 * FLOOR_HALF
    pts = torch.stack((xz[:, 0], torch.zeros_like(xz[:, 0]), xz[:, 1]), -1).float()
    img = lambda x: x.T[None, :, None, :].contiguous()  # noqa: E731
    gb = GBuffer(hit=torch.ones(1, 1, 1, len(pts), dtype=torch.bool), position=img(pts),
                 geometric_normal=img(torch.tensor([0.0, 1.0, 0.0]).expand_as(pts)))
    sun = DirectionalLight((math.sin(a), -math.cos(a), 0.0))
    for k in range(4):  # several jitters: acne would show at some sub-texel phase
        for size in (64, 256):
            test = shadow_test(gb, r.shadow_map(sun, 0.0, size, jitter=map_jitter(k)))
            assert bool(test.inside.all())
            assert float(test.visibility.min()) == 1.0, (angle, size, k)
    # a spot light whose rays meet the plane at 60 - 80 degrees
    axis = (math.sin(math.radians(70.0)), -math.cos(math.radians(70.0)), 0.0)
    spot = SpotLight((-1.2 - 1.0 * axis[0] / axis[1], 1.0, 0.0), axis, cone_angle=10.0)
    test = shadow_test(gb, r.shadow_map(spot, 0.0, 128))
    assert bool(test.inside.any())
    assert float(test.visibility[test.inside].min()) == 1.0


def test_shadow_map_jitter_and_projection(box_scene):
    """A jittered map holds the depth along the jittered rays; its camera projects texel samples exactly."""
    r, _, _ = box_scene
    sm = r.shadow_map(SUN, 0.0, (24, 32), jitter=(0.25, -0.5))
    assert sm.depth.shape == (1, 1, 24, 32) and sm.kind == "directional"
    assert sm.camera.jitter.tolist() == [[0.25, -0.5]]
    o, d = sm.camera.rays_world(jittered=True)
    hits = r.trace(o[0].reshape(-1, 3), d[0].reshape(-1, 3), 0.0)
    ref = torch.where(hits.hit, hits.t, torch.inf).reshape(1, 1, 24, 32)
    np.testing.assert_allclose(sm.depth.numpy(), ref.numpy(), rtol=1e-5)
    # the surface point of texel (i, k) projects to offset 0 from its sample, texel (i, k)
    pts = hits.position.reshape(24, 32, 3)
    gb = GBuffer(hit=hits.hit.reshape(1, 1, 24, 32), position=pts.permute(2, 0, 1)[None].contiguous())
    t = shadow_test(gb, sm)
    ok = t.inside[0, 0]
    assert float(ok.float().mean()) > 0.2
    np.testing.assert_allclose(t.offset[0][:, ok].numpy(), 0.0, atol=2e-3)
    index = torch.arange(24 * 32).reshape(24, 32)
    assert torch.equal(t.texel[0, 0][ok], index[ok])
    assert float(t.visibility[0, 0][ok].min()) == 1.0  # each surface sees itself lit


def test_shadow_map_cache_and_lights():
    moving = SceneObject("box", box_mesh((0.0, 0.0, 0.0)), motion=lambda t: np.array(
        [[1, 0, 0, 0.5 * t], [0, 1, 0, 2.0], [0, 0, 1, 0], [0, 0, 0, 1]], float))
    still = Scene([SceneObject("floor", floor_mesh()), SceneObject("box", box_mesh())], CameraPath(eye=EYE))
    r = Renderer(still, threads=1)
    a = r.shadow_map(SUN, 0.0, 32)
    assert r.shadow_map(SUN, 5.0, 32) is a and r.shadow_map_renders == 1  # nothing moves: one render
    assert r.shadow_map(SUN, 0.0, 32, jitter=map_jitter(0)) is a  # frame 0's map is the unjittered one
    r.shadow_map(SUN, 0.0, 32, jitter=(0.1, 0.2))
    r.shadow_map(SUN, 0.0, 48)
    assert r.shadow_map_renders == 3
    rm = Renderer(Scene([SceneObject("floor", floor_mesh()), moving], CameraPath(eye=EYE)), threads=1)
    m0 = rm.shadow_map(SUN, 0.0, 32)
    assert rm.shadow_map(SUN, 0.0, 32) is m0
    m1 = rm.shadow_map(SUN, 1.0, 32)
    assert rm.shadow_map_renders == 2 and not torch.equal(m0.depth, m1.depth)
    assert m1.same_view(m0)  # fit_time=0: one light view for the whole sequence
    assert rm.shadow_map(SUN, 1.0, 32, fit_time=None).camera is not None
    # dynamic texels: those that see an object that moved (since the given time; None: any that can)
    assert bool(m1.dynamic.any()) and not bool(m1.dynamic.all())
    assert not bool(rm.shadow_map(SUN, 1.0, 32, moved_since=1.0).dynamic.any())
    assert torch.equal(rm.shadow_map(SUN, 1.0, 32, moved_since=0.0).dynamic, m1.dynamic)
    assert not bool(a.dynamic.any())
    spot = r.shadow_map(SPOT, 0.0, 32)
    assert spot.kind == "spot" and spot.cone_angle == 40.0 and not spot.camera.orthographic
    with pytest.raises(SettingsError, match="cube map"):
        r.shadow_map(PointLight((0.0, 5.0, 0.0)), 0.0, 32)
    with pytest.raises(SettingsError, match="area light|DirectionalLight"):
        r.shadow_map(RectLight((0, 5, 0), (1, 0, 0), (0, 0, 1)), 0.0, 32)
    for bad in (0, (32,), 2.5, (8, -1)):
        with pytest.raises(SettingsError):
            r.shadow_map(SUN, 0.0, bad)
    with pytest.raises(SettingsError):
        r.shadow_map(SUN, 0.0, 32, jitter=(0.7, 0.0))


def test_directional_map_fitted_to_the_view():
    """view= fits the sun's map to what a camera sees: finer texels, every visible receiver inside, and
    the shadow still within one (finer) texel footprint of the exact edge."""
    scene = Scene([SceneObject("floor", floor_mesh()), SceneObject("box", box_mesh())],
                  CameraPath(eye=(1.5, 3.0, 3.0), target=(1.0, 0.0, 1.0)))
    r = Renderer(scene, threads=2)
    cam = scene.camera(0, 64, 48)
    gb = r.render(cam, 0.0)
    whole, fitted = r.shadow_map(SUN, 0.0, 48), r.shadow_map(SUN, 0.0, 48, view=cam)
    f_whole, f_fit = (float(m.camera.intrinsics[0, 0, 0]) for m in (whole, fitted))
    assert f_fit > 1.4 * f_whole  # the view sees a part of the scene: texels at least 1.4x finer
    assert fitted.same_view(r.shadow_map(SUN, 0.0, 48, jitter=(0.2, 0.1), view=cam))  # jitter aside, one view
    test = shadow_test(gb, fitted)
    assert bool(test.inside[gb.hit].all())
    truth = hard_shadow(r, gb, SUN, 0.0)
    floor = (gb.object_id == 0) & gb.hit
    pts = gb.position.permute(0, 2, 3, 1)[floor[:, 0]]
    dist = edge_distance(pts[:, [0, 2]].double().numpy(), shadow_polygon(SUN))
    slack = EDGE_SLACK * footprint_on_floor(fitted, pts, SUN)
    wrong = (test.visibility != truth)[floor].numpy()
    assert (dist[wrong] < slack[wrong]).all(), (dist[wrong] / slack[wrong]).max()
    assert (truth == 0)[floor].sum() > 50
    with pytest.raises(SettingsError):
        r.shadow_map(SPOT, 0.0, 48, view=cam)
    with pytest.raises(SettingsError):
        r.shadow_map(SUN, 0.0, 48, view="camera")


def test_light_inside_geometry_is_dark(box_scene):
    """A spot light inside the (closed) box sees only its inside: every receiver outside is shadowed."""
    r, _, gb = box_scene
    spot = SpotLight(BOX_CENTRE, (0.0, -1.0, 0.0), cone_angle=60.0)
    vis = shadow_test(gb, r.shadow_map(spot, 0.0, 64)).visibility
    truth = hard_shadow(r, gb, spot, 0.0)
    assert float(truth.max()) == 0.0 and float(vis.max()) == 0.0


def _band_errors(out, truth, band):
    return float(mean_abs_error(out, truth, band)), float(misclassified_fraction(out, truth, band))


def test_pixel_correct_converges_held_still(box_scene):
    """Held still, 60 jittered frames of a 48^2 map classify the edge band better than a plain 192^2 map."""
    r, cam, gb = box_scene
    truth = hard_shadow(r, gb, SUN, 0.0)
    band = edge_band(truth, gb.hit)
    assert int(band.sum()) > 200
    plain = shadow_test(gb, r.shadow_map(SUN, 0.0, 192)).visibility
    stream, pcs = FrameStream(), PixelCorrectShadows()
    first = None
    for k in range(60):
        out = pcs.update(stream.next(gb, cam), r.shadow_map(SUN, 0.0, 48, jitter=map_jitter(k)))
        first = out if first is None else first
        assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    assert pcs.frames == 60 and bool(pcs.valid[gb.hit].all())
    _, wrong_first = _band_errors(first, truth, band)
    _, wrong_pcs = _band_errors(out, truth, band)
    _, wrong_plain = _band_errors(plain, truth, band)
    assert wrong_pcs < wrong_plain < wrong_first, (wrong_pcs, wrong_plain, wrong_first)
    # the confidence-weighted mean gets there in 30 frames, and in mean |f - truth| as well
    stream, weighted = FrameStream(), PixelCorrectShadows(update="weighted", exponent_still=16.0)
    for k in range(30):
        out = weighted.update(stream.next(gb, cam), r.shadow_map(SUN, 0.0, 48, jitter=map_jitter(k)))
    err_w, wrong_w = _band_errors(out, truth, band)
    err_plain, _ = _band_errors(plain, truth, band)
    assert err_w < err_plain and wrong_w < wrong_plain, (err_w, err_plain, wrong_w, wrong_plain)
    # the nearest sample gets there in 30 frames too (binary: both errors are the misclassified fraction)
    stream, nearest = FrameStream(), PixelCorrectShadows(update="nearest")
    for k in range(30):
        out = nearest.update(stream.next(gb, cam), r.shadow_map(SUN, 0.0, 48, jitter=map_jitter(k)))
    err_n, wrong_n = _band_errors(out, truth, band)
    assert err_n < err_plain and wrong_n < wrong_plain, (err_n, err_plain, wrong_n, wrong_plain)
    assert set(out[gb.hit].unique().tolist()) <= {0.0, 1.0}


def test_moving_occluder_leaves_no_ghost():
    """The box jumps away after the history converged: its old shadow is gone at once (map change test)."""
    def motion(t):
        return np.array([[1, 0, 0, 0.0 if t < 10 else 3.0], [0, 1, 0, 2.0], [0, 0, 1, 0], [0, 0, 0, 1]], float)

    scene = Scene([SceneObject("floor", floor_mesh()), SceneObject("box", box_mesh((0.0, 0.0, 0.0)), motion=motion)],
                  CameraPath(eye=EYE, target=TARGET))
    r = Renderer(scene, threads=2)
    cam = scene.camera(0, IMAGE[1], IMAGE[0])
    truths = [hard_shadow(r, r.render(cam, float(k)), SUN, float(k)) for k in (9, 11)]
    results = {}
    for invalidate in (True, False):
        # fast_motion: keep m = m_still through the jump, so that only the invalidation differs
        stream, pcs = FrameStream(), PixelCorrectShadows(invalidate_moving=invalidate, fast_motion=1e6)
        changed = []
        for k in range(12):
            t = float(k)
            gb = r.render(cam, t, prev=(cam, t - 1.0))
            sm = r.shadow_map(SUN, t, 64, jitter=map_jitter(k), moved_since=t - 1.0)
            out = pcs.update(stream.next(gb, cam), sm)
            changed.append(int(pcs.changed.sum()))
        results[invalidate] = (out, shadow_test(gb, sm).visibility, changed)
    out, plain, changed = results[True]
    # the jump, and (almost) nothing while the box stood: a silhouette corner inside a 2x2 of samples
    # can hide one side from all four (changed_texels' notes)
    assert changed[10] > 500 and sum(changed[1:10]) <= 0.02 * changed[10], changed
    recent = gb.hit & (truths[0] != truths[1])  # truth changed in the last 2 frames
    assert int(recent.sum()) > 500
    err_pcs = float(mean_abs_error(out, truths[1], recent))
    err_plain = float(mean_abs_error(plain, truths[1], recent))
    err_ghost = float(mean_abs_error(results[False][0], truths[1], recent))
    assert err_pcs <= err_plain + 0.01, (err_pcs, err_plain)  # equal in expectation: both rest on 1-2 tests
    assert err_ghost > 0.3 > err_pcs, (err_ghost, err_pcs)


def test_pixel_correct_with_a_point_light(box_scene):
    """A point light's cube map: each pixel is decided by its face (point_light_visibility's rule), with that
    face's texel offset; frame 0 is the plain cube-map test, the jittered frames converge below a plain cube
    map of twice the resolution, no face's sample decides another face's pixel, and a change of light (a
    single map after the cube map) drops the history."""
    from tctorch.core import kernels
    from tctorch.techniques.shadows import CUBE_GAP

    r, cam, gb = box_scene
    light = PointLight((0.4, 3.5, 0.3))
    truth = hard_shadow(r, gb, light, 0.0)
    band = edge_band(truth, gb.hit)
    assert int(band.sum()) > 1000
    size, frames = 24, 16
    for update in ("ema", "weighted"):
        faces = r.cube_shadow_maps(light, 0.0, size, jitter=map_jitter(0))
        assert torch.equal(PixelCorrectShadows(update=update).update(FrameStream().next(gb, cam), faces),
                           point_light_visibility(gb, faces))
    runs = []
    for native_on in (True, False):  # the compiled selection and the torch code, on the first frames
        old = kernels.set_enabled(native_on)
        try:
            stream, pcs, outs = FrameStream(), PixelCorrectShadows(), []
            for k in range(frames if native_on else 3):
                faces = r.cube_shadow_maps(light, 0.0, size, jitter=map_jitter(k))
                outs.append(pcs.update(stream.next(gb, cam), faces))
                if not native_on or 2 < k < frames - 1:  # the checks below on the first frames and the last
                    continue
                full = shadow_test(gb, faces)
                face = (pcs.sample[:, 0:1] // (size + CUBE_GAP)).long()
                inside = pcs.test.inside
                # the stored sample lies in the deciding face's columns; the offset is that face's
                assert bool(inside[gb.hit].all()) and int(face.min()) >= 0 and int(face.max()) < 6
                assert torch.equal(pcs.test.visibility, point_light_visibility(gb, faces))
                want = torch.gather(full.offset, 1, torch.cat((2 * face, 2 * face + 1), 1))
                assert torch.equal(torch.where(inside, pcs.test.offset, 0.0), torch.where(inside, want, 0.0))
                if k == 0:
                    assert torch.equal(outs[0], point_light_visibility(gb, faces))
                    first_faces = face
            runs.append(outs)
        finally:
            kernels.set_enabled(old)
    assert all(torch.equal(a, b) for a, b in zip(*runs))
    assert torch.equal(face, first_faces)  # the camera is held: each pixel keeps its face's samples
    # the map-change test is conservative on perspective faces (a few texels at silhouettes and face edges)
    assert len(set(face[gb.hit].tolist())) >= 3 and float(pcs.valid[gb.hit].float().mean()) > 0.95
    plain2 = point_light_visibility(gb, r.cube_shadow_maps(light, 0.0, 2 * size))
    wrong_first = float(misclassified_fraction(runs[0][0], truth, band))
    wrong_last = float(misclassified_fraction(runs[0][-1], truth, band))
    wrong_plain2 = float(misclassified_fraction(plain2, truth, band))
    assert wrong_last < wrong_plain2 < wrong_first, (wrong_last, wrong_plain2, wrong_first)
    # a single map after the cube map: another light view, no history
    pcs.update(stream.next(gb, cam), r.shadow_map(SPOT, 0.0, size))
    assert not bool(pcs.valid.any())
    with pytest.raises(DTypeError, match="six"):
        pcs.update(stream.next(gb, cam), faces[:5])
    odd = list(faces)
    odd[2] = r.cube_shadow_maps(light, 0.0, size, jitter=(0.1, 0.2))[2]
    with pytest.raises(SettingsError, match="jitter"):
        pcs.update(stream.next(gb, cam), odd)
    with pytest.raises(DTypeError, match="ShadowMap"):
        pcs.update(stream.next(gb, cam), "faces")


def test_pixel_correct_settled_skip_with_a_point_light(box_scene):
    """A point light's cube map held still (frames marked static): the settled-pixel skip tests the
    unsettled and refreshed pixels only, their gathered test is the full cube-map test there (the deciding
    face's), and the output stays within a few pixels of the no-skip run's, never worse against the truth."""
    r, cam, gb = box_scene
    light = PointLight((0.4, 3.5, 0.3))
    truth = hard_shadow(r, gb, light, 0.0)
    size, frames = 24, 6
    cubes = [r.cube_shadow_maps(light, 0.0, size, jitter=map_jitter(k)) for k in range(frames)]
    runs = {}
    for settle in (True, False):
        stream, pcs, outs = FrameStream(), PixelCorrectShadows(settle=settle, settle_frames=2), []
        for k, faces in enumerate(cubes):
            outs.append(pcs.update(stream.next(gb, cam, scene_static=True), faces))
            if settle and k == frames - 1:
                assert pcs.reused > 0.5 * int(gb.hit.sum())
                idx = pcs.tested[0, 0].reshape(-1).nonzero()[:, 0]
                full = PixelCorrectShadows(settle=False)._light_test(gb.position, gb.geometric_normal, gb.hit,
                                                                     tuple(faces))[0]
                for name in ("visibility", "offset", "texel", "inside"):
                    got = getattr(pcs.test, name)[0, :, 0, :idx.numel()]
                    want = getattr(full, name)[0].reshape(getattr(full, name).shape[1], -1)[:, idx]
                    assert torch.equal(got, want), name
        runs[settle] = outs
    hit = gb.hit
    for a, b in zip(runs[True], runs[False], strict=True):
        assert int((a != b).sum()) <= 0.001 * int(hit.sum())
    err_on, err_off = (float(mean_abs_error(runs[s][-1], truth, hit)) for s in (True, False))
    assert err_on <= err_off + 2.0 / int(hit.sum()), (err_on, err_off)

"""The Embree renderer (data_gen.raycast): hits, G-buffers, motion vectors, light depth maps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from trimesh.ray.ray_triangle import RayMeshIntersector

from data_gen.raycast import RAY_OFFSET_RELATIVE, Hits, Renderer, offset_ray_origin, render_sequence
from data_gen.scene import CameraPath, DirectionalLight, PointLight, Scene, SceneObject, SpotLight, rigid_transform
from data_gen.scenes import get_scene
from tctorch import Camera, GBuffer
from tctorch.core.camera import halton_jitter, look_at
from tctorch.core.errors import SettingsError, ShapeError

W, H = 48, 32  # small images keep the file fast
T_REL = 1e-4  # relative ray-distance agreement with trimesh's float64 intersector (float32 Embree hits)
SPHERE_SUBDIV = 5  # icosphere level of the analytic-sphere tests: edge angle ~0.035 rad
SAGITTA_REL = 2e-3  # relative distance error allowed against a true sphere hit head-on (tessellation)
SAGITTA = 3e-4  # unit-sphere tessellation gap at level 5 (~ (edge/sqrt 3)^2 / 2), divided by the incidence cosine
NORMAL_COS = 0.999  # interpolated vertex normal vs analytic sphere normal (~2.6 degrees)
PIXEL_TOL = 2e-3  # pixels: float32 projection of a float32 hit point
FOOTPRINT_TOL = 1.5  # surface-point match at the nearest previous pixel, in pixel footprints (<= 0.71 by geometry)
GRAZING_COS = 0.25  # pixels seen more obliquely than this are left out of footprint comparisons
VISIBLE_REL = 1e-3  # relative distance agreement that marks a previous-frame point as visible


TRIMESH_SUBDIV = 3  # sphere level for comparisons with trimesh's pure-python intersector (slow per triangle)


def _sphere_plane_scene(offset=(0.0, 0.0, 0.0), moving=True, camera_moves=True, fps=24.0, subdiv=SPHERE_SUBDIV):
    off = np.asarray(offset, dtype=np.float64)
    ground = trimesh.Trimesh(np.array([[-6, 0, -6], [6, 0, -6], [6, 0, 6], [-6, 0, 6]], float) + off,
                             np.array([[0, 2, 1], [0, 3, 2]]), process=False)
    sphere = trimesh.creation.icosphere(subdivisions=subdiv, radius=1.0)
    box = trimesh.creation.box((0.8, 0.8, 0.8))
    box.apply_translation(off + (-2.0, 0.4, -1.0))
    if moving:
        def motion(t):
            return rigid_transform(off + (1.5 * math.sin(t), 1.0, 0.5 * t), axis=(0, 1, 0), angle=0.7 * t)
    else:
        sphere.apply_translation(off + (0.0, 1.0, 0.0))
        motion = None
    objs = [SceneObject("ground", ground, (0.5, 0.5, 0.5)), SceneObject("box", box, (0.2, 0.4, 0.8)),
            SceneObject("sphere", sphere, (0.8, 0.3, 0.2), motion)]
    if camera_moves:
        def eye(t):
            return off + np.array([5.0 * math.sin(0.3 * t), 2.5, 5.0 * math.cos(0.3 * t)])
    else:
        eye = tuple(off + (0.0, 2.5, 5.0))
    return Scene(objs, CameraPath(eye=eye, target=tuple(off + (0.0, 0.8, 0.0)), fov_y=50.0), fps=fps)


@pytest.fixture(scope="module")
def moving_scene():
    s = _sphere_plane_scene(fps=4.0)  # large steps: several pixels of motion per frame
    return s, Renderer(s)


def _world_mesh(scene, t):
    """All objects placed at time t, merged, with per-triangle object ids."""
    meshes, ids = [], []
    for i, o in enumerate(scene.objects):
        m = o.mesh.copy()
        m.apply_transform(scene.world_from_object(i, t))
        meshes.append(m)
        ids.append(np.full(len(m.faces), i))
    return trimesh.util.concatenate(meshes), np.concatenate(ids)


# ------------------------------------------------------------------------------ trace / occluded
def test_trace_matches_trimesh_ray_triangle():
    scene = _sphere_plane_scene(fps=4.0, subdiv=TRIMESH_SUBDIV)
    r = Renderer(scene)
    t = 0.7
    rng = np.random.default_rng(0)
    n = 400
    origins = rng.uniform(-1, 1, (n, 3)) * [3, 0.5, 3] + [0, 3.0, 6.0]
    targets = rng.uniform(-1, 1, (n, 3)) * [2.5, 1.0, 2.5] + [0, 1.0, 0]
    dirs = targets - origins
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = r.trace(torch.tensor(origins), torch.tensor(dirs), t)
    mesh, tri_obj = _world_mesh(scene, t)
    tri, ray, loc = RayMeshIntersector(mesh).intersects_id(origins, dirs, multiple_hits=False, return_locations=True)
    t_ref = np.full(n, np.inf)
    obj_ref = np.full(n, -1)
    t_ref[ray] = np.linalg.norm(loc - origins[ray], axis=1)
    obj_ref[ray] = tri_obj[tri]
    hit = hits.hit.numpy()
    assert hit.sum() > n // 2
    np.testing.assert_array_equal(hit, np.isfinite(t_ref))
    np.testing.assert_allclose(hits.t.numpy()[hit], t_ref[hit], rtol=T_REL)
    np.testing.assert_array_equal(hits.object_id.numpy(), obj_ref)
    np.testing.assert_allclose(hits.position.numpy()[hit], origins[hit] + t_ref[hit, None] * dirs[hit], atol=1e-4)
    # the reported geometric normal is the hit triangle's own (unflipped) face normal
    ref_n = mesh.face_normals[tri]
    order = np.argsort(ray)
    np.testing.assert_allclose(hits.geometric_normal.numpy()[ray[order]], ref_n[order], atol=1e-5)


def test_hits_layout_and_misses(moving_scene):
    _, r = moving_scene
    o = torch.tensor([[0.0, 3.0, 6.0], [0.0, 3.0, 6.0], [0.0, 30.0, 0.0]])
    d = torch.tensor([[0.0, -0.6, -0.8], [0.0, 0.6, 0.8], [0.0, 1.0, 0.0]])
    h = r.trace(o, d, 0.0)
    assert isinstance(h, Hits)
    assert h.t.shape == (3,) and h.t.dtype == torch.float32
    assert h.object_id.dtype == torch.int32 and h.primitive_id.dtype == torch.int32
    assert h.barycentric.shape == (3, 2) and h.geometric_normal.shape == (3, 3) and h.position.shape == (3, 3)
    assert h.hit.tolist() == [True, False, False]
    assert torch.isinf(h.t[1:]).all() and (h.object_id[1:] == -1).all() and (h.primitive_id[1:] == -1).all()
    assert (h.position[1:] == 0).all() and (h.geometric_normal[1:] == 0).all()
    assert torch.linalg.vector_norm(h.geometric_normal[0]).item() == pytest.approx(1.0, abs=1e-6)
    # tmax cuts hits off; float64 origins are accepted
    assert not r.trace(o.double(), d, 0.0, tmax=0.5).hit.any()


def test_occluded_agrees_with_trace(moving_scene):
    _, r = moving_scene
    rng = np.random.default_rng(1)
    n = 600
    o = torch.tensor(rng.uniform(-1, 1, (n, 3)) * [4, 0.2, 4] + [0, 2.0, 0], dtype=torch.float32)
    d = torch.tensor(rng.normal(size=(n, 3)), dtype=torch.float32)
    d = d / torch.linalg.vector_norm(d, dim=1, keepdim=True)
    tmax = torch.tensor(rng.uniform(0.1, 8.0, n), dtype=torch.float32)
    for t in (0.0, 1.3):
        h = r.trace(o, d, t)
        occ = r.occluded(o, d, t, tmax)
        assert occ.dtype == torch.bool and occ.shape == (n,)
        close = (h.t - tmax).abs() < 1e-4 * tmax  # ties at tmax are not decidable in float32
        np.testing.assert_array_equal(occ[~close].numpy(), (h.t < tmax)[~close].numpy())
        assert occ.any() and not occ.all()
    assert not r.occluded(o, d, 0.0, 0.0).any()


def test_offset_ray_origin_scale_aware():
    p = torch.tensor([[0.0, 0.0, 0.0], [1e5, 0.0, 0.0]])
    n = torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    q = offset_ray_origin(p, n, scale=10.0)
    assert q[0, 1].item() == pytest.approx(RAY_OFFSET_RELATIVE * 10.0)
    assert q[1, 1].item() == pytest.approx(RAY_OFFSET_RELATIVE * 1e5)
    assert torch.equal(q[:, 0], p[:, 0])
    with pytest.raises(ShapeError):
        offset_ray_origin(p, n[:1])
    with pytest.raises(TypeError):
        offset_ray_origin(p.long(), n)


def test_trace_bad_input(moving_scene):
    _, r = moving_scene
    o, d = torch.zeros(4, 3), torch.ones(4, 3)
    with pytest.raises(ShapeError):
        r.trace(o, d[:3], 0.0)
    with pytest.raises(ShapeError):
        r.trace(o[:, :2], d[:, :2], 0.0)
    with pytest.raises(TypeError):
        r.trace(o.int(), d, 0.0)
    with pytest.raises(ValueError):
        r.trace(o * np.nan, d, 0.0)
    with pytest.raises(ValueError):
        r.trace(o, d, 0.0, tmax=-1.0)
    with pytest.raises(ShapeError):
        r.occluded(o, d, 0.0, torch.ones(3))
    empty = r.trace(torch.zeros(0, 3), torch.zeros(0, 3), 0.0)
    assert empty.t.shape == (0,)


# ------------------------------------------------------------------------------ G-buffer geometry
def _render(r, scene, frame, w=W, h=H, jitter=(0.0, 0.0), prev=True, **kw):
    cam = scene.camera(frame, w, h, jitter)
    p = (scene.camera(frame - 1, w, h), scene.time(frame - 1)) if prev else None
    return cam, r.render(cam, scene.time(frame), prev=p, **kw)


def test_gbuffer_layers_and_background():
    scene = _sphere_plane_scene(moving=True)
    r = Renderer(scene)
    cam, gb = _render(r, scene, 2)
    nx = (scene.camera(3, W, H), scene.time(3))
    gb = r.render(cam, scene.time(2), prev=(scene.camera(1, W, H), scene.time(1)), next=nx)
    assert isinstance(gb, GBuffer) and gb.shape == (1, H, W)
    for name, c in GBuffer.CHANNELS.items():
        t = getattr(gb, name)
        assert t is not None and t.shape == (1, c, H, W), name
        assert not torch.isnan(t.float()).any(), name
    hit = gb.hit[0, 0]
    assert hit.any() and (~hit).any()  # sky at the top
    bg = ~hit
    for name in ("depth", "distance", "prev_depth"):
        assert torch.isinf(getattr(gb, name)[0, 0][bg]).all()
    for name in ("position", "normal", "geometric_normal", "albedo", "barycentric", "object_coordinates",
                 "motion", "motion_forward"):
        assert (getattr(gb, name)[0][:, bg] == 0).all(), name
    assert (gb.object_id[0, 0][bg] == -1).all() and (gb.primitive_id[0, 0][bg] == -1).all()
    assert torch.isfinite(gb.depth[0, 0][hit]).all() and torch.isfinite(gb.motion).all()
    # albedo and ids agree with the scene
    for i, o in enumerate(scene.objects):
        sel = gb.object_id[0, 0] == i
        if sel.any():
            np.testing.assert_allclose(gb.albedo[0][:, sel].T.numpy(), np.tile(o.albedo, (int(sel.sum()), 1)),
                                       rtol=1e-6)
            assert (gb.primitive_id[0, 0][sel] < len(o.mesh.faces)).all()


def test_depth_and_normals_against_analytic_sphere_and_plane():
    scene = _sphere_plane_scene(moving=False, camera_moves=False)
    r = Renderer(scene)
    jit = (0.3, -0.2)
    cam, gb = _render(r, scene, 0, w=96, h=64, jitter=jit, prev=False)
    o, d = cam.rays_world(jittered=True, dtype=torch.float64)
    o, d = o[0].reshape(-1, 3).numpy(), d[0].reshape(-1, 3).numpy()
    oid = gb.object_id[0, 0].reshape(-1).numpy()
    dist = gb.distance[0, 0].reshape(-1).numpy().astype(np.float64)
    nrm = gb.normal[0].reshape(3, -1).T.numpy()
    pos = gb.position[0].reshape(3, -1).T.numpy()
    # sphere: radius 1 at (0, 1, 0)
    s = oid == 2
    assert s.sum() > 200
    oc = o[s] - [0.0, 1.0, 0.0]
    b = (oc * d[s]).sum(1)
    t_true = -b - np.sqrt(b * b - ((oc * oc).sum(1) - 1.0))
    true_n = pos[s] - [0.0, 1.0, 0.0]
    true_n /= np.linalg.norm(true_n, axis=1, keepdims=True)
    cos_inc = np.abs((true_n * d[s]).sum(1))
    assert (np.abs(dist[s] - t_true) <= SAGITTA / np.maximum(cos_inc, 1e-3) + 1e-5 * t_true).all()
    assert ((nrm[s] * true_n).sum(1) > NORMAL_COS).all()
    # ground plane y = 0: exact up to float32
    g = oid == 0
    assert g.sum() > 200
    np.testing.assert_allclose(dist[g], -o[g, 1] / d[g, 1], rtol=1e-5)
    np.testing.assert_allclose(pos[g, 1], 0.0, atol=1e-5)
    np.testing.assert_allclose(nrm[g], np.tile([0.0, 1.0, 0.0], (g.sum(), 1)), atol=1e-6)
    # depth is the view z of the position; the position projects to pixel centre + jitter
    hit = oid >= 0
    xy, z = cam.world_to_pixel(torch.tensor(pos[hit], dtype=torch.float64)[None])
    np.testing.assert_allclose(z[0].numpy(), gb.depth[0, 0].reshape(-1).numpy()[hit], rtol=1e-5)
    centres = np.stack(np.meshgrid(np.arange(96) + 0.5, np.arange(64) + 0.5), -1).reshape(-1, 2)[hit] + jit
    np.testing.assert_allclose(xy[0].numpy(), centres, atol=PIXEL_TOL)
    # the face normal faces the camera; the shading normal lies on the same side of the surface
    gn = gb.geometric_normal[0].reshape(3, -1).T.numpy()
    assert ((gn[hit] * d[hit]).sum(1) <= 0).all()
    assert ((nrm[hit] * gn[hit]).sum(1) > 0).all()
    # flat faces (the box) keep their face normal: corners split at the crease angle
    b = oid == 1
    assert b.sum() > 20
    np.testing.assert_allclose(nrm[b], gn[b], atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(gn[hit], axis=1), 1.0, atol=1e-5)
    # static object: object coordinates are world coordinates
    np.testing.assert_allclose(gb.object_coordinates.numpy(), gb.position.numpy(), atol=1e-6)


def test_gbuffer_hits_match_trimesh_on_camera_rays():
    scene = _sphere_plane_scene(moving=True, subdiv=TRIMESH_SUBDIV)
    r = Renderer(scene)
    t = scene.time(3)
    cam, gb = _render(r, scene, 3, prev=False)
    o, d = cam.rays_world(jittered=True, dtype=torch.float64)
    o, d = o[0].reshape(-1, 3).numpy(), d[0].reshape(-1, 3).numpy()
    mesh, tri_obj = _world_mesh(scene, t)
    tri, ray, loc = RayMeshIntersector(mesh).intersects_id(o, d, multiple_hits=False, return_locations=True)
    t_ref = np.full(len(o), np.inf)
    t_ref[ray] = np.linalg.norm(loc - o[ray], axis=1)
    hit = gb.hit[0, 0].reshape(-1).numpy()
    np.testing.assert_array_equal(hit, np.isfinite(t_ref))
    np.testing.assert_allclose(gb.distance[0, 0].reshape(-1).numpy()[hit], t_ref[hit], rtol=T_REL)
    ids = np.full(len(o), -1)
    ids[ray] = tri_obj[tri]
    np.testing.assert_array_equal(gb.object_id[0, 0].reshape(-1).numpy(), ids)


# ------------------------------------------------------------------------------ motion vectors
def _prev_world(scene, gb, t_prev):
    """World position at t_prev of every hit pixel's surface point, from object coordinates."""
    oid = gb.object_id[0, 0].reshape(-1).numpy()
    oc = gb.object_coordinates[0].reshape(3, -1).T.numpy().astype(np.float64)
    out = np.zeros_like(oc)
    for i in np.unique(oid[oid >= 0]):
        m = scene.world_from_object(int(i), t_prev)
        sel = oid == i
        out[sel] = oc[sel] @ m[:3, :3].T + m[:3, 3]
    return out


def _check_motion_brute_force(scene, r, frame, w=W, h=H, jitter=False):
    j = (lambda k: halton_jitter(k)) if jitter else (lambda k: (0.0, 0.0))
    cam = scene.camera(frame, w, h, j(frame))
    cam_p = scene.camera(frame - 1, w, h, j(frame - 1))
    t, tp = scene.time(frame), scene.time(frame - 1)
    gb = r.render(cam, t, prev=(cam_p, tp))
    gp = r.render(cam_p, tp)
    hit = gb.hit[0, 0].reshape(-1).numpy()
    oid = gb.object_id[0, 0].reshape(-1).numpy()
    xw = _prev_world(scene, gb, tp)
    # the motion is where the point projects in the previous (unjittered) camera, minus this jitter
    q_ref, z_ref = cam_p.world_to_pixel(torch.tensor(xw[hit])[None])
    pix = np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), -1).reshape(-1, 2)
    mo = gb.motion[0].reshape(2, -1).T.numpy()
    np.testing.assert_allclose(pix[hit] + np.asarray(j(frame)) + mo[hit], q_ref[0].numpy(), atol=PIXEL_TOL)
    prev_depth = gb.prev_depth[0, 0].reshape(-1).numpy()
    np.testing.assert_allclose(prev_depth[hit], z_ref[0].numpy(), rtol=1e-5)
    # visibility in the previous frame by tracing from the previous eye toward the point
    eye = cam_p.position[0].numpy()
    dv = xw - eye
    dist = np.linalg.norm(dv, axis=1)
    dv = dv / np.maximum(dist, 1e-12)[:, None]
    vis_hits = r.trace(torch.tensor(np.broadcast_to(eye, xw.shape).copy()), torch.tensor(dv), tp)
    visible = hit & (vis_hits.object_id.numpy() == oid) & (np.abs(vis_hits.t.numpy() - dist) < VISIBLE_REL * dist)
    # the previous G-buffer at the pixel holding p + jitter + motion - previous jitter
    q = pix + np.asarray(j(frame)) + mo - np.asarray(j(frame - 1))
    ij = np.floor(q).astype(int)
    inside = (ij[:, 0] >= 1) & (ij[:, 0] < w - 1) & (ij[:, 1] >= 1) & (ij[:, 1] < h - 1)
    pid = gp.object_id[0, 0].numpy()
    sel = np.flatnonzero(visible & inside)
    # away from object boundaries of the previous frame (nearest-pixel sampling crosses them)
    same = np.array([(pid[y - 1:y + 2, x - 1:x + 2] == oid[k]).all() for k, (x, y) in zip(sel, ij[sel])], bool)
    sel = sel[same] if len(sel) else sel
    ndv = -(gb.normal[0].reshape(3, -1).T.numpy()[sel] * (dv[sel])).sum(1)  # cosine in the previous view
    sel = sel[ndv > GRAZING_COS]
    assert len(sel) > 0.3 * hit.sum(), "too few pixels to test"
    x, y = ij[sel, 0], ij[sel, 1]
    assert (pid[y, x] == oid[sel]).all()
    foot = gp.depth[0, 0].numpy()[y, x] / cam_p.intrinsics[0, 0, 0].item()
    cosv = ndv[ndv > GRAZING_COS]
    oc_prev = gp.object_coordinates[0].numpy()[:, y, x].T
    oc_cur = gb.object_coordinates[0].reshape(3, -1).T.numpy()[sel]
    scale = np.array([np.cbrt(abs(np.linalg.det(scene.world_from_object(int(i), tp)[:3, :3]))) for i in oid[sel]])
    err = np.linalg.norm(oc_prev - oc_cur, axis=1) * scale
    assert (err <= FOOTPRINT_TOL * foot / cosv).all(), float((err / (foot / cosv)).max())
    dz = np.abs(gp.depth[0, 0].numpy()[y, x] - prev_depth[sel])
    tan = np.sqrt(1 - cosv ** 2) / cosv
    assert (dz <= FOOTPRINT_TOL * foot * (1 + tan)).all()
    return gb


def test_motion_static_scene_is_exactly_zero():
    scene = get_scene("static")
    assert scene.is_static
    r = Renderer(scene)
    cam = scene.camera(5, W, H)
    gb = r.render(cam, scene.time(5), prev=(scene.camera(4, W, H), scene.time(4)),
                  next=(scene.camera(6, W, H), scene.time(6)))
    assert gb.hit.any()
    assert (gb.motion == 0).all() and (gb.motion_forward == 0).all()
    assert torch.equal(gb.prev_depth, gb.depth)
    gb_none = r.render(cam, scene.time(5))  # no prev/next: identity, documented
    assert (gb_none.motion == 0).all() and torch.equal(gb_none.prev_depth, gb_none.depth)


def test_motion_camera_only_brute_force():
    scene = _sphere_plane_scene(moving=False, fps=4.0)
    r = Renderer(scene)
    gb = _check_motion_brute_force(scene, r, 2)
    assert gb.motion.abs().max() > 1.0  # the camera really moved


def test_motion_moving_objects_brute_force(moving_scene):
    scene, r = moving_scene
    gb = _check_motion_brute_force(scene, r, 3)
    sphere = gb.object_id[0, 0] == 2
    assert sphere.any()
    # the moving sphere's motion differs from the ground's around it
    assert (gb.motion[0][:, sphere].mean(1) - gb.motion[0][:, gb.object_id[0, 0] == 0].mean(1)).abs().max() > 0.5


def test_motion_with_jitter_brute_force(moving_scene):
    scene, r = moving_scene
    _check_motion_brute_force(scene, r, 4, jitter=True)


def test_motion_orbit_scene_brute_force():
    scene = get_scene("orbit")
    _check_motion_brute_force(scene, Renderer(scene), 30, w=64, h=40)


def test_forward_motion_mirrors_backward(moving_scene):
    scene, r = moving_scene
    f = 2
    cam = scene.camera(f, W, H)
    nxt = scene.camera(f + 1, W, H)
    gb = r.render(cam, scene.time(f), next=(nxt, scene.time(f + 1)))
    xw = _prev_world(scene, gb, scene.time(f + 1))
    hit = gb.hit[0, 0].reshape(-1).numpy()
    q, _ = nxt.world_to_pixel(torch.tensor(xw[hit])[None])
    pix = np.stack(np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5), -1).reshape(-1, 2)
    np.testing.assert_allclose(pix[hit] + gb.motion_forward[0].reshape(2, -1).T.numpy()[hit], q[0].numpy(),
                               atol=PIXEL_TOL)


def test_point_behind_previous_camera_has_no_history(moving_scene):
    scene, r = moving_scene
    cam = scene.camera(1, W, H)
    turn = torch.diag(torch.tensor([-1.0, 1.0, -1.0, 1.0], dtype=torch.float64))
    behind = cam.with_pose(turn @ cam.view_from_world[0])
    gb = r.render(cam, scene.time(1), prev=(behind, scene.time(1)))
    hit = gb.hit[0, 0]
    assert torch.isinf(gb.prev_depth[0, 0][hit]).all()
    assert (gb.motion[0][:, hit] == 0).all()


# ------------------------------------------------------------------------------ structure
def test_static_geometry_uploaded_once(moving_scene):
    scene, _ = moving_scene
    r = Renderer(scene)
    assert r.scene_builds == 1 + len(scene.moving_objects)
    for f in range(5):
        _render(r, scene, f)
        r.trace(torch.zeros(2, 3), torch.tensor([[0.0, 0.0, -1.0]] * 2), scene.time(f))
    assert r.scene_builds == 1 + len(scene.moving_objects)


def test_threads_give_identical_results(moving_scene):
    scene, r2 = moving_scene
    r1 = Renderer(scene, threads=1)
    _, a = _render(r1, scene, 2, w=200, h=400)  # > one chunk of rays
    _, b = _render(r2, scene, 2, w=200, h=400)
    for name, t in a.items():
        assert torch.equal(t, getattr(b, name)), name


def test_batched_camera_equals_single_renders(moving_scene):
    scene, r = moving_scene
    c0, c1 = scene.camera(1, W, H), scene.camera(2, W, H)
    p = Camera.stack([scene.camera(0, W, H), scene.camera(1, W, H)])
    both = r.render(Camera.stack([c0, c1]), scene.time(1), prev=(p, scene.time(0)))
    assert both.shape == (2, H, W)
    one = r.render(c1, scene.time(1), prev=(scene.camera(1, W, H), scene.time(0)))
    for name, t in one.items():
        assert torch.equal(getattr(both, name)[1:], t), name


def test_render_sequence_neighbours_and_jitter(moving_scene):
    scene, r = moving_scene
    seq = list(render_sequence(scene, 3, W, H, jitter=True, start=0, renderer=r))
    assert [k for k, _, _ in seq] == [0, 1, 2]
    for k, cam, gb in seq:
        assert cam.jitter[0].tolist() == list(halton_jitter(k))
        ref = r.render(cam, scene.time(k), prev=(scene.camera(k - 1, W, H), scene.time(k - 1)),
                       next=(scene.camera(k + 1, W, H), scene.time(k + 1)))
        assert torch.equal(gb.motion, ref.motion) and torch.equal(gb.motion_forward, ref.motion_forward)
    assert seq[0][2].motion.abs().max() > 0  # frame 0 has real backward motion (to frame -1)
    with pytest.raises(ValueError):
        list(render_sequence(scene, -1, W, H, renderer=r))


def test_float64_gbuffer(moving_scene):
    scene, r = moving_scene
    _, a = _render(r, scene, 1)
    _, b = _render(r, scene, 1, dtype=torch.float64)
    assert b.depth.dtype == torch.float64 and b.object_id.dtype == torch.int32
    np.testing.assert_allclose(b.position.numpy(), a.position.numpy(), atol=1e-5)
    with pytest.raises(ValueError):
        _render(r, scene, 1, dtype=torch.float16)


def test_render_bad_input(moving_scene):
    scene, r = moving_scene
    cam = scene.camera(0, W, H)
    with pytest.raises(ValueError):
        r.render("camera", 0.0)
    with pytest.raises(ShapeError):
        r.render(cam, 0.0, prev=(scene.camera(0, W + 1, H), 0.0))
    with pytest.raises(ValueError):
        r.render(cam, 0.0, prev=cam)
    for t, name in ((float("nan"), "render: time"), ("abc", "render: time")):
        with pytest.raises(SettingsError, match=name):
            r.render(cam, t)
    with pytest.raises(SettingsError, match="prev time"):
        r.render(cam, 0.0, prev=(cam, float("inf")))
    with pytest.raises(ValueError):
        scene.camera(0, 0, H)  # zero size: tctorch.Camera raises SettingsError
    with pytest.raises(ValueError):
        scene.camera(0, W, -2)
    with pytest.raises(ValueError):
        Renderer("scene")
    with pytest.raises(ValueError):
        Renderer(scene, threads=0)


def test_camera_inside_geometry_sees_back_faces():
    sphere = trimesh.creation.icosphere(subdivisions=SPHERE_SUBDIV, radius=2.0)
    scene = Scene([SceneObject("shell", sphere)], CameraPath(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0)))
    r = Renderer(scene)
    cam = scene.camera(0, W, H)
    gb = r.render(cam, 0.0)
    assert gb.hit.all() and (gb.object_id == 0).all()
    np.testing.assert_allclose(gb.distance.numpy(), 2.0, rtol=SAGITTA_REL)
    _, d = cam.rays_world()
    # the inside (back) faces are shaded with normals flipped toward the camera
    assert ((gb.normal[0].permute(1, 2, 0) * d[0]).sum(-1) < 0).all()
    fn = r.trace(cam.position.float(), d[0, H // 2, W // 2][None], 0.0).geometric_normal
    assert (fn * d[0, H // 2, W // 2]).sum() > 0  # raw face normal points outward, away from the eye


def test_far_from_origin_keeps_precision():
    near = _sphere_plane_scene(moving=True)
    far = _sphere_plane_scene(offset=(1e5, 0.0, -1e5), moving=True)
    rn, rf = Renderer(near), Renderer(far)
    for f in (1, 2):
        _, a = _render(rn, near, f)
        _, b = _render(rf, far, f, dtype=torch.float64)
        np.testing.assert_array_equal(a.hit.numpy(), b.hit.numpy())
        np.testing.assert_array_equal(a.object_id.numpy(), b.object_id.numpy())
        hit = a.hit[0, 0]
        np.testing.assert_allclose(b.depth[0, 0][hit].numpy(), a.depth[0, 0][hit].numpy(), rtol=1e-4)
        np.testing.assert_allclose(b.motion[0][:, hit].numpy(), a.motion[0][:, hit].numpy(), atol=1e-2)
        np.testing.assert_allclose(b.prev_depth[0, 0][hit].numpy(), a.prev_depth[0, 0][hit].numpy(), rtol=1e-4)
        shift = np.array([1e5, 0.0, -1e5])[:, None]
        np.testing.assert_allclose(b.position[0][:, hit].numpy() - shift, a.position[0][:, hit].numpy(), atol=1e-3)
    # world-space trace with float64 origins far away
    o = torch.tensor([[1e5 + 4.0, 5.0, -1e5]], dtype=torch.float64)  # over open ground
    h = rf.trace(o, torch.tensor([[0.0, -1.0, 0.0]]), 0.0)
    assert h.object_id.item() == 0 and h.t.item() == pytest.approx(5.0, abs=1e-4)


# ------------------------------------------------------------------------------ light depth maps
@pytest.mark.parametrize("light", [DirectionalLight((0.2, -1.0, 0.1)), PointLight((1.0, 6.0, 2.0)),
                                   SpotLight((0.0, 5.0, 0.0), (0.0, -1.0, 0.1), 40.0)])
def test_light_depth_map_matches_trace(moving_scene, light):
    scene, r = moving_scene
    t = scene.time(1)
    depth, cam = r.light_depth_map(light, t, size=(24, 32))
    assert depth.shape == (1, 1, 24, 32) and depth.dtype == torch.float32
    assert cam.orthographic == isinstance(light, DirectionalLight)
    assert torch.isfinite(depth).any()
    o, d = cam.rays_world(jittered=False)
    h = r.trace(o[0].reshape(-1, 3), d[0].reshape(-1, 3), t)
    z = cam.world_to_pixel(h.position[None].double())[1][0].float()
    ref = torch.where(h.hit, z, torch.inf).reshape(1, 1, 24, 32)
    np.testing.assert_allclose(depth.numpy(), ref.numpy(), rtol=1e-4)
    with pytest.raises(ValueError):
        r.light_depth_map(light, t, size=(0, 4))


def test_directional_depth_map_of_ground_is_height():
    ground = trimesh.Trimesh(np.array([[-6, 0, -6], [6, 0, -6], [6, 0, 6], [-6, 0, 6]], float),
                             np.array([[0, 2, 1], [0, 3, 2]]), process=False)
    scene = Scene([SceneObject("g", ground)], CameraPath(eye=(0.0, 3.0, 5.0)))
    r = Renderer(scene)
    depth, cam = r.light_depth_map(DirectionalLight((0.0, -1.0, 0.0)), 0.0, size=(16, 16))
    eye_height = cam.position[0, 1].item()
    hit = torch.isfinite(depth)
    assert hit.float().mean() > 0.3
    np.testing.assert_allclose(depth[hit].numpy(), eye_height, rtol=1e-5)


# ------------------------------------------------------------------------------ native kernel, layers
def _native_or_skip():
    from data_gen import raycast_native
    if not raycast_native.available():
        pytest.skip(f"native G-buffer kernel unavailable: {raycast_native.LIBRARY.error()}")


def _assert_same_gbuffers(a: GBuffer, b: GBuffer):
    assert [k for k, _ in a.items()] == [k for k, _ in b.items()]
    for name, t in a.items():
        u = getattr(b, name)
        assert t.dtype == u.dtype, name
        assert torch.equal(t, u) or (t.is_floating_point() and torch.equal(t.nan_to_num(), u.nan_to_num())), name


def _both(scene, **kw):
    return Renderer(scene, native=False, **kw), Renderer(scene, native=True, **kw)


def test_native_equals_numpy_bit_for_bit(isa):
    _native_or_skip()
    orbit = get_scene("orbit")  # several moving objects (rows of one chunk owned by different objects)
    far = _sphere_plane_scene(offset=(1e5, 0.0, -1e5))
    for scene, frames, kw in ((orbit, (3, 9), {}), (far, (1, 2), {"threads": 1})):
        rn, rc = _both(scene, **kw)
        for f in frames:
            for dtype, jit in ((torch.float32, (0.0, 0.0)), (torch.float64, (0.31, -0.27))):
                cam = scene.camera(f, 80, 56, jit)
                args = dict(prev=(scene.camera(f - 1, 80, 56), scene.time(f - 1)),
                            next=(scene.camera(f + 1, 80, 56), scene.time(f + 1)), dtype=dtype)
                _assert_same_gbuffers(rn.render(cam, scene.time(f), **args), rc.render(cam, scene.time(f), **args))
        # orthographic view, and a previous perspective camera with points behind its eye
        oc = rn.light_camera(DirectionalLight((0.3, -1.0, 0.2)), scene.time(2), (40, 48))
        eye = rn.origin + (0.0, 0.5, 0.0)
        behind = Camera.from_fov(60.0, 48, 40, look_at(eye, eye + (0.0, 0.0, 5.0), (0.0, 1.0, 0.0)))
        for prev in ((oc, scene.time(1)), (behind, scene.time(1)), None):
            a = rn.render(oc, scene.time(2), prev=prev)
            _assert_same_gbuffers(a, rc.render(oc, scene.time(2), prev=prev))
            if prev is not None and prev[0] is behind:
                assert (a.hit & torch.isinf(a.prev_depth)).any()  # some points have no history


def test_native_equals_numpy_degenerate_shading_normals(moving_scene, isa):
    _native_or_skip()
    scene, _ = moving_scene
    rn, rc = _both(scene)
    for r in (rn, rc):
        local = r._rec.view(np.int32)[:, 13]  # the triangle record's local triangle index
        r._rec[local % 3 == 0, 0:9] = 0.0  # every third triangle: zero corner normals (the face-normal fallback)
    cam = scene.camera(2, W, H)
    a, b = rn.render(cam, scene.time(2)), rc.render(cam, scene.time(2))
    _assert_same_gbuffers(a, b)
    flat = (a.primitive_id[0, 0] % 3 == 0) & a.hit[0, 0]
    assert flat.any() and (a.object_id[0, 0][flat] == 2).any()  # the moving sphere too
    assert torch.equal(a.normal[0][:, flat], a.geometric_normal[0][:, flat])


@pytest.mark.parametrize("native", [False, True])
def test_layers_subset_equals_full_render(moving_scene, native):
    if native:
        _native_or_skip()
    scene, _ = moving_scene
    r = Renderer(scene, native=native)
    cam = scene.camera(2, W, H, (0.2, 0.1))
    args = dict(prev=(scene.camera(1, W, H), scene.time(1)), next=(scene.camera(3, W, H), scene.time(3)))
    full = r.render(cam, scene.time(2), **args)
    for layers in (["depth"], ["prev_depth"], ["motion_forward", "albedo"], ["normal"], ["geometric_normal"],
                   ["object_coordinates"], ["position", "primitive_id", "barycentric"], ["distance"], []):
        gb = r.render(cam, scene.time(2), layers=layers, **args)
        assert sorted(k for k, _ in gb.items()) == sorted(set(layers) | {"hit"})
        for name, t in gb.items():
            assert torch.equal(t, getattr(full, name)), (layers, name)
    oc = r.light_camera(DirectionalLight((0.0, -1.0, 0.3)), 0.0, (24, 20))  # orthographic distance = depth
    gb = r.render(oc, 0.0, layers=("distance",))
    assert gb.depth is None and torch.equal(gb.distance, r.render(oc, 0.0).distance)


def test_layers_and_native_bad_input(moving_scene, monkeypatch):
    scene, r = moving_scene
    cam = scene.camera(0, W, H)
    with pytest.raises(ValueError):
        r.render(cam, 0.0, layers=["depth", "colour"])
    with pytest.raises(ValueError):
        r.render(cam, 0.0, layers="depth")  # a string is not a list of names
    with pytest.raises(ValueError):
        Renderer(scene, native="yes")
    monkeypatch.setenv("TCTORCH_NATIVE", "0")
    with pytest.raises(ValueError):
        Renderer(scene, native=True)
    r0 = Renderer(scene)  # falls back to numpy
    assert not r0._native_on()
    _assert_same_gbuffers(r0.render(cam, 0.0), Renderer(scene, native=False).render(cam, 0.0))


def test_output_arrays_are_reused_only_when_free(moving_scene):
    scene, _ = moving_scene
    r = Renderer(scene)
    cam = scene.camera(1, W, H)
    gb = r.render(cam, scene.time(1))
    ptr = gb.depth.data_ptr()
    del gb
    gb = r.render(cam, scene.time(1))
    assert gb.depth.data_ptr() == ptr  # the dropped frame's memory is written again
    keep = {name: t.clone() for name, t in gb.items()}
    view = gb.normal[0, 1]  # a view alone keeps its frame's memory busy
    ref_view = view.clone()
    held = gb
    del gb
    for f in (2, 3, 4):
        r.render(scene.camera(f, W, H), scene.time(f))
    for name, t in held.items():
        assert torch.equal(t, keep[name]), name
    del held
    for f in (2, 3, 4):
        r.render(scene.camera(f, W, H), scene.time(f))
    assert torch.equal(view, ref_view)


def test_exact_ties_go_to_the_moving_object():
    # the same box twice, static and "moving" (identity motion), uploaded exactly (origin 0, box
    # centred at 0): every camera ray meets both at the same float32 t. The moving object, traced
    # before the static scene for camera rays, keeps every tie (the static scene must be strictly
    # nearer to take a pixel), as if traced after it with tfar = the static t.
    box = trimesh.creation.box((1.0, 1.0, 1.0))
    scene = Scene([SceneObject("static", box), SceneObject("moving", box.copy(), motion=lambda t: np.eye(4))],
                  CameraPath(eye=(1.3, 0.9, 2.2), target=(0.0, 0.0, 0.0), fov_y=50.0))
    r = Renderer(scene, origin=(0.0, 0.0, 0.0))
    gb = r.render(scene.camera(0, W, H), 0.0)
    assert gb.hit.float().mean() > 0.1
    assert (gb.object_id[gb.hit] == 1).all()
    o, d = scene.camera(0, W, H).rays_world()
    h = r.trace(o.reshape(-1, 3), d.reshape(-1, 3), 0.0)  # static scene first: Embree's tie test decides
    assert torch.equal(h.hit, gb.hit.flatten()) and set(h.object_id[h.hit].tolist()) <= {0, 1}

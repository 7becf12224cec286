"""The reprojection miss mask against ray-traced visibility on the built-in animated scenes.

Ground truth per pixel of frame k: carry its surface point back to frame k-1 (the object's
``world_from_object`` at the previous time applied to ``object_coordinates``) and trace from the
previous camera's eye toward it (``Renderer.trace``): *visible* if the first hit is the same
object at the point's distance and the point projects inside the previous image, else
*disoccluded*. A disoccluded point whose own surface is seen by a ray displaced by only
``embree_truth.BOUNDARY_PX`` in the previous image is a *boundary* case: the occluder's edge
passes within a tenth of a pixel of it, finer than any pixel-sampled depth buffer can resolve
(and reusing the history there reads the right surface). Boundary cases are counted and
reported, not scored (the rule lives in ``embree_truth``, shared with test_multipass_scenes).

Wanted: the miss mask catches >= 99 % of the disoccluded pixels and flags < 1 % of the visible.
"""

from __future__ import annotations

import pytest
import torch

from data_gen.raycast import Renderer, render_sequence
from data_gen.scenes import get_scene
from tctorch.core.reproject import ReprojectSettings, reprojection_taps

from embree_truth import near_own_surface, surface_points

W, H, FRAMES = 96, 64, 5
DIST_REL_TOL = 1e-3  # relative agreement of traced and expected distance: Embree is float32
CATCH_MIN = 0.99
FLAG_MAX = 0.01


def _trace_towards(r: Renderer, eye: torch.Tensor, points: torch.Tensor, t: float):
    d = points - eye
    dist = d.norm(dim=-1)
    hits = r.trace(eye.expand_as(points).contiguous(), (d / dist.clamp_min(1e-12)[:, None]).contiguous(), t)
    return hits, dist


def visibility_truth(scene, r: Renderer, cam_prev, t_prev: float, gb):
    """``(visible, disoccluded, boundary)`` ``(H, W)`` bool masks of ``gb``'s hit pixels."""
    hit = gb.hit[0, 0]
    oid = gb.object_id[0, 0].long()
    xp = surface_points(scene, gb, t_prev)
    eye = cam_prev.position[0]
    hits, dist = _trace_towards(r, eye, xp[hit], t_prev)
    ok = (hits.object_id.long() == oid[hit]) & ((hits.t.double() - dist).abs() <= DIST_REL_TOL * dist)
    q, z = cam_prev.world_to_pixel(xp[None])
    q, z = q[0], z[0]
    inside = (z > 0) & (q[..., 0] >= 0) & (q[..., 0] < W) & (q[..., 1] >= 0) & (q[..., 1] < H)
    vis = torch.zeros(H, W, dtype=torch.bool)
    vis[hit] = ok
    vis &= inside
    dis = hit & ~vis
    bnd = torch.zeros(H, W, dtype=torch.bool)
    cand = dis & inside
    bnd[cand] = near_own_surface(r, cam_prev, t_prev, xp[cand], oid[cand])
    return vis, dis & ~bnd, bnd


def _truths(name: str) -> list:
    """The scene's frame pairs with their truth: ``[((visible, disoccluded, boundary), g0, g1, c0, c1)]``."""
    scene = get_scene(name)
    r = Renderer(scene)
    frames = list(render_sequence(scene, FRAMES, W, H, renderer=r))
    return [(visibility_truth(scene, r, c0, scene.time(k0), g1), g0, g1, c0, c1)
            for (k0, c0, g0), (_, c1, g1) in zip(frames[:-1], frames[1:])]


def _count(truths: list, settings: ReprojectSettings) -> dict:
    """The miss mask under ``settings`` scored against ``truths`` (:func:`_truths`)."""
    n = dict(dis=0, caught=0, vis=0, flagged=0, boundary=0, boundary_caught=0)
    for (vis, dis, bnd), g0, g1, c0, c1 in truths:
        miss = ~reprojection_taps(g1, g0, settings, c1, c0).valid[0, 0]
        n["dis"] += int(dis.sum())
        n["caught"] += int((dis & miss).sum())
        n["vis"] += int(vis.sum())
        n["flagged"] += int((vis & miss).sum())
        n["boundary"] += int(bnd.sum())
        n["boundary_caught"] += int((bnd & miss).sum())
    return n


def _score(name: str, settings: ReprojectSettings) -> dict:
    return _count(_truths(name), settings)


@pytest.mark.parametrize("name", ["orbit", "sculpture", "cornell"])
def test_miss_mask_catches_disocclusions(name):
    n = _score(name, ReprojectSettings())
    print(name, n)
    assert n["dis"] > 0
    assert n["caught"] >= CATCH_MIN * n["dis"], n
    assert n["flagged"] < FLAG_MAX * n["vis"], n


def test_static_scene_everything_hits():
    n = _score("static", ReprojectSettings())
    assert n["dis"] == 0 and n["boundary"] == 0 and n["flagged"] == 0 and n["vis"] > 0.9 * W * H


def test_the_truth_discriminates():
    """Without the depth and object-id tests the same truth catches far fewer disocclusions."""
    n = _score("sculpture", ReprojectSettings(depth=False, object_id=False))
    assert n["caught"] < 0.9 * n["dis"], n

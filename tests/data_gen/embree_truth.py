"""Shared Embree ground truth for the miss-mask tests (test_disocclusion, test_multipass_scenes).

A pixel's surface point is carried along its object's rigid motion (``object_coordinates`` and
``world_from_object``) to the time of a reference view; the tests then trace toward it from the
reference camera's eye. A point found hidden there whose own surface is still seen by a ray
displaced by only ``BOUNDARY_PX`` in the reference image is a *boundary* case: the occluder's
edge passes within a tenth of a pixel of it, finer than any pixel-sampled depth buffer can
resolve (and reusing the history there reads the right surface). Both tests count boundary
cases and report them, and score neither their misses nor their hits.

Test modules import these with ``from embree_truth import ...`` (pytest puts this directory on
``sys.path`` when it collects a test file here).
"""

from __future__ import annotations

import torch

from tctorch.core.camera import transform_vectors

BOUNDARY_PX = 0.1  # a hidden point within this many pixels of its visible surface is a boundary case
BOUNDARY_DIST_REL = 0.02  # the displaced ray's hit is "the same surface" within 2 % of the distance
# the four displacements of the boundary rule, in pixels (x right, y down)
_OFFSETS = ((BOUNDARY_PX, 0.0), (-BOUNDARY_PX, 0.0), (0.0, BOUNDARY_PX), (0.0, -BOUNDARY_PX))


def surface_points(scene, gb, time: float) -> torch.Tensor:
    """World positions at ``time`` of ``gb``'s surface points, moved with their objects.

    ``gb``: a one-image G-buffer with ``hit``, ``object_id`` and ``object_coordinates``.
    Returns ``(H, W, 3)`` float64 world-space points (scene units): each hit pixel's
    ``object_coordinates`` mapped by ``scene.world_from_object(object_id, time)``; 0 at background.
    """
    hit = gb.hit[0, 0]
    oid = gb.object_id[0, 0].long()
    oc = gb.object_coordinates[0].permute(1, 2, 0).double()
    x = torch.zeros(oc.shape, dtype=torch.float64)
    for k in range(len(scene.objects)):
        sel = hit & (oid == k)
        m = torch.as_tensor(scene.world_from_object(k, time))
        x[sel] = oc[sel] @ m[:3, :3].T + m[:3, 3]
    return x


def near_own_surface(renderer, camera, time: float, points: torch.Tensor, object_id: torch.Tensor) -> torch.Tensor:
    """The boundary rule: is each point's own surface seen within ``BOUNDARY_PX`` of it?

    ``points``: ``(N, 3)`` float64 world positions at ``time``; ``object_id``: ``(N,)`` integer ids.
    ``camera``: the one reference camera (``camera.position`` ``(1, 3)``). Returns ``(N,)`` bool:
    True where a ray from ``camera``'s eye through the point's projection displaced by
    ``BOUNDARY_PX`` along +-x or +-y of the image first hits the same object at the point's
    distance (within ``BOUNDARY_DIST_REL``), traced in the scene at ``time``. Callers pass points
    already found hidden and projecting inside the image.
    """
    out = torch.zeros(len(points), dtype=torch.bool)
    if len(points) == 0:
        return out
    eye = camera.position[0]
    dist = (points - eye).norm(dim=-1)
    q = camera.world_to_pixel(points[None])[0][0]
    oid = object_id.long()
    for dx, dy in _OFFSETS:
        p = q + torch.tensor([dx, dy], dtype=torch.float64)
        dv = camera.pixel_to_view(p[None], torch.ones(1, len(p), dtype=torch.float64))
        dw = transform_vectors(camera.world_from_view, dv)[0]
        dw = dw / dw.norm(dim=-1, keepdim=True)
        hh = renderer.trace(eye.expand(len(p), 3).contiguous(), dw.contiguous(), time)
        out |= (hh.object_id.long() == oid) & ((hh.t.double() - dist).abs() <= BOUNDARY_DIST_REL * dist)
    return out

"""Screen-space ambient occlusion (SSAO) and temporal SSAO (TSSAO).

API summary (images ``(B, C, H, W)``; dtype/device follow the depth buffer):

* ``ssao(depth, camera, normal=None, settings=None, frame=0, **fields) -> (B, 1, H, W)`` and
  ``SSAO(nn.Module)`` (holds an ``SSAOSettings``): one frame's AO from its depth buffer.
* ``TemporalSSAO(settings=None, **fields)`` with ``update(gbuffer, camera, static=None)``,
  ``reset()``, ``ao``, ``samples``, ``confidence``; settings ``TSSAOSettings``: Mattausch et al.
  2010 on the reprojection core (``tctorch.core.reproject`` / ``tctorch.core.accumulate``).
* Building blocks: ``sample_kernel``, ``rotation_angles``, ``view_positions``, ``view_normals``,
  ``prepare_frame`` -> ``SSAOFrame``, ``surface_depth``, ``occluded``,
  ``invalidation_confidence``, ``invalidation_region``, ``convergence_filter``.

AO convention (the same as ``data_gen.reference.ambient_occlusion``): a value in ``[0, 1]``,
``1`` = fully occluded, ``0`` = open; background pixels hold ``0``.

SSAO (Mittring 2007, "Finding next gen: CryEngine 2") treats the depth buffer as the scene: a
point sample near the surface point ``P`` counts as occluded when it lies farther from the eye
than the depth-buffer surface at its projection. Two kernels:

* ``"hemisphere"`` (normal-oriented): directions cosine-weighted about the normal, so the
  fraction of occluded samples estimates the cosine-weighted AO that the ray-traced reference
  computes. With sample distances drawn with CDF ``F`` on ``[0, R]`` the expectation is (for a
  depth buffer that is a height field, i.e. a sample is behind the surface exactly when the ray
  from ``P`` toward it crossed a surface first) ``(1/pi) int cos(theta) (1 - F(d(w))) dw``,
  ``d(w)`` the hit distance of the ray ``P + t w``. ``radial="shell"`` (every sample at
  distance ``R``, ``F`` a step at ``R``) is the reference's binary "hit within max_distance":
  use ``radius = max_distance``. ``"uniform"`` gives the linear falloff ``1 - d/R``,
  ``"volume"`` the cubic ``1 - (d/R)^3``.
* ``"sphere"`` (Crytek): samples all around ``P`` in antipodal pairs; the occluded fraction
  ``f`` is remapped to ``max(0, 2 f - 1)`` so that an open plane (exactly one sample of each
  pair behind it) gives exactly 0. Its expectation is the *uniformly* (not cosine) weighted AO
  over the upper hemisphere with the same falloff ``1 - F(d)`` (``"volume"`` is Crytek's
  original uniform-in-the-ball kernel); it therefore differs from the reference by the weighting
  and wastes half its samples below the surface.

A depth buffer is not a height field: a sample beyond a ridge or a small object that its ray
passed through is in front of every surface, and counts as open. ``steps`` therefore tests
``steps`` points evenly spaced on the segment from ``P`` to each sample (a short ray march, 4
by default) and counts the sample occluded if any of them is behind the surface; ``steps = 1``
is Crytek's single point. Cost is ``samples * steps`` depth lookups per pixel.

Range check: an occluder that blocks a ray of length ``<= R`` from ``P`` lies at most ``R`` above
``P``'s tangent plane, so a depth-buffer surface point (on the sample's eye ray) higher than
``range_check * R`` above it is a foreground object in front of the sample, not an occluder, and
is ignored (``range_check = 1``). On the ray-traced ``sculpture`` (160x90, radius 0.5) this
bound, 4 steps and geometric normals gave the smallest error against the reference among the
bounds (0.75 - 3 R, depth or distance instead of height) and step counts (1 - 8) tried; at
640x360 (``benchmarks/ssao.py``) SSAO-32 is off by RMSE 0.036 (0.157 with one step) and the
converged screen-space estimate (512 samples) by 0.030, the reference's own noise being 0.007:
what remains is what a depth buffer cannot see (hidden and thin geometry, foreground halos).

The depth-buffer surface at a sample's projection is the *tangent plane* of the nearest pixel
(its view-space point and normal), intersected with the sample's eye ray: exact for planar
surfaces whatever the perspective, so an open plane gives AO 0 with no depth bias (``bias``, a
fraction of the radius, defaults to 0; raise it for noisy depth buffers). Sample sets are rotated per pixel about
the normal in a 4x4 interleaved tile (16 rotations), and are Halton points whose index advances
with ``frame`` so that every frame draws new samples (TSSAO accumulates them).

AO from a depth buffer is piecewise constant in the depth (a sample flips between occluded and
not): its derivative is zero almost everywhere, so nothing here is differentiable and no
gradient flows (outputs are computed under ``torch.no_grad``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch
from torch import nn

from ..core.accumulate import AccumulateSettings, Accumulation, accumulate, reproject_accumulation
from ..core.camera import Camera, halton, orthonormal_basis, pixel_grid
from ..core.checks import check_float, check_range, check_same_device, check_shape, resolve_settings
from ..core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from ..core.gbuffer import GBuffer
from ..core.reproject import STATIC_MOTION_TOLERANCE, ReprojectSettings, motion_from_depth, reprojection_taps

# ------------------------------------------------------------------------------------ constants
VARIANTS = ("hemisphere", "sphere")
RADIAL = ("shell", "uniform", "volume")
BAYER_4X4 = ((0, 8, 2, 10), (12, 4, 14, 6), (3, 11, 1, 9), (15, 7, 13, 5))  # interleaved ranks
GRAZING_COS = 1e-6  # orthographic: |n_z| below this means the tangent plane is edge-on (no hit)
NORMAL_EPS = 1e-12  # squared length below which an estimated normal is degenerate
DEPTH_EPS = 1e-5  # relative depth gap below which a sample is on the surface (float32 products)
DEFAULT_BIAS = 0.0  # extra depth margin (fraction of R); the tangent planes need none: on the
#                     sculpture 0.01 raised the RMSE vs ray tracing from 0.029 to 0.031


def _check_choice(value, name, choices):
    if value not in choices:
        raise SettingsError(f"{name}: expected one of {choices}, got {value!r}")


def _check_int(value, name, lo):
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise SettingsError(f"{name}: expected an int >= {lo}, got {value!r}")


@dataclass(frozen=True)
class SSAOSettings:
    """Screen-space AO settings (Crytek: 8 to 32 samples, radius in world units)."""

    samples: int = 16  # samples (directions) per pixel, each marched in `steps` lookups; even for "sphere"
    radius: float = 1.0  # sampling radius R, world units (the reference's max_distance)
    variant: str = "hemisphere"  # "hemisphere" (cosine about the normal) or "sphere" (Crytek)
    radial: str = "shell"  # sample distances: "shell" (all at R), "uniform" on [0, R], "volume"
    steps: int = 4  # depth lookups per sample, evenly spaced from P to it; occluded if any is behind
    bias: float = DEFAULT_BIAS  # a sample must be this fraction of R behind the surface
    range_check: float = 1.0  # occluders more than range_check * R above P's tangent plane are ignored
    tile: int = 4  # side of the interleaved rotation tile (tile^2 rotations); 1: no rotation

    def __post_init__(self):
        _check_int(self.samples, "samples", 1)
        check_range(self.radius, "radius", 0.0, lo_open=True)
        if math.isinf(float(self.radius)):
            raise SettingsError(f"radius: expected a finite number, got {self.radius}")
        _check_choice(self.variant, "variant", VARIANTS)
        _check_choice(self.radial, "radial", RADIAL)
        if self.variant == "sphere" and self.samples % 2:
            raise SettingsError(f"samples: the sphere kernel uses antipodal pairs, expected an even "
                                f"number, got {self.samples}")
        _check_int(self.steps, "steps", 1)
        check_range(self.bias, "bias", 0.0, 1.0)
        check_range(self.range_check, "range_check", 0.0, lo_open=True)
        _check_int(self.tile, "tile", 1)


# --------------------------------------------------------------------------------- sample sets
def sample_kernel(samples: int, variant: str = "hemisphere", radial: str = "shell",
                  frame: int = 0, dtype=torch.float32, device=None) -> torch.Tensor:
    """The unit sample offsets of one frame in the tangent frame ``(t1, t2, n)``, ``(K, 3)``.

    Hemisphere: Halton(2, 3, 5) points with index ``frame * K + k + 1``; ``u1`` gives a
    cosine-weighted polar angle (``sin^2 theta = u1``), ``u2`` the azimuth, ``u3`` the distance
    (1 for ``"shell"``, ``u3`` for ``"uniform"``, ``u3^(1/3)`` for ``"volume"``). Sphere: ``K/2``
    uniform directions (``z = 1 - 2 u1``) and their antipodes. Every frame gets new points; the
    union over frames stays a low-discrepancy set. Distances are in units of the radius.

    >>> sample_kernel(8).shape
    torch.Size([8, 3])
    """
    _check_int(samples, "samples", 1)
    _check_choice(variant, "variant", VARIANTS)
    _check_choice(radial, "radial", RADIAL)
    _check_int(frame, "frame", 0)
    n = samples // 2 if variant == "sphere" else samples
    if variant == "sphere" and samples % 2:
        raise SettingsError(f"samples: the sphere kernel needs an even number, got {samples}")
    first = frame * n + 1
    u = torch.tensor([[halton(first + k, b) for b in (2, 3, 5)] for k in range(n)], dtype=torch.float64)
    phi = 2.0 * math.pi * u[:, 1]
    if variant == "hemisphere":
        sin_t = torch.sqrt(u[:, 0])
        cos_t = torch.sqrt(1.0 - u[:, 0])
    else:
        cos_t = 1.0 - 2.0 * u[:, 0]
        sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp_min(0.0))
    t = {"shell": torch.ones_like(u[:, 2]), "uniform": u[:, 2], "volume": u[:, 2] ** (1.0 / 3.0)}[radial]
    k = torch.stack((sin_t * torch.cos(phi), sin_t * torch.sin(phi), cos_t), dim=-1) * t[:, None]
    if variant == "sphere":
        k = torch.cat((k, -k))
    return k.to(dtype=dtype, device=device)


def rotation_angles(height: int, width: int, tile: int = 4, dtype=torch.float32, device=None) -> torch.Tensor:
    """Per-pixel kernel rotation about the normal, ``(H, W)`` radians in ``[0, 2 pi)``.

    ``tile = 4``: the 4x4 Bayer ranks, so that neighbouring pixels get far-apart rotations and a
    4x4 box over the result sees all 16; other sizes use ranks ``(i * tile + j) * golden`` mod 1.
    ``tile = 1``: no rotation (all 0).

    >>> a = rotation_angles(8, 8)
    >>> a.shape, len(torch.unique(a))
    (torch.Size([8, 8]), 16)
    """
    _check_int(tile, "tile", 1)
    if tile == 4:
        r = (torch.tensor(BAYER_4X4, dtype=torch.float64) + 0.5) / 16.0
    elif tile == 1:
        r = torch.zeros(1, 1, dtype=torch.float64)
    else:
        idx = torch.arange(tile * tile, dtype=torch.float64).reshape(tile, tile)
        r = torch.remainder(idx * (math.sqrt(5.0) - 1.0) / 2.0, 1.0)
    r = r.repeat((height + tile - 1) // tile, (width + tile - 1) // tile)[:height, :width]
    return (2.0 * math.pi * r).to(dtype=dtype, device=device)


# ------------------------------------------------------------------------------ view geometry
def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """Half precision cannot hold pixel coordinates or depth products: compute in >= float32."""
    return torch.promote_types(dtype, torch.float32)


def _check_camera(camera, d: dict) -> Camera:
    if not isinstance(camera, Camera):
        raise DTypeError(f"camera: expected a tctorch.Camera, got {type(camera).__name__}")
    if (camera.height, camera.width) != (d["H"], d["W"]):
        raise ShapeError(f"camera: expected image size {(d['H'], d['W'])} like depth, got "
                         f"{(camera.height, camera.width)}")
    if len(camera) not in (1, d["B"]):
        raise ShapeError(f"camera: expected 1 or {d['B']} cameras, got {len(camera)}")
    if len(camera) != d["B"] and d["B"] > 0:
        camera = Camera.stack([camera] * d["B"])
    return camera


def _check_depth(depth: torch.Tensor, name: str = "depth") -> dict:
    check_float(depth, name)
    d = check_shape(depth, ["B", 1, "H", "W"], name)
    if depth.numel():
        if bool(torch.isnan(depth).any()):
            raise NonFiniteError(f"{name}: expected view-space z > 0 or +inf at background, found NaN")
        if bool(((depth <= 0) | (depth == -math.inf)).any()):
            raise NonFiniteError(f"{name}: expected view-space z > 0 or +inf at background, found "
                                 f"values <= 0")
    return d


def view_positions(depth: torch.Tensor, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """View-space points of every pixel and the hit mask.

    Args:
        depth: ``(B, 1, H, W)`` float, view-space z, world units; ``+inf`` at background.
        camera: the ``B`` (or 1) cameras that rendered ``depth``; the ray of pixel centre ``p``
            passes through ``p + jitter``.
    Returns:
        ``points`` ``(B, H, W, 3)`` view space, world units, ``0`` at background, in at least
        float32; ``hit`` ``(B, H, W)`` bool.

    >>> p, hit = view_positions(torch.ones(1, 1, 2, 3), Camera.from_fov(60.0, 3, 2))
    >>> p.shape, bool(hit.all())
    (torch.Size([1, 2, 3, 3]), True)
    """
    d = _check_depth(depth)
    camera = _check_camera(camera, d).to(depth.device)
    cdt = _compute_dtype(depth.dtype)
    z = depth[:, 0].to(cdt)
    hit = torch.isfinite(z)
    z = torch.where(hit, z, 0.0)
    g = pixel_grid(d["H"], d["W"], cdt, depth.device)[None] + camera.jitter.to(cdt)[:, None, None, :]
    p = camera.pixel_to_view(g, z)
    return torch.where(hit[..., None], p, 0.0), hit


def view_normals(depth: torch.Tensor, camera: Camera, normal: torch.Tensor | None = None) -> torch.Tensor:
    """Unit view-space normals facing the eye, ``(B, H, W, 3)`` (``0`` at background).

    Args:
        depth: ``(B, 1, H, W)`` float, view-space z, world units, ``+inf`` at background.
        camera: the cameras of ``depth``.
        normal: ``(B, 3, H, W)`` float, world-space unit normals (a ``GBuffer.normal``), or
            ``None`` to estimate them from the depth buffer: the cross product of the horizontal
            and vertical point differences, each taken toward the neighbour whose depth is
            closer (so that a depth edge does not tilt the normal).
    Returns:
        ``(B, H, W, 3)`` in at least float32, flipped to face the eye where needed.
    """
    points, hit = view_positions(depth, camera)
    b, h, w, _ = points.shape
    camera = _check_camera(camera, {"B": b, "H": h, "W": w}).to(depth.device)
    if normal is not None:
        check_float(normal, "normal")
        check_shape(normal, [b, 3, h, w], "normal")
        check_same_device(("depth", depth), ("normal", normal))
        rot = camera.view_from_world[:, :3, :3].to(points.dtype)
        n = torch.einsum("bij,bjhw->bhwi", rot, torch.nan_to_num(normal.to(points.dtype)))
    else:
        z = torch.where(hit, points[..., 2], math.inf)
        bad = torch.zeros_like(hit)

        def one_sided(dim: int) -> torch.Tensor:
            # the difference toward the neighbour along ``dim`` (1: rows, 2: columns) whose depth
            # is closer; image borders and background neighbours count as infinitely far
            nxt = torch.cat((points.narrow(dim, 1, points.shape[dim] - 1), points.narrow(dim, -1, 1)), dim)
            prv = torch.cat((points.narrow(dim, 0, 1), points.narrow(dim, 0, points.shape[dim] - 1)), dim)
            inf = torch.full_like(z.narrow(dim, 0, 1), math.inf)
            dzf = (torch.cat((z.narrow(dim, 1, z.shape[dim] - 1), inf), dim) - z).abs()
            dzb = (z - torch.cat((inf, z.narrow(dim, 0, z.shape[dim] - 1)), dim)).abs()
            dzf, dzb = torch.nan_to_num(dzf, nan=math.inf), torch.nan_to_num(dzb, nan=math.inf)
            bad.logical_or_(~torch.isfinite(torch.minimum(dzf, dzb)))
            return torch.where((dzb < dzf)[..., None], points - prv, nxt - points)

        n = torch.linalg.cross(one_sided(1), one_sided(2))
        n = torch.where(bad[..., None], 0.0, n)
    # face the eye: n . (eye - P) > 0; perspective eye at the origin, orthographic view along +z
    n = _face_eye(n.permute(3, 0, 1, 2), points.permute(3, 0, 1, 2), camera.orthographic).permute(1, 2, 3, 0)
    return torch.where(hit[..., None], n, 0.0)


# ------------------------------------------------------------------------------ the sampler
def _pixel_from_view(camera: Camera, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """``(A, t)``, ``(B, 3, 3)`` and ``(B, 3)``: ``h = A x + t`` maps view points to ``(u h_z, v h_z, h_z)``.

    ``(u, v)`` are *padded pixel-index* coordinates: jitter removed and shifted by one pixel, so
    that pixel ``(i, j)`` covers ``[j + 1, j + 2) x [i + 1, i + 2)`` of an image with a one-pixel
    border; ``h_z`` is the view depth. Perspective: ``A`` is the intrinsic matrix shifted by
    ``1 - jitter``, ``t = 0``; orthographic: ``h = (K_2x2 x + c + 1 - jitter, z)``. The same
    mapping as :meth:`Camera.view_to_pixel` minus the jitter plus one, kept linear so that it
    folds into the per-pixel sample basis (tests check the two agree).
    """
    k = camera.intrinsics.clone()
    k[:, :2, 2] += 1.0 - camera.jitter
    b = k.shape[0]
    t = torch.zeros(b, 3, dtype=k.dtype, device=k.device)
    if camera.orthographic:
        t[:, :2] = k[:, :2, 2]
        k[:, :2, 2] = 0.0
        k[:, 2, 2] = 1.0
    return k.to(dtype), t.to(dtype)


@dataclass(frozen=True)
class SSAOFrame:
    """One frame's depth buffer prepared for sampling (built by :func:`prepare_frame`).

    "Homogeneous pixel space" is ``h = A x + t`` of :func:`_pixel_from_view`. Per-hit-pixel
    tensors have ``N`` = the most hit pixels of any batch element; entries past a frame's own
    count are padding (``valid`` False). Channel-first layouts keep each channel contiguous.

    Fields:
        camera: the ``B`` cameras, on the depth's device.
        height, width: image size.
        a, t: ``(B, 3, 3)``, ``(B, 3)`` the view -> homogeneous pixel map.
        planes: ``(4, B * (H + 2) * (W + 2))`` per pixel ``(m, d)`` of its tangent plane
            ``m . h = d`` in homogeneous pixel space (``m = A^-T n``, ``d = n . P + m . t``), on
            the image padded by a one-pixel border; 0 at background and in the border (where
            every sample outside the image lands).
        index: ``(B, N)`` int64, flat ``i * W + j`` of each hit pixel (0 in padding).
        valid: ``(B, N)`` bool, False in padding.
        points: ``(3, B, N)`` view-space points ``P`` of the hit pixels, world units.
        basis: ``(3, 3, B, N)`` the view-space rotated tangent frame: ``basis[r]`` is ``t1, t2, n``.
        hpoints: ``(3, B, N)`` ``h(P)``; hbasis: ``(3, 3, B, N)`` ``A basis[r]``.
        offset: ``(B, N)`` int32 start of each pixel's frame in ``planes`` (``b (H+2) (W+2)``).
        hit: ``(B, H, W)`` bool.
        image_depth: ``(B * H * W,)`` view z of every pixel (0 at background).
    """

    camera: Camera
    height: int
    width: int
    a: torch.Tensor
    t: torch.Tensor
    planes: torch.Tensor
    index: torch.Tensor
    valid: torch.Tensor
    points: torch.Tensor
    basis: torch.Tensor
    hpoints: torch.Tensor
    hbasis: torch.Tensor
    offset: torch.Tensor
    hit: torch.Tensor
    image_depth: torch.Tensor


def prepare_frame(depth: torch.Tensor, camera: Camera, normal: torch.Tensor | None = None,
                  tile: int = 4) -> SSAOFrame:
    """Tangent planes, hit-pixel list and rotated sample frames of one depth buffer.

    Args:
        depth: ``(B, 1, H, W)`` float, view-space z, world units, ``+inf`` at background.
        camera: its ``B`` (or 1) cameras.
        normal: ``(B, 3, H, W)`` world-space unit normals, or ``None`` (estimated from depth).
        tile: rotation tile side (:func:`rotation_angles`).
    Returns:
        an :class:`SSAOFrame` (compute dtype: at least float32).
    """
    d = _check_depth(depth)
    camera = _check_camera(camera, d).to(depth.device)
    b, h, w = d["B"], d["H"], d["W"]
    dev = depth.device
    cdt = _compute_dtype(depth.dtype)
    z_img = depth[:, 0].to(cdt)
    hit = torch.isfinite(z_img)
    index, valid = _compact(hit.reshape(b, h * w))
    n_max = index.shape[1]
    bidx = torch.arange(b, device=dev)[:, None]
    # everything below is per hit pixel, channel first: (3, B, N)
    z = torch.where(valid, torch.gather(z_img.reshape(b, -1), 1, index), 1.0)
    row = torch.div(index, w, rounding_mode="floor")
    col = index - row * w
    xy = torch.stack((col.to(cdt) + 0.5, row.to(cdt) + 0.5), -1) + camera.jitter.to(cdt)[:, None, :]
    p = camera.pixel_to_view(xy, z).permute(2, 0, 1)
    if normal is None:
        nrm = view_normals(depth, camera).reshape(b, h * w, 3)[bidx, index].permute(2, 0, 1)
    else:
        check_float(normal, "normal")
        check_shape(normal, [b, 3, h, w], "normal")
        check_same_device(("depth", depth), ("normal", normal))
        nw = torch.gather(normal.reshape(b, 3, -1).to(cdt), 2, index[:, None].expand(b, 3, -1))
        rot = camera.view_from_world[:, :3, :3].to(cdt)
        nrm = _face_eye(torch.bmm(rot, torch.nan_to_num(nw)).permute(1, 0, 2), p, camera.orthographic)
    a, t = _pixel_from_view(camera, cdt)
    nb = nrm.permute(1, 0, 2)  # (B, 3, N)
    m = torch.linalg.solve(a.transpose(1, 2), nb)  # (B, 3, N): m = A^-T n
    dd = (nrm * p).sum(0) + (m * t[:, :, None]).sum(1)
    vals = torch.cat((m.permute(1, 0, 2), dd[None]), 0)  # (4, B, N)
    planes = torch.zeros(4, b * (h + 2) * (w + 2), dtype=cdt, device=dev)
    dest = bidx * ((h + 2) * (w + 2)) + (row + 1) * (w + 2) + (col + 1)
    planes[:, dest[valid]] = vals[:, valid]
    # tangent frame about n (channel first: (3, B, N)), rotated by the pixel's tile angle
    t1, t2 = (t.movedim(-1, 0) for t in orthonormal_basis(nrm.movedim(0, -1)))
    ang = rotation_angles(h, w, tile, cdt, dev).reshape(-1)[index]
    ca, sa = torch.cos(ang), torch.sin(ang)
    basis = torch.stack((ca * t1 + sa * t2, ca * t2 - sa * t1, nrm))  # (3 rows, 3, B, N)

    def to_pixels(x, shift):  # A x (+ t): (3, B, N) -> (3, B, N)
        y = torch.bmm(a, x.permute(1, 0, 2)).permute(1, 0, 2)
        return y + t.T[:, :, None] if shift else y

    hp = to_pixels(p, True).contiguous()
    hb = torch.stack([to_pixels(basis[i], False) for i in range(3)]).contiguous()
    offset = (bidx * ((h + 2) * (w + 2))).to(torch.int32).expand(b, n_max)
    image_depth = torch.where(hit, z_img, 0.0).reshape(-1)
    return SSAOFrame(camera, h, w, a, t, planes, index, valid, p.contiguous(), basis.contiguous(), hp, hb,
                     offset, hit, image_depth)


def _padded_flat(mask: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` bool -> ``(B * (H + 2) * (W + 2),)`` bool with an empty one-pixel border."""
    return torch.nn.functional.pad(mask[:, 0].to(torch.uint8), (1, 1, 1, 1)).reshape(-1).bool()


def _compact(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions of the True entries of each row of ``mask`` ``(B, L)``: ``(B, M)`` int64 and a validity mask.

    ``M`` is the largest count of any row; rows with fewer are padded with index 0 (``valid``
    False). Row order is kept.
    """
    b = mask.shape[0]
    counts = mask.sum(1)
    m = int(counts.max()) if b else 0
    if b == 1:
        index = torch.nonzero(mask[0])[:, 0][None]
    else:
        index = torch.argsort((~mask).to(torch.uint8), dim=1, stable=True)[:, :m]
    valid = torch.arange(m, device=mask.device)[None] < counts[:, None]
    return torch.where(valid, index, 0), valid


def _face_eye(n: torch.Tensor, p: torch.Tensor, orthographic: bool) -> torch.Tensor:
    """Unit normals ``(3, ...)`` flipped to face the eye from points ``p`` ``(3, ...)`` (view space).

    Degenerate normals (zero length) become the direction toward the eye.
    """
    if orthographic:
        toward = torch.zeros_like(p)
        toward[2] = -1.0
    else:
        toward = -p
    n = torch.where((n * toward).sum(0) < 0, -n, n)
    ln = (n * n).sum(0)
    ok = ln > NORMAL_EPS
    fallback = toward * torch.rsqrt((toward * toward).sum(0).clamp(min=NORMAL_EPS))
    return torch.where(ok, n * torch.rsqrt(ln.clamp(min=NORMAL_EPS)), fallback)


def surface_depth(frame: SSAOFrame, h: torch.Tensor, flags: torch.Tensor | None = None):
    """Depth of the depth-buffer surface along the eye rays of points given in homogeneous pixels.

    The surface at a point's projection is the tangent plane of the pixel it falls in,
    intersected with the point's eye ray: exact for planar surfaces.

    Args:
        frame: the prepared depth buffer (:func:`prepare_frame`).
        h: ``(3, B, M)`` the points' homogeneous pixel coordinates in ``frame`` (``h = A x + t``).
    Returns:
        ``z_surface`` ``(B, M)`` world units, finite, meaningful only where ``found`` ``(B, M)``
        bool is True: False where the point projects outside the image or onto background, lies
        at or behind the eye, or the plane is edge-on or back-facing along the ray. With
        ``flags`` (a ``(B * (H + 2) * (W + 2),)`` bool image padded like ``planes``), also
        ``flags`` read at the same pixel, ``(B, M)``.
    """
    hh, ww = frame.height, frame.width
    ortho = frame.camera.orthographic
    hz = h[2]
    if ortho:
        u, v = h[0], h[1]
    else:
        inv = 1.0 / hz.clamp(min=torch.finfo(hz.dtype).tiny)  # finite: no NaN reaches the index
        u, v = h[0] * inv, h[1] * inv
    # clamped into the padded image: a point outside lands in the empty border
    flat = v.clamp(0.0, hh + 1.5).to(torch.int32) * (ww + 2) + u.clamp(0.0, ww + 1.5).to(torch.int32)
    if frame.offset.shape[0] > 1:
        flat += frame.offset[:, :1]
    flat = flat.reshape(-1)
    m0, m1, m2, dq = (frame.planes[c].index_select(0, flat).view_as(hz) for c in range(4))
    extra = None if flags is None else flags.index_select(0, flat).view_as(hz)
    mh = m0 * h[0] + m1 * h[1] + m2 * hz
    if ortho:  # the eye ray is (u, v) fixed, h_z free: m . h = d  =>  z = h_z + (d - m . h) / m_z
        found = m2 < -GRAZING_COS
        zsurf = hz + (dq - mh) / torch.clamp(m2, max=-GRAZING_COS)
    else:  # the eye ray is lambda * h: m . h = d  =>  z = h_z d / (m . h); d < 0 for eye-facing planes
        found = (hz > 0) & (dq < 0) & (mh < 0)
        zsurf = hz * dq / torch.clamp(mh, max=-torch.finfo(mh.dtype).tiny)
    return (zsurf, found) if flags is None else (zsurf, found, extra)


def occluded(frame: SSAOFrame, kernel: torch.Tensor, settings: SSAOSettings) -> torch.Tensor:
    """Number of occluded samples per hit pixel, ``(B, N)`` float (0 in padding).

    A sample ``s = P + R * (k_x t1 + k_y t2 + k_z n)`` is occluded when it lies more than
    ``bias * R`` behind the depth-buffer surface on its eye ray and that surface point is less
    than ``range_check * R`` above ``P``'s tangent plane (the range check).

    Args:
        frame: the prepared depth buffer.
        kernel: ``(K, 3)`` unit offsets in the tangent frame (:func:`sample_kernel`).
        settings: radius, bias, range check.
    """
    r = float(settings.radius)
    bias, reach = settings.bias * r, settings.range_check * r
    hp, hb = frame.hpoints, frame.hbasis
    nrm = frame.basis[2]
    c = (nrm * frame.points).sum(0)  # P's tangent plane n . x = c, (B, N)
    count = torch.zeros_like(c)
    ortho = frame.camera.orthographic
    steps = settings.steps
    for k in (kernel.to(torch.float64) * r).tolist():
        occ = None
        for m in range(1, steps + 1):
            kx, ky, kz = (x * m / steps for x in k)
            h = torch.add(hp, hb[0], alpha=kx).add_(hb[1], alpha=ky).add_(hb[2], alpha=kz)
            zsurf, found = surface_depth(frame, h)
            zs = h[2]
            # height of the occluder Q (the surface point on s's eye ray) above P's tangent plane
            if ortho:
                hq = (zsurf - zs) * nrm[2] + kz
            else:
                hq = zsurf / zs * (c + kz) - c
            step = found & (zs - zsurf > bias + DEPTH_EPS * zs) & (hq < reach)
            occ = step if occ is None else occ.logical_or_(step)
        count += occ
    return count * frame.valid


def _to_image(frame: SSAOFrame, values: torch.Tensor, dtype) -> torch.Tensor:
    """Scatter ``(B, N)`` per-hit-pixel values into a ``(B, 1, H, W)`` image, 0 at background."""
    b, h, w = frame.hit.shape
    out = values.new_zeros(b, h * w)
    out.scatter_(1, frame.index, torch.where(frame.valid, values, 0.0))
    return out.reshape(b, 1, h, w).to(dtype)


def _ao_from_count(count: torch.Tensor, samples: int, variant: str) -> torch.Tensor:
    f = count / samples
    return (2.0 * f - 1.0).clamp_(0.0, 1.0) if variant == "sphere" else f


def ssao(depth: torch.Tensor, camera: Camera, normal: torch.Tensor | None = None,
         settings: SSAOSettings | None = None, frame: int = 0, **overrides) -> torch.Tensor:
    """Screen-space ambient occlusion of a depth buffer (see the module docstring).

    Args:
        depth: ``(B, 1, H, W)`` float, view-space z, world units; ``+inf`` at background. NaN,
            ``-inf`` and values ``<= 0`` raise :class:`NonFiniteError`.
        camera: the ``B`` (or 1) cameras that rendered ``depth`` (perspective or orthographic).
        normal: ``(B, 3, H, W)`` world-space unit normals facing the camera (``GBuffer.normal``
            or ``geometric_normal``), or ``None`` to estimate them from the depth buffer.
        settings: :class:`SSAOSettings`; ``overrides`` replace single fields.
        frame: frame number: selects the frame's Halton points (``0`` for a single image).
    Returns:
        ``(B, 1, H, W)`` AO in ``[0, 1]``, 1 = occluded, dtype of ``depth``; ``0`` at background.
        Not differentiable (piecewise constant in the depth).

    >>> cam = Camera.from_fov(60.0, 8, 6)
    >>> ssao(torch.full((2, 1, 6, 8), 5.0), cam, samples=8).shape
    torch.Size([2, 1, 6, 8])
    """
    s = _settings(settings, overrides)
    _check_int(frame, "frame", 0)
    d = _check_depth(depth)
    _check_camera(camera, d)
    if d["B"] == 0:
        return depth.new_zeros(depth.shape)
    with torch.no_grad():
        fr = prepare_frame(depth, camera, normal, s.tile)
        kernel = sample_kernel(s.samples, s.variant, s.radial, frame, torch.float64)
        count = occluded(fr, kernel, s)
        return _to_image(fr, _ao_from_count(count, s.samples, s.variant), depth.dtype)


def _settings(settings, overrides, cls=SSAOSettings):
    """``settings`` (or the defaults) of dataclass ``cls`` with single fields replaced by ``overrides``."""
    return resolve_settings(cls, settings, overrides)


class SSAO(nn.Module):
    """:func:`ssao` as a module holding an :class:`SSAOSettings` (no parameters)."""

    def __init__(self, settings: SSAOSettings | None = None, **overrides):
        super().__init__()
        self.settings = _settings(settings, overrides)

    def forward(self, depth: torch.Tensor, camera: Camera, normal: torch.Tensor | None = None,
                frame: int = 0) -> torch.Tensor:
        return ssao(depth, camera, normal, self.settings, frame)

    def extra_repr(self) -> str:
        return repr(self.settings)


# ==================================================================================== TSSAO
DEFAULT_TSSAO_SAMPLES = 8  # new samples per pixel and frame (Mattausch et al. use 8-16, unverified)
DEFAULT_MAX_SAMPLES = 500  # n_max: the accumulated sample count is capped here (the paper's order
#                            of magnitude, unverified); the history then weighs k / n_max per frame
DEFAULT_INVALIDATION_SAMPLES = 4  # sample points per pixel compared between frames (a few)
DEFAULT_INVALIDATION_THRESHOLD = 0.15  # relative distance change where n starts to drop; 0 at 2x
INVALIDATION_STRIDE = 2  # the pass runs on every 2nd row and column (1/4 of the pixels); the pool
#                           below spreads each result over its neighbours
INVALIDATION_POOL = 2  # px: a pixel keeps the lowest confidence of its 5x5 neighbourhood, which
#                         covers the 4x4 rotation tile (16 direction sets instead of one)
REGION_BLOCK = 8  # px: the moving-object mask is dilated on 8x8 blocks (cheap, conservative)
INVALIDATION_FLOOR = 0.1  # distances below this fraction of R count as this (near P, noise)
DEFAULT_FILTER_SAMPLES = 128  # pixels holding fewer accumulated samples are filtered
DEFAULT_FILTER_RADIUS = 4.0  # pixels: the kernel radius for a pixel with no history (n = k)
FILTER_TAPS = 2  # the filter's passes read 2 * 2 + 1 pixels each (a 5 x 5 neighbourhood)
FILTER_MIN_RADIUS = 0.5  # px: pixels with a smaller radius are converged and left alone
FILTER_PLANE_TOLERANCE = 0.1  # neighbours whose depth is farther than this fraction of R from P's
#                               tangent plane are another surface (edge, crease) and get no weight
NORMALS = ("geometric", "shading", "depth")


@dataclass(frozen=True)
class TSSAOSettings:
    """Temporal SSAO (Mattausch, Scherzer, Wimmer 2010); the sampler's fields as in SSAOSettings."""

    samples: int = DEFAULT_TSSAO_SAMPLES  # new sample directions per pixel per frame (k)
    radius: float = 1.0  # sampling radius R, world units (the reference's max_distance)
    variant: str = "hemisphere"  # "hemisphere" (cosine about the normal) or "sphere" (Crytek)
    radial: str = "shell"  # sample distances: "shell" (all at R), "uniform" on [0, R], "volume"
    steps: int = 4  # depth lookups per sample (a short march from P), as in SSAOSettings
    bias: float = DEFAULT_BIAS  # a sample must be this fraction of R behind the surface
    range_check: float = 1.0  # occluders more than range_check * R above P's tangent plane are ignored
    tile: int = 4  # side of the interleaved rotation tile (tile^2 rotations)
    normal: str = "geometric"  # G-buffer normals used: "geometric", "shading", or "depth" (estimated)
    max_samples: int = DEFAULT_MAX_SAMPLES  # n_max, the cap of the accumulated sample count n
    invalidation: bool = True  # compare sample distances with the previous frame (moving objects)
    invalidation_samples: int = DEFAULT_INVALIDATION_SAMPLES  # sample points per pixel compared
    invalidation_threshold: float = DEFAULT_INVALIDATION_THRESHOLD  # relative change where n drops
    filter: bool = True  # adaptive convergence-aware filter of the undersampled pixels
    filter_samples: int = DEFAULT_FILTER_SAMPLES  # pixels with n below this are filtered
    filter_radius: float = DEFAULT_FILTER_RADIUS  # kernel radius (px) at n = k; shrinks to 0 at filter_samples
    reproject: ReprojectSettings = field(default_factory=ReprojectSettings)  # cache-miss tests (the core's)

    def __post_init__(self):
        self.ssao_settings()  # validates the sampler's fields
        _check_choice(self.normal, "normal", NORMALS)
        _check_int(self.max_samples, "max_samples", self.samples)
        _check_int(self.invalidation_samples, "invalidation_samples", 1)
        _check_int(self.filter_samples, "filter_samples", 1)
        for name in ("invalidation", "filter"):
            if not isinstance(getattr(self, name), bool):
                raise SettingsError(f"{name}: expected a bool, got {getattr(self, name)!r}")
        check_range(self.invalidation_threshold, "invalidation_threshold", 0.0, lo_open=True)
        check_range(self.filter_radius, "filter_radius", 0.0)
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")

    def ssao_settings(self) -> SSAOSettings:
        """The per-frame sampler's :class:`SSAOSettings`."""
        return SSAOSettings(samples=self.samples, radius=self.radius, variant=self.variant, radial=self.radial,
                            steps=self.steps, bias=self.bias, range_check=self.range_check, tile=self.tile)

    def accumulate_settings(self) -> AccumulateSettings:
        """The core's running mean: ``a = max(k / n_max, 1 / frames)``, history capped at ``n_max / k`` frames.

        So ``AO <- (n AO_old + k C) / (n + k)`` with ``n = k * frames`` until ``n`` reaches
        ``n_max``, then a fixed weight ``k / n_max`` for the new samples.
        """
        return AccumulateSettings(alpha=self.samples / self.max_samples, use_length=True,
                                  max_length=self.max_samples / self.samples, moments=False)


def _gather_pixels(index: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """``(B, C, H, W)`` -> ``(C, B, M)`` values at the flat pixel indices ``index`` ``(B, M)``."""
    b, c = image.shape[:2]
    flat = image.reshape(b, c, -1)
    return torch.gather(flat, 2, index[:, None].expand(b, c, -1)).permute(1, 0, 2)


def _select(x: torch.Tensor, sel: torch.Tensor) -> torch.Tensor:
    """Per-hit-pixel ``(..., B, N)`` -> ``(..., B, M)`` at the positions ``sel`` ``(B, M)``."""
    return torch.gather(x, -1, sel.expand(x.shape[:-1] + sel.shape[-1:]))


def _occluder_distance(frame: SSAOFrame, p: torch.Tensor, nrm: torch.Tensor, s: torch.Tensor,
                       h: torch.Tensor, reach: float, cap: float, moving: torch.Tensor | None):
    """``|Q - P|`` capped at ``cap``: ``Q`` the depth-buffer surface on the eye ray of ``s``.

    ``p``, ``nrm``, ``s``: ``(3, B, N)`` view space of ``frame``; ``h``: ``s`` in homogeneous pixels.
    Where nothing is found, or ``Q`` is more than ``reach`` above ``P``'s tangent plane (a
    foreground object, as in the range check), the distance is ``cap``. Also returns whether
    ``Q`` lies on a moving object (``moving``: padded flat bool mask; ``None``: all True).
    """
    if moving is None:
        zsurf, found = surface_depth(frame, h)
        on_moving = None
    else:
        zsurf, found, on_moving = surface_depth(frame, h, moving)
    if frame.camera.orthographic:
        q = torch.stack((s[0], s[1], zsurf))
    else:
        q = s * (zsurf / h[2].clamp(min=torch.finfo(zsurf.dtype).tiny))
    d = q - p
    ok = found & ((nrm * d).sum(0) < reach)
    return torch.where(ok, (d * d).sum(0).sqrt().clamp(max=cap), cap), on_moving


def invalidation_confidence(frame: SSAOFrame, prev_frame: SSAOFrame, motion: torch.Tensor,
                            prev_depth: torch.Tensor, kernel: torch.Tensor, settings: TSSAOSettings,
                            where: torch.Tensor | None = None,
                            moving: tuple[torch.Tensor | None, torch.Tensor | None] = (None, None)) -> torch.Tensor:
    """How much of each pixel's history survives the motion of its neighbourhood, ``(B, N)`` in [0, 1].

    For the first ``invalidation_samples`` offsets ``o_i`` of this frame's kernel, the sample
    point ``s_i = P + o_i`` and its previous-frame counterpart ``s'_i = P' + R o_i`` (``P'`` the
    pixel's point one frame earlier, from ``motion`` and ``prev_depth``; ``R`` the relative
    camera rotation) are looked up in their frame's depth buffer, giving the surface points
    ``Q_i`` and ``Q'_i`` on their eye rays. A rigidly moving neighbourhood keeps
    ``|Q_i - P| = |Q'_i - P'|``; an occluder that approached or left changes it. With the
    relative change ``delta = max_i |d_i - d'_i| / max(d_i, d'_i)`` (distances capped at
    ``range_check * R``, floored at ``INVALIDATION_FLOOR * R``) the confidence is
    ``clamp(2 - delta / threshold, 0, 1)``: 1 below the threshold, 0 at twice it.
    (Mattausch et al. reproject the sample points with their own motion; looking them up in the
    previous depth buffer instead also sees an occluder that has left.) With ``moving`` masks,
    a change counts only where ``Q_i`` or ``Q'_i`` lies on a moving object: the camera's own
    motion also moves ``Q`` along grazing eye rays (creases, silhouettes), and that is no reason
    to drop a static neighbourhood's history.

    Args:
        frame, prev_frame: this and the previous frame's prepared depth buffers.
        motion: ``(B, 2, H, W)`` backward motion of this frame, pixels (jitter-free).
        prev_depth: ``(B, 1, H, W)`` view z of each pixel's point in the previous camera.
        kernel: ``(K, 3)`` this frame's unit sample offsets; settings: the TSSAO settings.
        where: optional ``(B, N)`` bool: test only these hit pixels (e.g. near moving objects).
        moving: ``(current, previous)`` padded flat bool masks of moving-object pixels (as
            :func:`surface_depth`'s ``flags``), or ``None`` for "unknown: any pixel may move".
    Returns:
        ``(B, N)`` confidence per hit pixel: 1 in padding, outside ``where`` and where the point
        has no previous position (behind the previous eye: the core's depth test handles those).
    """
    r = float(settings.radius)
    reach, cap, floor = settings.range_check * r, settings.range_check * r, INVALIDATION_FLOOR * r
    cam, pcam = frame.camera, prev_frame.camera
    cdt = frame.points.dtype
    todo = frame.valid if where is None else (where & frame.valid)
    sel, sel_valid = _compact(todo)
    out = torch.ones(frame.valid.shape, dtype=cdt, device=frame.points.device)
    if sel.shape[1] == 0:
        return out
    index = torch.gather(frame.index, 1, sel)
    points, basis = _select(frame.points, sel), _select(frame.basis, sel)
    hpoints, hbasis = _select(frame.hpoints, sel), _select(frame.hbasis, sel)
    m = _gather_pixels(index, motion.to(cdt))
    zp = _gather_pixels(index, prev_depth.to(cdt))[0]
    has_prev = torch.isfinite(zp) & (zp > 0)
    zp = torch.where(has_prev, zp, 1.0)
    cols = torch.remainder(index, frame.width).to(cdt) + 0.5
    rows = torch.div(index, frame.width, rounding_mode="floor").to(cdt) + 0.5
    q = torch.stack((cols, rows), -1) + cam.jitter.to(cdt)[:, None] + m.permute(1, 2, 0)
    pp = pcam.pixel_to_view(q, zp).permute(2, 0, 1)  # (3, B, M) previous view space
    rot = pcam.view_from_view(cam)[:, :3, :3].to(cdt)  # (B, 3, 3) current view -> previous view
    a, t = _pixel_from_view(pcam, cdt)

    def rotate(mat, x):  # (B, 3, 3) @ (3, B, M)
        return torch.bmm(mat, x.permute(1, 0, 2)).permute(1, 0, 2)

    basis_prev = torch.stack([rotate(rot, basis[i]) for i in range(3)])
    hp_prev = rotate(a, pp) + t.T[:, :, None]
    hb_prev = torch.stack([rotate(a, basis_prev[i]) for i in range(3)])

    def point(x, bas, kx, ky, kz):
        return torch.add(x, bas[0], alpha=kx).add_(bas[1], alpha=ky).add_(bas[2], alpha=kz)

    delta = torch.zeros_like(zp)
    for kx, ky, kz in (kernel[:settings.invalidation_samples].to(torch.float64) * r).tolist():
        s, h = point(points, basis, kx, ky, kz), point(hpoints, hbasis, kx, ky, kz)
        d, mv = _occluder_distance(frame, points, basis[2], s, h, reach, cap, moving[0])
        s1, h1 = point(pp, basis_prev, kx, ky, kz), point(hp_prev, hb_prev, kx, ky, kz)
        d1, mv1 = _occluder_distance(prev_frame, pp, basis_prev[2], s1, h1, reach, cap, moving[1])
        change = (d - d1).abs() / torch.maximum(d, d1).clamp(min=floor)
        if mv is not None or mv1 is not None:
            caused = (mv if mv is not None else True) | (mv1 if mv1 is not None else True)
            change = change * caused
        delta = torch.maximum(delta, change)
    conf = (2.0 - delta / settings.invalidation_threshold).clamp(0.0, 1.0)
    conf = torch.where(has_prev & sel_valid, conf, 1.0)
    return out.scatter_reduce_(1, sel, conf, reduce="amin")


def invalidation_region(moving: torch.Tensor, motion: torch.Tensor, depth: torch.Tensor, camera: Camera,
                        settings: TSSAOSettings) -> torch.Tensor:
    """Pixels whose AO a moving object can change: ``(B, 1, H, W)`` bool.

    A point ``P`` within ``R`` of an object sees it through samples at most ``R`` away, so in
    the image it lies within ``R f / (z_min - 2 R)`` pixels of the object (``z_min`` the
    object's nearest depth) now, and ``|motion|`` more for where it was; plus the invalidation's
    neighbourhood. The object pixels (``moving``) are dilated by that, in 8x8 blocks.

    Args:
        moving: ``(B, 1, H, W)`` bool, pixels whose motion is not the camera's alone.
        motion: ``(B, 2, H, W)`` backward motion, pixels; depth: ``(B, 1, H, W)``.
        camera: the cameras (focal length in pixels); settings: ``radius``.
    """
    b, _, h, w = moving.shape
    if not bool(moving.any()):
        return moving.clone()
    r = float(settings.radius)
    z_min = float(depth[moving].min())
    f = float(camera.intrinsics[:, :2, :2].abs().amax())
    if camera.orthographic:
        reach = r * f
    elif z_min - 2.0 * r > INVALIDATION_FLOOR * r:
        reach = r * f / (z_min - 2.0 * r)
    else:  # the object is about as close as the radius: anything may change
        return torch.ones_like(moving)
    reach += float(motion.abs().amax(1, keepdim=True)[moving].max()) + INVALIDATION_POOL + 1.0
    blk = REGION_BLOCK
    coarse = torch.nn.functional.max_pool2d(moving.to(torch.float32), blk, blk, ceil_mode=True)
    rb = int(math.ceil(reach / blk))
    coarse = torch.nn.functional.max_pool2d(coarse, 2 * rb + 1, 1, rb)
    full = coarse.repeat_interleave(blk, 2).repeat_interleave(blk, 3)[:, :, :h, :w]
    return full > 0


def convergence_filter(frame: SSAOFrame, ao: torch.Tensor, samples: torch.Tensor,
                       settings: TSSAOSettings) -> torch.Tensor:
    """Adaptive convergence-aware filter: smooth the undersampled pixels only.

    A hit pixel ``p`` holding ``n_p < filter_samples`` accumulated samples gets a Gaussian of
    standard deviation ``sigma_p = r_p / 2``, ``r_p = filter_radius * (sqrt(k / n_p) -
    sqrt(k / f)) / (1 - sqrt(k / f))`` (``f`` = ``filter_samples``; the noise falls as
    ``1 / sqrt(n)``, so the area to pool as ``1 / n``: the full radius with one frame of
    samples, 0 at ``f``), over a ``5 x 5`` neighbourhood, applied as a horizontal then a
    vertical 5-tap pass (separable, as SSAO blurs usually are). A neighbour ``q`` weighs
    ``n_q * exp(-d^2 / (2 sigma_p^2))`` (its sample count, so converged neighbours count more;
    the second pass weighs by the first pass's pooled counts) and 0 if its depth is more than
    ``FILTER_PLANE_TOLERANCE * R`` from ``p``'s tangent plane along its eye ray (a depth edge,
    a crease, background: the filter does not blur across them). Pixels with
    ``r_p < FILTER_MIN_RADIUS`` (converged) keep their value exactly. The passes run densely
    over the image (shifted views, no gathers).

    Args:
        frame: the prepared depth buffer (tangent planes and depths of the pixels).
        ao: ``(B, 1, H, W)`` accumulated AO; samples: ``(B, 1, H, W)`` accumulated counts ``n``.
        settings: the TSSAO settings (``samples`` = ``k``, ``filter_*``, ``radius``).
    Returns:
        ``(B, 1, H, W)`` filtered AO, dtype of ``ao``.
    """
    b, _, h, w = ao.shape
    cdt = frame.points.dtype
    lim, k = float(settings.filter_samples), float(settings.samples)
    if settings.filter_radius < FILTER_MIN_RADIUS or lim <= k:
        return ao.clone()
    n = samples[:, 0].to(cdt)
    floor = math.sqrt(k / lim)
    rad = settings.filter_radius * ((torch.sqrt(k / n.clamp(min=k)) - floor) / (1.0 - floor)).clamp(0.0, 1.0)
    todo = frame.hit & (rad >= FILTER_MIN_RADIUS)
    if not bool(todo.any()):
        return ao.clone()
    inv = 2.0 / rad.clamp(min=FILTER_MIN_RADIUS) ** 2  # 1 / (2 sigma^2), sigma = r / 2
    pl = frame.planes.reshape(4, b, h + 2, w + 2)[:, :, 1:-1, 1:-1]  # (4, B, H, W): m, d per pixel
    z = frame.image_depth.reshape(b, h, w)
    tol = FILTER_PLANE_TOLERANCE * float(settings.radius)
    ortho = frame.camera.orthographic
    if not ortho:
        v, u = torch.meshgrid(torch.arange(h, dtype=cdt, device=z.device) + 1.5,
                              torch.arange(w, dtype=cdt, device=z.device) + 1.5, indexing="ij")
        d0 = pl[0] * u + pl[1] * v + pl[2]  # m . (u_p, v_p, 1) in padded pixel coordinates
    r = FILTER_TAPS
    value, weight = ao[:, 0].to(cdt), n
    for axis in (2, 1):  # columns, then rows
        slope = pl[0] if axis == 2 else pl[1]  # change of m . (u, v, 1) per pixel along the axis
        if ortho:
            slope = slope / pl[2]
        pad = (r, r, 0, 0) if axis == 2 else (0, 0, r, r)
        zp = torch.nn.functional.pad(z, pad)
        vp = torch.nn.functional.pad(value * weight, pad)
        wp = torch.nn.functional.pad(weight, pad)
        acc = torch.zeros_like(value)
        wsum = torch.zeros_like(value)
        size = w if axis == 2 else h
        for o in range(-r, r + 1):
            zq, vq, wq = (x.narrow(axis, r + o, size) for x in (zp, vp, wp))
            z_exp = z - o * slope if ortho else pl[3] / (d0 + o * slope)  # p's plane on q's ray
            g = torch.exp(inv * float(-o * o)) * ((zq - z_exp).abs() < tol)
            acc += g * vq
            wsum += g * wq
        value = torch.where(wsum > 0, acc / wsum.clamp(min=torch.finfo(cdt).tiny), value)
        weight = wsum
    return torch.where(todo[:, None], value[:, None], ao.to(cdt)).to(ao.dtype)


class TemporalSSAO:
    """Temporal SSAO: per-pixel accumulated AO and sample count, reprojected frame to frame.

    Each :meth:`update` draws ``samples`` new sample directions per pixel from a set that
    changes every frame (the Halton index advances), reads the previous frame's accumulated AO
    and sample count through the reprojection core (:func:`tctorch.core.reproject.reprojection_taps`:
    its miss tests, depth included, invalidate disocclusions), lowers the count where the
    neighbourhood moved (:func:`invalidation_confidence`, skipped when nothing but the camera
    moves), blends with the core's running mean (:func:`tctorch.core.accumulate.accumulate`:
    ``AO <- (n AO_old + k C) / (n + k)``, ``n <= n_max``) and filters the undersampled pixels
    (:func:`convergence_filter`). The filter only shapes the output; the history stays unfiltered.

    State (``None`` before the first frame): ``ao`` and ``samples`` ``(B, 1, H, W)`` (the
    accumulated, unfiltered AO and count ``n``), ``confidence`` (``(B, 1, H, W)``, the last
    frame's invalidation factor on ``n``, 1 outside the tested region; ``None`` when the pass was
    skipped), ``frame`` (frames since :meth:`reset`).

    >>> from tctorch import GBuffer
    >>> cam = Camera.from_fov(60.0, 8, 6)
    >>> z = torch.full((1, 1, 6, 8), 4.0)
    >>> gb = GBuffer(hit=torch.ones(1, 1, 6, 8, dtype=torch.bool), depth=z, motion=torch.zeros(1, 2, 6, 8),
    ...              prev_depth=z)
    >>> t = TemporalSSAO(normal="depth", reproject=ReprojectSettings(normal=False, object_id=False))
    >>> t.update(gb, cam).shape, t.update(gb, cam, static=True).shape, float(t.samples.max())
    (torch.Size([1, 1, 6, 8]), torch.Size([1, 1, 6, 8]), 16.0)
    """

    def __init__(self, settings: TSSAOSettings | None = None, **overrides):
        self.settings = settings = _settings(settings, overrides, TSSAOSettings)
        self._ssao = settings.ssao_settings()
        self._acc = settings.accumulate_settings()
        self.reset()

    def reset(self) -> None:
        """Forget the history: the next frame starts from its own samples everywhere."""
        self._state: Accumulation | None = None
        self._prev_gbuffer: GBuffer | None = None
        self._prev_frame: SSAOFrame | None = None
        self._prev_camera: Camera | None = None
        self._prev_moving: torch.Tensor | None = None  # padded flat moving-object mask (None: unknown)
        self.confidence: torch.Tensor | None = None
        self.frame = 0

    @property
    def ao(self) -> torch.Tensor | None:
        """``(B, 1, H, W)`` accumulated AO before the filter (``None`` before the first frame)."""
        if self._state is None:
            return None
        return self._remap(self._state.mean)

    @property
    def samples(self) -> torch.Tensor | None:
        """``(B, 1, H, W)`` accumulated sample count ``n`` per pixel (``k`` after a miss)."""
        return None if self._state is None else self._state.length * self.settings.samples

    def _remap(self, fraction: torch.Tensor) -> torch.Tensor:
        return (2.0 * fraction - 1.0).clamp(0.0, 1.0) if self.settings.variant == "sphere" else fraction

    def _normal(self, gb: GBuffer):
        n = self.settings.normal
        if n == "depth":
            return None
        t = gb.geometric_normal if n == "geometric" and gb.geometric_normal is not None else gb.normal
        if t is None:
            raise SettingsError(f"TemporalSSAO: normal={n!r} needs the G-buffer's normals (or use 'depth')")
        return t

    def update(self, gbuffer: GBuffer, camera: Camera, static: bool | None = None) -> torch.Tensor:
        """Accumulate one frame and return its AO.

        Args:
            gbuffer: this frame's :class:`GBuffer`: ``depth`` (and ``hit``) always; ``motion``
                and ``prev_depth`` from the second frame on (computed from the cameras, i.e.
                camera-only motion, when ``motion`` is absent); ``normal`` /
                ``geometric_normal`` and ``object_id`` as ``settings.normal`` and the
                reprojection tests need. The previous call's G-buffer is the "previous" frame.
            camera: this frame's ``B`` (or 1) cameras.
            static: True if nothing but the camera moves (skips the invalidation pass), False
                if something may move; ``None`` decides per frame: static when ``motion``
                equals the camera-only motion (:func:`tctorch.core.reproject.motion_from_depth`)
                within ``STATIC_MOTION_TOLERANCE`` at every hit pixel.
        Returns:
            ``(B, 1, H, W)`` AO in [0, 1], 1 = occluded, dtype of ``depth``; 0 at background.
        """
        if not isinstance(gbuffer, GBuffer):
            raise DTypeError(f"gbuffer: expected a tctorch.GBuffer, got {type(gbuffer).__name__}")
        if gbuffer.depth is None:
            raise SettingsError("TemporalSSAO: the G-buffer needs its depth layer")
        if static is not None and not isinstance(static, bool):
            raise SettingsError(f"static: expected None or a bool, got {static!r}")
        depth = gbuffer.depth
        d = _check_depth(depth)
        camera = _check_camera(camera, d)
        if self._state is not None and tuple(self._state.mean.shape) != tuple(depth.shape):
            raise ShapeError(f"TemporalSSAO: frame shape {tuple(depth.shape)} differs from the history's "
                             f"{tuple(self._state.mean.shape)}; call reset() first")
        if d["B"] == 0:
            return depth.new_zeros(depth.shape)
        s, k = self.settings, self.settings.samples
        with torch.no_grad():
            fr = prepare_frame(depth, camera, self._normal(gbuffer), s.tile)
            kernel = sample_kernel(k, s.variant, s.radial, self.frame, torch.float64)
            hist, valid, conf, moving_flat = None, None, None, None
            if self._state is not None:
                cur = gbuffer
                cam_motion = None
                if cur.motion is None or cur.prev_depth is None:
                    m, pz = motion_from_depth(depth, camera, self._prev_camera)
                    cur = replace(cur, motion=cur.motion if cur.motion is not None else m,
                                  prev_depth=cur.prev_depth if cur.prev_depth is not None else pz)
                    cam_motion = m
                taps = reprojection_taps(cur, self._prev_gbuffer, s.reproject, camera, self._prev_camera)
                hist, valid = reproject_accumulation(self._state, taps), taps.valid
                moving = self._moving(static, cur, camera, cam_motion) if s.invalidation else None
                moving_flat = None if moving is None else _padded_flat(moving)
                if moving is not None and bool(moving.any()):
                    region = invalidation_region(moving, cur.motion, depth, camera, s)
                    region = _gather_pixels(fr.index, region)[0]
                    # every other row and column: the 5x5 pooling below spreads the result
                    row = torch.div(fr.index, fr.width, rounding_mode="floor")
                    col = fr.index - row * fr.width
                    region &= (row % INVALIDATION_STRIDE == 0) & (col % INVALIDATION_STRIDE == 0)
                    c = invalidation_confidence(fr, self._prev_frame, cur.motion, cur.prev_depth, kernel, s,
                                                where=region, moving=(moving_flat, self._prev_moving))
                    conf = _to_image(fr, c - 1.0, c.dtype) + 1.0
                    # neighbours sample other directions (the rotation tile): the change any of
                    # them saw holds for the neighbourhood
                    r = INVALIDATION_POOL
                    conf = -torch.nn.functional.max_pool2d(-conf, 2 * r + 1, 1, r)
                    hist = hist._replace(length=hist.length * conf.to(hist.length.dtype))
                gbuffer = cur
            frac = _to_image(fr, occluded(fr, kernel, self._ssao) / k, fr.points.dtype)
            self._state = accumulate(frac, hist, valid, self._acc)
            ao = self._remap(self._state.mean)
            if s.filter:
                ao = convergence_filter(fr, ao, self._state.length * k, s)
            ao = torch.where(fr.hit[:, None], ao, 0.0)
        self.confidence = conf
        self._prev_gbuffer, self._prev_frame, self._prev_camera = gbuffer, fr, camera
        self._prev_moving = moving_flat
        self.frame += 1
        return ao.to(depth.dtype)

    def _moving(self, static, gb: GBuffer, camera: Camera, cam_motion) -> torch.Tensor:
        """``(B, 1, H, W)`` bool pixels of moving objects (all False when only the camera moves)."""
        hit = torch.isfinite(gb.depth) & (gb.depth > 0)
        if static is not None:
            return hit & (not static)
        if cam_motion is None:
            cam_motion, _ = motion_from_depth(gb.depth, camera, self._prev_camera)
        diff = (gb.motion.to(cam_motion.dtype) - cam_motion).abs().amax(1, keepdim=True)
        return (diff > STATIC_MOTION_TOLERANCE) & hit

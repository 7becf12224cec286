"""Screen-space ambient occlusion (SSAO) of one frame's depth buffer.

API summary (images ``(B, C, H, W)``; dtype/device follow the depth buffer):

* ``ssao(depth, camera, normal=None, settings=None, frame=0, **fields) -> (B, 1, H, W)`` and
  ``SSAO(nn.Module)`` (holds an ``SSAOSettings``): one frame's AO from its depth buffer.
* Building blocks (also used by temporal SSAO, :mod:`tctorch.techniques.tssao`): ``sample_kernel``,
  ``rotation_angles``, ``view_positions``, ``view_normals``, ``prepare_frame`` -> ``SSAOFrame``,
  ``surface_depth``, ``occluded``, ``to_image``, ``compact_rows``, ``pixel_from_view``,
  ``check_depth``, ``check_camera``.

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

The sampling loop (:func:`occluded`, used by :func:`ssao` and by temporal SSAO) runs as one compiled
pass (:func:`tctorch.core.kernels.ssao_occluded`, ``tctorch/core/csrc/ssao_body.h``) on CPU float32 /
float64 tensors that record no gradient; the torch loop is its reference and runs everywhere else
(other devices or dtypes, a gradient recorded, kernels switched off with
:func:`tctorch.core.kernels.set_enabled`). Both give the same occluded counts bit for bit: the kernel
repeats torch's operations in its order and rounding, including the single rounding of
``torch.add(x, y, alpha=a)`` where torch's CPU kernels fuse it into a multiply-add (probed once per
dtype; where torch mixes fused and unfused elements, the torch loop runs). The frame preparation
(:func:`prepare_frame`) is compiled on the same terms (csrc ``prepare_body.h``, two passes over the hit
pixels): its torch code is written as elementwise operations in a fixed order, which the kernel repeats,
so every field of the :class:`SSAOFrame` is the same bits on both paths.

Range check: an occluder that blocks a ray of length ``<= R`` from ``P`` lies at most ``R`` above
``P``'s tangent plane, so a depth-buffer surface point (on the sample's eye ray) higher than
``range_check * R`` above it is a foreground object in front of the sample, not an occluder, and
is ignored (``range_check = 1``). Against the ray-traced reference of the ``sculpture`` scene
this bound, 4 steps and geometric normals gave the smallest error among the bounds (0.75 - 3 R,
depth or distance instead of height) and step counts (1 - 8) tried; the error that remains, also
in the converged screen-space estimate (figures: ``benchmarks/ssao.py``), is what a depth buffer
cannot see (hidden and thin geometry, foreground halos).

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

import functools
import math
from dataclasses import dataclass, replace

import torch
from torch import nn

from ..core.camera import Camera, halton, orthonormal_basis, pixel_grid
from ..core.checks import check_float, check_int, check_range, check_same_device, check_shape, resolve_settings
from ..core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError

__all__ = [
    "VARIANTS", "RADIAL", "BAYER_4X4", "GRAZING_COS", "NORMAL_EPS", "DEPTH_EPS", "DEFAULT_BIAS", "SSAOSettings",
    "sample_kernel", "rotation_angles", "check_camera", "check_depth", "view_positions", "view_normals",
    "pixel_from_view", "SSAOFrame", "prepare_frame", "subset_frame", "compact_rows", "surface_depth", "occluded",
    "to_image", "ssao", "SSAO",
]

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
        check_int(self.samples, "samples", 1)
        check_range(self.radius, "radius", 0.0, lo_open=True)
        if math.isinf(float(self.radius)):
            raise SettingsError(f"radius: expected a finite number, got {self.radius}")
        _check_choice(self.variant, "variant", VARIANTS)
        _check_choice(self.radial, "radial", RADIAL)
        if self.variant == "sphere" and self.samples % 2:
            raise SettingsError(f"samples: the sphere kernel uses antipodal pairs, expected an even "
                                f"number, got {self.samples}")
        check_int(self.steps, "steps", 1)
        check_range(self.bias, "bias", 0.0, 1.0)
        check_range(self.range_check, "range_check", 0.0, lo_open=True)
        check_int(self.tile, "tile", 1)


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
    check_int(samples, "samples", 1)
    _check_choice(variant, "variant", VARIANTS)
    _check_choice(radial, "radial", RADIAL)
    check_int(frame, "frame", 0)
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
    check_int(tile, "tile", 1)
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


def check_camera(camera, d: dict) -> Camera:
    if not isinstance(camera, Camera):
        raise DTypeError(f"camera: expected a tctorch.Camera, got {type(camera).__name__}")
    if (camera.height, camera.width) != (d["H"], d["W"]):
        raise ShapeError(f"camera: expected image size {(d['H'], d['W'])} like depth, got "
                         f"{(camera.height, camera.width)}")
    if len(camera) not in (1, d["B"]):
        raise ShapeError(f"camera: expected {d['B']} cameras (or 1 for all), got {len(camera)}"
                         if d["B"] != 1 else f"camera: expected 1 camera, got {len(camera)}")
    if len(camera) != d["B"] and d["B"] > 0:
        camera = Camera.stack([camera] * d["B"])
    return camera


def check_depth(depth: torch.Tensor, name: str = "depth") -> dict:
    check_float(depth, name)
    d = check_shape(depth, ["B", 1, "H", "W"], name)
    # one pass in the common case: z > 0 is False exactly at NaN, -inf and values <= 0
    if depth.numel() and not bool((depth > 0).all()):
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
    d = check_depth(depth)
    camera = check_camera(camera, d).to(depth.device)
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
    camera = check_camera(camera, {"B": b, "H": h, "W": w}).to(depth.device)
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
def pixel_from_view(camera: Camera, dtype) -> tuple[torch.Tensor, torch.Tensor]:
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

    "Homogeneous pixel space" is ``h = A x + t`` of :func:`pixel_from_view`. Per-hit-pixel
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
        index: ``(B, N)`` int64, flat ``i * W + j`` of each hit pixel, in row-major order (0 in padding).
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

    @functools.cached_property
    def planes_interleaved(self) -> torch.Tensor:
        """``(B * (H + 2) * (W + 2), 4)`` the ``planes`` with each pixel's ``(m, d)`` adjacent (what the
        compiled samplers read: one load per lookup), made at the first use and kept with the frame (the
        compiled preparation writes it with the frame)."""
        return self.planes.T.contiguous()


def _dot3(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``x . y`` over the first dimension (3 components, channel first), as ``(x0 y0 + x1 y1) + x2 y2``:
    elementwise operations in a fixed order (a sum over a dimension has none), which the compiled
    preparation (csrc ``prepare_body.h``) repeats bit for bit."""
    return (x[0] * y[0] + x[1] * y[1]) + x[2] * y[2]


def _mat3(m: torch.Tensor, x: torch.Tensor, shift: torch.Tensor | None = None) -> torch.Tensor:
    """``m x (+ shift)`` for ``m`` ``(B, 3, 3)``, ``x`` ``(3, B, N)`` and ``shift`` ``(B, 3)``, channel first
    ``(3, B, N)``: row ``i`` is ``((m_i0 x0 + m_i1 x1) + m_i2 x2) (+ shift_i)`` (a fixed order, unlike bmm's)."""
    rows = []
    for i in range(3):
        r = (m[:, i, 0, None] * x[0] + m[:, i, 1, None] * x[1]) + m[:, i, 2, None] * x[2]
        rows.append(r if shift is None else r + shift[:, i, None])
    return torch.stack(rows)


def _plane_map(camera: Camera, dtype) -> torch.Tensor:
    """``A^-T`` ``(B, 3, 3)`` in ``dtype``, inverted in float64: a view normal ``n`` is the plane normal
    ``m = A^-T n`` in homogeneous pixels (:func:`pixel_from_view`)."""
    a64, _ = pixel_from_view(camera, torch.float64)
    return torch.linalg.inv(a64).transpose(1, 2).to(dtype)


def _rotation_table(tile: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """cos and sin of one tile's rotation angles, each ``(tile * tile,)``: pixel ``(i, j)`` takes entry
    ``(i % tile) * tile + j % tile`` (:func:`rotation_angles` repeats the tile). torch's vectorized cos / sin
    are not what C's give: both paths read this table."""
    ang = rotation_angles(tile, tile, tile, dtype, device).reshape(-1)
    return torch.cos(ang), torch.sin(ang)


def prepare_frame(depth: torch.Tensor, camera: Camera, normal: torch.Tensor | None = None,
                  tile: int = 4, where: torch.Tensor | None = None) -> SSAOFrame:
    """Tangent planes, hit-pixel list and rotated sample frames of one depth buffer.

    Args:
        depth: ``(B, 1, H, W)`` float, view-space z, world units, ``+inf`` at background.
        camera: its ``B`` (or 1) cameras.
        normal: ``(B, 3, H, W)`` world-space unit normals, or ``None`` (estimated from depth). NaN
            components count as 0, infinities as the dtype's largest value (``nan_to_num``).
        tile: rotation tile side (:func:`rotation_angles`).
        where: optional ``(B, H * W)`` bool: the per-hit-pixel lists hold only the hit pixels where it is
            True (the frame :func:`subset_frame` cuts from the whole one, the same bits: its planes, depth
            image and ``hit`` stay whole, so the samples still see every pixel). The compiled passes then
            make the planes in one light pass and the lists for those pixels only.
    Returns:
        an :class:`SSAOFrame` (compute dtype: at least float32).

    On CPU float32 / float64 tensors that record no gradient the frame is made by two compiled passes
    over the hit pixels (:func:`tctorch.core.kernels.ssao_prepare_points` and ``ssao_prepare_frame``,
    csrc ``prepare_body.h``), with the normals' ``rsqrt`` between them in torch; the torch code below is
    their reference and runs everywhere else (kernels switched off, other devices). Every field is the
    same bits on both paths: the torch code is written as elementwise operations in a fixed order
    (:func:`_dot3`, :func:`_mat3`, ``orthonormal_basis``), which the kernel repeats.
    """
    check_int(tile, "tile", 1)
    d = check_depth(depth)
    camera = check_camera(camera, d).to(depth.device)
    b, h, w = d["B"], d["H"], d["W"]
    if normal is not None:
        check_float(normal, "normal")
        check_shape(normal, [b, 3, h, w], "normal")
        check_same_device(("depth", depth), ("normal", normal))
    if where is not None:
        check_shape(where, [b, h * w], "where")
        if where.dtype != torch.bool:
            raise DTypeError(f"where: expected a bool tensor, got {where.dtype}")
        check_same_device(("depth", depth), ("where", where))
    cdt = _compute_dtype(depth.dtype)
    fr = _prepare_native(depth, camera, normal, tile, cdt, where)
    if fr is not None:
        return fr
    if where is not None:
        return subset_frame(prepare_frame(depth, camera, normal, tile), where)
    dev = depth.device
    z_img = depth[:, 0].to(cdt)
    hit = torch.isfinite(z_img)
    index, valid = compact_rows(hit.reshape(b, h * w))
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
        nw = torch.gather(normal.reshape(b, 3, -1).to(cdt), 2, index[:, None].expand(b, 3, -1))
        rot = camera.view_from_world[:, :3, :3].to(cdt)
        nrm = _face_eye(_mat3(rot, torch.nan_to_num(nw).permute(1, 0, 2)), p, camera.orthographic)
    a, t = pixel_from_view(camera, cdt)
    m = _mat3(_plane_map(camera, cdt), nrm)  # (3, B, N): m = A^-T n
    dd = _dot3(nrm, p) + _dot3(m, t.T[:, :, None])
    vals = torch.cat((m, dd[None]), 0)  # (4, B, N)
    # the hit pixels' list is the row-major order of hit: masked_scatter_ fills them in that order
    # (one sequential copy, where an index_put would scatter)
    planes = torch.zeros(4, b, h, w, dtype=cdt, device=dev)
    planes.masked_scatter_(hit, vals[:, valid] if b > 1 else vals)
    planes = torch.nn.functional.pad(planes, (1, 1, 1, 1)).reshape(4, -1)
    # tangent frame about n (channel first: (3, B, N), contiguous), rotated by the pixel's tile angle
    t1, t2 = orthonormal_basis(nrm, dim=0)
    cos_t, sin_t = _rotation_table(tile, cdt, dev)
    sel = (row % tile) * tile + col % tile
    ca, sa = cos_t[sel], sin_t[sel]
    # (3 rows, 3, B, N), each row written in place (no stacking copy)
    basis = torch.empty((3,) + nrm.shape, dtype=cdt, device=dev)
    torch.add(ca * t1, sa * t2, out=basis[0])
    torch.sub(ca * t2, sa * t1, out=basis[1])
    basis[2].copy_(nrm)
    hp = _mat3(a, p, t)
    hb = torch.stack([_mat3(a, basis[r]) for r in range(3)])
    image_depth = torch.where(hit, z_img, 0.0).reshape(-1)
    return SSAOFrame(camera, h, w, a, t, planes, index, valid, p.contiguous(), basis.contiguous(), hp, hb,
                     _frame_offsets(b, h, w, n_max, dev), hit, image_depth)


def _frame_offsets(b: int, h: int, w: int, n: int, device) -> torch.Tensor:
    """``SSAOFrame.offset``: ``(B, N)`` int32 (a broadcast view), ``b (H + 2) (W + 2)`` in row ``b``."""
    return (torch.arange(b, device=device)[:, None] * ((h + 2) * (w + 2))).to(torch.int32).expand(b, n)


def _prepare_params(camera: Camera, a: torch.Tensor, t: torch.Tensor, dtype) -> torch.Tensor:
    """The cameras as the compiled preparation reads them, ``(B, PREP_PARAMS)`` in ``dtype`` (the layout
    of csrc ``prepare_body.h``): jitter, the intrinsics of :meth:`Camera.pixel_to_view`, the view rotation,
    ``A``, ``t`` and ``A^-T``, each rounded to ``dtype`` as the torch path rounds it."""
    b = len(camera)
    k = camera.intrinsics.to(dtype)
    return torch.cat((camera.jitter.to(dtype), k[:, 0, 0:1], k[:, 1, 1:2], k[:, 0, 2:3], k[:, 1, 2:3], k[:, 0, 1:2],
                      camera.view_from_world[:, :3, :3].to(dtype).reshape(b, 9), a.reshape(b, 9), t,
                      _plane_map(camera, dtype).reshape(b, 9)), 1).contiguous()


def _prepare_native(depth: torch.Tensor, camera: Camera, normal: torch.Tensor | None, tile: int,
                    cdt: torch.dtype, where: torch.Tensor | None = None) -> SSAOFrame | None:
    """:func:`prepare_frame` by the compiled passes (with ``where``: the cut passes,
    :func:`tctorch.core.kernels.ssao_prepare_cut`), or None where the torch path must run: kernels off or
    not built, a tensor off the CPU or recording a gradient, a compute dtype other than float32 / float64,
    an empty batch."""
    from ..core import kernels

    if cdt not in (torch.float32, torch.float64) or depth.shape[0] == 0 or not kernels.usable(
            depth, normal, camera.intrinsics, camera.view_from_world, camera.jitter):
        return None
    b, _, h, w = depth.shape
    z_img = depth[:, 0].to(cdt).contiguous()
    hit = torch.isfinite(z_img)
    if where is not None:
        return _prepare_cut(z_img, hit, depth, camera, normal, tile, cdt, where)
    counts = hit.sum(2)  # (B, H) hits per row
    total = counts.sum(1)
    n_max = int(total.max())
    start = (torch.cumsum(counts, 1) - counts).contiguous()
    view = normal is None
    # the estimate from depth stays torch's (view_normals: final unit normals, (B, H, W, 3))
    nimg = view_normals(depth, camera).contiguous() if view else normal.to(cdt).contiguous()
    a, t = pixel_from_view(camera, cdt)
    params = _prepare_params(camera, a, t, cdt)

    def lists(*lead):
        return torch.empty(lead + (b, n_max), dtype=cdt)

    index, valid = torch.empty(b, n_max, dtype=torch.int64), torch.empty(b, n_max, dtype=torch.bool)
    points, basis, hp, hb = lists(3), lists(3, 3), lists(3), lists(3, 3)
    ln, tt = (None, None) if view else (lists(), lists())
    image_depth = torch.empty(b * h * w, dtype=cdt)
    kernels.ssao_prepare_points(z_img, hit, start, total, nimg, view, params, camera.orthographic,
                                (index, valid, points, basis[2], ln, tt, image_depth))
    # _face_eye's normalisation: torch's rsqrt, on (B, N) lists as the torch path's
    inv_n, inv_t = (None, None) if view else (torch.rsqrt(ln.clamp(min=NORMAL_EPS)),
                                              torch.rsqrt(tt.clamp(min=NORMAL_EPS)))
    rotation = torch.stack(_rotation_table(tile, cdt, depth.device)).contiguous()
    length = b * (h + 2) * (w + 2)
    planes, planes_i = torch.empty(4, length, dtype=cdt), torch.empty(length, 4, dtype=cdt)
    kernels.ssao_prepare_frame(hit, start, total, params, rotation, tile, view, camera.orthographic, NORMAL_EPS,
                               ln, inv_n, inv_t, index, points, (basis, hp, hb, planes, planes_i))
    fr = SSAOFrame(camera, h, w, a, t, planes, index, valid, points, basis, hp, hb,
                   _frame_offsets(b, h, w, n_max, depth.device), hit, image_depth)
    fr.__dict__["planes_interleaved"] = planes_i  # the cached_property's value, made by the kernel
    return fr


def _prepare_cut(z_img: torch.Tensor, hit: torch.Tensor, depth: torch.Tensor, camera: Camera,
                 normal: torch.Tensor | None, tile: int, cdt: torch.dtype, where: torch.Tensor) -> SSAOFrame:
    """:func:`_prepare_native` with ``where``: the frame :func:`subset_frame` would cut, by the cut passes."""
    from ..core import kernels

    b, h, w = hit.shape
    flat = hit.reshape(b, -1)
    sel, ok = compact_rows(where & flat)
    # subset_frame's padding entries repeat the whole list's first entry: the first hit pixel (pixel 0 in an
    # element without any, whose depth the passes then take as 1, as the whole list's padding)
    first = flat.to(torch.uint8).argmax(1, keepdim=True)
    pix = torch.where(ok, sel, first).contiguous()
    view = normal is None
    nimg = view_normals(depth, camera).contiguous() if view else normal.to(cdt).contiguous()
    a, t = pixel_from_view(camera, cdt)
    rotation = torch.stack(_rotation_table(tile, cdt, depth.device)).contiguous()
    planes, planes_i, image_depth, points, basis, hp, hb = kernels.ssao_prepare_cut(
        z_img, hit, nimg, view, _prepare_params(camera, a, t, cdt), rotation, tile, camera.orthographic, NORMAL_EPS,
        pix)
    fr = SSAOFrame(camera, h, w, a, t, planes, pix, ok, points, basis, hp, hb,
                   _frame_offsets(b, h, w, pix.shape[1], depth.device).contiguous(), hit, image_depth)
    fr.__dict__["planes_interleaved"] = planes_i
    return fr


def _select(x: torch.Tensor, sel: torch.Tensor) -> torch.Tensor:
    """Per-hit-pixel ``(..., B, N)`` -> ``(..., B, M)`` at the positions ``sel`` ``(B, M)``."""
    return torch.gather(x, -1, sel.expand(x.shape[:-1] + sel.shape[-1:]))


def subset_frame(frame: SSAOFrame, where: torch.Tensor) -> SSAOFrame:
    """``frame`` with its per-hit-pixel lists cut to the hit pixels where ``where`` ``(B, H * W)`` bool
    is True (the planes, the depth image and ``hit`` stay whole: the samples still see every pixel)."""
    sel, ok = compact_rows(torch.gather(where, 1, frame.index) & frame.valid)
    out = replace(frame, index=torch.gather(frame.index, 1, sel), valid=ok, points=_select(frame.points, sel),
                  basis=_select(frame.basis, sel), hpoints=_select(frame.hpoints, sel),
                  hbasis=_select(frame.hbasis, sel), offset=frame.offset[:, :1].expand(sel.shape).contiguous())
    if "planes_interleaved" in frame.__dict__:  # the planes stay whole: so does their interleaved copy
        out.__dict__["planes_interleaved"] = frame.__dict__["planes_interleaved"]
    return out


def compact_rows(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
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
    n = torch.where(_dot3(n, toward) < 0, -n, n)
    ln = _dot3(n, n)
    ok = ln > NORMAL_EPS
    fallback = toward * torch.rsqrt(_dot3(toward, toward).clamp(min=NORMAL_EPS))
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

    The compiled sampler computes this where it may (see the module docstring), the torch loop
    below elsewhere; the counts are the same.
    """
    r = float(settings.radius)
    bias, reach = settings.bias * r, settings.range_check * r
    hp, hb = frame.hpoints, frame.hbasis
    nrm = frame.basis[2]
    c = (nrm * frame.points).sum(0)  # P's tangent plane n . x = c, (B, N)
    offsets = kernel.to(torch.float64) * r
    count = _occluded_native(frame, offsets, c, settings.steps, bias, reach)
    if count is not None:
        return count
    count = torch.zeros_like(c)
    ortho = frame.camera.orthographic
    steps = settings.steps
    for k in offsets.tolist():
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


_FUSED_ADD: dict = {}  # dtype -> whether torch's CPU add(x, y, alpha=a) rounds once (see _add_alpha_fused)


def _add_alpha_fused(dtype: torch.dtype) -> bool | None:
    """How torch's CPU ``torch.add(x, y, alpha=a)`` rounds in ``dtype``: True where every element is
    ``fma(y, a, x)`` (its vectorized kernels use FMA where the CPU has it), False where every one is
    ``x + round(a y)``, None where both occur (the compiled sampler then cannot give its bits).

    Probed once per dtype on 67 elements (vector body and scalar tail) whose fused and unfused sums differ.
    """
    if dtype not in _FUSED_ADD:
        e = 2.0 ** (-12 if dtype == torch.float32 else -27)
        x = torch.full((67,), 1.0 + e, dtype=dtype)
        # (1 + e)^2 - 1: fused 2e + e^2 exactly; unfused 2e (the product rounds the e^2 away)
        got = torch.add(torch.full_like(x, -1.0), x, alpha=1.0 + e)
        fused = got == 2.0 * e + e * e
        _FUSED_ADD[dtype] = True if bool(fused.all()) else (False if bool((got == 2.0 * e).all()) else None)
    return _FUSED_ADD[dtype]


def _occluded_native(frame: SSAOFrame, offsets: torch.Tensor, c: torch.Tensor, steps: int, bias: float,
                     reach: float) -> torch.Tensor | None:
    """:func:`occluded` by the compiled sampler (:func:`tctorch.core.kernels.ssao_occluded`), or None
    where the torch loop must run: kernels off or not built, a tensor off the CPU or recording a
    gradient, a dtype other than float32 / float64, torch's ``add`` rounding that the kernel cannot
    follow, entries not in the order prepare_frame makes them, or a NaN sample coordinate (on which the
    torch loop raises its own error)."""
    from ..core import kernels

    hp, hb = frame.hpoints, frame.hbasis
    if hp.dtype not in (torch.float32, torch.float64) or not kernels.usable(hp, hb, frame.planes, c):
        return None
    fused = _add_alpha_fused(hp.dtype)
    if fused is None or not kernels.size_ok(frame.planes.shape[1]):
        return None
    index, valid = frame.index.contiguous(), frame.valid.contiguous()
    # the kernel finds a tile's entries by binary search: the valid ones first, in row-major order
    # (as compact_rows makes them)
    if index.shape[1] > 1 and not bool(((index[:, 1:] > index[:, :-1]) | ~valid[:, 1:]).all() &
                                        (valid[:, :-1] | ~valid[:, 1:]).all()):
        return None
    ortho = frame.camera.orthographic
    nz = frame.basis[2, 2].contiguous() if ortho else None
    count = torch.zeros_like(c)
    ok = kernels.ssao_occluded(index, valid.view(torch.uint8), hp.contiguous(), hb.contiguous(), nz, c.contiguous(),
                               frame.planes_interleaved, offsets.cpu().contiguous(), (frame.height, frame.width),
                               steps, ortho, fused, bias, reach, DEPTH_EPS, GRAZING_COS, count)
    return count if ok else None


def to_image(frame: SSAOFrame, values: torch.Tensor, dtype) -> torch.Tensor:
    """Scatter ``(B, N)`` per-hit-pixel values into a ``(B, 1, H, W)`` image, 0 at background."""
    b, h, w = frame.hit.shape
    # padding entries (valid False) name pixel 0 or an element's first hit pixel: they go to a spare slot
    # past the image, so they never overwrite a hit pixel's value (in a batch whose elements have
    # different hit counts)
    out = values.new_zeros(b, h * w + 1)
    out.scatter_(1, torch.where(frame.valid, frame.index, h * w), values)
    return out[:, : h * w].reshape(b, 1, h, w).to(dtype)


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
    s = resolve_settings(SSAOSettings, settings, overrides)
    check_int(frame, "frame", 0)
    d = check_depth(depth)
    check_camera(camera, d)
    if d["B"] == 0:
        return depth.new_zeros(depth.shape)
    with torch.no_grad():
        fr = prepare_frame(depth, camera, normal, s.tile)
        kernel = sample_kernel(s.samples, s.variant, s.radial, frame, torch.float64)
        count = occluded(fr, kernel, s)
        return to_image(fr, _ao_from_count(count, s.samples, s.variant), depth.dtype)


class SSAO(nn.Module):
    """:func:`ssao` as a module holding an :class:`SSAOSettings` (no parameters)."""

    def __init__(self, settings: SSAOSettings | None = None, **overrides):
        super().__init__()
        self.settings = resolve_settings(SSAOSettings, settings, overrides)

    def forward(self, depth: torch.Tensor, camera: Camera, normal: torch.Tensor | None = None,
                frame: int = 0) -> torch.Tensor:
        return ssao(depth, camera, normal, self.settings, frame)

    def extra_repr(self) -> str:
        return repr(self.settings)

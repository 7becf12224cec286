"""Temporal SSAO (TSSAO; Mattausch, Scherzer, Wimmer 2010) on the frame protocol and the reprojection core.

API summary (images ``(B, C, H, W)``; dtype/device follow the depth buffer):

* ``TemporalSSAO(settings=None, **fields)`` (a :class:`~tctorch.core.frame.TemporalTechnique`) with
  ``update(frame) -> (B, 1, H, W)``, ``reset()``, ``ao``, ``samples``, ``confidence``, ``frames``;
  settings ``TSSAOSettings``.
* Building blocks: ``invalidation_confidence``, ``invalidation_region``, ``convergence_filter``;
  the per-frame sampler is :mod:`tctorch.techniques.ssao`'s (``prepare_frame``, ``sample_kernel``,
  ``occluded``).

    stream = FrameStream()
    tssao = TemporalSSAO(samples=8, radius=0.5)
    for gbuffer, camera in frames:
        ao = tssao.update(stream.next(gbuffer, camera))

Per frame: ``samples`` new directions per pixel (the Halton index advances with the frames
accumulated since the history started), the previous frame's accumulated AO and sample count read
through the reprojection taps (their miss tests, depth included, drop disocclusions), the count
lowered where the neighbourhood moved (:func:`invalidation_confidence`), the running mean of the
core (:func:`tctorch.core.accumulate.accumulate`) and the filter of the undersampled pixels
(:func:`convergence_filter`, output only). On a static frame (camera and every motion vector still,
:func:`tctorch.core.reproject.is_static`; not tested when ``frame.scene_static`` is False) the
pixels whose count is at its cap ``n_max`` keep their AO and draw no new samples
(``static_reuse``): the depth buffer is the previous frame's, so is their AO, and at the cap more
samples only trade the running mean's noise for noise of the same size; when that is every hit
pixel, the frame prepares no depth buffer at all, and a following frame told ``scene_static = True`` whose
depth and valid history equal that frame's returns its AO again without a pass over the image (the
state is unchanged: nothing was blended); when it keeps most but not all of them (a still camera whose
jitter changes, at the pixels a jitter shift moved across a silhouette), the work is the others': the
prepared frame cut to them (``prepare_frame(..., where=)``: the planes in one light pass, the lists of
those pixels), the running mean at them and the filter at them and the pixels it reads
(``convergence_filter(..., where=)``), with the bits of the passes over the whole image. What a frame
yields that the next frame needs (its
prepared depth buffer, its moving-object mask, the camera-derived motion) is kept on the frame
(:meth:`~tctorch.core.frame.Frame.memo`), so another technique on the same frames reuses it; the
taps are the frame's shared ones (:meth:`~tctorch.core.frame.Frame.taps`) when the G-buffer carries
``motion`` and ``prev_depth``.

The invalidation (after its entry selection), its region's reductions, the filter's radii and its two
passes run as compiled passes (:func:`tctorch.core.kernels.tssao_confidence`,
:func:`tctorch.core.kernels.tssao_region`, :func:`tctorch.core.kernels.tssao_filter_radius`,
:func:`tctorch.core.kernels.tssao_filter`, ``tctorch/core/csrc/tssao_body.h``) where the SSAO sampler does
(CPU float32 / float64, no gradient, kernels on), with the torch passes' bits; the torch passes are their
reference and run everywhere else.

AO convention (as :mod:`tctorch.techniques.ssao`): ``[0, 1]``, 1 = occluded, 0 at background; not
differentiable (computed under ``torch.no_grad``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch

from ..core import window
from ..core.accumulate import AccumulateSettings, Accumulation, accumulate, reproject_accumulation
from ..core.camera import Camera
from ..core.checks import all_true, any_true, check_bool, check_int, check_range
from ..core.errors import SettingsError, ShapeError
from ..core.frame import CAMERA_MOTION_KEY, MOVING_KEY, Frame, TemporalTechnique
from ..core.gbuffer import GBuffer
from ..core.reproject import ReprojectSettings, identity_elements, reprojection_taps
from .ssao import (
    DEFAULT_BIAS,
    GRAZING_COS,
    SSAOFrame,
    SSAOSettings,
    _add_alpha_fused,
    _select,
    check_camera,
    check_depth,
    compact_rows,
    occluded,
    pixel_from_view,
    prepare_frame,
    sample_kernel,
    subset_frame,
    surface_depth,
    to_image,
)

__all__ = [
    "DEFAULT_TSSAO_SAMPLES", "DEFAULT_MAX_SAMPLES", "DEFAULT_INVALIDATION_SAMPLES",
    "DEFAULT_INVALIDATION_THRESHOLD", "INVALIDATION_STRIDE", "INVALIDATION_POOL", "REGION_BLOCK",
    "INVALIDATION_FLOOR", "DEFAULT_FILTER_SAMPLES", "DEFAULT_FILTER_RADIUS", "FILTER_TAPS", "FILTER_MIN_RADIUS",
    "FILTER_PLANE_TOLERANCE", "NORMALS", "TSSAOSettings", "invalidation_confidence", "invalidation_region",
    "convergence_filter", "SSAO_FRAME_KEY", "CAMERA_MOTION_KEY", "MOVING_KEY", "MOVING_PADDED_KEY", "TemporalSSAO",
]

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
    static_reuse: bool = True  # a static frame draws no new samples at pixels whose count is at n_max

    def __post_init__(self):
        self.ssao_settings()  # validates the sampler's fields
        if self.normal not in NORMALS:
            raise SettingsError(f"normal: expected one of {NORMALS}, got {self.normal!r}")
        check_int(self.max_samples, "max_samples", self.samples)
        check_int(self.invalidation_samples, "invalidation_samples", 1)
        check_int(self.filter_samples, "filter_samples", 1)
        check_bool(self.invalidation, "invalidation")
        check_bool(self.filter, "filter")
        check_bool(self.static_reuse, "static_reuse")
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


def _rotate(mat: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``(B, 3, 3)`` matrices applied to ``(3, B, M)`` vectors: ``(3, B, M)``, each row summed in a fixed order
    ``(m0 x0 + m1 x1) + m2 x2`` (elementwise, so that the compiled pass repeats its rounding)."""
    m = mat[..., None]
    return torch.stack([(m[:, i, 0] * x[0] + m[:, i, 1] * x[1]) + m[:, i, 2] * x[2] for i in range(3)])


def _camera_values(cam: Camera, pcam: Camera, b: int, dtype: torch.dtype) -> torch.Tensor:
    """``(B, kernels.TSSAO_CAM)`` what the compiled invalidation reads of the two cameras, in ``dtype`` as the
    torch path rounds them: jitter (2), the previous intrinsics fx, fy, cx, cy, skew (5), the rotation from this
    view into the previous one (9), the previous camera's :func:`pixel_from_view` ``A`` (9) and ``t`` (3)."""
    k = pcam.intrinsics.to(dtype)
    a, t = pixel_from_view(pcam, dtype)
    rot = pcam.view_from_view(cam)[:, :3, :3].to(dtype)
    parts = [cam.jitter.to(dtype), k[:, 0, 0, None], k[:, 1, 1, None], k[:, 0, 2, None], k[:, 1, 2, None],
             k[:, 0, 1, None], rot.reshape(-1, 9), a.reshape(-1, 9), t]
    return torch.cat([x.expand(b, -1) for x in parts], 1).contiguous()


def _invalidation_native(frame: SSAOFrame, prev_frame: SSAOFrame, motion: torch.Tensor, prev_depth: torch.Tensor,
                         sel: torch.Tensor, sel_valid: torch.Tensor, offsets: torch.Tensor, settings: TSSAOSettings,
                         moving: tuple, out: torch.Tensor) -> bool:
    """:func:`invalidation_confidence` after its entry selection by the compiled passes
    (:func:`tctorch.core.kernels.tssao_confidence`): lowers ``out`` ``(B, N)`` (all 1) to the confidence at
    the selected entries ``sel`` ``(B, M)`` (``sel_valid``: not padding) and returns True, or returns False
    (``out`` untouched) where the torch path must run: kernels off or not built, a tensor off the CPU or
    recording a gradient, mixed dtypes or one other than float32 / float64, torch's ``add`` rounding that the
    kernel cannot follow, or a NaN pixel coordinate (on which the torch loop raises its own error).
    ``offsets`` ``(K, 3)`` float64 the unit offsets times R; ``motion``, ``prev_depth``, ``moving`` as
    :func:`invalidation_confidence` takes them."""
    from ..core import kernels

    floats = [frame.points, frame.basis, frame.hpoints, frame.hbasis, frame.planes, prev_frame.planes]
    dtype = floats[0].dtype
    if dtype not in (torch.float32, torch.float64) or any(t.dtype != dtype for t in floats):
        return False
    if not kernels.usable(*floats, motion, prev_depth, *moving) or not kernels.size_ok(frame.planes.shape[1]):
        return False
    fused = _add_alpha_fused(dtype)
    if fused is None:
        return False
    b = frame.index.shape[0]
    r = float(settings.radius)
    cam = _camera_values(frame.camera, prev_frame.camera, b, dtype)
    lists = (frame.index.contiguous(),) + tuple(t.contiguous() for t in floats[:4])
    return kernels.tssao_confidence(
        (frame.planes_interleaved, None if moving[0] is None else moving[0].contiguous()),
        (prev_frame.planes_interleaved, None if moving[1] is None else moving[1].contiguous()), lists,
        sel.contiguous(), sel_valid.contiguous(), motion.to(dtype).contiguous(), prev_depth.to(dtype).contiguous(),
        cam, (frame.height, frame.width), offsets.cpu().contiguous(), frame.camera.orthographic, fused,
        settings.range_check * r, GRAZING_COS, settings.range_check * r, INVALIDATION_FLOOR * r,
        settings.invalidation_threshold, out)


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
    to drop a static neighbourhood's history. Everything after the selection of the tested entries
    (their previous positions and rotated bases, the lookups, the distances, the comparison, the
    confidence) runs as two compiled passes around torch's square roots
    (:func:`tctorch.core.kernels.tssao_confidence`) where :func:`~tctorch.techniques.ssao.occluded`'s
    sampler may run (CPU float32 / float64, no gradient, kernels on), with the same bits as the torch path
    (whose rotations are fixed-order elementwise sums, :func:`_rotate`, for that reason).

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
    sel, sel_valid = compact_rows(todo)
    out = torch.ones(frame.valid.shape, dtype=cdt, device=frame.points.device)
    if sel.shape[1] == 0:
        return out
    offsets = kernel[:settings.invalidation_samples].to(torch.float64) * r
    if _invalidation_native(frame, prev_frame, motion, prev_depth, sel, sel_valid, offsets, settings, moving, out):
        return out
    # the torch path (the compiled passes' reference)
    index = torch.gather(frame.index, 1, sel)
    points, basis = _select(frame.points, sel), _select(frame.basis, sel)
    hpoints, hbasis = _select(frame.hpoints, sel), _select(frame.hbasis, sel)
    m = _gather_pixels(index, motion.to(cdt))
    zp = _gather_pixels(index, prev_depth.to(cdt))[0]
    # without a finite previous position (non-finite motion, a point behind the previous eye) the
    # taps miss the pixel: nothing to invalidate
    has_prev = torch.isfinite(zp) & (zp > 0) & torch.isfinite(m).all(0)
    m = torch.where(has_prev, m, 0.0)
    zp = torch.where(has_prev, zp, 1.0)
    cols = torch.remainder(index, frame.width).to(cdt) + 0.5
    rows = torch.div(index, frame.width, rounding_mode="floor").to(cdt) + 0.5
    q = torch.stack((cols, rows), -1) + cam.jitter.to(cdt)[:, None] + m.permute(1, 2, 0)
    pp = pcam.pixel_to_view(q, zp).permute(2, 0, 1)  # (3, B, M) previous view space
    rot = pcam.view_from_view(cam)[:, :3, :3].to(cdt)  # (B, 3, 3) current view -> previous view
    a, t = pixel_from_view(pcam, cdt)
    basis_prev = torch.stack([_rotate(rot, basis[i]) for i in range(3)])
    hp_prev = _rotate(a, pp) + t.T[:, :, None]
    hb_prev = torch.stack([_rotate(a, basis_prev[i]) for i in range(3)])

    def point(x, bas, kx, ky, kz):
        return torch.add(x, bas[0], alpha=kx).add_(bas[1], alpha=ky).add_(bas[2], alpha=kz)

    delta = torch.zeros_like(zp)
    for kx, ky, kz in offsets.tolist():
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
    # a distance that overflowed (motion far outside the image) says nothing survived
    conf = torch.where(has_prev & sel_valid, torch.nan_to_num(conf, nan=0.0), 1.0)
    return out.scatter_reduce_(1, sel, conf, reduce="amin")


def invalidation_region(moving: torch.Tensor, motion: torch.Tensor, depth: torch.Tensor, camera: Camera,
                        settings: TSSAOSettings) -> torch.Tensor:
    """Pixels whose AO a moving object can change: ``(B, 1, H, W)`` bool.

    A point ``P`` within ``R`` of an object sees it through samples at most ``R`` away, so in
    the image it lies within ``R f / (z_min - 2 R)`` pixels of the object (``z_min`` the
    object's nearest depth) now, and ``|motion|`` more for where it was; plus the invalidation's
    neighbourhood. The object pixels (``moving``) are dilated by that, in 8x8 blocks. The reductions
    (the nearest depth, the fastest finite motion, the blocks' maxima) are one compiled pass
    (:func:`tctorch.core.kernels.tssao_region`) on CPU tensors with kernels on (the same result).

    Args:
        moving: ``(B, 1, H, W)`` bool, pixels whose motion is not the camera's alone.
        motion: ``(B, 2, H, W)`` backward motion, pixels; depth: ``(B, 1, H, W)``.
        camera: the cameras (focal length in pixels); settings: ``radius``.
    """
    b, _, h, w = moving.shape
    blk = REGION_BLOCK
    native = _region_native(moving, motion, depth)
    if native is None:
        if not any_true(moving):
            return moving.clone()
        # masked reductions instead of boolean indexing (no copy of the selected pixels): the same extrema
        z_min = float(torch.where(moving, depth, math.inf).amin())
        # non-finite motion is a miss of the taps (no history to invalidate); speeds are >= 0: 0 stands for none
        speed = motion.abs().amax(1, keepdim=True)
        v_max = float(torch.where(moving & torch.isfinite(speed), speed, 0.0).amax())
        coarse = torch.nn.functional.max_pool2d(moving.to(torch.float32), blk, blk, ceil_mode=True)
    else:
        count, z_min, v_max, coarse = native
        if not count:
            return moving.clone()
    r = float(settings.radius)
    f = float(camera.intrinsics[:, :2, :2].abs().amax())
    if camera.orthographic:
        reach = r * f
    elif z_min - 2.0 * r > INVALIDATION_FLOOR * r:
        reach = r * f / (z_min - 2.0 * r)
    else:  # the object is about as close as the radius: anything may change
        return torch.ones_like(moving)
    # motion that carries a point farther than the image is wide reaches every pixel
    reach += v_max + INVALIDATION_POOL + 1.0
    if not reach < h + w:
        return torch.ones_like(moving)
    rb = int(math.ceil(reach / blk))
    coarse = window.max_filter(coarse, rb) > 0  # the max over (2 rb + 1)^2 blocks, as two 1-D passes
    hb, wb = coarse.shape[2:]
    full = coarse[:, :, :, None, :, None].expand(b, 1, hb, blk, wb, blk).reshape(b, 1, hb * blk, wb * blk)
    return full[:, :, :h, :w]


def _region_native(moving: torch.Tensor, motion: torch.Tensor, depth: torch.Tensor) -> tuple | None:
    """:func:`invalidation_region`'s reductions by one compiled pass (:func:`tctorch.core.kernels.tssao_region`):
    ``(moving pixels, their least depth, their largest finite motion component (0: none), the (B, 1, H / 8,
    W / 8) float32 block maxima of the mask)``, or None where torch reduces (kernels off or not built, a tensor
    off the CPU, depth and motion of different dtypes or not float32 / float64)."""
    from ..core import kernels

    if depth.dtype not in (torch.float32, torch.float64) or motion.dtype != depth.dtype:
        return None
    if not kernels.usable(moving, motion, depth):
        return None
    count, z_min, v_max, coarse = kernels.tssao_region(moving[:, 0].contiguous(), depth[:, 0].contiguous(),
                                                       motion.contiguous(), REGION_BLOCK)
    return count, z_min, v_max, coarse[:, None].to(torch.float32)


def convergence_filter(frame: SSAOFrame, ao: torch.Tensor, samples: torch.Tensor,
                       settings: TSSAOSettings, where: torch.Tensor | None = None) -> torch.Tensor:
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
    over the image (shifted views, no gathers): on CPU float32 / float64 tensors that record no
    gradient as one compiled pass each (:func:`tctorch.core.kernels.tssao_filter`), and so do the radii
    (:func:`tctorch.core.kernels.tssao_filter_radius`, around torch's square roots), with the same bits as
    the torch passes, which run everywhere else and with kernels switched off.

    Args:
        frame: the prepared depth buffer (tangent planes and depths of the pixels).
        ao: ``(B, 1, H, W)`` accumulated AO; samples: ``(B, 1, H, W)`` accumulated counts ``n``.
        settings: the TSSAO settings (``samples`` = ``k``, ``filter_*``, ``radius``).
        where: optional ``(B, H * W)`` bool: only these pixels may be filtered (the others keep ``ao``), for a
            caller that knows no other pixel is (e.g. the rest at their cap); the compiled passes then run on
            them and the neighbours they read only.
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
    tol = FILTER_PLANE_TOLERANCE * float(settings.radius)
    near = None if where is None else where.reshape(b, h, w) & frame.hit
    native = _filter_native(frame, ao, n, k, floor, settings, tol, near)
    if native is None:
        rad = settings.filter_radius * ((torch.sqrt(k / n.clamp(min=k)) - floor) / (1.0 - floor)).clamp(0.0, 1.0)
        todo = frame.hit & (rad >= FILTER_MIN_RADIUS)
        if near is not None:
            todo &= near
        if not any_true(todo):
            return ao.clone()
        inv = 2.0 / rad.clamp(min=FILTER_MIN_RADIUS) ** 2  # 1 / (2 sigma^2), sigma = r / 2
        value = _filter_torch(frame, ao, n, frame.image_depth.reshape(b, h, w), inv, tol)
    else:
        value, todo = native
        if value is None:
            return ao.clone()
    return torch.where(todo[:, None], value[:, None], ao.to(cdt)).to(ao.dtype)


def _filter_torch(frame: SSAOFrame, ao: torch.Tensor, n: torch.Tensor, z: torch.Tensor, inv: torch.Tensor,
                  tol: float) -> torch.Tensor:
    """The two passes of :func:`convergence_filter` in torch (the reference of the compiled kernel): the
    filtered value ``(B, H, W)`` at every pixel. ``ao`` ``(B, 1, H, W)``; ``n`` (the counts), ``z`` (the
    view depth, 0 at background), ``inv`` (``1 / (2 sigma^2)``): ``(B, H, W)`` in the compute dtype;
    ``tol`` the plane tolerance, world units."""
    b, h, w = z.shape
    cdt = n.dtype
    pl = frame.planes.reshape(4, b, h + 2, w + 2)[:, :, 1:-1, 1:-1]  # (4, B, H, W): m, d per pixel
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
    return value


def _filter_native(frame: SSAOFrame, ao: torch.Tensor, n: torch.Tensor, k: float, floor: float,
                   settings: TSSAOSettings, tol: float, near: torch.Tensor | None = None) -> tuple | None:
    """:func:`convergence_filter`'s radii and two passes by the compiled kernels
    (:func:`tctorch.core.kernels.tssao_filter_radius`, :func:`tctorch.core.kernels.tssao_filter`):
    ``(value, todo)``, the filtered value ``(B, H, W)`` at every pixel and the ``(B, H, W)`` bool pixels it
    applies to, ``(None, None)`` when no pixel is filtered, or None where the torch passes must run (kernels
    off or not built, a tensor off the CPU or recording a gradient, a compute dtype other than float32 /
    float64). The square roots of the radii and the Gaussian weights' ``exp`` are torch's, as the torch
    passes compute them; ``n`` ``(B, H, W)`` the counts in the compute dtype, ``k`` the samples per frame,
    ``floor`` ``sqrt(k / filter_samples)``, ``tol`` the plane tolerance, world units; ``near`` ``(B, H, W)`` bool
    or None: the pixels that may be filtered (the radii are then made at them and the pixels the rows pass
    reads, gathered: elementwise, the same bits; the passes run masked)."""
    from ..core import kernels

    cdt = frame.planes.dtype
    if cdt not in (torch.float32, torch.float64) or n.dtype != cdt or FILTER_TAPS != kernels.TSSAO_FILTER_TAPS:
        return None
    if not kernels.usable(ao, n, frame.planes) or not kernels.size_ok(frame.planes.shape[1]):
        return None
    n = n.contiguous()
    b, h, w = n.shape
    masks = (None, None)
    if near is None:
        todo, inv, e1, e4 = kernels.tssao_filter_radius(n, frame.hit.contiguous(), k, floor, settings.filter_radius,
                                                        FILTER_MIN_RADIUS)
    else:
        at = _dilate_rows(near, FILTER_TAPS).reshape(-1).nonzero()[:, 0]
        cut = kernels.tssao_filter_radius(n.reshape(-1)[at], frame.hit.reshape(-1)[at], k, floor,
                                          settings.filter_radius, FILTER_MIN_RADIUS)
        if cut[0] is not None:
            todo, inv, e1, e4 = torch.zeros(b * h * w, dtype=torch.bool), n.new_empty(b * h * w), \
                n.new_empty(b * h * w), n.new_empty(b * h * w)
            for x, y in zip((todo, inv, e1, e4), cut):
                x[at] = y
            todo = todo.view(b, h, w) & near
            masks = (_dilate_rows(todo, FILTER_TAPS), todo)
            inv, e1, e4 = (x.view(b, h, w) for x in (inv, e1, e4))
        if cut[0] is None or not any_true(todo):
            return None, None
    if todo is None:
        return None, None
    value, _ = kernels.tssao_filter(frame.planes.contiguous(), frame.image_depth.reshape(b, h, w).contiguous(), inv,
                                    e1, e4, ao[:, 0].to(cdt).contiguous(), n, frame.camera.orthographic, tol, masks)
    return value, todo


def _dilate_rows(mask: torch.Tensor, r: int) -> torch.Tensor:
    """``(B, H, W)`` bool: ``mask`` or any pixel up to ``r`` rows above or below it."""
    out = mask.clone()
    for o in range(1, r + 1):
        out[:, o:] |= mask[:, :-o]
        out[:, :-o] |= mask[:, o:]
    return out


def _accumulate_unkept(frac: torch.Tensor, hist: Accumulation, valid: torch.Tensor, keep: torch.Tensor,
                       hit: torch.Tensor, settings: AccumulateSettings) -> Accumulation:
    """The state of a frame that keeps the pixels ``keep``: ``accumulate(frac, hist, valid, settings)`` with the
    kept pixels' history in its place (``alpha`` 0 there), computed where it is not kept only.

    ``frac`` ``(B, 1, H, W)`` this frame's samples (0 where not sampled); ``hist`` the reprojected history
    (one channel, no moments); ``valid``, ``keep``, ``hit`` ``(B, 1, H, W)`` bool. The core's step runs on the
    pixels that are not kept and are hit or valid (elementwise torch operations: the same bits as over the
    image); a pixel neither kept, hit nor valid is a miss, whose state is the core's documented reset
    (``mean = sample``, ``length = weight_sq = alpha = 1``).
    """
    blend = (~keep & (hit | valid)).reshape(-1).nonzero()[:, 0]

    def cut(x):
        return None if x is None else x.reshape(-1)[blend].view(1, 1, 1, -1)

    part = accumulate(cut(frac), Accumulation(*(cut(x) for x in hist)), cut(valid), settings)
    base = Accumulation(torch.where(keep, hist.mean, frac), None, torch.where(keep, hist.length, 1.0),
                        torch.where(keep, hist.weight_sq, 1.0), torch.where(keep, 0.0, torch.ones_like(hist.alpha)))
    for x, y in zip(base, part):
        if x is not None:
            x.view(-1)[blend] = y.reshape(-1)
    return base


def _versions(state: Accumulation) -> tuple:
    """The in-place versions of ``state``'s tensors (a change made from outside shows in them)."""
    return tuple(None if t is None else t._version for t in state)


def _padded_flat(mask: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` bool -> ``(B * (H + 2) * (W + 2),)`` bool with an empty one-pixel border."""
    return torch.nn.functional.pad(mask[:, 0].to(torch.uint8), (1, 1, 1, 1)).reshape(-1).bool()


# Frame.memo keys of what a frame yields for the next one (and for other techniques on the same frame):
SSAO_FRAME_KEY = "ssao frame"  # (SSAO_FRAME_KEY, normal layer or None, tile) -> the frame's SSAOFrame
# CAMERA_MOTION_KEY and MOVING_KEY (the object-motion test's) are the frame protocol's (Frame.moving_objects)
MOVING_PADDED_KEY = ("moving objects", "padded flat")  # -> the same mask padded flat (surface_depth's flags)


class TemporalSSAO(TemporalTechnique):
    """Temporal SSAO: per-pixel accumulated AO and sample count, reprojected frame to frame.

    Each :meth:`update` draws ``samples`` new sample directions per pixel from a set that
    changes every frame (the Halton index is :attr:`frames`), reads the previous frame's accumulated
    AO and sample count through the frame's reprojection taps (:meth:`Frame.taps` with
    ``settings.reproject``: its miss tests, depth included, invalidate disocclusions), lowers the
    count where the neighbourhood moved (:func:`invalidation_confidence`, skipped when nothing but
    the camera moves), blends with the core's running mean (:func:`tctorch.core.accumulate.accumulate`:
    ``AO <- (n AO_old + k C) / (n + k)``, ``n <= n_max``) and filters the undersampled pixels
    (:func:`convergence_filter`). The filter only shapes the output; the history stays unfiltered.

    State (``None`` before the first frame and after a restart): ``ao`` and ``samples``
    ``(B, 1, H, W)`` (the accumulated, unfiltered AO and count ``n``), ``confidence``
    (``(B, 1, H, W)``, the last frame's invalidation factor on ``n``, 1 outside the tested region;
    ``None`` when the pass was skipped), ``frames`` (frames accumulated since the history started),
    ``reused`` (hit pixels the last frame kept without new samples: a static frame, count at ``n_max``).
    The image size is fixed by the first frame; a frame of another size needs :meth:`reset` first.

    >>> from tctorch import GBuffer
    >>> from tctorch.core.frame import FrameStream
    >>> cam = Camera.from_fov(60.0, 8, 6)
    >>> z = torch.full((1, 1, 6, 8), 4.0)
    >>> gb = GBuffer(hit=torch.ones(1, 1, 6, 8, dtype=torch.bool), depth=z, motion=torch.zeros(1, 2, 6, 8),
    ...              prev_depth=z)
    >>> t = TemporalSSAO(normal="depth", reproject=ReprojectSettings(normal=False, object_id=False))
    >>> stream = FrameStream()
    >>> t.update(stream.next(gb, cam)).shape, t.update(stream.next(gb, cam, scene_static=True)).shape
    (torch.Size([1, 1, 6, 8]), torch.Size([1, 1, 6, 8]))
    >>> float(t.samples.max())
    16.0
    """

    settings_class = TSSAOSettings
    # a static frame that keeps most hit pixels works on the others only (False: over the whole image, the
    # same bits; the reference of the tests)
    _restrict_unkept = True

    def __init__(self, settings: TSSAOSettings | None = None, **overrides):
        super().__init__(settings, **overrides)
        self._ssao = self.settings.ssao_settings()
        self._acc = self.settings.accumulate_settings()
        self._shape: tuple[int, ...] | None = None  # (B, 1, H, W) of the frames since reset()
        self._reset_history()

    def _release_shape(self) -> None:
        self._shape = None

    def _reset_history(self) -> None:
        self._state: Accumulation | None = None
        self.confidence: torch.Tensor | None = None
        self.reused = 0  # hit pixels the last frame kept without new samples (static frame, count at n_max)
        # after a frame that kept every hit pixel: (its depth, its taps' valid, its AO, the state it left and
        # the versions of the state's tensors); None otherwise
        self._still: tuple | None = None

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

    def _normal_layer(self, gb: GBuffer) -> str | None:
        """The G-buffer layer ``settings.normal`` reads (``None``: normals estimated from the depth)."""
        n = self.settings.normal
        if n == "depth":
            return None
        name = "geometric_normal" if n == "geometric" and gb.geometric_normal is not None else "normal"
        if getattr(gb, name) is None:
            raise SettingsError(f"TemporalSSAO: normal={n!r} needs the G-buffer's normals (or use 'depth')")
        return name

    def _ssao_frame(self, frame: Frame, where: torch.Tensor | None = None) -> SSAOFrame:
        """The frame's prepared depth buffer (:func:`prepare_frame`), made once per frame and normal layer;
        with ``where`` ``(B, H * W)`` bool, its lists cut to those hit pixels (:func:`subset_frame` of the
        frame's one where that was made, else made cut and not kept: another reader needs the whole one)."""
        gb, tile = frame.gbuffer, self.settings.tile
        layer = self._normal_layer(gb)
        normal = None if layer is None else getattr(gb, layer)
        key = (SSAO_FRAME_KEY, layer, tile)
        if where is not None:
            whole = frame.recall(key)
            return prepare_frame(gb.depth, frame.camera, normal, tile, where) if whole is None else \
                subset_frame(whole, where)
        return frame.memo(key, lambda: prepare_frame(gb.depth, frame.camera, normal, tile))

    def update(self, frame: Frame) -> torch.Tensor:
        """Accumulate one frame and return its AO.

        Args:
            frame: a :class:`~tctorch.core.frame.Frame` with its ``camera`` (``B`` or 1 cameras,
                required) and a G-buffer with ``depth`` (and ``hit``) always; ``motion`` and
                ``prev_depth`` from the second frame on (computed from the two frames' cameras, i.e.
                camera-only motion, where absent); ``normal`` / ``geometric_normal`` and
                ``object_id`` as ``settings.normal`` and the reprojection tests need.
                ``frame.scene_static``: True skips the invalidation pass (nothing but the camera
                moved), False forces it; ``None`` decides per frame: static when ``motion`` equals
                the camera-only motion (:func:`tctorch.core.reproject.motion_from_depth`) within
                ``STATIC_MOTION_TOLERANCE`` at every hit pixel. Unless it is False, a static frame
                (:func:`~tctorch.core.reproject.is_static`) keeps the AO of the pixels at the cap
                without new samples (``settings.static_reuse``; :attr:`reused` counts them).
        Returns:
            ``(B, 1, H, W)`` AO in [0, 1], 1 = occluded, dtype of ``depth``; 0 at background.

        A frame whose ``previous`` is not the frame this technique processed last (a cut, a
        skipped frame) starts the accumulation afresh. Invalid input raises before anything changes.
        """
        return super().update(frame)  # the base class checks, then calls _step

    def _check_inputs(self, frame: Frame) -> None:
        gb = frame.gbuffer
        if gb.depth is None:
            raise SettingsError("TemporalSSAO: the G-buffer needs its depth layer")
        if frame.camera is None:
            raise SettingsError("TemporalSSAO: the frame needs its camera (FrameStream.next(gbuffer, camera))")
        check_camera(frame.camera, check_depth(gb.depth))
        self._normal_layer(gb)
        shape = tuple(gb.depth.shape)
        if self._shape is not None and shape != self._shape:
            raise ShapeError(f"TemporalSSAO: frame shape {shape} differs from the earlier frames' {self._shape}; "
                             f"call reset() first")

    def _step(self, frame: Frame, previous: Frame | None) -> torch.Tensor:
        depth = frame.gbuffer.depth
        self._shape = tuple(depth.shape)
        b, _, h, w = depth.shape
        if b == 0:
            return depth.new_zeros(depth.shape)
        camera = check_camera(frame.camera, {"B": b, "H": h, "W": w})
        s, k = self.settings, self.settings.samples
        still, self._still = self._still, None
        if still is not None and previous is not None and frame.scene_static is True:
            from ..core import kernels  # the compiled torch.equal: it stops at the first block that differs
            gb = frame.gbuffer
            taps = frame.taps(s.reproject) if gb.motion is not None and gb.prev_depth is not None else None
            if taps is not None and taps.own_pixel and self._state is still[3] \
                    and _versions(self._state) == still[4] \
                    and kernels.equal(taps.valid, still[1]) and kernels.equal(depth, still[0]):
                # the last frame kept every hit pixel, and this one has its depth and its valid history:
                # the same state (alpha already 0) and the same AO, without a pass over the image
                self._still = still
                return still[2].clone()
        self.reused = 0
        with torch.no_grad():
            kernel = None  # this frame's sample directions, made when a pass needs them

            def directions():
                nonlocal kernel
                if kernel is None:
                    kernel = sample_kernel(k, s.variant, s.radial, self.frames, torch.float64)
                return kernel

            hist, valid, conf, keep = None, None, None, None
            if previous is not None and self._state is not None:
                prev_camera = check_camera(previous.camera, {"B": b, "H": h, "W": w})
                cur, _, taps = self._reprojection(frame, previous, camera, prev_camera)
                hist, valid = reproject_accumulation(self._state, taps), taps.valid
                # still: the scene and the view did not move (is_static per element: a jitter that changed
                # moves the samples within their pixels, not the AO of the surface they see); identity taps
                # settle it for the whole batch, and a batch element's AO must not depend on the others
                still = None
                pixel_taps = taps.own_pixel  # every element still (still: its jitter aside)
                if s.static_reuse and frame.scene_static is not False and not pixel_taps:
                    still = identity_elements(cur.motion, camera, prev_camera, jitter=False)
                if s.static_reuse and frame.scene_static is not False and (pixel_taps or
                                                                           (still is not None and any_true(still))):
                    # nothing moved (a jitter aside): the depth buffer, hence every AO, is the previous frame's,
                    # and a count at its cap gains nothing from more samples (the running mean then
                    # only trades its noise for noise of the same size)
                    keep = valid & hist.capped(self._acc.max_length)
                    if still is not None:
                        keep &= still.view(b, 1, 1, 1)
                    self.reused = int(keep.sum())
                    if not self.reused:
                        keep = None
                if s.invalidation:
                    moving = self._moving(frame, cur)
                    if any_true(moving):
                        fr = self._ssao_frame(frame)
                        conf = self._confidence(frame, previous, fr, cur, moving, camera, directions())
                        hist = hist._replace(length=hist.length * conf.to(hist.length.dtype))
            hit = torch.isfinite(depth)
            if keep is not None and all_true(keep | ~hit) and not self._filters_capped():
                # every hit pixel is kept: no depth buffer to prepare, no samples, no filter
                self._state = hist._replace(alpha=torch.zeros_like(hist.alpha))
                self.confidence = conf
                out = torch.where(hit, self._remap(hist.mean), 0.0).to(depth.dtype)
                if conf is None:
                    self._still = (depth.clone(), valid.clone(), out.clone(), self._state, _versions(self._state))
                return out
            # a kept pixel's count is at the cap, where the filter leaves it alone (not _filters_capped): the
            # pixels that are not kept are all the frame samples, blends and filters, and the work is theirs
            # (the lists of the prepared frame, the running mean, the filter cut to them; the same bits)
            unkept = None if keep is None or self._filters_capped() or not self._restrict_unkept else \
                (~keep & hit)[:, 0].reshape(b, -1)
            if unkept is None:
                fr = self._ssao_frame(frame)
                todo = fr if keep is None else subset_frame(fr, ~keep[:, 0].reshape(b, -1))
            else:
                fr = todo = self._ssao_frame(frame, unkept)
            frac = to_image(todo, occluded(todo, directions(), self._ssao) / k, fr.points.dtype)
            if unkept is not None:
                state = _accumulate_unkept(frac, hist, valid, keep, hit, self._acc)
            else:
                state = accumulate(frac, hist, valid, self._acc)
                if keep is not None:
                    state = Accumulation(*(None if a is None else torch.where(keep, o, a)
                                           for a, o in zip(state, hist._replace(alpha=torch.zeros_like(hist.alpha)))))
            self._state = state
            ao = self._remap(self._state.mean)
            if s.filter:
                ao = convergence_filter(fr, ao, self._state.length * k, s, where=unkept)
            ao = torch.where(fr.hit[:, None], ao, 0.0)
        self.confidence = conf
        return ao.to(depth.dtype)

    def _filters_capped(self) -> bool:
        """Whether the convergence filter changes a pixel whose count is at the cap (n_max < filter_samples)."""
        s = self.settings
        return s.filter and s.max_samples < s.filter_samples

    def _reprojection(self, frame: Frame, previous: Frame, camera: Camera, prev_camera: Camera):
        """``(G-buffer with motion and prev_depth, camera-only motion or None, taps)`` of the frame pair.

        With the G-buffer's own ``motion`` and ``prev_depth`` the taps are the frame's shared ones;
        missing layers are derived from the cameras (a static scene), and the taps made from them.
        """
        gb = frame.gbuffer
        if gb.motion is not None and gb.prev_depth is not None:
            return gb, None, frame.taps(self.settings.reproject)
        m, pz = frame.camera_motion()
        cur = replace(gb, motion=gb.motion if gb.motion is not None else m,
                      prev_depth=gb.prev_depth if gb.prev_depth is not None else pz)
        return cur, m, reprojection_taps(cur, previous.gbuffer, self.settings.reproject, camera, prev_camera)

    def _confidence(self, frame: Frame, previous: Frame, fr: SSAOFrame, cur: GBuffer, moving: torch.Tensor,
                    camera: Camera, kernel: torch.Tensor) -> torch.Tensor:
        """``(B, 1, H, W)`` the invalidation factor on the history's sample count (1 away from moving objects)."""
        s = self.settings
        region = invalidation_region(moving, cur.motion, cur.depth, camera, s)
        # every other row and column: the 5x5 pooling below spreads the result
        stride = torch.zeros(region.shape[2:], dtype=torch.bool, device=region.device)
        stride[::INVALIDATION_STRIDE, ::INVALIDATION_STRIDE] = True
        region = _gather_pixels(fr.index, region & stride)[0]
        flags = frame.memo(MOVING_PADDED_KEY, lambda: _padded_flat(moving))
        # the previous frame's mask if it was made (else unknown: any of its pixels may have moved)
        prev_moving = previous.recall(MOVING_KEY)
        prev_flags = None if prev_moving is None else \
            previous.memo(MOVING_PADDED_KEY, lambda: _padded_flat(prev_moving))
        c = invalidation_confidence(fr, self._ssao_frame(previous), cur.motion, cur.prev_depth, kernel, s,
                                    where=region, moving=(flags, prev_flags))
        conf = to_image(fr, c - 1.0, c.dtype) + 1.0
        # neighbours sample other directions (the rotation tile): the change any of them saw holds
        # for the neighbourhood
        return window.min_filter(conf, INVALIDATION_POOL)

    def _moving(self, frame: Frame, gb: GBuffer) -> torch.Tensor:
        """``(B, 1, H, W)`` bool pixels of moving objects (all False when only the camera moves)."""
        if frame.scene_static is None:
            return frame.moving_objects()
        if frame.scene_static:  # nothing but the camera moved: no pixel to test
            return frame.memo(MOVING_KEY, lambda: torch.zeros(gb.depth.shape, dtype=torch.bool, device=gb.depth.device))
        return frame.memo(MOVING_KEY, lambda: torch.isfinite(gb.depth) & (gb.depth > 0))

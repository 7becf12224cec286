"""Shadow maps as tensors, and pixel-correct shadows by temporal reprojection (Scherzer et al. 2007).

API summary (images ``(B, C, H, W)``; dtype and device follow the receiver points):

* :class:`ShadowMap` — a light's depth map ``(B, 1, Hs, Ws)`` (light-view z, world units, ``+inf``
  where the light sees no geometry), the light's :class:`~tctorch.core.camera.Camera` (its jitter
  included) and its kind (``"directional"``: orthographic; ``"spot"``: perspective, with a cone).
* :func:`shadow_test` ``(points or GBuffer, shadow_map(s), bias, normals, pcf)`` -> :class:`ShadowTest`:
  visibility (1 lit, 0 shadowed; in [0, 1] with PCF), the texel-space offset of every point from
  the sample of its texel, and the depth bias used. A sequence of maps tests several lights at once
  (one channel per light).
* :func:`point_light_visibility` — a point light's visibility from the six faces of its cube map.
* :class:`ShadowBias` — constant, slope-scaled and normal-offset bias, in texel footprints.
* :func:`confidence` — Scherzer's shadow-test confidence ``(1 - 2 max(|dx|, |dy|))^m``.
* :func:`changed_texels`, :func:`map_changed` — texels (and the receivers reading them) whose depth
  changed between two frames' maps: moving occluders.
* :func:`map_jitter` — the per-frame sub-texel jitter of the map (Halton(2, 3), frame 0 at the texel centre).
* :class:`PixelCorrectShadows` (settings :class:`PixelCorrectSettings`) — the temporal technique on
  the frame protocol: ``update(frame, shadow_map or a cube map's six faces)`` -> ``(B, 1, H, W)``
  shadow in [0, 1]; on frames where nothing moves it re-tests only the pixels whose state has not
  settled (``settle``; ``reused`` counts the others).

Texel geometry. The map's camera projects a world point to continuous image coordinates ``q``
(pixels, unjittered, :meth:`Camera.world_to_pixel`). The map was rendered with the camera's jitter
``j`` (texels): texel ``(i, k)`` (row, column) holds the depth seen through ``(k + 0.5, i + 0.5) + j``.
So a point lies in texel ``floor(q - j)`` and its offset from that texel's sample is
``q - j - (floor(q - j) + 0.5)``, in ``[-0.5, 0.5)^2`` texels: the ``offset`` of :class:`ShadowTest`.

Bias. A receiver at light-view depth ``z`` is lit when ``z - bias <= depth[texel]``. The bias is
measured in *texel footprints* ``w`` (the world size of one texel at the receiver: ``1 / fx`` for an
orthographic map, ``z / fx`` for a perspective one), so the defaults are scale- and
resolution-free: ``bias = (constant + slope * reach * tan(theta)) * w``, ``theta`` the angle
between the geometric normal and the direction to the light (``tan`` capped at ``max_slope``),
``reach`` the farthest a deciding sample can lie from the point, in texels (``sqrt(2) / 2`` for the
nearest texel, ``sqrt(2) (k + 1) / 2`` for ``k x k`` PCF): on a plane the depth changes by at most
``reach * w * tan(theta)`` between a point and any sample that decides it, so ``slope >= 1`` keeps
a plane free of acne up to ``atan(max_slope)``. The normal offset moves the receiver
``normal * w`` world units along its geometric normal before it is projected (Holbert 2010).
Receivers whose geometric normal faces away from the light are shadowed by themselves (0), as in
``data_gen.reference.hard_shadow``.

Outside the map (beyond its image, behind the light, or outside a spot light's cone) the map
decides nothing: a directional light counts as unoccluded there (1), a spot light lights nothing
there (0); ``inside`` says where the map decided. Background pixels (``hit`` False) hold 0.

Pixel-correct shadows (Scherzer, Jeschke, Wimmer, "Pixel-correct shadow maps with temporal
reprojection and shadow test confidence", EGSR 2007): every frame the map is rendered with a new
sub-texel jitter, every pixel is tested, and the result is blended into the reprojected history
with the test's confidence as the weight, ``f = conf s + (1 - conf) f(pi(p))``; a cache miss takes
the current test (``update="ema"``). A test near its texel's sample is nearly exact (conf -> 1),
one near a texel border is the least reliable (conf -> 0), so over jittered frames each pixel
converges to the test of the samples nearest to it: the shadow of a map of unbounded
resolution. The default, ``update="nearest"``, uses the confidence to select instead of to
blend: each pixel keeps the most confident (nearest) map sample it has seen, carried through
the reprojection, and tests its receiver against it. See
:class:`PixelCorrectShadows` for the rule that adapts ``m`` and for the moving-occluder test.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
import torch.nn.functional as F

from ..core import kernels, window
from ..core.accumulate import DEFAULT_REFRESH_FRACTION, alpha_blur_bound, ema, refresh_mask, refresh_phase
from ..core.camera import Camera, halton
from ..core.checks import (
    all_true,
    any_true,
    check_bool,
    check_dtype,
    check_float,
    check_float_dtype,
    check_int,
    check_range,
    check_same_device,
    check_shape,
)
from ..core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from ..core.frame import Frame, TemporalTechnique
from ..core.gbuffer import GBuffer
from ..core.reproject import ReprojectSettings, fetch

__all__ = [
    "ShadowMap", "ShadowBias", "ShadowTest", "shadow_test", "point_light_visibility", "confidence", "changed_texels",
    "map_changed",
    "map_jitter",
    "PixelCorrectSettings", "PixelCorrectShadows", "SHADOW_KINDS",
]

SHADOW_KINDS = ("directional", "spot")
DEFAULT_CONSTANT_BIAS = 1.0  # texel footprints: covers float32 depth rounding and a surface's curvature within a texel
DEFAULT_SLOPE_BIAS = 1.25  # per texel of reach and unit tan(theta): 1 is a plane's exact bound, +25 % for the
#                            perspective map's non-linear depth and for curved receivers
MAX_SLOPE = math.tan(math.radians(85.0))  # receivers nearer than 5 degrees to edge-on get this finite slope bias
NEAREST_REACH = math.sqrt(2.0) / 2.0  # texels: farthest the nearest texel's sample lies from the point
MIN_LIGHT_DEPTH = 1e-9  # world units: a perspective map sees nothing at or behind its eye (z <= this)
MIN_COS = 1e-30  # the cosine tan(theta) divides by, at least: a normal at 90 degrees to the light gets max_slope
JITTER_PHASES = 64  # distinct Halton(2, 3) map offsets before the sequence repeats: 8 x 8 strata of the texel
DEFAULT_EXPONENT_STILL = 8.0  # m for a still camera: between the paper's fast (m < 4) and accurate (m > 12) ranges;
#                               benchmarks/shadows.py sweeps it for both updates
DEFAULT_EXPONENT_MOVING = 0.0  # m for a fast camera: conf = 1, the current test (plain quality, as the paper
#                                finds when things move); m < 4 is the paper's "fast, noisy" range
DEFAULT_FAST_MOTION = 1.0  # px/frame of mean screen motion at which m (and the weighted history) reach their
#                            moving values: each bilinear reprojection blurs a binary history by about that much
DEFAULT_BLUR_TOLERANCE = 0.05  # px^2: the resampling blur a history may gather (std ~0.22 px, under the
#                                edge band's pixel quantisation)
DEFAULT_RECEIVER_MOTION = 0.5  # texel footprints: a receiver that moved farther reads another sample's shadow
UPDATES = ("ema", "weighted", "nearest")
DEFAULT_SETTLE_DISTANCE = 0.0  # texels (max-norm): rule a off; the pixels it would add lie at edges, where the nearer
#                              sample it gives up is what corrects the output (PixelCorrectShadows, settled pixels)
DEFAULT_SETTLE_FRAMES = 8  # consecutive static tests agreeing with the output that settle a pixel (no edge near)
SETTLE_FRAMES_MAX = 254  # the agreement streak is counted in a uint8, saturating at 255


def map_jitter(frame: int, phases: int = JITTER_PHASES) -> tuple[float, float]:
    """The sub-texel jitter of the shadow map of frame ``frame``, texels, in ``[-0.5, 0.5)^2``; frame 0 is ``(0, 0)``.

    The Halton(2, 3) points of indices ``1 .. phases`` (:func:`tctorch.core.camera.halton`), used
    in turn (``frame % phases + 1``) and shifted toroidally (mod 1, per axis) so that the first
    one, ``(1/2, 1/3)``, lands on the texel centre: ``j = wrap(h(frame % phases + 1) - h(1))``
    with ``wrap(a) = ((a + 1/2) mod 1) - 1/2``. The texel offsets a map's samples take are
    periodic (a point's offset from its texel's sample is the same in every texel), so what
    matters is how evenly the set covers the unit torus; a shift of the torus moves every point
    by the same amount and keeps every distance and every box count of the set (its periodic
    discrepancy), so any run of consecutive frames still covers the texel evenly. Frame 0's map
    is then the unjittered map: the first frame of :class:`PixelCorrectShadows`, which has no
    history, is exactly the plain shadow test. Render the map of frame ``k`` with the light
    camera's jitter set to ``map_jitter(k)``.

    >>> map_jitter(0), map_jitter(1)
    ((0.0, 0.0), (-0.25, 0.33333333333333326))
    """
    check_int(frame, "frame", lo=0)
    check_int(phases, "phases", lo=1)
    k = frame % phases + 1
    return tuple(((halton(k, b) - halton(1, b) + 0.5) % 1.0) - 0.5 for b in (2, 3))


# ------------------------------------------------------------------------------------ shadow map
@dataclass(frozen=True)
class ShadowMap:
    """A light's depth map with the camera it was rendered with.

    Fields:
        depth: ``(B, 1, Hs, Ws)`` float, light-view z of the nearest surface, world units; ``+inf``
            where the light sees no geometry. NaN and ``-inf`` are rejected; ``B`` is 1 (one map
            for every frame of a batch) or the receivers' batch size.
        camera: the light's camera, batch ``B`` (or 1), image ``Ws x Hs``, its ``jitter`` (texels) the
            sub-texel offset the map was rendered with. Orthographic for ``"directional"``,
            perspective for ``"spot"``.
        kind: ``"directional"`` or ``"spot"``.
        cone_angle: a spot light's half angle, degrees in (0, 90); points outside the cone are
            unlit. ``None``: the whole frustum is lit (and for directional maps).
        dynamic: optional ``(B, 1, Hs, Ws)`` bool, True at texels whose nearest surface belongs to
            an object that moves (a renderer knows; :func:`changed_texels` counts them as changed).
    """

    depth: torch.Tensor
    camera: Camera
    kind: str = "directional"
    cone_angle: float | None = None
    dynamic: torch.Tensor | None = None

    def __post_init__(self):
        if self.kind not in SHADOW_KINDS:
            raise SettingsError(f"ShadowMap.kind: expected one of {SHADOW_KINDS}, got {self.kind!r}")
        if not isinstance(self.camera, Camera):
            raise DTypeError(f"ShadowMap.camera: expected a tctorch.Camera, got {type(self.camera).__name__}")
        check_float(self.depth, "ShadowMap.depth")
        d = check_shape(self.depth, ["B", 1, "Hs", "Ws"], "ShadowMap.depth")
        if d["Hs"] == 0 or d["Ws"] == 0 or d["B"] == 0:
            raise ShapeError(f"ShadowMap.depth: expected a non-empty map, got {tuple(self.depth.shape)}")
        if (self.camera.height, self.camera.width) != (d["Hs"], d["Ws"]):
            raise ShapeError(f"ShadowMap: the camera's image {self.camera.height}x{self.camera.width} (H x W) "
                             f"differs from the depth map's {d['Hs']}x{d['Ws']}")
        if len(self.camera) not in (1, d["B"]):
            raise ShapeError(f"ShadowMap: expected 1 or {d['B']} cameras (the map's batch), got {len(self.camera)}")
        if self.camera.orthographic != (self.kind == "directional"):
            raise SettingsError(f"ShadowMap: a {self.kind!r} map needs an "
                                f"{'orthographic' if self.kind == 'directional' else 'perspective'} camera")
        if self.cone_angle is not None:
            if self.kind != "spot":
                raise SettingsError("ShadowMap.cone_angle: only a 'spot' map has a cone")
            check_range(self.cone_angle, "ShadowMap.cone_angle", 0.0, 90.0, lo_open=True, hi_open=True)
        if bool(torch.isnan(self.depth).any()) or bool((self.depth == -math.inf).any()):
            raise NonFiniteError("ShadowMap.depth: expected light-view depths (finite, or +inf where no geometry), "
                                 "found NaN or -inf")
        if self.dynamic is not None:
            check_dtype(self.dynamic, [torch.bool], "ShadowMap.dynamic")
            check_shape(self.dynamic, [d["B"], 1, d["Hs"], d["Ws"]], "ShadowMap.dynamic")
            check_same_device(("ShadowMap.depth", self.depth), ("ShadowMap.dynamic", self.dynamic))
        if self.depth.device != self.camera.device:
            raise SettingsError(f"ShadowMap: depth is on {self.depth.device} but the camera on {self.camera.device}")

    @property
    def size(self) -> tuple[int, int]:
        """``(Hs, Ws)`` in texels."""
        return self.depth.shape[-2], self.depth.shape[-1]

    def same_view(self, other: ShadowMap) -> bool:
        """True if ``other`` was rendered from the same light view (pose, intrinsics, size, kind; jitter aside)."""
        a, b = self.camera, other.camera
        return (self.kind == other.kind and self.size == other.size and len(a) == len(b)
                and a.orthographic == b.orthographic and torch.equal(a.intrinsics, b.intrinsics)
                and torch.equal(a.view_from_world, b.view_from_world))


@dataclass(frozen=True)
class ShadowBias:
    """Depth bias of the shadow test, in texel footprints (module notes)."""

    constant: float = DEFAULT_CONSTANT_BIAS  # texel footprints of light-view depth
    slope: float = DEFAULT_SLOPE_BIAS  # texel footprints per texel of reach and unit tan(theta)
    normal: float = 0.0  # texel footprints the receiver moves along its geometric normal
    max_slope: float = MAX_SLOPE  # cap of tan(theta)

    def __post_init__(self):
        for name in ("constant", "slope", "normal", "max_slope"):
            check_range(getattr(self, name), f"ShadowBias.{name}", lo=0.0)
            if not math.isfinite(float(getattr(self, name))):
                raise SettingsError(f"ShadowBias.{name}: expected a finite number, got {getattr(self, name)}")


DEFAULT_BIAS = ShadowBias()


class ShadowTest(NamedTuple):
    """Result of :func:`shadow_test` for ``L`` maps (lights); per receiver pixel and light.

    Fields:
        visibility: ``(B, L, H, W)`` receivers' dtype; 1 lit, 0 shadowed (in [0, 1] with PCF);
            0 at background pixels.
        offset: ``(B, 2L, H, W)`` receivers' dtype, texels: ``(dx, dy)`` of light ``l`` in channels
            ``2l, 2l + 1``, the offset of the (normal-offset) point from its texel's sample, in
            ``[-0.5, 0.5)``; 0 where not ``inside``.
        inside: ``(B, L, H, W)`` bool, True where the map decided (hit pixel, in the map's image,
            in front of the light, in a spot light's cone).
        texel: ``(B, L, H, W)`` int64, flat index ``row * Ws + column`` of the point's texel (0
            where not ``inside``).
        bias: ``(B, L, H, W)`` receivers' dtype, the depth bias used, light-view world units.
        footprint: ``(B, L, H, W)`` receivers' dtype, world units, the size of one texel at the
            receiver (``1 / fx`` orthographic, ``z / fx`` perspective).
        depth: ``(B, L, H, W)`` receivers' dtype, the (normal-offset) receiver's light-view z,
            world units, the value compared (less ``bias``) with the map; 0 where not ``inside``.
        facing: ``(B, L, H, W)`` bool, hit pixels whose geometric normal faces the light (all hit
            pixels without normals); the others are shadowed by themselves.
    """

    visibility: torch.Tensor
    offset: torch.Tensor
    inside: torch.Tensor
    texel: torch.Tensor
    bias: torch.Tensor
    footprint: torch.Tensor
    depth: torch.Tensor | None = None
    facing: torch.Tensor | None = None


def _receivers(points, normals, hit):
    """``(points (B, 3, H, W), normals or None, hit (B, 1, H, W) bool)`` from a G-buffer or tensors."""
    if isinstance(points, GBuffer):
        gb = points
        if gb.position is None:
            raise ShapeError("shadow_test: the G-buffer needs its 'position' layer")
        if normals is None:
            normals = _normals(gb)
        return gb.position, normals, gb.hit if hit is None else hit
    check_float(points, "points")
    d = check_shape(points, ["B", 3, "H", "W"], "points")
    if hit is None:
        hit = torch.ones(d["B"], 1, d["H"], d["W"], dtype=torch.bool, device=points.device)
    return points, normals, hit


def _normals(gb: GBuffer) -> torch.Tensor | None:
    """The normals :func:`shadow_test` reads from a G-buffer: ``geometric_normal``, else ``normal``."""
    return gb.geometric_normal if gb.geometric_normal is not None else gb.normal


def _uniform(out: torch.Tensor, hit: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: hit pixels whose 3x3 neighbourhood of hit pixels holds one value of the binary
    ``out`` ``(B, 1, H, W)`` (no edge of the output next to them; background neighbours do not count)."""
    lit = out > 0.5
    return hit & ~(window.dilate(lit & hit) & window.dilate(~lit & hit))


def _neighbours(lin: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """``(N, 9)`` int64 the flat indices (into ``(B * H * W)``) of the 3x3 neighbourhoods of the pixels of
    flat indices ``lin`` ``(N,)``; -1 beyond the image."""
    p = lin % (h * w)
    i, j = torch.div(p, w, rounding_mode="floor")[:, None], (p % w)[:, None]
    d = torch.tensor([-1, 0, 1], dtype=lin.dtype, device=lin.device)
    ni, nj = (i + d.repeat_interleave(3)), (j + d.repeat(3))
    out = (lin - p)[:, None] + ni * w + nj
    return torch.where((ni >= 0) & (ni < h) & (nj >= 0) & (nj < w), out, torch.full_like(out, -1))


def _uniform_at(out: torch.Tensor, hit: torch.Tensor, lin: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """:func:`_uniform` at the pixels of flat indices ``lin`` ``(N,)`` only (``out``, ``hit`` flat
    ``(B * H * W)``): ``(N,)`` bool."""
    near = _neighbours(lin, h, w)
    inside = near >= 0
    near = near.clamp_min(0)
    counts = hit[near] & inside
    lit = out[near] > 0.5
    return hit[lin] & ~((lit & counts).any(1) & (~lit & counts).any(1))


def _equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    """``torch.equal(a, b)``; compiled for contiguous CPU tensors of one shape and dtype (``kernels.equal``)."""
    return kernels.equal(a, b)


def _gather(depth_flat: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``depth_flat (Bm, N)`` read at ``index (B, H, W)`` (``Bm`` 1 or ``B``)."""
    b = index.shape[0]
    src = depth_flat.expand(b, -1) if depth_flat.shape[0] != b else depth_flat
    return torch.gather(src, 1, index.reshape(b, -1)).reshape(index.shape)


def _texel_index(ix: torch.Tensor, iy: torch.Tensor, hs: int, ws: int) -> torch.Tensor:
    return iy.clamp(0, hs - 1).long() * ws + ix.clamp(0, ws - 1).long()


def _dot3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(a_x b_x + a_y b_y) + a_z b_z`` over the last dim of ``(..., 3)`` tensors, in this order (``sum(-1)``
    has no fixed order; the compiled test adds so)."""
    return (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]) + a[..., 2] * b[..., 2]


_root = kernels.rounded_sqrt  # sqrt, float32 correctly rounded as the compiled test takes it (tests swap it)


def _camera_params(cam: Camera, ct: torch.dtype) -> torch.Tensor:
    """``(Bc, kernels.SHADOW_CAM_PARAMS)`` the light camera as :func:`_project` and the test read it: rows 0-2 of
    ``view_from_world``, ``fx, fy, cx, cy, skew``, the jitter, the view direction (world) and the eye, in ``ct``."""
    k = cam.intrinsics.to(ct)
    b = k.shape[0]
    axis_eye = _axis_and_eye(cam)
    return torch.cat((cam.view_from_world[:, :3, :].to(ct).reshape(b, 12), k[:, 0, 0:1], k[:, 1, 1:2], k[:, 0, 2:3],
                      k[:, 1, 2:3], k[:, 0, 1:2], cam.jitter.to(ct).expand(b, 2), axis_eye.to(ct).expand(b, 6)),
                     1).contiguous()


_AXIS_EYE: dict = {}  # view_from_world values -> _axis_and_eye (the light views of the last frames)
AXIS_EYE_VIEWS = 8  # light views remembered (a scene has a few lights; each keeps its view while it stands still)


def _axis_and_eye(cam: Camera) -> torch.Tensor:
    """``(Bc, 6)`` float64: the camera's view direction in world (column 2 of ``world_from_view``) and its eye
    (:attr:`Camera.position`), remembered per view for CPU cameras without gradient (a light keeps its view
    over many frames while its map's jitter changes, and the inverse is a dozen small operations)."""
    m = cam.view_from_world
    if m.device.type != "cpu" or m.requires_grad:
        wfv = cam.world_from_view
        return torch.cat((wfv[:, :3, 2], wfv[:, :3, 3]), 1)
    key = (m.dtype, tuple(m.shape), tuple(m.reshape(-1).tolist()))
    got = _AXIS_EYE.get(key)
    if got is None:
        wfv = cam.world_from_view
        got = torch.cat((wfv[:, :3, 2], wfv[:, :3, 3]), 1)
        if len(_AXIS_EYE) >= AXIS_EYE_VIEWS:
            _AXIS_EYE.pop(next(iter(_AXIS_EYE)))
        _AXIS_EYE[key] = got
    return got


def _project(params: torch.Tensor, ortho: bool, p: torch.Tensor):
    """``(q (B, H, W, 2) pixels, z (B, H, W))``: :meth:`Camera.world_to_pixel` of ``p`` ``(B, H, W, 3)`` with the
    camera of :func:`_camera_params`, its 3x4 transform as fixed-order sums (``((m0 x + m1 y) + m2 z) + m3`` per
    row; the matmul's order is the BLAS's)."""
    c = params.view(-1, 1, 1, params.shape[-1])
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    v = [((c[..., 4 * r] * x + c[..., 4 * r + 1] * y) + c[..., 4 * r + 2] * z) + c[..., 4 * r + 3] for r in range(3)]
    u, w = (v[0], v[1]) if ortho else (v[0] / v[2], v[1] / v[2])
    fx, fy, cx, cy, skew = (c[..., 12 + i] for i in range(5))
    return torch.stack(((fx * u + skew * w) + cx, fy * w + cy), dim=-1), v[2]


def _reach(pcf: int) -> float:
    """Texels: the farthest a deciding sample lies from the point (module notes)."""
    return NEAREST_REACH if pcf == 0 else math.sqrt(2.0) * (pcf + 1) / 2.0


def _test_one(pts, nrm, hit, sm: ShadowMap, bias: ShadowBias, pcf: int):
    """One map: visibility, offset (B, H, W, 2), inside, texel, bias, each ``(B, H, W)`` (compute dtype).

    The reference of the compiled test (``kernels.shadow_test``): its dot products, norm and transform are
    fixed-order sums and its roots correctly rounded (:func:`_dot3`, :func:`_root`, :func:`_project`)."""
    cam = sm.camera
    hs, ws = sm.size
    ct = pts.dtype
    ortho = cam.orthographic
    params = _camera_params(cam, ct)
    fx = params[:, 12].view(-1, 1, 1)
    q, z = _project(params, ortho, pts)
    footprint = (1.0 / fx).expand_as(z) if ortho else z.clamp_min(MIN_LIGHT_DEPTH) / fx
    fwd = params[:, 19:22].view(-1, 1, 1, 3)  # the light's travel direction, world
    if ortho:
        to_light = (-fwd).expand_as(pts)
    else:
        v = params[:, 22:25].view(-1, 1, 1, 3) - pts
        to_light = v / _root(_dot3(v, v)).clamp_min(MIN_LIGHT_DEPTH)[..., None]
    facing = torch.ones_like(z, dtype=torch.bool)
    tan = torch.zeros_like(z)
    if nrm is not None:
        cos = _dot3(nrm, to_light)
        facing = cos > 0
        sin = _root((1.0 - cos * cos).clamp_min(0.0))
        tan = torch.where(facing, sin / cos.clamp_min(MIN_COS), torch.zeros_like(cos)).clamp_max(bias.max_slope)
        if bias.normal > 0:
            pts = pts + nrm * (bias.normal * footprint)[..., None]
            q, z = _project(params, ortho, pts)
            footprint = (1.0 / fx).expand_as(z) if ortho else z.clamp_min(MIN_LIGHT_DEPTH) / fx
    elif bias.normal > 0:
        raise ShapeError("shadow_test: a normal-offset bias needs the receivers' normals")
    depth_bias = (bias.constant + bias.slope * _reach(pcf) * tan) * footprint
    jit = params[:, 17:19].view(-1, 1, 1, 2)
    u = q - jit  # continuous texel coordinates: texel (i, k) spans [k, k + 1) x [i, i + 1)
    finite = torch.isfinite(u).all(-1) & torch.isfinite(z)
    u = torch.where(finite[..., None], u, torch.zeros_like(u))
    cell = torch.floor(u)
    inside = hit & finite & (cell[..., 0] >= 0) & (cell[..., 0] < ws) & (cell[..., 1] >= 0) & (cell[..., 1] < hs)
    if not ortho:
        inside &= z > MIN_LIGHT_DEPTH
        if sm.cone_angle is not None:
            inside &= (-_dot3(to_light, fwd)) >= math.cos(math.radians(sm.cone_angle))
    receiver = z - depth_bias
    flat = sm.depth.to(ct).reshape(sm.depth.shape[0], -1)
    texel = _texel_index(cell[..., 0], cell[..., 1], hs, ws)
    if pcf == 0:
        lit = (receiver <= _gather(flat, texel)).to(ct)
    else:
        lit = torch.zeros_like(z)
        half = (pcf - 1) / 2.0
        for a in range(pcf):
            for c in range(pcf):
                t = u + torch.tensor([c - half, a - half], dtype=ct, device=u.device) - 0.5
                x0 = torch.floor(t)
                w = t - x0
                for dy in (0, 1):
                    wy = w[..., 1] if dy else 1.0 - w[..., 1]
                    for dx in (0, 1):
                        wx = w[..., 0] if dx else 1.0 - w[..., 0]
                        idx = _texel_index(x0[..., 0] + dx, x0[..., 1] + dy, hs, ws)
                        lit = lit + wx * wy * (receiver <= _gather(flat, idx)).to(ct)
        lit = (lit / float(pcf * pcf)).clamp(0.0, 1.0)  # the weights' rounding may pass 1 by an ulp
    outside = 1.0 if sm.kind == "directional" else 0.0
    vis = torch.where(inside, lit, torch.full((), outside, dtype=ct, device=z.device))
    vis = torch.where(hit & facing, vis, torch.zeros((), dtype=ct, device=z.device))
    offset = torch.where(inside[..., None], u - cell - 0.5, torch.zeros_like(u))
    texel = torch.where(inside, texel, torch.zeros_like(texel))
    return vis, offset, inside, texel, depth_bias, footprint, torch.where(inside, z, torch.zeros_like(z)), \
        hit & facing


def _native_test(pts, nrm, hit, maps, bias: ShadowBias, pcf: int, rows: torch.Tensor | None = None):
    """:func:`shadow_test` of ``maps`` by the compiled test (``kernels.shadow_test``, the same bits as
    :func:`_test_one`), or None where the torch code runs: ``pts`` ``(B, 3, H, W)`` float32 / float64 (its
    dtype the compute dtype), ``nrm`` the same or None, ``hit`` ``(B, 1, H, W)`` bool, ``rows`` ``(B, N)``
    int64 flat pixel indices (the test of those receivers as ``(B, L, 1, N)`` images) or None; every
    tensor on the CPU without gradient."""
    ct = pts.dtype
    if ct not in (torch.float32, torch.float64) or (nrm is not None and nrm.dtype != ct) or pts.numel() == 0 \
            or not kernels.usable(pts, nrm, hit, rows, *[m.depth for m in maps]) \
            or any(m.camera.intrinsics.requires_grad or m.camera.view_from_world.requires_grad for m in maps) \
            or any(m.depth[0].numel() >= 2 ** 31 for m in maps):  # the kernel's texels are int32
        return None
    if nrm is None and bias.normal > 0:
        raise ShapeError("shadow_test: a normal-offset bias needs the receivers' normals")
    b, _, h, w = pts.shape
    size = (h, w) if rows is None else (1, rows.shape[1])
    n = size[0] * size[1]
    nl = len(maps)
    out = (torch.empty(b, nl, *size, dtype=ct), torch.empty(b, 2 * nl, *size, dtype=ct),
           torch.empty(b, nl, *size, dtype=torch.bool), torch.empty(b, nl, *size, dtype=torch.int64),
           *(torch.empty(b, nl, *size, dtype=ct) for _ in range(3)), torch.empty(b, nl, *size, dtype=torch.bool))
    pts, nrm, hit = pts.contiguous(), None if nrm is None else nrm.contiguous(), hit.contiguous()
    rows = None if rows is None else rows.contiguous()
    for light, sm in enumerate(maps):
        ortho = sm.camera.orthographic
        kw = dict(orthographic=ortho, cone=sm.cone_angle is not None, pcf=pcf, min_depth=MIN_LIGHT_DEPTH,
                  cos_cone=math.cos(math.radians(sm.cone_angle)) if sm.cone_angle is not None else 0.0,
                  normal_scale=float(bias.normal) if nrm is not None else 0.0, constant=float(bias.constant),
                  slope_reach=float(bias.slope) * _reach(pcf), max_slope=float(bias.max_slope), tiny=MIN_COS,
                  outside=1.0 if sm.kind == "directional" else 0.0)
        args = (pts, nrm, hit, rows, _camera_params(sm.camera, ct), sm.depth.to(ct).reshape(sm.depth.shape[0], -1)
                .contiguous(), sm.size, (light, nl), out)
        roots = {}
        if ct == torch.float64:  # the roots are torch's own (see _root), taken between the kernel's stages
            if not ortho:
                roots["sq_norm"] = torch.empty(b, n, dtype=ct)
                kernels.shadow_test(*args, stage=1, **kw, **roots)
                roots["sq_norm"].sqrt_()
            if nrm is not None:
                roots["sq_sin"] = torch.empty(b, n, dtype=ct)
                kernels.shadow_test(*args, stage=2, **kw, **roots)
                roots["sq_sin"].sqrt_()
        kernels.shadow_test(*args, stage=0, **kw, **roots)
    return ShadowTest(*out)


def shadow_test(points, shadow_map: ShadowMap | Sequence[ShadowMap], bias: ShadowBias | None = None,
                normals: torch.Tensor | None = None, pcf: int = 0, hit: torch.Tensor | None = None) -> ShadowTest:
    """Shadow-map test of every receiver pixel against one or several lights' maps.

    Args:
        points: ``(B, 3, H, W)`` float world-space receiver points (world units), or a
            :class:`GBuffer` (its ``position``, ``geometric_normal`` (else ``normal``) and ``hit``).
        shadow_map: a :class:`ShadowMap` (batch 1 or ``B``), or a sequence of ``L`` of them (lights).
        bias: :class:`ShadowBias` (module notes; default :data:`DEFAULT_BIAS`).
        normals: ``(B, 3, H, W)`` world-space unit geometric normals, or ``None`` (no slope bias, no
            normal offset, no back-face test); overrides the G-buffer's.
        pcf: 0 tests the nearest texel (visibility in {0, 1}); ``k >= 1`` averages a ``k x k`` grid of
            hardware-style 2x2 bilinear-weighted tests one texel apart (``k = 1``: the hardware's
            2x2 PCF), edges clamped.
        hit: ``(B, 1, H, W)`` bool, the receiver pixels (default: the G-buffer's, else all).
    Returns:
        :class:`ShadowTest` (``L = 1`` for a single map). Computed in the receivers' dtype (float32
        for half inputs, returned in the receivers' dtype); a zero-size image gives empty tensors.

    >>> cam = Camera.orthographic_from_extent(2.0, 4, 4, torch.eye(4))
    >>> sm = ShadowMap(torch.full((1, 1, 4, 4), 5.0), cam)
    >>> p = torch.tensor([0.1, 0.2, 4.0]).view(1, 3, 1, 1)  # in front of the map's surface: lit
    >>> shadow_test(p, sm).visibility.flatten().tolist()
    [1.0]
    """
    maps = [shadow_map] if isinstance(shadow_map, ShadowMap) else list(shadow_map)
    if not maps or not all(isinstance(m, ShadowMap) for m in maps):
        raise DTypeError("shadow_map: expected a ShadowMap or a non-empty sequence of ShadowMaps")
    bias = DEFAULT_BIAS if bias is None else bias
    if not isinstance(bias, ShadowBias):
        raise DTypeError(f"bias: expected a ShadowBias, got {type(bias).__name__}")
    check_int(pcf, "pcf", lo=0)
    pts, nrm, hit = _receivers(points, normals, hit)
    check_float(pts, "points")
    d = check_shape(pts, ["B", 3, "H", "W"], "points")
    check_dtype(hit, [torch.bool], "hit")
    check_shape(hit, [d["B"], 1, d["H"], d["W"]], "hit")
    if nrm is not None:
        check_float(nrm, "normals")
        check_shape(nrm, [d["B"], 3, d["H"], d["W"]], "normals")
    check_same_device(("points", pts), ("normals", nrm), ("hit", hit), *[("shadow_map", m.depth) for m in maps])
    for m in maps:
        if m.depth.shape[0] not in (1, d["B"]):
            raise ShapeError(f"shadow_map: a map of batch {m.depth.shape[0]} for {d['B']} receiver frames "
                             f"(expected 1 or {d['B']})")
    return _test_maps(pts, nrm, hit, maps, bias, pcf)


def _rows(x: torch.Tensor | None, rows: torch.Tensor) -> torch.Tensor | None:
    """``x`` ``(B, C, H, W)`` at the flat pixel indices ``rows`` ``(B, N)``: ``(B, C, 1, N)`` (None for None)."""
    if x is None:
        return None
    b, c = x.shape[:2]
    n = rows.shape[1]
    flat = x.reshape(b, c, -1)
    if b == 1:  # index_select reads each channel's plane at the same indices without an expanded index
        return flat.index_select(2, rows[0].to(x.device)).view(1, c, 1, n)
    return torch.gather(flat, 2, rows.to(x.device)[:, None].expand(b, c, n)).view(b, c, 1, n)


def _test_maps(pts, nrm, hit, maps, bias: ShadowBias, pcf: int, rows: torch.Tensor | None = None) -> ShadowTest:
    """:func:`shadow_test` of checked inputs (``pts`` ``(B, 3, H, W)``, ``nrm`` or None, ``hit`` ``(B, 1, H, W)``
    bool, the maps' batches checked); ``rows`` ``(B, N)`` int64: only the receivers at those flat pixel
    indices, as ``(B, L, 1, N)`` images. The compiled test where it may run (:func:`_native_test`)."""
    native = _native_test(pts, nrm, hit, maps, bias, pcf, rows)
    if native is not None:
        return native
    if rows is not None:
        pts, nrm, hit = _rows(pts, rows), _rows(nrm, rows), _rows(hit, rows)
    out_dt = pts.dtype
    ct = torch.promote_types(out_dt, torch.float32)
    p = pts.to(ct).permute(0, 2, 3, 1)
    n = None if nrm is None else nrm.to(ct).permute(0, 2, 3, 1)
    h0 = hit[:, 0]
    res = [_test_one(p, n, h0, m, bias, pcf) for m in maps]
    vis = torch.stack([r[0] for r in res], 1).to(out_dt)
    offset = torch.cat([r[1].permute(0, 3, 1, 2) for r in res], 1).to(out_dt)
    inside = torch.stack([r[2] for r in res], 1)
    texel = torch.stack([r[3] for r in res], 1)
    dbias = torch.stack([r[4] for r in res], 1).to(out_dt)
    foot = torch.stack([r[5] for r in res], 1).to(out_dt)
    depth = torch.stack([r[6] for r in res], 1).to(out_dt)
    facing = torch.stack([r[7] for r in res], 1)
    return ShadowTest(vis, offset, inside, texel, dbias, foot, depth, facing)


def point_light_visibility(points, faces: Sequence[ShadowMap], bias: ShadowBias | None = None,
                           normals: torch.Tensor | None = None, pcf: int = 0,
                           hit: torch.Tensor | None = None) -> torch.Tensor:
    """Visibility of a point light from its cube map: ``(B, 1, H, W)``, 1 lit, 0 shadowed (in [0, 1] with PCF).

    Args:
        points, bias, normals, pcf, hit: as :func:`shadow_test`.
        faces: the six perspective ``"spot"`` maps of one light without a cone (e.g.
            ``data_gen.raycast.Renderer.cube_shadow_maps``), all from the same eye.
    Returns:
        per receiver, the visibility from the face whose axis (its camera's view direction) is
        nearest to the direction from the light to the point (for six axis-aligned faces: the
        face of the direction's dominant axis), so overlapping faces decide no point twice.
        PCF kernels are clamped at a face's edge (no reads across faces). 0 at background pixels.
    """
    faces = _cube_faces(faces)
    test = shadow_test(points, faces, bias, normals, pcf, hit)
    return torch.gather(test.visibility, 1, _cube_face(_receivers(points, normals, hit)[0], faces))


def _cube_faces(faces, name: str = "faces") -> list[ShadowMap]:
    """``faces`` as a list, checked to be the six faces of one point light's cube map."""
    faces = list(faces) if not isinstance(faces, ShadowMap) else [faces]
    if len(faces) != 6 or not all(isinstance(f, ShadowMap) for f in faces):
        raise DTypeError(f"{name}: expected the six ShadowMaps of a cube map, got {len(faces)} items")
    if any(f.kind != "spot" or f.cone_angle is not None for f in faces):
        raise SettingsError(f"{name}: a cube map's faces are perspective ('spot') maps without a cone")
    eyes = torch.stack([f.camera.position.reshape(-1, 3)[0].to(torch.float64) for f in faces])
    if not bool(torch.allclose(eyes, eyes[:1].expand_as(eyes), rtol=0.0, atol=1e-9 * (1.0 + float(eyes.abs().max())))):
        raise SettingsError(f"{name}: the six faces of a cube map must share the light's position")
    return faces


def _cube_face(points: torch.Tensor, faces: Sequence[ShadowMap]) -> torch.Tensor:
    """``(B, 1, H, W)`` int64: the face deciding each of ``points`` ``(B, 3, H, W)``, the one whose axis (its
    camera's view direction) is nearest to the direction from the light to the point."""
    ct = points.dtype if points.dtype in (torch.float32, torch.float64) else torch.float32
    eye = faces[0].camera.position.reshape(-1, 3)[0]
    axes = torch.stack([f.camera.world_from_view[0, :3, 2] for f in faces]).to(device=points.device, dtype=ct)
    to_point = points.to(ct) - eye.to(device=points.device, dtype=ct).view(1, 3, 1, 1)
    return torch.einsum("fc,bchw->bfhw", axes, to_point).argmax(1, keepdim=True)


def confidence(offset: torch.Tensor, exponent) -> torch.Tensor:
    """Shadow-test confidence ``(1 - 2 max(|dx|, |dy|))^m`` (Scherzer et al. 2007).

    Args:
        offset: ``(B, 2, H, W)`` float, texels, a point's offset from its texel's sample
            (``ShadowTest.offset`` of one light), in ``[-0.5, 0.5]``; larger values give 0.
        exponent: ``m >= 0``, a float or a tensor broadcastable to ``(B, 1, H, W)``.
    Returns:
        ``(B, 1, H, W)``: 1 at the sample, 0 on the texel's border, monotone in the max-norm.

    >>> confidence(torch.tensor([0.0, 0.25, 0.5]).view(1, 1, 1, 3).expand(1, 2, 1, 3), 1.0).flatten().tolist()
    [1.0, 0.5, 0.0]
    """
    check_float(offset, "offset")
    check_shape(offset, ["B", 2, "H", "W"], "offset")
    if isinstance(exponent, torch.Tensor):
        check_float(exponent, "exponent")
        m = exponent.to(offset.dtype)
    else:
        m = check_range(exponent, "exponent", lo=0.0)
    base = (1.0 - 2.0 * offset.abs().amax(1, keepdim=True)).clamp(0.0, 1.0)
    return base ** m


def changed_texels(shadow_map: ShadowMap, previous: ShadowMap, tolerance: float = DEFAULT_CONSTANT_BIAS,
                   dilate: int = 1) -> torch.Tensor:
    """Texels of ``shadow_map`` whose depth changed since ``previous`` (the same light view, another jitter).

    Texel ``(i, k)``'s depth ``d`` was sampled at its centre + this map's jitter; the previous map
    sampled the same view at its own jitter, so that point lies among four previous samples (the
    2x2 around it: with one jitter per map, the same integer offset for every texel). On static
    geometry ``d`` lies within their depth range (exactly on a plane; at a straight silhouette ``d``
    is one of the two sides); beyond it by more than ``tolerance`` texel footprints, something moved
    in front of the light there. The one static exception is a silhouette corner that cuts off a
    sliver of the 2x2 square holding none of its samples: rare, and such texels only make their
    receivers take their current test. An occluder that moves by less than a texel per frame
    keeps every depth within that range, so the maps' ``dynamic`` masks (texels that see a moving
    object, in either map) count as changed too. The changed texels are then dilated by ``dilate`` texels:
    a receiver within a texel of the edge of an occluder's old footprint has a 2x2 that still
    straddles that edge, and only its neighbours see the change.

    Args:
        shadow_map, previous: this frame's and the previous frame's maps of one light, same view
            (:meth:`ShadowMap.same_view`), same batch.
        tolerance: texel footprints of depth (``1 / fx``, or ``d / fx`` for a perspective map).
        dilate: texels, ``>= 0``.
    Returns:
        ``(Bm, 1, Hs, Ws)`` bool. A different light view raises :class:`SettingsError`.
    """
    for name, m in (("shadow_map", shadow_map), ("previous", previous)):
        if not isinstance(m, ShadowMap):
            raise DTypeError(f"{name}: expected a ShadowMap, got {type(m).__name__}")
    if not shadow_map.same_view(previous) or shadow_map.depth.shape != previous.depth.shape:
        raise SettingsError("changed_texels: the two maps must share the light view (pose, intrinsics, size, batch)")
    check_range(tolerance, "tolerance", lo=0.0)
    check_int(dilate, "dilate", lo=0)
    ct = torch.promote_types(shadow_map.depth.dtype, torch.float32)
    cur = shadow_map.depth.to(ct)
    hs, ws = shadow_map.size
    padded = F.pad(previous.depth.to(ct), (1, 1, 1, 1), mode="replicate")  # clamp-to-edge reads
    fx = shadow_map.camera.intrinsics[:, 0, 0].to(ct).view(-1, 1, 1, 1)
    footprint = 1.0 / fx if shadow_map.camera.orthographic else torch.where(torch.isfinite(cur), cur, 0.0) / fx
    tol = float(tolerance) * footprint
    shift = (shadow_map.camera.jitter - previous.camera.jitter).expand(cur.shape[0], 2)
    out = []
    for bi in range(cur.shape[0]):
        # the 2x2 of texel k starts at previous texel k + floor(shift), padded texel k + floor(shift) + 1: its
        # four corners are four shifted views of the padded map (min / max propagate NaN, as max_pool2d does)
        ox, oy = (int(math.floor(float(v))) + 1 for v in shift[bi])
        p = padded[bi:bi + 1]
        a, b = p[..., oy:oy + hs, ox:ox + ws], p[..., oy:oy + hs, ox + 1:ox + 1 + ws]
        c2, d = p[..., oy + 1:oy + 1 + hs, ox:ox + ws], p[..., oy + 1:oy + 1 + hs, ox + 1:ox + 1 + ws]
        lo = torch.minimum(torch.minimum(a, b), torch.minimum(c2, d))
        hi = torch.maximum(torch.maximum(a, b), torch.maximum(c2, d))
        c, t = cur[bi:bi + 1], tol[min(bi, tol.shape[0] - 1):][:1]
        out.append((c < lo - t) | (c > hi + t))
    changed = torch.cat(out)
    for m in (shadow_map, previous):
        if m.dynamic is not None:
            changed = changed | m.dynamic
    return window.dilate(changed, dilate)


def map_changed(test: ShadowTest, shadow_map: ShadowMap, previous: ShadowMap, light: int = 0,
                tolerance: float = DEFAULT_CONSTANT_BIAS, dilate: int | None = None) -> torch.Tensor:
    """Receivers whose shadow-map texel changed between the previous frame's map and this one.

    Args:
        test: this frame's :func:`shadow_test` result against ``shadow_map``.
        shadow_map, previous: this frame's and the previous frame's maps of the light.
        light: which light of ``test`` (channel) the maps belong to.
        tolerance, dilate: as :func:`changed_texels`; ``dilate`` defaults to 1 texel beyond the
            reach of the test (``pcf // 2 + 1`` for ``k x k`` PCF; pass the test's ``pcf`` reach).
    Returns:
        ``(B, 1, H, W)`` bool, True at ``inside`` pixels whose texel (:func:`changed_texels`) changed;
        everywhere ``inside`` if the light view changed (pose, intrinsics, size).
    """
    if not isinstance(test, ShadowTest):
        raise DTypeError(f"test: expected a ShadowTest, got {type(test).__name__}")
    check_int(light, "light", lo=0, hi=test.visibility.shape[1] - 1)
    inside = test.inside[:, light:light + 1]
    if not shadow_map.same_view(previous) or shadow_map.depth.shape != previous.depth.shape:
        return inside.clone()
    tex = changed_texels(shadow_map, previous, tolerance, 1 if dilate is None else dilate)
    flat = tex.reshape(tex.shape[0], -1).to(torch.uint8)
    return inside & _gather(flat, test.texel[:, light]).bool()[:, None]


# ---------------------------------------------------------------------------- pixel-correct shadows
CUBE_GAP = 2  # texels of empty columns between the faces of a cube map laid side by side (PixelCorrectShadows):
#               two faces' samples then lie farther apart than any point lies from its own face's (1/2 texel
#               in the max-norm), so one face's sample never decides a point of another face


class _MapSamples(NamedTuple):
    """The samples of a light's map(s) as ``update="nearest"`` reads them.

    Fields: ``depth`` ``(Bm, N)`` the texels' depths (light-view z, world units), rows of ``width``
    texels; ``jitter`` ``(Bj, 2)`` texels, the maps' sub-texel jitter (``Bm``, ``Bj``: 1 or ``B``)."""

    depth: torch.Tensor
    width: int
    jitter: torch.Tensor


@dataclass(frozen=True)
class PixelCorrectSettings:
    """Pixel-correct shadow maps (Scherzer et al. 2007); the exponent rule is in :class:`PixelCorrectShadows`."""

    exponent_still: float = DEFAULT_EXPONENT_STILL  # confidence exponent m for a still camera
    exponent_moving: float = DEFAULT_EXPONENT_MOVING  # m at and above fast_motion (0: the current test alone)
    fast_motion: float = DEFAULT_FAST_MOTION  # px/frame of mean screen motion where m reaches exponent_moving
    update: str = "nearest"  # "nearest": the test against the most confident (nearest) map sample seen so far
    #                         (benchmarks/shadows.py: the best measured); "ema": Scherzer's f = conf s + (1 - conf) f;
    #                         "weighted": the confidence-weighted mean
    receiver_motion: float = DEFAULT_RECEIVER_MOTION  # texel footprints a receiver may move before its history goes
    blur_tolerance: float = DEFAULT_BLUR_TOLERANCE  # px^2: the current test weighs at least alpha_blur_bound of it
    bias: ShadowBias = field(default_factory=ShadowBias)  # the shadow test's depth bias
    pcf: int = 0  # PCF of the per-frame test (0: the nearest texel, Scherzer's binary test)
    invalidate_moving: bool = True  # drop the history where the light's depth map changed (moving occluders)
    reproject: ReprojectSettings = field(default_factory=ReprojectSettings)  # the core's cache-miss tests
    settle: bool = True  # update="nearest", static frames: re-test only the unsettled (and refreshed) pixels
    settle_distance: float = DEFAULT_SETTLE_DISTANCE  # texels: a kept sample nearer than this settles its pixel
    #                                                   (rule a; 0: off)
    settle_frames: int = DEFAULT_SETTLE_FRAMES  # a pixel whose last this many tests agreed settles (0: never)
    settle_jitter: bool = True  # settled pixels also kept on a still camera whose jitter changed (still taps)
    refresh_fraction: float = DEFAULT_REFRESH_FRACTION  # share of settled pixels re-tested per static frame

    def __post_init__(self):
        check_range(self.exponent_still, "exponent_still", lo=0.0)
        check_range(self.exponent_moving, "exponent_moving", lo=0.0)
        check_range(self.fast_motion, "fast_motion", lo=0.0, lo_open=True)
        if not math.isfinite(float(self.exponent_still)) or not math.isfinite(float(self.exponent_moving)):
            raise SettingsError("exponent_still / exponent_moving: expected finite numbers")
        if not isinstance(self.bias, ShadowBias):
            raise SettingsError(f"bias: expected a ShadowBias, got {type(self.bias).__name__}")
        check_int(self.pcf, "pcf", lo=0)
        check_bool(self.invalidate_moving, "invalidate_moving")
        if self.update not in UPDATES:
            raise SettingsError(f"update: expected one of {UPDATES}, got {self.update!r}")
        if self.update == "nearest" and self.pcf != 0:
            raise SettingsError("update='nearest' re-tests single map samples: it needs pcf=0")
        check_range(self.receiver_motion, "receiver_motion", lo=0.0)
        check_range(self.blur_tolerance, "blur_tolerance", lo=0.0, lo_open=True)
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")
        check_bool(self.settle, "settle")
        check_bool(self.settle_jitter, "settle_jitter")
        check_range(self.settle_distance, "settle_distance", 0.0, 0.5)
        check_int(self.settle_frames, "settle_frames", lo=0, hi=SETTLE_FRAMES_MAX)
        check_range(self.refresh_fraction, "refresh_fraction", 0.0, 1.0, lo_open=True)


class PixelCorrectShadows(TemporalTechnique):
    """``update(frame, shadow_map)`` -> ``(B, 1, H, W)`` float shadow of one light in [0, 1] (1 lit).

    Per frame (``frame.gbuffer`` needs ``hit``, ``position``, ``geometric_normal`` or ``normal``,
    ``motion``, and what the reprojection tests read; ``shadow_map`` is this frame's map, rendered
    with :func:`map_jitter` of the frame, batch 1 or ``B``, or a point light's cube map, its six
    faces with one size, batch and jitter, e.g. ``data_gen.raycast.Renderer.cube_shadow_maps``):

    1. ``s`` = :func:`shadow_test` of every pixel, ``conf`` = :func:`confidence` of its offset
       (1 where the map decides nothing: the test is exact there);
    2. the history is reprojected through ``frame.taps(settings.reproject)``; a miss takes ``s``.
       ``update="nearest"`` (default) keeps per pixel the map sample that decided it, its map
       coordinate (texels of the fixed light view) and depth: the sample of the nearest previous
       pixel (the bilinear tap of largest weight) is kept where it lies nearer to the pixel's own
       map coordinate, in the max-norm, than this frame's sample (so its confidence is higher for
       every ``m``), and the pixel's receiver is tested against it, with the slope bias of its
       reach (``sqrt(2)`` times its distance, at most the nearest texel's); else this frame's
       sample and test. A map sample is a depth along a fixed light ray, true for every receiver
       while nothing moves, so the result is the shadow test against the union of the jittered
       maps' samples, a map of growing resolution; it stays binary, and resampling blurs nothing
       (the history holds samples, not shadow values). ``"ema"`` is the paper's
       ``f = conf s + (1 - conf) f(pi(p))`` (:func:`tctorch.core.accumulate.ema`). ``"weighted"``
       is the confidence-weighted mean of the pixel's tests, ``f = (W f(pi(p)) + conf s) / (W + conf)``
       with ``W`` the summed confidence (reprojected with ``f``; a miss starts at ``W = conf``): the
       first, coarse test then weighs only its own confidence instead of ``1``, so the estimate
       converges toward the tests nearest the pixel in a few frames (``benchmarks/shadows.py``
       compares both);
    3. moving occluders: where :func:`map_changed` finds this frame's map changed against the
       previous frame's (kept in ``frame.previous``'s memo), the history is dropped, so a moving
       object leaves no stale shadow behind; a new light view drops it everywhere. Moving
       receivers: a shadow belongs to a world position, not to the surface point that reprojection
       follows, so a pixel whose surface moved by more than ``receiver_motion`` texel footprints
       since the previous frame (its ``position`` against the previous frame's, fetched through the
       taps) drops its history too. Both tests are skipped for a frame made with ``scene_static=True``.

    Settled pixels (``settle``, on by default; ``update="nearest"`` only, the other updates ignore it):
    held still, a pixel's kept sample changes only where a new jittered map's sample lies nearer to
    its map coordinate, and its output only where that flips its test, so most pixels need no test
    at all. A frame *qualifies* when nothing moves: ``frame.scene_static`` is True, the reprojection
    taps are the identity (the core's static test: camera and every motion still) and the G-buffer's
    ``hit`` and ``position`` equal the previous frame's, or, with ``settle_jitter`` (default) and rule a
    off, the taps are a still pair's (a still camera whose jitter changed: other receiver points of each
    pixel, which a settled pixel's agreeing tests at earlier points stand for; a pixel the jitter made
    hit is tested, one it made background shows 0), every map has
    the previous frame's light view (:meth:`ShadowMap.same_view`; the jitter differs) and the
    history is this view's. On such a frame only the unsettled hit pixels and the periodic refresh
    (:func:`tctorch.core.accumulate.refresh_mask` of ``refresh_fraction``: every pixel once in any
    ``ceil(1 / refresh_fraction)`` consecutive frames) are tested: their G-buffer rows are gathered
    into ``(B, C, 1, N)`` images, tested and selected as above, and scattered back, so the work
    shrinks with their count; every other pixel keeps its output and its sample. A hit pixel is
    settled when

    a. its output came from its kept sample (not from that frame's) and the sample lies within
       ``settle_distance`` texels (max-norm) of the pixel's own map coordinate: a new map's sample
       replaces it with probability below ``(2 settle_distance)^2`` per frame, and wherever none
       does, keeping the output is exactly what the test would give (off by default, 0: see below); or
    b. its last ``settle_frames`` tests, on consecutive qualifying frames, agreed (each frame's own
       single-sample test equalled the output and the output did not change: samples all around the
       pixel fell on one side of every edge near it), and no edge of the output passes next to it
       (its 3x3 neighbourhood of hit pixels holds one value; re-evaluated every frame, so a
       neighbour's change unsettles it); 0 switches this rule off.

    Rule b is not exact (an edge the pixel's samples have not straddled yet, e.g. a pixel just outside a
    shadow whose texel the shadow mostly covers, which is why the pixels next to an edge of the output
    never settle by it): the refresh tests the pixel again and a disagreeing test restarts its streak.
    Rule a is exact only until a nearer sample arrives, and the pixels it adds to rule b's are the ones
    at edges, where that nearer sample is what corrects the output: ``benchmarks/shadow_settle.py``
    measures both rules, their parameters and the cost, and finds rule a costing accuracy on the finely
    detailed scene while saving little, hence its default 0 (off). Background pixels are never tested
    (their output is 0). A frame that does not qualify tests every pixel and restarts every streak.
    Camera-only motion does not qualify: a pixel's receiver point moves with the camera, and whether its
    reprojected sample is near its own map coordinate takes that point's projection, the very test the
    skip saves. The pixels kept untested are counted in :attr:`reused` (``FramePipeline``'s record shows
    them).

    Point lights: each pixel is decided by one face of the cube map, the face of its dominant
    axis (:func:`point_light_visibility`'s rule), with that face's test, texel offset and
    confidence; ``update="nearest"`` reads the faces laid side by side, ``CUBE_GAP`` empty texel
    columns apart, so a sample of one face never decides a pixel of another (a pixel whose face
    changes starts from its new face's sample), and the moving-occluder test compares each face
    with its previous one. A cube map after a single map, or the reverse, is another light view.

    Why the default is not the paper's EMA (``benchmarks/shadows.py`` measures both): the EMA's
    error at a pixel is the weighted mean of its tests' errors, the first (coarse) test keeping
    the weight ``prod(1 - conf_j)``, which stays near ``exp(-n E[conf])`` with
    ``E[conf] = 2 / ((m + 1) (m + 2))`` for uniform offsets; its steady state weighs the
    tests' errors by ``conf``, ``3 / (m + 3)`` of one test's. A large ``m`` is accurate but slow
    (m = 8: about half of the first test's weight is left after 30 frames), a small one fast but
    coarse; and on a moving camera every bilinear fetch of the blended values blurs the edges.
    The nearest sample has neither limit.

    Motion rule (``"ema"``, ``"weighted"``): with ``v`` the mean ``|motion|`` (px/frame) over this
    frame's hit pixels (per batch element) and ``k = max(0, 1 - v / fast_motion)``, the exponent is
    ``m = m_moving + (m_still - m_moving) k`` (Scherzer et al.'s "small m while the camera moves
    fast, large when slow or still", linear in between), and the ``"weighted"`` history weight is
    scaled by ``k``. The defaults (``m_moving = 0``, ``fast_motion = 1`` px/frame) fall back to the
    current test for a fast camera, the paper's "plain shadow-map quality when things move".
    Slow motion blurs too: every bilinear reprojection by a fractional offset mixes neighbours,
    and a long history piles that up (Yang et al. 2009), so the weight of the current test is at
    least :func:`tctorch.core.accumulate.alpha_blur_bound` of the pixel's motion for
    ``blur_tolerance`` px^2 (0 at a still or integral motion, where nothing blurs). Object motion
    counts in ``v`` in proportion to its screen area.

    Attributes after an update: ``shadow`` (the output), ``test`` (this frame's ShadowTest, one
    channel: for a cube map the deciding face's, its ``texel`` indexing the faces side by side),
    ``exponent`` (``(B,)`` m; None for ``"nearest"``, which needs none), ``sample`` (``"nearest"``:
    ``(B, 3, H, W)`` the deciding samples' map ``x, y`` (texels; a cube map's face ``f`` adds
    ``f (Ws + CUBE_GAP)`` to ``x``) and depth (world units)),
    ``changed`` (``(B, 1, H, W)`` bool, history dropped by a moving occluder or receiver),
    ``valid`` (``(B, 1, H, W)`` bool, history used), ``weight`` (``"weighted"``: the summed
    confidence ``W``). With ``settle`` (``"nearest"``): ``reused`` (int, hit pixels kept untested this
    frame), ``tested`` (``(B, 1, H, W)`` bool, the pixels a qualifying frame tested; None where every
    pixel was), ``settled`` (``(B, 1, H, W)`` bool, the pixels the next qualifying frame may keep),
    ``distance`` (``(B, 1, H, W)`` the max-norm distance, texels, of the stored sample from the
    pixel's own map coordinate), ``kept`` (``(B, 1, H, W)`` bool, the output came from the stored
    sample) and ``agree`` (``(B, 1, H, W)`` uint8, the streak of agreeing tests); on a qualifying
    frame these buffers and ``sample`` change in place, and ``test`` holds the tested pixels only, as
    ``(B, 1, 1, N)`` rows in raster order (per batch element; a shorter one repeats its first pixel).

    Args:
        settings: :class:`PixelCorrectSettings`, or keyword overrides of its fields.
        dtype, device: of the history and output (default: those of the G-buffer's positions).
    """

    settings_class = PixelCorrectSettings
    reused_reason = "static frame, settled pixels not re-tested"  # FramePipeline's record of the reused pixels

    def __init__(self, settings: PixelCorrectSettings | None = None, *, dtype: torch.dtype | None = None,
                 device=None, **overrides):
        super().__init__(settings, **overrides)
        self.dtype = check_float_dtype(dtype)
        self.device = None if device is None else torch.device(device)
        self._memo_key = ("pixel_correct_shadows.map", id(self))
        self._reset_history()

    def _reset_history(self) -> None:
        self.shadow: torch.Tensor | None = None
        self.weight: torch.Tensor | None = None
        self.test: ShadowTest | None = None
        self.exponent: torch.Tensor | None = None
        self.changed: torch.Tensor | None = None
        self.valid: torch.Tensor | None = None
        self.sample: torch.Tensor | None = None
        self.distance: torch.Tensor | None = None
        self.kept: torch.Tensor | None = None
        self.agree: torch.Tensor | None = None
        self.settled: torch.Tensor | None = None
        self.tested: torch.Tensor | None = None
        self._edge_free: torch.Tensor | None = None  # _uniform of the output (the settled state's edge guard)
        self._rows_buffer: torch.Tensor | None = None  # (B, H * W) int64 scratch of the settled path's pixel choice
        self.reused = 0

    def motion_factor(self, gbuffer: GBuffer) -> torch.Tensor:
        """``(B,)`` float64 ``k = max(0, 1 - v / fast_motion)`` of a frame (class notes; 1 without motion)."""
        b = gbuffer.shape[0]
        if gbuffer.motion is None:
            return torch.ones(b, dtype=torch.float64)
        mo = gbuffer.motion
        speed = torch.hypot(mo[:, 0:1], mo[:, 1:2])  # linalg.vector_norm over a channel dim is many times slower
        speed = torch.where(gbuffer.hit & torch.isfinite(speed), speed, torch.zeros((), dtype=speed.dtype,
                                                                                    device=speed.device))
        count = gbuffer.hit.reshape(b, -1).sum(1).clamp_min(1)
        v = speed.reshape(b, -1).sum(1).to(torch.float64).cpu() / count.cpu()
        return (1.0 - v / float(self.settings.fast_motion)).clamp_min(0.0)

    def exponent_for(self, gbuffer: GBuffer) -> torch.Tensor:
        """``(B,)`` float64 the confidence exponent m of a frame by the rule of the class notes."""
        s = self.settings
        k = self.motion_factor(gbuffer)
        return float(s.exponent_moving) + (float(s.exponent_still) - float(s.exponent_moving)) * k

    def _check_inputs(self, frame: Frame, shadow_map) -> None:
        """Validate the frame's inputs before anything changes."""
        name = "PixelCorrectShadows.update"
        if isinstance(shadow_map, ShadowMap):
            maps = [shadow_map]
        elif isinstance(shadow_map, Sequence) and not isinstance(shadow_map, (str, bytes)):
            maps = _cube_faces(shadow_map, f"{name} (a point light's cube map)")
            first = maps[0]
            if any(m.size != first.size or m.depth.shape[0] != first.depth.shape[0]
                   or not torch.equal(m.camera.jitter, first.camera.jitter) for m in maps):
                raise SettingsError(f"{name}: the six faces of a cube map need one size, batch and jitter "
                                    "(e.g. data_gen.raycast.Renderer.cube_shadow_maps)")
        else:
            raise DTypeError(f"{name}: expected a ShadowMap or the six faces of a point light's cube map, "
                             f"got {type(shadow_map).__name__}")
        if maps[0].depth.shape[0] not in (1, frame.shape[0]):
            raise ShapeError(f"{name}: a map of batch {maps[0].depth.shape[0]} for "
                             f"{frame.shape[0]} frames (expected 1 or {frame.shape[0]})")
        if frame.gbuffer.position is None:
            raise ShapeError("PixelCorrectShadows.update: the G-buffer needs its 'position' layer")

    def _previous_maps(self, previous: Frame) -> tuple[ShadowMap, ...] | None:
        """The maps the previous frame was given (one, or a cube map's six faces), None if unknown."""
        return previous.memo(self._memo_key, lambda: None) if previous.known(self._memo_key) else None

    def _light_test(self, points: torch.Tensor, normals: torch.Tensor | None, hit: torch.Tensor,
                    maps: tuple[ShadowMap, ...], rows: torch.Tensor | None = None):
        """``(test, full, face)``: the :class:`ShadowTest` of one channel of the receivers ``points``
        ``(B, 3, H, W)`` (world), ``normals`` (or None) and ``hit`` ``(B, 1, H, W)`` bool (a frame's
        G-buffer, or the gathered rows of some of its pixels as ``(B, C, 1, N)``), the test of every
        map (``full``: ``L`` = 1 or 6 channels) and ``(B, 1, H, W)`` int64 the deciding face (None for
        one map). ``rows`` ``(B, N)`` int64: the test of the receivers at those flat pixel indices only, as
        ``(B, 1, 1, N)`` images (the inputs a frame's checked G-buffer).

        A cube map's channel is its deciding face's (:func:`point_light_visibility`'s rule), with the
        texel index of the faces laid side by side (:meth:`_samples`)."""
        s = self.settings
        if rows is None:
            full = shadow_test(points, maps if len(maps) > 1 else maps[0], s.bias, normals=normals, pcf=s.pcf, hit=hit)
        else:
            full = _test_maps(points, normals, hit, maps, s.bias, s.pcf, rows)
        if len(maps) == 1:
            return full, full, None
        face = _cube_face(points if rows is None else _rows(points, rows), maps)

        def pick(t):
            return torch.gather(t, 1, face)

        ws = maps[0].size[1]
        inside = pick(full.inside)
        tex = pick(full.texel)
        row = torch.div(tex, ws, rounding_mode="floor")
        texel = torch.where(inside, row * (len(maps) * (ws + CUBE_GAP)) + face * (ws + CUBE_GAP) + tex % ws,
                            torch.zeros((), dtype=tex.dtype, device=tex.device))
        offset = torch.gather(full.offset, 1, torch.cat((2 * face, 2 * face + 1), 1))
        test = ShadowTest(pick(full.visibility), offset, inside, texel, pick(full.bias), pick(full.footprint),
                          pick(full.depth), pick(full.facing))
        return test, full, face

    @staticmethod
    def _samples(maps: tuple[ShadowMap, ...]) -> _MapSamples:
        """The map samples of one map, or of a cube map's faces side by side (``CUBE_GAP`` columns of
        ``+inf`` after each face): rows of ``6 (Ws + CUBE_GAP)`` texels, the faces' common jitter."""
        m0 = maps[0]
        if len(maps) == 1:
            return _MapSamples(m0.depth.reshape(m0.depth.shape[0], -1), m0.size[1], m0.camera.jitter)
        wide = torch.cat([F.pad(m.depth, (0, CUBE_GAP), value=math.inf) for m in maps], -1)
        return _MapSamples(wide.reshape(wide.shape[0], -1), wide.shape[-1], m0.camera.jitter)

    def _map_changed(self, full: ShadowTest, face, maps, prev_maps) -> torch.Tensor:
        """``(B, 1, H, W)`` bool, :func:`map_changed` of the deciding map (everywhere inside for another light)."""
        s = self.settings
        kw = dict(tolerance=s.bias.constant, dilate=1 + (s.pcf + 1) // 2)
        if face is None:
            if len(prev_maps) != 1:
                return full.inside.clone()
            return map_changed(full, maps[0], prev_maps[0], **kw)
        inside = torch.gather(full.inside, 1, face)
        if len(prev_maps) != len(maps):
            return inside
        changed = torch.zeros_like(inside)
        for light, (m, pm) in enumerate(zip(maps, prev_maps)):
            changed |= map_changed(full, m, pm, light=light, **kw) & (face == light)
        return changed

    def _moved(self, frame: Frame, previous: Frame, taps, test: ShadowTest, full: ShadowTest, face,
               maps: tuple[ShadowMap, ...]) -> torch.Tensor:
        """Pixels whose history a moving occluder or receiver made stale (class notes, step 3)."""
        s = self.settings
        changed = torch.zeros_like(frame.gbuffer.hit)
        prev_maps = self._previous_maps(previous)
        if prev_maps is not None:
            changed = self._map_changed(full, face, maps, prev_maps)
        prev_pos = previous.gbuffer.position
        if prev_pos is not None and tuple(prev_pos.shape[-2:]) == tuple(taps.source_size):
            pos = frame.gbuffer.position
            was = fetch(prev_pos.to(pos.dtype), taps)
            step = pos - was
            dist2 = step[:, 0:1] * step[:, 0:1] + step[:, 1:2] * step[:, 1:2] + step[:, 2:3] * step[:, 2:3]
            moved = dist2 > (s.receiver_motion * test.footprint) ** 2
            changed = changed | (moved & taps.valid)
        return changed

    def _step(self, frame: Frame, previous: Frame | None, shadow_map) -> torch.Tensor:
        s = self.settings
        gb = frame.gbuffer
        maps = (shadow_map,) if isinstance(shadow_map, ShadowMap) else tuple(shadow_map)
        self.reused = 0
        settle = s.update == "nearest" and s.settle
        if settle and self._may_skip(frame, previous, maps):
            return self._step_settled(frame, maps)
        test, full, face = self._light_test(gb.position, _normals(gb), gb.hit, maps)
        dtype = self.dtype or test.visibility.dtype
        device = self.device or test.visibility.device
        vis = test.visibility.to(dtype=dtype, device=device)
        nearest = s.update == "nearest"
        if nearest:  # the selection needs no exponent (conf is monotone in the distance for every m > 0)
            k = m = conf = None
        else:
            k = self.motion_factor(gb)
            m = float(s.exponent_moving) + (float(s.exponent_still) - float(s.exponent_moving)) * k
            m_px = m.to(dtype=dtype, device=device).view(-1, 1, 1, 1)
            # the offset is 0 where the map decides nothing, so conf = 1 there: the test is exact
            conf = confidence(test.offset.to(dtype=dtype, device=device), m_px)
        changed = torch.zeros_like(gb.hit, device=device)
        weight = conf
        sample = None
        if previous is not None and self.shadow is not None:
            taps = frame.taps(s.reproject)
            valid = taps.valid.to(device)
            # the least weight of the current test that keeps the resampling blur within tolerance (a static
            # frame's identity taps resample nothing)
            blur = None if nearest or taps.identity or gb.motion is None else \
                alpha_blur_bound(gb.motion, float(s.blur_tolerance)).to(dtype=dtype, device=device)
            # a frame marked static (nothing but the camera moved) has no moving occluders or receivers
            if s.invalidate_moving and frame.scene_static is not True:
                changed = self._moved(frame, previous, taps, test, full, face, maps).to(device)
                valid = valid & ~changed
            if s.update == "nearest":
                prev_maps = self._previous_maps(previous)
                if prev_maps is None or len(prev_maps) != len(maps) \
                        or not all(a.same_view(b) for a, b in zip(prev_maps, maps)) or self.sample is None \
                        or tuple(self.sample.shape[-2:]) != tuple(taps.source_size):
                    valid = torch.zeros_like(valid)  # the stored samples are coordinates of another light view
                out, sample, dist, kept = self._nearest(test, self._samples(maps), vis, taps, valid, state=settle)
            elif s.update == "ema":
                out = ema(fetch(self.shadow, taps), vis, conf if blur is None else torch.maximum(conf, blur), valid)
            else:
                w_old = fetch(self.weight, taps) * k.to(dtype=dtype, device=device).view(-1, 1, 1, 1)
                w_old = torch.where(valid, w_old, torch.zeros((), dtype=dtype, device=device))
                weight = w_old + conf
                # the share of the new test (0 when W and conf are both 0: the history stays), at least
                # the blur bound
                share = conf / weight.clamp_min(torch.finfo(dtype).tiny)
                if blur is not None:
                    share = torch.maximum(share, blur)
                out = ema(fetch(self.shadow, taps), vis, share, valid)
        else:
            valid = torch.zeros_like(gb.hit, device=device)
            out = vis
            if s.update == "nearest":
                out, sample, dist, kept = self._nearest(test, self._samples(maps), vis, None, valid, state=settle)
        if not s.reproject.background:  # else background pixels miss and hold their test, 0
            out = torch.where(gb.hit.to(device), out, torch.zeros((), dtype=dtype, device=device))
        frame.remember(self._memo_key, maps)
        self.shadow, self.test, self.exponent, self.changed, self.valid = out, test, m, changed, valid
        self.weight = weight if s.update == "weighted" else None
        self.sample = sample if s.update == "nearest" else None
        if settle:
            # a frame that may not skip starts every agreement streak afresh (the pixel's receiver, the light
            # view or the history may have changed); a near kept sample settles its pixel at once
            self.distance, self.kept = dist, kept
            self.agree = torch.zeros(out.shape, dtype=torch.uint8, device=out.device)
            hit = gb.hit.to(out.device)
            self._edge_free = _uniform(out, hit)
            self.settled = self._settled(hit, dist, kept, self.agree, self._edge_free)
        else:
            self.distance = self.kept = self.agree = self.settled = self._edge_free = None
        self.tested = None
        return out

    # ------------------------------------------------------------------ settled pixels (class notes)
    def _may_skip(self, frame: Frame, previous: Frame | None, maps: tuple[ShadowMap, ...]) -> bool:
        """Whether this frame may keep settled pixels untested: nothing moved (``frame.scene_static`` True,
        identity taps, the G-buffer's ``hit`` and ``position`` equal to the previous frame's), the light view
        is the previous frame's and the settled state is this history's."""
        if previous is None or self.shadow is None or self.settled is None or frame.scene_static is not True:
            return False
        prev_maps = self._previous_maps(previous)
        if prev_maps is None or len(prev_maps) != len(maps) or not all(a.same_view(b) for a, b in zip(prev_maps, maps)):
            return False
        taps = frame.taps(self.settings.reproject)
        if not (bool(taps.own_pixel) and tuple(self.sample.shape[-2:]) == tuple(taps.source_size)
                and tuple(self.shadow.shape) == (*frame.shape[:1], 1, *frame.shape[1:])):
            return False
        if taps.still:
            # a still camera whose jitter changed sees other receiver points of each pixel: a settled pixel (its
            # last settle_frames tests, at other points of the pixel, agreed, and no edge of the output is near)
            # keeps its output for them too (settle_jitter); the distance rule measures from a receiver that
            # moved, so it must be off
            return self.settings.settle_jitter and float(self.settings.settle_distance) == 0.0
        # identity taps (no jitter change): the receivers are the previous frame's, unless the static test was
        # fooled (a still motion recording a surface that changed)
        gb, pg = frame.gbuffer, previous.gbuffer
        return pg.position is not None and _equal(gb.hit, pg.hit) and _equal(gb.position, pg.position)

    def _settled(self, hit: torch.Tensor, dist: torch.Tensor, kept: torch.Tensor, agree: torch.Tensor,
                 edge_free: torch.Tensor) -> torch.Tensor:
        """Bool, the inputs' shape (``(B, 1, H, W)`` or rows of pixels): background, a kept sample within
        ``settle_distance``, or ``settle_frames`` agreeing tests away from an edge of the output
        (``edge_free``: :func:`_uniform` of the output)."""
        s = self.settings
        settled = ~hit | (kept & (dist < float(s.settle_distance)))
        if s.settle_frames > 0:
            settled |= (agree >= s.settle_frames) & edge_free
        return settled

    def _update_settled(self, hit: torch.Tensor, lin: torch.Tensor, changed: torch.Tensor) -> None:
        """The settled state after a settled frame changed the pixels of flat indices ``lin`` (into
        ``(B * H * W)``; their ``agree``, ``distance``, ``kept`` and output), ``changed`` (flat indices too)
        those whose output changed: the edge guard of their 3x3 neighbours is evaluated again (where
        nothing changed it stays), then the rules at every pixel either touched (the same result as
        evaluating every pixel, at the cost of a few)."""
        b, _, h, w = hit.shape
        flat = [x.reshape(-1) for x in (hit, self.distance, self.kept, self.agree, self._edge_free, self.settled)]
        if changed.numel():
            near = _neighbours(changed, h, w).reshape(-1)
            near = torch.unique(near[near >= 0])
            flat[4][near] = _uniform_at(self.shadow.reshape(-1), flat[0], near, h, w)
            lin = torch.cat((lin, near))
        flat[5][lin] = self._settled(*(x[lin] for x in flat[:5]))

    def _step_settled(self, frame: Frame, maps: tuple[ShadowMap, ...]) -> torch.Tensor:
        """A static frame: test the unsettled and the refreshed hit pixels only, their rows gathered into
        ``(B, C, 1, N)`` images (``N`` the most of any batch element; shorter rows repeat their first
        pixel), and keep every other pixel's output and state. On the CPU the choice of the pixels and the
        state after the test are compiled (``kernels.shadow_settle_rows`` / ``shadow_settle_update``: the
        same results as the torch code here)."""
        s = self.settings
        gb = frame.gbuffer
        b, h, w = frame.shape
        device = self.shadow.device
        hit = gb.hit.to(device)
        taps = frame.taps(s.reproject)
        native = self.shadow.dtype in (torch.float32, torch.float64) and \
            kernels.usable(self.shadow, self.sample, self.distance) and not self.shadow.requires_grad
        if taps.still:
            # the jitter moved the silhouettes: a pixel that hits now and missed the history (it showed background)
            # is tested, and one that turned background shows 0 and stays settled (as background is)
            self.settled = self.settled & (taps.valid.to(device) | ~hit)
            self.shadow = torch.where(hit, self.shadow, torch.zeros((), dtype=self.shadow.dtype, device=device))
        if native:
            hit, settled = hit.contiguous(), self.settled.contiguous()
            phase, period = refresh_phase(h, w, s.refresh_fraction, device)
            todo = torch.empty_like(hit)
            if self._rows_buffer is None or self._rows_buffer.shape != (b, h * w):
                self._rows_buffer = torch.empty(b, h * w, dtype=torch.int64)  # kept: a fresh one faults its pages in
            flat = self._rows_buffer
            counts_t, hits_t = torch.empty(b, dtype=torch.int64), torch.empty(b, dtype=torch.int64)
            kernels.shadow_settle_rows(hit, settled, phase, (-int(frame.index)) % period, todo, flat, counts_t, hits_t)
            counts = counts_t.tolist()
            found = [flat[bi, :c] for bi, c in enumerate(counts)]
            self.reused = int(sum(hits_t.tolist())) - sum(counts)
        else:
            todo = hit & (~self.settled | refresh_mask((b, h, w), frame.index, s.refresh_fraction, device))
            flat = todo.reshape(b, -1)
            found = [flat[bi].nonzero()[:, 0] for bi in range(b)]  # per batch element, in raster order
            counts = [int(r.numel()) for r in found]
            self.reused = int(hit.sum()) - sum(counts)
        n = max(counts)
        self.tested = todo
        frame.remember(self._memo_key, maps)
        self.changed = torch.zeros_like(hit)
        self.valid = taps.valid.to(device)
        self.exponent = self.weight = None
        if n == 0:
            self.test = None
            return self.shadow
        # per batch element its tested pixels, padded with its first (or pixel 0: its output and state are then
        # written back unchanged)
        if b == 1:
            index = found[0][None]
        else:
            index = torch.zeros(b, n, dtype=torch.int64, device=device)
            for bi, rows in enumerate(found):
                if rows.numel():
                    index[bi, :rows.numel()] = rows
                    index[bi, rows.numel():] = rows[0]
        test, _, _ = self._light_test(gb.position, _normals(gb), gb.hit, maps, rows=index)
        dtype = self.shadow.dtype
        vis = test.visibility.to(dtype=dtype, device=device)
        out, sample, dist, kept = self._nearest(test, self._samples(maps), vis, taps, self.valid, self.sample,
                                                state=True, rows=index)
        # the history's own buffers change in place; the output is a new tensor (the caller may hold the last)
        self.shadow = self.shadow.clone(memory_format=torch.contiguous_format)
        self.test = test
        if native and all(t.is_contiguous() for t in (self.sample, self.distance, self.kept, self.agree,
                                                        self._edge_free, self.settled)) \
                and all(t.dtype == dtype for t in (out, sample, dist)):
            kernels.shadow_settle_update(index.contiguous(), counts_t, out.contiguous(), vis.contiguous(),
                                         sample.contiguous(), dist.contiguous(), kept.contiguous(), self.shadow,
                                         self.sample, self.distance, self.kept, self.agree, hit, self._edge_free,
                                         self.settled, float(s.settle_distance), int(s.settle_frames))
            return self.shadow
        some = torch.tensor(counts, device=device).view(b, 1, 1, 1) > 0

        def rows_of(x: torch.Tensor | None) -> torch.Tensor | None:
            return _rows(x, index)

        prev_out = rows_of(self.shadow)
        agree = rows_of(self.agree)
        same = (out == vis) & (out == prev_out)
        agree = torch.where(same, agree.clamp_max(254) + 1, torch.zeros((), dtype=agree.dtype, device=device))
        if not all_true(some):  # a batch element with nothing to test: write its pixel 0 back unchanged
            out, sample, dist, kept, agree = (
                torch.where(some, new, rows_of(old)) for new, old in
                ((out, self.shadow), (sample, self.sample), (dist, self.distance), (kept, self.kept),
                 (agree, self.agree)))

        def scatter(full: torch.Tensor, part: torch.Tensor) -> None:
            c = full.shape[1]
            full.view(b, c, -1).scatter_(2, index[:, None].expand(b, c, n), part.reshape(b, c, n).to(full.dtype))

        for full, part in ((self.shadow, out), (self.sample, sample), (self.distance, dist), (self.kept, kept),
                           (self.agree, agree)):
            scatter(full, part)
        offset = torch.arange(b, device=device).view(b, 1, 1, 1) * (h * w)
        lin = (index.view(b, 1, 1, n) + offset).reshape(-1)
        self._update_settled(hit, lin, lin[(out != prev_out).reshape(-1)])
        return self.shadow

    def _nearest(self, test: ShadowTest, samples: _MapSamples, vis: torch.Tensor, taps, valid: torch.Tensor,
                 hist: torch.Tensor | None = None, state: bool = False, rows: torch.Tensor | None = None):
        """``update="nearest"``: ``(out (B, 1, H, W), sample (B, 3, H, W), dist, kept)`` (class notes).

        ``sample`` holds per pixel the map sample that decided it: its unjittered map coordinate
        ``(x, y)`` (texels of the fixed light view) and its depth (light-view z, world units). Every
        stored value is a real sample of some map (where the map decided nothing: the sample of
        texel 0, which no pixel selects, as it is not nearer than the pixel's own). ``taps`` None (or
        ``valid`` all False): the current samples alone. ``hist``: the stored samples the taps read
        (default :attr:`sample`; the gathered rows of the tested pixels on a settled frame). With
        ``state``: ``dist`` ``(B, 1, H, W)`` the max-norm distance, texels, of ``sample`` from the
        pixel's own map coordinate (this frame's offset where the history did not decide) and
        ``kept`` ``(B, 1, H, W)`` bool, where the history's sample decided; else both None. ``rows`` ``(B, N)``
        int64 (identity taps; ``test`` and ``vis`` ``(B, C, 1, N)``): the pixels' flat indices into the full
        ``valid`` and ``hist``, which are read there."""
        dtype, device = vis.dtype, vis.device
        sdt = torch.promote_types(dtype, torch.float32)  # map coordinates up to thousands of texels
        ws = samples.width
        # gathered rows read the full valid plane: no pass over it (where no pixel is valid none uses history, the
        # same result)
        history = taps is not None and (rows is not None or any_true(valid))
        hist = self.sample if hist is None else hist
        if self._native_nearest(test, samples, vis, taps if history else None, hist):
            return self._nearest_native(test, samples, vis, taps if history else None, valid, hist, state, rows)
        if rows is not None:
            valid, hist = _rows(valid, rows), _rows(hist, rows)
        tex = test.texel[:, :1].to(device)
        jit = samples.jitter.to(device=device, dtype=sdt).view(-1, 2, 1, 1) + 0.5
        flat = samples.depth.to(device=device, dtype=sdt)
        # this frame's samples: texel centre + the map's jitter, and the texel's depth
        current = torch.cat((tex % ws, torch.div(tex, ws, rounding_mode="floor")), 1).to(sdt)
        current = torch.cat((current + jit, _gather(flat, tex[:, 0])[:, None]), 1)
        off = test.offset[:, :2].to(device=device, dtype=sdt)
        d_cur = torch.maximum(off[:, 0:1].abs(), off[:, 1:2].abs())
        if not history:
            return vis, current, d_cur.to(dtype) if state else None, torch.zeros_like(vis, dtype=torch.bool) \
                if state else None
        hist = hist.to(device=device, dtype=sdt)
        b, _, h, w = vis.shape
        if taps.own_pixel:  # (a still pair's taps: each pixel's own, the largest weight first)
            best = hist
        else:
            # the validated tap of largest bilinear weight: the previous pixel nearest to pi(p) (a chain of
            # wheres: argmax over the 4 taps' channel is many times slower on CPU)
            wt, index = taps.weight, taps.index
            top, idx = wt[:, 0:1], index[:, 0:1]
            for i in range(1, wt.shape[1]):
                better = wt[:, i:i + 1] > top
                top = torch.where(better, wt[:, i:i + 1], top)
                idx = torch.where(better, index[:, i:i + 1], idx)
            idx = idx.to(device).reshape(b, 1, -1).expand(b, 3, -1)
            best = torch.gather(hist.reshape(b, 3, -1), 2, idx).reshape(b, 3, h, w)
        # max-norm distances, texels (conf is monotone in them): the stored sample's from q = current + off
        near = (best[:, :2] - current[:, :2] - off).abs_()
        d_best = torch.maximum(near[:, 0:1], near[:, 1:2])
        closer = d_best < d_cur
        facing = test.facing[:, :1].to(device) if test.facing is not None else test.inside[:, :1].to(device)
        use = closer & facing & valid & test.inside[:, :1].to(device)
        dist = torch.where(use, d_best, d_cur).to(dtype) if state else None
        # the slope term of the bias scales with the sample's reach (on a plane the depth changes by at most
        # reach * footprint * tan(theta) between the point and the sample; the reach is at most sqrt(2) d_best,
        # and the test's is sqrt(2) / 2); the constant term stays
        const = float(self.settings.bias.constant) * test.footprint[:, :1].to(device=device, dtype=sdt)
        slope = (test.bias[:, :1].to(device=device, dtype=sdt) - const).mul_(d_best.mul_(2.0).clamp_max_(1.0))
        recv = test.depth[:, :1].to(device=device, dtype=sdt) - const - slope
        lit = (recv <= best[:, 2:3]).to(dtype)
        return torch.where(use, lit, vis), torch.where(use, best, current), dist, use if state else None

    def _native_nearest(self, test: ShadowTest, samples: _MapSamples, vis: torch.Tensor, taps, hist) -> bool:
        """True when :meth:`_nearest` may run as the compiled kernel: every tensor it reads on the CPU,
        without gradient, of the output's float32 / float64 dtype (else the torch code, its reference)."""
        dtype = vis.dtype
        if dtype not in (torch.float32, torch.float64) or test.offset.dtype != dtype:
            return False
        if taps is not None and (hist.dtype != dtype or (not taps.identity and taps.weight.dtype != dtype)):
            return False
        return kernels.usable(vis, test.offset, samples.depth, None if taps is None else hist,
                              None if taps is None or taps.identity else taps.weight)

    def _nearest_native(self, test: ShadowTest, samples: _MapSamples, vis: torch.Tensor, taps, valid: torch.Tensor,
                        hist: torch.Tensor, state: bool, rows: torch.Tensor | None = None):
        """:meth:`_nearest` by ``tctorch.core.kernels.shadow_nearest`` (the same bits, one pass)."""
        dtype = vis.dtype
        b, _, h, w = vis.shape
        jit = (samples.jitter.to(dtype=dtype) + 0.5).reshape(-1, 2).contiguous()
        flat = samples.depth.to(dtype).contiguous()
        facing = test.facing if test.facing is not None else test.inside
        identity = taps is not None and taps.own_pixel  # each pixel reads itself
        hist = None if taps is None else hist.contiguous()
        index = None if taps is None or identity else taps.index.contiguous()
        weight = None if taps is None or identity else taps.weight.contiguous()
        out = torch.empty_like(vis, memory_format=torch.contiguous_format)
        sample = torch.empty(b, 3, h, w, dtype=dtype)
        dist = torch.empty(b, 1, h, w, dtype=dtype) if state else None
        kept = torch.empty(b, 1, h, w, dtype=torch.bool) if state else None
        kernels.shadow_nearest(test.texel[:, :1].contiguous(), test.offset[:, :2].contiguous(),
                               test.inside[:, :1].contiguous(), facing[:, :1].contiguous(), valid.contiguous(),
                               test.bias[:, :1].contiguous(), test.footprint[:, :1].contiguous(),
                               test.depth[:, :1].contiguous(), vis.contiguous(), flat, samples.width, jit, hist,
                               index, weight, identity, float(self.settings.bias.constant), out, sample, dist, kept,
                               None if rows is None or taps is None else rows.contiguous())
        return out, sample, dist, kept

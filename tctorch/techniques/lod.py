"""Discrete LOD blending with visibility textures, the two LODs rendered in alternate frames.

Scherzer & Wimmer, "Frame Sequential Interpolation for Discrete Level-of-Detail Rendering"
(EGSR 2008). Popping at a level-of-detail switch is temporal aliasing; here the switch from
level ``k`` (finer) to ``k + 1`` (coarser) of an object is a transition over a parameter
``t`` in [0, 1] in which each level draws a fraction of its fragments, chosen by a visibility
texture compared with a threshold:

* **Selection** (:func:`select_lod`): by the object's projected size, with a transition band
  around each switch size (in log size); ``t`` is the position in the band.
* **Mapping** (:func:`transition_visibility`): ``coarse = clamp(2 t, 0, 1)``, ``fine = clamp(2 (1 - t),
  0, 1)``: over ``t`` in [0, 1/2] the coarser level fades in while the finer is complete; at 1/2
  both are complete; over [1/2, 1] the finer fades out. Walked backwards (the object growing on
  screen), the finer level fades in first and the coarser fades out: the incoming level always
  comes in before the outgoing one leaves, so no pixel of the object is ever uncovered.
* **Visibility texture** (:class:`VisibilityTexture`): a value in [0, 1) per fragment from its
  object-space position ``p`` through the lecture's mapping ``(u, v) = (p.x + p.z, p.y + p.z)``;
  the default is a tiled texture of a random permutation of the stratified values
  ``(i + 1/2) / n^2`` (every tile holds each fraction exactly), any function of ``(u, v)`` can
  replace it. The threshold test (:func:`visible`) keeps a fragment where ``value < threshold``;
  the coarser level keeps ``value < coarse``, the finer ``value >= 1 - fine`` (:func:`lod_keep`),
  so a texel's coarse fragment appears at ``t = value / 2`` and its fine one leaves at
  ``t = (1 + value) / 2``.
* **Combination** (:func:`dissolve_combine`): per pixel the kept fragment of the two level buffers,
  by depth: the fine one where it lies in front of the coarse surface (nearer by more than
  :data:`SAME_SURFACE` of its depth), else the coarse one. Two levels of one surface differ by a
  decimation error; a strict "nearer wins" would pick between them by that error's sign, a noise
  that reprojection cannot reproduce. So over the first half of a transition the coarse texels
  appear one by one where the surfaces agree, and over the second half the fine level's fragments
  in front of the coarse surface (and its silhouette beyond it) dissolve.
* **Alternate frames** (:class:`AlternateFrameDissolve`): each frame renders ONE of the two buffers
  (fine in even frames, coarse in odd ones, :meth:`AlternateFrameDissolve.side_for`); the other
  comes from the previous frame by reverse reprojection through the frame's shared taps, and the
  combination pass merges them. The transition costs one render plus the combination pass.

Baselines: the hard switch (:func:`hard_levels`: the coarser level from ``t >= 1/2``), the two
levels rendered every frame with the same dissolve (:func:`dissolve_combine` on two fresh
buffers), and alpha blending (:func:`alpha_blend`).

Layers read from a level buffer's G-buffer: ``object_id`` ``(B, 1, H, W)`` int (``-1``
background), ``object_coordinates`` ``(B, 3, H, W)`` float (object units, rest frame),
``depth`` ``(B, 1, H, W)`` (view z, world units, ``+inf`` background); the alternate-frame scheme
also ``motion`` and ``prev_depth`` (the reprojection).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from tctorch.core import kernels
from tctorch.core.cache import frame_slope_map, kernel_layers
from tctorch.core.checks import (
    all_true,
    check_dtype,
    check_finite_sample,
    check_float,
    check_int,
    check_range,
    check_shape,
)
from tctorch.core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from tctorch.core.frame import Frame, TemporalTechnique
from tctorch.core.reproject import ReprojectSettings, fetch, geometry_dtype, reprojection_taps, taps_kind

__all__ = ["DEFAULT_TEXELS_PER_UNIT", "DEFAULT_TEXTURE_SIZE", "DEFAULT_BAND", "SAME_SURFACE", "FAR_DEPTH", "FINE",
           "COARSE", "LOD_DEPTH_TOLERANCE", "LOD_TAPS", "SILHOUETTE_TAPS",
           "VisibilityTexture", "visible", "transition_visibility", "lod_keep", "select_lod", "hard_levels",
           "dissolve_combine", "alpha_blend", "AlternateFrameDissolveSettings", "AlternateFrameDissolve"]

DEFAULT_TEXELS_PER_UNIT = 24.0  # visibility texels per object unit along u and v: a few pixels per texel
#                                 at the sizes where the built-in scenes switch (fine enough to read as a
#                                 dissolve, coarse enough that a texel is not sub-pixel noise)
DEFAULT_TEXTURE_SIZE = 64  # texels per tile side: 4096 stratified values, kept fraction exact to 1/4096 per tile
DEFAULT_BAND = 0.35  # transition band: relative half-width in size, [s / 1.35, s * 1.35] around each switch size
SAME_SURFACE = 0.01  # relative depth within which two levels' fragments are one surface (decimation moves
#                      it by less): the coarse one shows, so the choice never hangs on the levels' tiny offsets
FAR_DEPTH = 1e30  # the history's stand-in for a background depth (+inf): finite through the bilinear fetch
FINE, COARSE = 0, 1  # the two level buffers of a transition: level k and level k + 1
LOD_DEPTH_TOLERANCE = 0.05  # relative depth: two levels of one surface differ by their decimation error (a few
#                             % of the depth at the switch sizes); a disoccluded surface lies farther
# the alternate-frame scheme's taps: the previous buffer holds the OTHER level, so its normals differ by design
# (no normal test) and its depth by the decimation error; bilinear, for the colour (a nearest fetch is off by up
# to half a pixel, a larger error on detailed shading than the blur); a texel's visibility value, the depth and
# the object id are read at the tap of largest weight (blended, a value would mix two texels at every border)
LOD_TAPS = ReprojectSettings(normal=False, depth_tolerance=LOD_DEPTH_TOLERANCE)
# the fallback taps of the alternate-frame scheme where the core's validated bilinear taps miss: the nearest
# texel wherever it lands (its fragment then competes by depth, the combination's own test)
SILHOUETTE_TAPS = ReprojectSettings(filter="nearest", depth=False, normal=False, object_id=False, background=False)


# ------------------------------------------------------------------------------- visibility texture
class VisibilityTexture:
    """Per-fragment values in [0, 1) from object-space positions (module notes).

    Args:
        texels_per_unit: texture coordinates per object unit (``> 0``).
        size: texels per side of the default tile (``>= 1``).
        seed: seed of the default tile's permutation.
        noise: optional function ``(B, 2, H, W)`` float texture coordinates ``(u, v)`` (already
            scaled by ``texels_per_unit``) -> ``(B, 1, H, W)`` float in [0, 1); replaces the tile.
    """

    def __init__(self, texels_per_unit: float = DEFAULT_TEXELS_PER_UNIT, size: int = DEFAULT_TEXTURE_SIZE,
                 seed: int = 0, noise: Callable[[torch.Tensor], torch.Tensor] | None = None):
        self.texels_per_unit = check_range(texels_per_unit, "texels_per_unit", 0.0, lo_open=True)
        self.size = check_int(size, "size", 1)
        self.seed = check_int(seed, "seed")
        if noise is not None and not callable(noise):
            raise SettingsError(f"noise: expected None or a callable (u, v) -> values, got {type(noise).__name__}")
        self.noise = noise
        g = torch.Generator().manual_seed(self.seed)
        n = self.size * self.size
        # a permutation of the stratified values: every tile keeps exactly round(threshold * n) texels
        self.tile = ((torch.randperm(n, generator=g).to(torch.float64) + 0.5) / n).reshape(self.size, self.size)

    @staticmethod
    def coordinates(object_coordinates: torch.Tensor) -> torch.Tensor:
        """The lecture's mapping: ``(B, 3, H, W)`` object-space ``p`` -> ``(B, 2, H, W)`` ``(p.x + p.z, p.y + p.z)``."""
        check_shape(object_coordinates, ["B", 3, "H", "W"], "object_coordinates")
        p = object_coordinates
        return torch.cat([p[:, 0:1] + p[:, 2:3], p[:, 1:2] + p[:, 2:3]], 1)

    def __call__(self, object_coordinates: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` float object coordinates -> ``(B, 1, H, W)`` values in [0, 1), their dtype.

        Non-finite coordinates (never a hit's) give some value in [0, 1). A ``noise`` returning values
        outside [0, 1) (or NaN) raises :class:`SettingsError`.
        """
        check_float(object_coordinates, "object_coordinates")
        check_shape(object_coordinates, ["B", 3, "H", "W"], "object_coordinates")
        p = object_coordinates.to(torch.promote_types(object_coordinates.dtype, torch.float32))
        f = self.texels_per_unit
        if self.noise is not None:
            uv = torch.nan_to_num(self.coordinates(p), nan=0.0, posinf=0.0, neginf=0.0) * f
            out = self.noise(uv)
            check_shape(out, [uv.shape[0], 1, uv.shape[2], uv.shape[3]], "noise(uv)")
            if out.numel():
                lo, hi = torch.aminmax(out)
                if not (float(lo) >= 0.0 and float(hi) < 1.0):  # NaN fails too
                    raise SettingsError(f"noise(uv): expected values in [0, 1), got [{float(lo)}, {float(hi)}]")
            return out.to(object_coordinates.dtype)
        z = p[:, 2:3]
        # texel (column, row) = floor((p.x + p.z, p.y + p.z) * f) mod size, row-major in the tile; a
        # non-finite coordinate lands on some texel (its int conversion is arbitrary, the mod keeps it in range)
        col = torch.floor((p[:, 0:1] + z) * f).remainder_(self.size)
        row = torch.floor((p[:, 1:2] + z) * f).remainder_(self.size)
        flat = torch.nan_to_num_(row.mul_(self.size).add_(col), nan=0.0).to(torch.int64)
        tile = self.tile.to(device=p.device, dtype=object_coordinates.dtype).flatten()
        return torch.take(tile, flat)


def visible(values: torch.Tensor, threshold) -> torch.Tensor:
    """The threshold test: ``values < threshold`` (bool, broadcast shape).

    ``values``: float in [0, 1); ``threshold``: float or tensor in [0, 1]: 0 keeps nothing, 1 keeps all.
    """
    return values < threshold


def _check_t(t: torch.Tensor, name: str = "transition") -> torch.Tensor:
    check_float(t, name)
    if t.numel() and not bool(torch.isfinite(t).all()):
        raise NonFiniteError(f"{name}: expected finite values in [0, 1], got NaN/Inf")
    if t.numel() and (float(t.min()) < 0.0 or float(t.max()) > 1.0):
        raise SettingsError(f"{name}: expected values in [0, 1], got [{float(t.min())}, {float(t.max())}]")
    return t


def transition_visibility(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(fine, coarse)`` visible fractions of a transition at ``t`` (float tensor in [0, 1], any shape).

    ``coarse = clamp(2 t, 0, 1)`` (fades in over the first half), ``fine = clamp(2 - 2 t, 0, 1)``
    (fades out over the second). NaN or values outside [0, 1] raise.
    """
    _check_t(t)
    return _visibility(t)


def _visibility(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`transition_visibility` without the checks (``t`` already validated)."""
    return (2.0 - 2.0 * t).clamp(0.0, 1.0), (2.0 * t).clamp(0.0, 1.0)


def _per_pixel_t(object_id: torch.Tensor, transition: torch.Tensor) -> torch.Tensor:
    """``(B, 1, H, W)`` t of each pixel's object (0 at background and at ids past the table)."""
    b = object_id.shape[0]
    t = transition if transition.dim() == 2 else transition.expand(b, -1)
    ids = object_id.to(torch.int64)
    table = torch.cat([t, torch.zeros(t.shape[0], 1, dtype=t.dtype, device=t.device)], 1)
    n = t.shape[1]
    ids = torch.where((ids >= 0) & (ids < n), ids, torch.full_like(ids, n))
    return torch.gather(table, 1, ids.reshape(b, -1)).reshape(object_id.shape)


def _check_transition(transition: torch.Tensor, b: int) -> torch.Tensor:
    if not isinstance(transition, torch.Tensor):
        raise DTypeError(f"transition: expected a (B, O) or (O,) float tensor, got {type(transition).__name__}")
    if transition.dim() == 1:
        transition = transition[None]
    check_shape(transition, ["*", "O"], "transition")
    if transition.shape[0] not in (1, b):
        raise ShapeError(f"transition: expected batch 1 or {b}, got {tuple(transition.shape)}")
    return _check_t(transition)


def lod_keep(values: torch.Tensor, object_id: torch.Tensor, transition: torch.Tensor, side: int) -> torch.Tensor:
    """Which fragments of one level buffer are drawn.

    Args:
        values: ``(B, 1, H, W)`` float visibility values in [0, 1) (:class:`VisibilityTexture`).
        object_id: ``(B, 1, H, W)`` int object of each pixel (``-1`` background).
        transition: ``(B, O)`` or ``(O,)`` float t of each object in [0, 1] (0: not in transition; then
            the fine buffer keeps all of it and the coarse buffer none). NaN / out of range raise.
        side: :data:`FINE` (level k: keeps ``values >= 1 - fine(t)``) or :data:`COARSE` (level k + 1:
            ``values < coarse(t)``).
    Returns:
        ``(B, 1, H, W)`` bool; True at background pixels and at ids without an entry in ``transition``.
    """
    if side not in (FINE, COARSE):
        raise SettingsError(f"side: expected FINE (0) or COARSE (1), got {side!r}")
    check_dtype(object_id, [torch.int32, torch.int64], "object_id")
    d = check_shape(object_id, ["B", 1, "H", "W"], "object_id")
    check_shape(values, [d["B"], 1, d["H"], d["W"]], "values")
    transition = _check_transition(transition, d["B"]).to(values.dtype)
    return _keep(values, side, _table_index(object_id, transition.shape[1]), _side_table(transition, side))


def _table_index(object_id: torch.Tensor, n: int) -> torch.Tensor:
    """``(B, H*W)`` int64 index of each pixel into a per-object table ``[free, object 0 .. n-1, free]``
    (background and ids without an entry are free)."""
    return (object_id.reshape(object_id.shape[0], -1).clamp(-1, n) + 1).to(torch.int64)


def _side_table(transition: torch.Tensor, side: int) -> torch.Tensor:
    """``(B, O + 2)`` bound of each object's threshold test on ``side`` (:func:`_keep`), free entries keeping all."""
    t = transition if transition.dim() == 2 else transition[None]
    fine, coarse = _visibility(t)
    bound = 1.0 - fine if side == FINE else coarse
    free = torch.full_like(t[:, :1], 0.0 if side == FINE else 1.0)
    return torch.cat([free, bound, free], 1)


def _alternate_tables(transition: torch.Tensor, side: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The alternate-frame scheme's ``(this side's, the other side's)`` tables (:func:`_side_table`), except
    that an object not in transition (``t = 0``) and the free entries are this frame's fragment alone: the
    rendered buffer keeps all of it, the other buffer none. Both buffers hold such an object at its one
    level, so the fresh render shows (the dissolve's rule, coarse keeps none at ``t = 0``, would show last
    frame's fine buffer through the reprojection every other frame)."""
    t = transition if transition.dim() == 2 else transition[None]
    free = torch.ones_like(t[:, :1], dtype=torch.bool)
    still = torch.cat([free, t == 0, free], 1)
    inf = math.inf
    mine = torch.where(still, 0.0 if side == FINE else 1.0, _side_table(t, side))  # keeps every value in [0, 1)
    theirs = torch.where(still, inf if side == COARSE else -inf, _side_table(t, 1 - side))  # keeps none
    return mine, theirs


def _keep(values: torch.Tensor, side: int, index: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """The threshold test of one side, per pixel: fine keeps ``values >= 1 - fine(t)``, coarse
    ``values < coarse(t)`` (so a free pixel, bound 0 or 1, keeps every value in [0, 1))."""
    b = values.shape[0]
    bound = torch.gather(table.expand(b, -1), 1, index).view(values.shape)
    return values >= bound if side == FINE else visible(values, bound)


# --------------------------------------------------------------------------------------- selection
def select_lod(size: torch.Tensor, switches, band: float = DEFAULT_BAND) -> tuple[torch.Tensor, torch.Tensor]:
    """Level and transition parameter from projected size.

    Args:
        size: ``(...)`` float projected size (e.g. bounding-sphere radius in pixels), ``> 0``; ``+inf``
            is the finest level.
        switches: the sizes at which level ``k`` gives way to ``k + 1``, strictly decreasing, ``> 0``
            (``L - 1`` of them for ``L`` levels; empty for an object with one level: level 0, t 0).
        band: relative half-width of each transition band, ``> 0``: the transition around switch
            ``s_k`` runs over sizes ``[s_k / (1 + band), s_k (1 + band)]``; neighbouring bands may not
            overlap (``s_k / s_{k+1} >= (1 + band)^2``).
    Returns:
        ``(level, t)``: ``level`` int64 (the finer level of the pair), ``t`` float in [0, 1) of
        ``size``'s dtype, ``t = (log(s_k (1 + band)) - log(size)) / (2 log(1 + band))`` inside a band,
        else 0 (the object shows ``level`` alone).
    """
    check_float(size, "size")
    if size.numel() and (bool(torch.isnan(size).any()) or float(size.min()) <= 0):
        raise SettingsError("size: expected projected sizes > 0 (NaN is no size)")
    sw = [check_range(s, f"switches[{i}]", 0.0, lo_open=True) for i, s in enumerate(switches)]
    h = math.log1p(check_range(band, "band", 0.0, lo_open=True))
    for i in range(len(sw) - 1):
        if math.log(sw[i]) - math.log(sw[i + 1]) < 2 * h * (1 - 1e-12):
            raise SettingsError(f"switches: bands overlap between {sw[i]} and {sw[i + 1]} with band {band} "
                                f"(need a ratio >= {math.exp(2 * h):.4g}) or switches not decreasing")
    x = torch.log(size.to(torch.float64))
    level = torch.zeros(size.shape, dtype=torch.int64, device=size.device)
    t = torch.zeros(size.shape, dtype=torch.float64, device=size.device)
    for k, s in enumerate(sw):
        top, bottom = math.log(s) + h, math.log(s) - h
        level = torch.where(x <= bottom, torch.full_like(level, k + 1), level)
        inside = (x > bottom) & (x < top)
        level = torch.where(inside, torch.full_like(level, k), level)
        t = torch.where(inside, (top - x) / (2 * h), t)
    return level, t.to(size.dtype)


def hard_levels(level: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The hard switch's level: ``level + 1`` where ``t >= 1/2`` (the band's middle: the switch size), else
    ``level``."""
    _check_t(t, "t")
    return level + (t >= 0.5).to(level.dtype)


# -------------------------------------------------------------------------------------- combination
def dissolve_combine(fine: torch.Tensor, fine_keep: torch.Tensor, fine_depth: torch.Tensor,
                     coarse: torch.Tensor, coarse_keep: torch.Tensor, coarse_depth: torch.Tensor) -> torch.Tensor:
    """The combination pass: per pixel the nearer of the kept fragments of the two buffers.

    Args:
        fine, coarse: ``(B, C, H, W)`` float shaded level buffers (any units).
        fine_keep, coarse_keep: ``(B, 1, H, W)`` bool (:func:`lod_keep`).
        fine_depth, coarse_depth: ``(B, 1, H, W)`` float depths compared with each other (the same
            space for both, e.g. view z; ``+inf`` background).
    Returns:
        ``(B, C, H, W)``: the kept fragment where one buffer keeps it; where both do, the fine one only
        if it is nearer by more than :data:`SAME_SURFACE` of its depth (in front of the coarse surface),
        else the coarse one (the two levels of one surface: module notes); the fine buffer where
        neither keeps its fragment (only two objects in transition overlapping can cause that).
    """
    d = check_shape(fine, ["B", "C", "H", "W"], "fine")
    check_shape(coarse, [d["B"], d["C"], d["H"], d["W"]], "coarse")
    for name, m in (("fine_keep", fine_keep), ("coarse_keep", coarse_keep)):
        check_dtype(m, [torch.bool], name)
        check_shape(m, [d["B"], 1, d["H"], d["W"]], name)
    for name, z in (("fine_depth", fine_depth), ("coarse_depth", coarse_depth)):
        check_shape(z, [d["B"], 1, d["H"], d["W"]], name)
    return torch.where(_coarse_wins(fine_keep, fine_depth, coarse_keep, coarse_depth), coarse, fine)


def _coarse_wins(fine_keep, fine_depth, coarse_keep, coarse_depth) -> torch.Tensor:
    """Where the combination shows the coarse fragment: kept, and the fine one dropped or not nearer by more
    than :data:`SAME_SURFACE` of its depth (module notes)."""
    return coarse_keep & (~fine_keep | (coarse_depth <= fine_depth * (1.0 + SAME_SURFACE)))


def alpha_blend(fine: torch.Tensor, fine_id: torch.Tensor, coarse: torch.Tensor, coarse_id: torch.Tensor,
                transition: torch.Tensor) -> torch.Tensor:
    """Alpha blending of the two levels: ``lerp(fine, coarse, t)`` with the ``t`` of the pixel's object.

    ``fine``, ``coarse``: ``(B, C, H, W)`` float buffers; ``fine_id``, ``coarse_id``: their ``(B, 1, H, W)``
    int object ids; ``transition``: ``(B, O)`` / ``(O,)`` t per object. The pixel's object is the
    fine buffer's, or the coarse buffer's where the fine one is background. Returns ``(B, C, H, W)``.
    """
    d = check_shape(fine, ["B", "C", "H", "W"], "fine")
    check_shape(coarse, [d["B"], d["C"], d["H"], d["W"]], "coarse")
    for name, m in (("fine_id", fine_id), ("coarse_id", coarse_id)):
        check_dtype(m, [torch.int32, torch.int64], name)
        check_shape(m, [d["B"], 1, d["H"], d["W"]], name)
    transition = _check_transition(transition, d["B"])
    ids = torch.where(fine_id >= 0, fine_id, coarse_id)
    return torch.lerp(fine, coarse, _per_pixel_t(ids, transition.to(fine.dtype)))


# ---------------------------------------------------------------------------------- alternate frames
def _fetch_other(buffer: torch.Tensor, taps, c: int) -> torch.Tensor:
    """The other level's fragments read through ``taps``: ``(B, c + 3, H, W)``, the colour (``c`` channels) as
    :func:`~tctorch.core.reproject.fetch` gives it, the visibility value, depth and object id at the tap of
    largest weight (the first of equal ones; a discrete value is never blended); 0 at misses."""
    if taps.identity or taps.index.shape[1] == 1:
        return fetch(buffer, taps)
    b = buffer.shape[0]
    h, w = taps.valid.shape[-2:]
    colour = fetch(buffer[:, :c], taps)
    q = torch.gather(taps.index, 1, taps.weight.argmax(1, keepdim=True)).reshape(b, 1, -1)
    disc = torch.gather(buffer[:, c:].reshape(b, 3, -1), 2, q.expand(b, 3, -1)).reshape(b, 3, h, w)
    return torch.cat([colour, torch.where(taps.valid, disc, 0.0)], 1)


@dataclass(frozen=True)
class AlternateFrameDissolveSettings:
    """The visibility texture and the reprojection of the other level's buffer."""

    texels_per_unit: float = DEFAULT_TEXELS_PER_UNIT  # visibility texels per object unit (u and v)
    texture_size: int = DEFAULT_TEXTURE_SIZE  # texels per side of the default tile
    seed: int = 0  # seed of the default tile
    noise: Callable[[torch.Tensor], torch.Tensor] | None = None  # optional (u, v) -> [0, 1) replacing the tile
    reproject: ReprojectSettings = field(default_factory=lambda: LOD_TAPS)  # the core's taps (LOD_TAPS)
    silhouettes: bool = False  # where those miss, the nearest texel wherever it lands (SILHOUETTE_TAPS)
    #   competes by depth, so the other level's silhouette outside the rendered one's stays drawn; off by
    #   default: landing by the motion of the background there, it ghosts a band along moving silhouettes

    def __post_init__(self):
        VisibilityTexture(self.texels_per_unit, self.texture_size, self.seed, self.noise)  # validates
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")
        if not isinstance(self.silhouettes, bool):
            raise SettingsError(f"silhouettes: expected a bool, got {self.silhouettes!r}")


class AlternateFrameDissolve(TemporalTechnique):
    """``update(frame, sample, transition, side)``: the dissolve of two level buffers, one rendered per frame.

    Each frame the caller renders the buffer :meth:`side_for` names (``FINE``: every object in
    transition at its level ``k``; ``COARSE``: at ``k + 1``; the other objects alike in both) and
    passes its G-buffer (in ``frame``; layers: module notes) and its shading ``sample``
    ``(B, C, H, W)`` float (finite). The other buffer is last frame's, reverse-reprojected through
    ``frame.taps(settings.reproject)``: its colour (through the taps' weights), visibility value (the
    texture's value at its fragment, stored by the frame that rendered it), depth and object id (at the tap
    of largest weight) are fetched; its fragments are kept by the threshold test at THIS frame's
    ``transition`` (``(B, O)`` or ``(O,)`` float t per object, in [0, 1]; an object at ``t = 0``, not in
    transition, shows this frame's render alone: both buffers hold it at its one level); the combination
    pass takes the nearer kept fragment (depths compared in the previous camera: the fetched depth against this
    pixel's ``prev_depth``). Where nothing of the other buffer is found (first frame, cut, a
    disocclusion, the other level's silhouette outside this one's) the rendered buffer is shown.

    Returns ``(B, C, H, W)`` of ``sample``'s dtype.
    """

    settings_class = AlternateFrameDissolveSettings

    def __init__(self, settings=None, **overrides):
        super().__init__(settings, **overrides)
        s = self.settings
        self.texture = VisibilityTexture(s.texels_per_unit, s.texture_size, s.seed, s.noise)
        self._buffer: torch.Tensor | None = None  # (B, C + 3, H, W): colour, visibility value, depth, object id
        self._spare: torch.Tensor | None = None  # the compiled pass writes the next buffer here, then swaps
        self._tiles: dict = {}
        self._side: int | None = None

    def _reset_history(self) -> None:
        self._side = None  # the buffer stays allocated for reuse; without a side it is never read

    def side_for(self, index: int) -> int:
        """The buffer to render in frame ``index`` of a stream: ``FINE`` for even, ``COARSE`` for odd."""
        return COARSE if check_int(index, "index") % 2 else FINE

    def _check_inputs(self, frame: Frame, sample: torch.Tensor, transition: torch.Tensor, side: int) -> None:
        gb = frame.gbuffer
        b, h, w = frame.shape
        for name in ("object_id", "object_coordinates", "depth", "prev_depth", "motion"):
            if getattr(gb, name) is None:
                raise SettingsError(f"AlternateFrameDissolve: the frame's G-buffer needs the {name} layer")
        check_float(sample, "sample")
        check_shape(sample, [b, "C", h, w], "sample")
        check_finite_sample(sample, type(self).__name__)
        _check_transition(transition, b)
        if side not in (FINE, COARSE):
            raise SettingsError(f"side: expected FINE (0) or COARSE (1), got {side!r}")

    def _step(self, frame: Frame, previous: Frame | None, sample: torch.Tensor, transition: torch.Tensor,
              side: int) -> torch.Tensor:
        gb = frame.gbuffer
        dt = sample.dtype
        b, c = sample.shape[:2]
        transition = (transition[None] if transition.dim() == 1 else transition).to(dt)
        history = previous is not None and self._side is not None and self._side != side
        if self._compiled(frame, previous, sample, history):
            return self._compiled_step(frame, previous if history else None, sample, transition, side)
        taps = frame.taps(self.settings.reproject) if history else None
        noise = self.texture(gb.object_coordinates.to(dt))
        n = transition.shape[1]
        index = _table_index(gb.object_id, n)
        mine, theirs = _alternate_tables(transition, side)
        keep = _keep(noise, side, index, mine)
        out = sample
        if history:
            other = _fetch_other(self._buffer, taps, c)
            found = taps.valid
            o_index = index  # a validated tap has this pixel's object (the object_id test)
            if self.settings.silhouettes and not all_true(found):
                loose = reprojection_taps(gb, previous.gbuffer, SILHOUETTE_TAPS, frame.camera, previous.camera)
                other = torch.where(found, other, _fetch_other(self._buffer, loose, c))
                found = found | loose.valid
                o_id = torch.where(found, other[:, c + 2:c + 3].round(), -1.0)
                o_index = _table_index(o_id.to(torch.int64), n)
                found = found & (o_id >= 0)
            elif not self.settings.reproject.object_id:
                o_index = _table_index(other[:, c + 2:c + 3].round().to(torch.int64), n)
            o_keep = _keep(other[:, c:c + 1], 1 - side, o_index, theirs) & found
            here, there = gb.prev_depth.to(dt), other[:, c + 1:c + 2]  # +inf here: anything found is nearer
            if side == FINE:
                take = _coarse_wins(keep, here, o_keep, there)
            else:  # the fine fragment from last frame shows where the coarse one loses (and was found)
                take = o_keep & ~_coarse_wins(o_keep, there, keep, here)
            out = torch.where(take, other[:, :c], sample)
        # what the next frame fetches: this buffer's colour, visibility value, depth and object id
        if self._buffer is None or self._buffer.shape != (b, c + 3) + sample.shape[2:] or self._buffer.dtype != dt:
            self._buffer = torch.empty((b, c + 3) + sample.shape[2:], dtype=dt, device=sample.device)
        self._buffer[:, :c] = sample.detach()  # a cache: no graph from one frame into the next
        self._buffer[:, c:c + 1] = noise
        self._buffer[:, c + 1:c + 2] = gb.depth.clamp(max=FAR_DEPTH)
        self._buffer[:, c + 2:c + 3] = gb.object_id
        self._side = side
        return out

    def _compiled(self, frame: Frame, previous: Frame | None, sample: torch.Tensor, history: bool) -> bool:
        """True when the compiled combination pass (``kernels.lod_combine``) computes this frame: float32 /
        float64 on the CPU without gradients, no silhouette taps (those stay torch) where there is history."""
        s = self.settings
        b, h, w = frame.shape
        c = sample.shape[1]
        dt = sample.dtype
        if (s.silhouettes and history) or dt not in (torch.float32, torch.float64) or not kernels.size_ok(h * w):
            return False
        if history and (tuple(previous.shape[1:]) != tuple(self._buffer.shape[2:]) or self._buffer.dtype != dt
                        or tuple(self._buffer.shape[:2]) != (b, c + 3)):
            return False  # a size change the torch fetch names
        layers = [t for _, t in frame.gbuffer.items()] + ([t for _, t in previous.gbuffer.items()] if history else [])
        return kernels.usable(sample, *layers)

    def _compiled_step(self, frame: Frame, previous: Frame | None, sample: torch.Tensor, transition: torch.Tensor,
                       side: int) -> torch.Tensor:
        """The frame by ``kernels.lod_combine``; ``previous`` None: no history. The taps are the frame's shared
        ones where another technique asked for them (or the geometry's dtype is not the sample's), else
        computed inside the pass (the same taps: the core's compiled tap code)."""
        gb = frame.gbuffer
        dt = sample.dtype
        b, c = sample.shape[:2]
        rs = self.settings.reproject
        tables = [x.expand(b, -1).contiguous() for x in _alternate_tables(transition, side)]
        tex = self.texture
        layer = kernel_layers(frame, dt)  # converted once per frame, shared with the taps' argument block
        coords = tile = noise = None
        if tex.noise is None:
            coords = layer("object_coordinates")
            tile = self._tile(dt)
        else:
            noise = tex(gb.object_coordinates.to(dt)).contiguous()
        shape = (b, c + 3) + tuple(sample.shape[2:])
        spare = self._spare
        if spare is None or tuple(spare.shape) != shape or spare.dtype != dt:
            spare = torch.empty(shape, dtype=dt, device=sample.device)
        out = None  # without history the rendered buffer is shown as it is
        buf = args = index = weight = valid = keep = None
        if previous is not None:
            out = torch.empty(sample.shape, dtype=dt, device=sample.device)
            buf = self._buffer
            if frame.has_taps(rs) or geometry_dtype(gb.motion.dtype) != dt or previous.shape != frame.shape:
                taps = frame.taps(rs)
                valid = taps.valid.contiguous()
                if not taps.identity:
                    index, weight = taps.index.contiguous(), taps.weight.to(dt).contiguous()
            else:
                kind = taps_kind(gb.motion, frame.camera, previous.camera)  # still: the identity's pass + slope
                slope = frame_slope_map(previous, rs, dt) if rs.depth and rs.slope_scale > 0 and kind != "identity" \
                    else None
                args, keep = kernels.reprojection_args(layer, kernel_layers(previous, dt), rs,
                                                       previous.gbuffer.shape[1:], identity=kind == "identity",
                                                       prev_slope=slope, prev_slope_hit=rs.background,
                                                       still=kind == "still")
        kernels.lod_combine(sample.contiguous(), coords, noise, tile, tex.texels_per_unit, layer("object_id"),
                            layer("prev_depth"), layer("depth"), buf, args, index, weight, valid, not rs.object_id,
                            tables[0], tables[1], side, 1.0 + SAME_SURFACE, FAR_DEPTH, out, spare)
        del keep
        self._spare, self._buffer = self._buffer, spare
        self._side = side
        return sample if out is None else out

    def _tile(self, dtype: torch.dtype) -> torch.Tensor:
        """The default tile ``(S, S)``, contiguous in ``dtype`` (made once per dtype)."""
        t = self._tiles.get(dtype)
        if t is None:
            t = self._tiles[dtype] = self.texture.tile.to(dtype).contiguous()
        return t

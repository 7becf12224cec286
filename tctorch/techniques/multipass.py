"""Multi-pass effects through the reprojection cache: stereo, motion blur, depth of field.

Nehab et al. (2007)'s first application of reverse reprojection: render a set of images from
nearby viewpoints (two eyes, times across a shutter, points on a lens), shade ONE of them fully
(the *source*), and build the others by fetching the source's shading through reverse
reprojection, reshading only the cache misses (disocclusions, pixels that left the source image).
The saving grows with the shader's cost; the renderer still makes a G-buffer per sub-view.
The misses of all sub-views of one call are shaded in a single shader call (brute force, too,
shades all its views in one call), so a shader's fixed per-call cost is paid once.

API summary (images ``(B, C, H, W)``; every view of one call has the same ``B, H, W``):

* ``MultipassSettings`` — mode (``"full"`` reuse of the whole shading, or ``"split"``: reuse the
  view-independent part and recompute the view-dependent part per view), reprojection settings,
  channels, background value, the layers handed to the shader.
* ``shade_view(shader, gbuffer, camera, settings) -> (B, C, H, W)`` — brute force: every
  foreground pixel of one view.
* ``reuse_view(shader, target, target_camera, source, source_camera, cache, settings)
  -> ViewResult`` — one view built from a cached one; the building block of the effects.
* ``stereo(shader, left, right, left_camera, right_camera, settings) -> StereoResult``.
* ``motion_blur(shader, middle, middle_camera, samples, cameras, settings) -> MultipassResult``;
  ``depth_of_field(shader, centre, centre_camera, samples, cameras, settings)`` likewise;
  ``brute_force(shader, samples, cameras, settings)`` the reference that shades every sub-view.
* Sample placement: ``shutter_times(n, time, shutter)``, ``lens_cameras(camera, n,
  aperture_radius, focus_distance)``, ``stereo_camera(camera, baseline)``.
* Pictures: ``error_image(image, reference, gain)`` and ``hit_mask_image(result_valid, hit)``.

Shaders (the contract of :func:`tctorch.core.cache.shade_misses`): ``shader(rows, pixels)`` with
``rows`` a dict of ``(N, C_l)`` G-buffer rows of the pixels to shade and ``pixels`` ``(N, 3)``
int64 ``(b, i, j)``; it returns ``(N, C)``. Besides the G-buffer layers, ``rows["eye"]`` is the
``(N, 3)`` world-space eye position of the view the row belongs to, so a view-dependent term
(specular) can form its view vector. Background pixels are never shaded: they hold
``settings.background``. ``mode="split"`` needs a shader with two more methods of the same
signature, ``view_independent`` and ``view_dependent``, whose sum is the full shading.

How the sub-views must be rendered: each sample's G-buffer has ``motion`` / ``prev_depth``
pointing into the SOURCE view (render it with ``prev = (source camera, source time)``), so that
moving objects reproject with their own motion. A G-buffer without ``motion`` gets the
camera-only motion of :func:`tctorch.core.reproject.motion_from_depth` (static scenes: stereo, depth
of field). tctorch never renders: a driver (``benchmarks/multipass.py``, ``examples/stereo.py``)
calls the renderer.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import torch

from ..core.cache import shade_misses
from ..core.camera import Camera, thin_lens_offsets
from ..core.checks import check_dtype, check_int, check_range, check_shape, check_tensor
from ..core.errors import DTypeError, SettingsError, ShapeError
from ..core.gbuffer import GBuffer
from ..core.reproject import ReprojectSettings, fetch, motion_from_depth, reprojection_taps

__all__ = [
    "EYE_LAYER", "ERROR_GAIN", "MODES", "Shader", "MultipassSettings", "DEFAULT_SETTINGS", "ViewResult",
    "StereoResult", "MultipassResult", "shade_view", "reuse_view", "stereo", "motion_blur", "depth_of_field",
    "brute_force", "shutter_times", "lens_cameras", "stereo_camera", "error_image", "hit_mask_image",
]

# ------------------------------------------------------------------------------------ constants
EYE_LAYER = "eye"  # row name of the view's world-space eye position handed to shaders
ERROR_GAIN = 8.0  # error images show |estimate - reference| x 8: an error of 1/32 reads as 1/4 grey
MODES = ("full", "split")

Shader = Callable[[dict, torch.Tensor], torch.Tensor]


def _default_reproject() -> ReprojectSettings:
    return ReprojectSettings()


@dataclass(frozen=True)
class MultipassSettings:
    """How sub-views reuse the source view's shading."""

    mode: str = "full"  # "full": reuse all shading (fast; view-dependent terms wrong),
    #                     "split": recompute view_dependent per view
    reproject: ReprojectSettings = field(default_factory=_default_reproject)  # fetch filter and cache-miss tests
    channels: int = 3  # channels C the shader returns
    background: float = 0.0  # value of background pixels (never shaded)
    layers: tuple | None = None  # G-buffer layers handed to the shader (None: the shader's .layers, else all)

    def __post_init__(self):
        if self.mode not in MODES:
            raise SettingsError(f"mode: expected one of {MODES}, got {self.mode!r}")
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")
        check_int(self.channels, "channels", 1)
        v = float(self.background)
        if not math.isfinite(v):
            raise SettingsError(f"background: expected a finite number, got {self.background}")
        if self.layers is not None and not all(isinstance(n, str) for n in self.layers):
            raise SettingsError(f"layers: expected a tuple of layer names, got {self.layers!r}")


DEFAULT_SETTINGS = MultipassSettings()


class ViewResult(NamedTuple):
    """One view built from the cache.

    Fields:
        image: ``(B, C, H, W)`` the view's shading (``background`` at background pixels).
        valid: ``(B, 1, H, W)`` bool, cache hits (False at background and at misses).
        reshaded: ``(B, 1, H, W)`` bool, foreground pixels the shader was called on (misses).
    """

    image: torch.Tensor
    valid: torch.Tensor
    reshaded: torch.Tensor


class StereoResult(NamedTuple):
    """Both eyes: ``left`` and ``right`` ``(B, C, H, W)``; ``valid`` / ``reshaded`` ``(B, 1, H, W)``
    bool of the right eye; ``hit_rate`` = hits / foreground pixels of the right eye (1 if none)."""

    left: torch.Tensor
    right: torch.Tensor
    valid: torch.Tensor
    reshaded: torch.Tensor
    hit_rate: float


class MultipassResult(NamedTuple):
    """An accumulated multi-pass image.

    Fields:
        image: ``(B, C, H, W)`` the mean of the ``N`` sub-view images.
        valid: ``(N, B, 1, H, W)`` bool cache hits per sub-view (all False for brute force).
        reshaded: ``(N, B, 1, H, W)`` bool foreground pixels shaded per sub-view.
        hit_rate: hits / foreground pixels over all sub-views (0 for brute force).
        shaded_pixels: pixels the shader was called on, the source's included.
    """

    image: torch.Tensor
    valid: torch.Tensor
    reshaded: torch.Tensor
    hit_rate: float
    shaded_pixels: int


# ---------------------------------------------------------------------------------- validation
def _check_settings(settings) -> MultipassSettings:
    s = DEFAULT_SETTINGS if settings is None else settings
    if not isinstance(s, MultipassSettings):
        raise DTypeError(f"settings: expected MultipassSettings, got {type(s).__name__}")
    return s


def _check_shader(shader, s: MultipassSettings):
    if not callable(shader):
        raise DTypeError(f"shader: expected a callable shader(rows, pixels), got {type(shader).__name__}")
    if s.mode == "split":
        for name in ("view_independent", "view_dependent"):
            if not callable(getattr(shader, name, None)):
                raise SettingsError(f"mode='split' needs a shader with a {name}(rows, pixels) method; "
                                    f"{type(shader).__name__} has none (use mode='full')")


def _check_view(gb, cam, name: str, like: tuple | None, dtype: torch.dtype | None):
    """Check one view; return ``(B, H, W)`` and its depth dtype."""
    if not isinstance(gb, GBuffer):
        raise DTypeError(f"{name}: expected a tctorch.GBuffer, got {type(gb).__name__}")
    if not isinstance(cam, Camera):
        raise DTypeError(f"{name} camera: expected a tctorch.Camera, got {type(cam).__name__}")
    if gb.depth is None:
        raise SettingsError(f"{name}: the depth layer is required")
    b, h, w = gb.shape
    if like is not None and (b, h, w) != like:
        raise ShapeError(f"{name}: expected (B, H, W) = {like} like the source view, got {(b, h, w)}")
    if (cam.height, cam.width) != (h, w):
        raise ShapeError(f"{name} camera: expected image size {(h, w)} like its G-buffer, "
                         f"got {(cam.height, cam.width)}")
    if len(cam) not in (1, b):
        raise ShapeError(f"{name} camera: expected 1 or {b} cameras, got {len(cam)}")
    if dtype is not None and gb.depth.dtype != dtype:
        raise DTypeError(f"{name}: expected float layers of dtype {dtype} like the source view, got {gb.depth.dtype}")
    return (b, h, w), gb.depth.dtype


def _check_samples(samples, cameras, like, dtype, what: str):
    if isinstance(samples, GBuffer) or not isinstance(samples, Sequence):
        raise DTypeError(f"samples: expected a sequence of GBuffer (one per {what}), got {type(samples).__name__}")
    if isinstance(cameras, Camera) or not isinstance(cameras, Sequence):
        raise DTypeError(f"cameras: expected a sequence of Camera (one per {what}), got {type(cameras).__name__}")
    if len(samples) == 0:
        raise SettingsError(f"samples: expected at least one {what}, got 0")
    if len(cameras) != len(samples):
        raise ShapeError(f"cameras: expected {len(samples)} (one per sample), got {len(cameras)}")
    for k, (gb, cam) in enumerate(zip(samples, cameras)):
        like, dtype = _check_view(gb, cam, f"samples[{k}]", like, dtype)
    return like, dtype


# ---------------------------------------------------------------------------------- shading
def _layer_names(shader, gb: GBuffer, s: MultipassSettings) -> list[str]:
    names = s.layers if s.layers is not None else getattr(shader, "layers", None)
    names = [k for k, _ in gb.items()] if names is None else [n for n in names if n != EYE_LAYER]
    return names + [EYE_LAYER]


def _cat(xs: list) -> torch.Tensor:
    return xs[0] if len(xs) == 1 else torch.cat(xs)


def _rows_source(views: Sequence[GBuffer], cams: Sequence[Camera], names: Sequence[str]) -> dict:
    """The layers ``shade_misses`` gathers from, the views stacked along the batch (``(N B, C, H, W)``;
    one view: its own layers, no copy), plus each view's eye position (expanded, never copied)."""
    src = {}
    for n in names:
        if n == EYE_LAYER:
            continue
        ts = [getattr(gb, n, None) if n in GBuffer.CHANNELS else None for gb in views]
        if any(t is None for t in ts):
            raise SettingsError(f"the shader needs the {n!r} layer, which the G-buffer does not hold")
        src[n] = _cat(ts)
    b, h, w = views[0].shape
    dt, dev = views[0].depth.dtype, views[0].hit.device
    eyes = _cat([cam.to(dev).position.to(dt).expand(b, 3) for cam in cams])
    src[EYE_LAYER] = eyes[:, :, None, None].expand(-1, 3, h, w)
    return src


def _shade_into(fn, where: torch.Tensor, rows: dict, names: list[str], out: torch.Tensor) -> int:
    """Call ``fn`` on the pixels where ``where`` (``(B, 1, H, W)`` bool) holds; write into ``out``."""
    shade_misses(fn, ~where, rows, out, names)
    return int(where.sum())


def _background_filled(b: int, s: MultipassSettings, h: int, w: int, like: torch.Tensor) -> torch.Tensor:
    return torch.full((b, s.channels, h, w), float(s.background), dtype=like.dtype, device=like.device)


def _cache_fn(shader, s: MultipassSettings):
    """What the cache holds: the full shading, or its view-independent part."""
    return shader.view_independent if s.mode == "split" else shader


def shade_view(shader: Shader, gbuffer: GBuffer, camera: Camera,
               settings: MultipassSettings | None = None) -> torch.Tensor:
    """Brute force: shade every foreground pixel of one view (``shader`` itself, in either mode).

    Args:
        shader: ``shader(rows, pixels) -> (N, C)`` (module doc).
        gbuffer: ``(B, ., H, W)`` the view's layers (``hit`` and those the shader reads).
        camera: the view's camera, batch ``B`` or 1 (gives ``rows["eye"]``).
        settings: :class:`MultipassSettings` (``channels``, ``background``, ``layers``).
    Returns:
        ``(B, C, H, W)`` in the dtype of the G-buffer's float layers; ``background`` where
        ``hit`` is False.

    >>> gb = GBuffer(hit=torch.ones(1, 1, 2, 3, dtype=torch.bool), depth=torch.full((1, 1, 2, 3), 2.0))
    >>> shade_view(lambda r, p: r["depth"].expand(-1, 3), gb, Camera.from_fov(60, 3, 2)).shape
    torch.Size([1, 3, 2, 3])
    """
    s = _check_settings(settings)
    _check_shader(shader, replace(s, mode="full"))
    (b, h, w), _ = _check_view(gbuffer, camera, "gbuffer", None, None)
    names = _layer_names(shader, gbuffer, s)
    out = _background_filled(b, s, h, w, gbuffer.depth)
    _shade_into(shader, gbuffer.hit, _rows_source([gbuffer], [camera], names), names, out)
    return out


# ---------------------------------------------------------------------------------- one view
def _with_motion(target: GBuffer, target_camera: Camera, source_camera: Camera) -> GBuffer:
    if target.motion is not None:
        if target.prev_depth is None:
            raise SettingsError("a sub-view G-buffer with motion also needs prev_depth (into the source view)")
        return target
    motion, prev_depth = motion_from_depth(target.depth, target_camera, source_camera)
    return replace(target, motion=motion, prev_depth=prev_depth)


def _reuse(shader, targets, target_cameras, source, source_camera, cache, s: MultipassSettings):
    """Build ``N`` views from the cache: fetch each, then shade every view's misses in ONE shader
    call (and, in split mode, every view's view-dependent part in one more), so the shader's
    per-call cost is paid once, not ``N`` times. Returns ``(images (N B, C, H, W), valid list,
    reshaded list, pixels shaded)``; no checks."""
    b, h, w = source.shape
    out = torch.empty((len(targets) * b, s.channels, h, w), dtype=cache.dtype, device=cache.device)
    valid, reshade = [], []
    for k, (target, cam) in enumerate(zip(targets, target_cameras)):
        target = _with_motion(target, cam, source_camera)
        taps = reprojection_taps(target, source, s.reproject, cam, source_camera)
        o = out[k * b:(k + 1) * b]
        fetch(cache, taps, out=o)
        if s.background != 0.0:
            o.masked_fill_(~target.hit.expand_as(o), float(s.background))
        valid.append(taps.valid)
        reshade.append(target.hit & ~taps.valid)
    names = _layer_names(shader, targets[0], s)
    rows = _rows_source(targets, target_cameras, names)
    shaded = _shade_into(_cache_fn(shader, s), _cat(reshade), rows, names, out)
    if s.mode == "split":
        vd = torch.zeros_like(out)
        _shade_into(shader.view_dependent, _cat([t.hit for t in targets]), rows, names, vd)
        out = out + vd
    return out, valid, reshade, shaded


def reuse_view(shader: Shader, target: GBuffer, target_camera: Camera, source: GBuffer,
               source_camera: Camera, cache: torch.Tensor,
               settings: MultipassSettings | None = None) -> ViewResult:
    """Build one view from the cached shading of another: fetch at hits, shade the misses.

    Args:
        shader: the shader (module doc); in ``"split"`` mode its ``view_independent`` part
            reshades the misses and ``view_dependent`` is added at every foreground pixel.
        target: the view to build, ``(B, ., H, W)``; ``motion`` / ``prev_depth`` into the source
            view (else camera-only motion from ``depth``), plus the layers the miss tests read
            (``normal``, ``object_id``, ``hit`` with the default tests) and the shader reads.
        target_camera, source_camera: the two views' cameras (batch ``B`` or 1).
        source: the source view's G-buffer (``depth``, ``normal``, ``object_id``, ``hit``).
        cache: ``(B, C, H, W)`` the source view's shading (its view-independent part in
            ``"split"`` mode), e.g. from :func:`shade_view`.
        settings: :class:`MultipassSettings`.
    Returns:
        :class:`ViewResult`, image in ``cache``'s dtype.
    """
    s = _check_settings(settings)
    _check_shader(shader, s)
    like, dt = _check_view(source, source_camera, "source", None, None)
    _check_view(target, target_camera, "target", like, dt)
    check_tensor(cache, "cache")
    check_shape(cache, [like[0], s.channels, like[1], like[2]], "cache")
    img, valid, reshade, _ = _reuse(shader, [target], [target_camera], source, source_camera, cache, s)
    return ViewResult(img, valid[0], reshade[0])


# ---------------------------------------------------------------------------------- the effects
def stereo(shader: Shader, left: GBuffer, right: GBuffer, left_camera: Camera, right_camera: Camera,
           settings: MultipassSettings | None = None) -> StereoResult:
    """Stereo pair: shade the left eye, build the right eye from it, reshading the misses.

    In ``"full"`` mode the right eye reuses the left eye's whole shading, so view-dependent terms
    (specular) keep the left eye's view direction; ``"split"`` reuses only the view-independent
    part and evaluates the view-dependent part for each eye.

    Args:
        shader: module doc.
        left, right: the eyes' G-buffers, ``(B, ., H, W)`` each; ``right.motion`` (if present)
            maps right-eye pixels into the left image (render with ``prev = (left camera,
            time)``); without it the camera-only motion from ``right.depth`` is used.
        left_camera, right_camera: batch ``B`` or 1 (:func:`stereo_camera` makes the right one).
        settings: :class:`MultipassSettings`.
    Returns:
        :class:`StereoResult`.
    """
    s = _check_settings(settings)
    _check_shader(shader, s)
    like, dt = _check_view(left, left_camera, "left", None, None)
    _check_view(right, right_camera, "right", like, dt)
    cache = shade_view(_cache_fn(shader, s), left, left_camera, replace(s, mode="full"))
    img, valid, reshade, _ = _reuse(shader, [right], [right_camera], left, left_camera, cache, s)
    if s.mode == "split":
        left_img = cache + shade_view(shader.view_dependent, left, left_camera, replace(s, mode="full", background=0.0))
    else:
        left_img = cache
    fg = int(right.hit.sum())
    hit_rate = float(valid[0].sum()) / fg if fg else 1.0
    return StereoResult(left_img, img, valid[0], reshade[0], hit_rate)


def _mean_of_views(images: torch.Tensor, n: int) -> torch.Tensor:
    """Mean of the ``n`` views stacked in ``images`` ``(n B, C, H, W)``, as a running mean
    ``acc += (image - acc) / (k + 1)``, so that ``n`` equal images give that image exactly."""
    views = images.reshape((n, images.shape[0] // n) + images.shape[1:])
    acc = views[0].clone()
    for k in range(1, n):
        acc.lerp_(views[k], 1.0 / (k + 1))
    return acc


def _blend(shader, source, source_camera, samples, cameras, settings, what: str) -> MultipassResult:
    s = _check_settings(settings)
    _check_shader(shader, s)
    like, dt = _check_view(source, source_camera, "source", None, None)
    _check_samples(samples, cameras, like, dt, what)
    cache = shade_view(_cache_fn(shader, s), source, source_camera, replace(s, mode="full"))
    images, valid, reshaded, shaded = _reuse(shader, samples, cameras, source, source_camera, cache, s)
    valid, reshaded = torch.stack(valid), torch.stack(reshaded)
    fg = sum(int(gb.hit.sum()) for gb in samples)
    hit_rate = int(valid.sum()) / fg if fg else 1.0
    return MultipassResult(_mean_of_views(images, len(samples)), valid, reshaded, hit_rate,
                           int(source.hit.sum()) + shaded)


def motion_blur(shader: Shader, middle: GBuffer, middle_camera: Camera, samples: Sequence[GBuffer],
                cameras: Sequence[Camera], settings: MultipassSettings | None = None) -> MultipassResult:
    """Motion blur: shade the middle of the shutter once, reproject it to ``N`` time samples, average.

    Args:
        shader: module doc.
        middle: G-buffer at the middle time (the source), ``(B, ., H, W)``.
        middle_camera: its camera.
        samples: ``N`` G-buffers at the sample times (:func:`shutter_times`), each rendered with
            ``prev = (middle camera, middle time)`` so ``motion`` carries every object's own
            motion into the middle view.
        cameras: the ``N`` sample cameras.
        settings: :class:`MultipassSettings`.
    Returns:
        :class:`MultipassResult`: a box-filtered shutter of ``N`` samples.
    """
    return _blend(shader, middle, middle_camera, samples, cameras, settings, "time sample")


def depth_of_field(shader: Shader, centre: GBuffer, centre_camera: Camera, samples: Sequence[GBuffer],
                   cameras: Sequence[Camera], settings: MultipassSettings | None = None) -> MultipassResult:
    """Depth of field: shade the lens centre once, reproject it to ``N`` aperture samples, average.

    Args:
        shader: module doc.
        centre: G-buffer of the pinhole camera at the lens centre (the source).
        centre_camera: its camera.
        samples: ``N`` G-buffers of the thin-lens sample cameras (:func:`lens_cameras`), with
            motion into the centre view (``prev = (centre camera, time)``) or none (camera-only
            motion from depth).
        cameras: the ``N`` sample cameras.
        settings: :class:`MultipassSettings`.
    Returns:
        :class:`MultipassResult`: the thin-lens image of ``N`` aperture samples.
    """
    return _blend(shader, centre, centre_camera, samples, cameras, settings, "aperture sample")


def brute_force(shader: Shader, samples: Sequence[GBuffer], cameras: Sequence[Camera],
                settings: MultipassSettings | None = None) -> MultipassResult:
    """The reference the cache replaces: shade every sub-view fully and average.

    Args and result as :func:`motion_blur` without a source; ``valid`` is all False and
    ``hit_rate`` 0. ``settings.mode`` is ignored (the full ``shader`` shades each view).
    """
    s = _check_settings(settings)
    _check_shader(shader, replace(s, mode="full"))
    _check_samples(samples, cameras, None, None, "sample")  # every sample like the first
    b, h, w = samples[0].shape
    hit = _cat([gb.hit for gb in samples])
    names = _layer_names(shader, samples[0], s)
    images = _background_filled(len(samples) * b, s, h, w, samples[0].depth)
    shaded = _shade_into(shader, hit, _rows_source(samples, cameras, names), names, images)  # one call
    r = hit.reshape((len(samples), b) + hit.shape[1:])
    return MultipassResult(_mean_of_views(images, len(samples)), torch.zeros_like(r), r, 0.0, shaded)


# ---------------------------------------------------------------------------------- sample placement
def shutter_times(n: int, time: float, shutter: float) -> list[float]:
    """``n`` stratified times over the shutter ``[time - shutter/2, time + shutter/2]``.

    Sample ``k`` sits at the centre of stratum ``k``: ``time + shutter ((k + 0.5) / n - 0.5)``;
    ``shutter = 0`` gives ``n`` copies of ``time``. Seconds.

    >>> shutter_times(4, 1.0, 0.4)
    [0.85, 0.95, 1.05, 1.15]
    """
    check_int(n, "n (time samples)", 1)
    t = check_range(time, "time")
    sh = check_range(shutter, "shutter", 0.0)
    if not (math.isfinite(t) and math.isfinite(sh)):
        raise SettingsError(f"time and shutter: expected finite numbers, got {time}, {shutter}")
    return [round(t + sh * ((k + 0.5) / n - 0.5), 15) for k in range(n)]


def lens_cameras(camera: Camera, n: int, aperture_radius: float, focus_distance: float) -> list[Camera]:
    """``n`` thin-lens sample cameras around ``camera`` (the lens centre), in focus at ``focus_distance``.

    Uses :func:`tctorch.core.camera.thin_lens_offsets` (a golden-angle spiral over the aperture
    disc) and :meth:`tctorch.Camera.with_lens_offset`; ``aperture_radius`` in world units;
    radius 0 gives ``n`` copies of ``camera``.
    """
    if not isinstance(camera, Camera):
        raise DTypeError(f"camera: expected a tctorch.Camera, got {type(camera).__name__}")
    offsets = thin_lens_offsets(n, aperture_radius)
    return [camera.with_lens_offset(o, focus_distance) for o in offsets]


def stereo_camera(camera: Camera, baseline: float) -> Camera:
    """The right eye of a parallel stereo pair whose left eye is ``camera``: moved ``baseline``
    world units along the camera's view x (right), same orientation and intrinsics."""
    if not isinstance(camera, Camera):
        raise DTypeError(f"camera: expected a tctorch.Camera, got {type(camera).__name__}")
    b = check_range(baseline, "baseline")
    if not math.isfinite(b):
        raise SettingsError(f"baseline: expected a finite number, got {baseline}")
    return camera.with_lens_offset((b, 0.0), math.inf)


# ---------------------------------------------------------------------------------- pictures
def error_image(image: torch.Tensor, reference: torch.Tensor, gain: float = ERROR_GAIN) -> torch.Tensor:
    """Enhanced error picture: mean over channels of ``|image - reference|`` times ``gain``, in [0, 1].

    Args:
        image, reference: ``(B, C, H, W)`` float, same shape.
        gain: > 0 multiplier (default ``ERROR_GAIN``).
    Returns:
        ``(B, 1, H, W)`` in [0, 1], dtype of ``image`` (non-finite differences read as 1).

    >>> error_image(torch.zeros(1, 3, 1, 1), torch.full((1, 3, 1, 1), 0.05)).item()
    0.4000000059604645
    """
    check_tensor(image, "image")
    d = check_shape(image, ["B", "C", "H", "W"], "image")
    check_shape(reference, [d["B"], d["C"], d["H"], d["W"]], "reference")
    g = check_range(gain, "gain", 0.0, lo_open=True)
    e = (image - reference.to(image.dtype)).abs().mean(1, keepdim=True) * g
    return torch.nan_to_num(e, nan=1.0, posinf=1.0).clamp(0.0, 1.0)


def hit_mask_image(valid: torch.Tensor, hit: torch.Tensor) -> torch.Tensor:
    """Cache hit/miss picture ``(B, 3, H, W)`` float32: hits green, reshaded misses red, background black.

    Args:
        valid: ``(B, 1, H, W)`` bool cache hits; hit: ``(B, 1, H, W)`` bool foreground.
    """
    check_dtype(valid, [torch.bool], "valid")
    d = check_shape(valid, ["B", 1, "H", "W"], "valid")
    check_dtype(hit, [torch.bool], "hit")
    check_shape(hit, [d["B"], 1, d["H"], d["W"]], "hit")
    miss = hit & ~valid
    z = torch.zeros_like(valid, dtype=torch.float32)
    return torch.cat((miss.float(), (valid & hit).float(), z), 1)

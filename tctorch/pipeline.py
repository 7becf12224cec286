"""A frame pipeline: the techniques of one frame run on one :class:`~tctorch.core.frame.Frame`, with the
skips the scene allows decided once, from the frame's inputs, and recorded.

API summary (images ``(B, C, H, W)``; per-pixel masks ``(B, 1, H, W)`` bool):

* ``PipelineSettings`` — which skips are on, the convergence threshold and the refresh fraction.
* ``FramePipeline(techniques=None, cache=None, settings=None, *, copy=False, **overrides)``:
  ``begin(gbuffer, camera=None, cut=False) -> shade mask``, then the caller shades where the mask is
  True (``shade(shader, out)``: :func:`~tctorch.core.cache.shade_misses` on the mask), then
  ``finish(sample=None, inputs=None) -> {name: output}``; ``record`` (a :class:`FrameRecord`) says what
  ran, what was skipped and why, how many pixels were shaded and how long each technique took.
* ``refresh_mask(shape, index, fraction, device)`` — the periodic refresh pattern (from
  :mod:`tctorch.core.accumulate`, which techniques may import, re-exported here).
* ``blur_frames(refresh_fraction)`` — the factor of the converged skip's blur test.

Per frame::

    pipe = FramePipeline({"ao": TemporalSSAO(samples=8)}, cache=ReprojectionCache())
    for gbuffer, camera in frames:
        mask = pipe.begin(gbuffer, camera)        # the frame, its skips, the cache's lookup
        pipe.shade(my_shader, out)                # the expensive shader, where mask is True only
        result = pipe.finish(out)                 # {"cache": mean, "ao": ao}; pipe.record

The skips, each a field of :class:`PipelineSettings`, each decided from the frame's inputs:

* ``static``: the camera (intrinsics and pose) and every pixel's motion are still
  (:func:`~tctorch.core.reproject.is_static`): the frame is static. Its taps are the identity (the core
  detects that itself) and ``frame.scene_static = True`` (no invalidation samples in TSSAO).
* ``camera_only``: the camera moved but no object did (:meth:`Frame.moving_objects
  <tctorch.core.frame.Frame.moving_objects>` is empty): ``frame.scene_static = True`` too.
  Where an object moves, ``scene_static`` stays ``None`` and the techniques read the same moving-object
  mask from the frame.
* ``converged``: with a cache holding moments, a pixel whose reprojected history is at its cap and whose
  standard error is below ``converged_error`` in every channel is not reshaded
  (:meth:`Accumulation.converged <tctorch.core.accumulate.Accumulation.converged>`); the cache keeps
  its history there (``ReprojectionCache.update(..., shaded=mask)``). A fixed share of pixels,
  ``refresh_fraction``, is reshaded every frame whatever their state, in a pattern that reaches every
  pixel once per ``ceil(1 / refresh_fraction)`` frames (:func:`refresh_mask`), so a slow change of the
  lighting, which a converged history would never see, gets in (Nehab et al. 2007 refresh their cache
  the same way, staggered so the cost stays even). ``converged_test="change"`` instead calls a capped
  pixel converged when one more sample would move its mean by less than ``converged_error``
  (:func:`_small_change`): fewer pixels shaded under camera motion, at a cost in accuracy, because a
  pixel kept through a moving camera is resampled (blurred) again each frame without a new sample
  (``benchmarks/pipeline.py`` measures the trade-off). Under camera motion the standard error stays
  up for a reason: the bilinear taps mix the neighbours' means into the second moment (the spread of
  a textured signal), and the resampled mean is in fact that far from the signal.
  With ``converged_blur`` (default) a pixel of a moving frame (bilinear taps, not the identity) also
  needs its resampling error (:func:`~tctorch.core.accumulate.resampling_error` of the fetched mean
  by the frame's motion, the second-order error of one more bilinear resampling) times
  :func:`blur_frames` below ``converged_error``: a kept pixel is resampled every frame without a
  sample until the refresh reaches it, and that blur piles up (Yang et al. 2009); where the signal
  is smooth or the motion integral, it stays converged.
* Background pixels (``hit`` False) show no surface: they are never in the shade mask, and the cache
  takes 0 there.
* Techniques that keep pixels without new work report it in a ``reused`` attribute (TemporalSSAO on a
  static frame: its pixels at the sample cap; PixelCorrectShadows: its settled pixels), and why in an
  optional ``reused_reason``; the record keeps both per technique.

With a skip off the techniques do all their work: ``scene_static = False`` forces TSSAO's invalidation
over the whole image and its sampling on static frames, and every surface pixel is shaded.

A technique whose input is the caller's shaded signal names it in ``inputs`` by one of three markers:
:data:`CACHED`, the cache's output of this frame (its mean: at a shaded pixel that hits, the sample blended
into the history; 0 at background); :data:`SAMPLE`, the caller's sample where the shade mask shaded and the
cache's output elsewhere (0 at background); :data:`FRESH`, ``(B, 1, H, W)`` bool, the pixels whose
:data:`SAMPLE` value is this frame's (the shade mask and the background). The supersampler takes the samples
themselves, ``AmortizedSupersampler.update(frame, sample, fresh)`` as ``{"supersample": (SAMPLE, FRESH)}``:
its sub-pixel buffers take each fresh jittered sample into the quadrant it fell in, and keep their
reconstruction (``alpha`` 0) where the value is the cache's mean, an estimate of the whole pixel that
:data:`CACHED` would blend into every quadrant again each frame, as if it were a new sample. A pixel is left
out of the mask only where its history's standard error is below ``converged_error``: the samples it took
there (jittered over the pixel, for a supersampler's schedule) agree with their mean within that bound.

The reprojection taps of the frame pair are computed once per distinct
:class:`~tctorch.core.reproject.ReprojectSettings` and shared (:meth:`Frame.taps
<tctorch.core.frame.Frame.taps>`). Where the cache's compiled step runs (every pixel shaded: no lookup
before the shading), the pipeline asks for the cache's taps first (:meth:`Frame.request_taps
<tctorch.core.frame.Frame.request_taps>`): the step computes them inside anyway and publishes them, the
same bits :func:`~tctorch.core.reproject.reprojection_taps` makes, so the other techniques pay only for
writing them out. The record counts the sets computed (``tap_sets``) and the distinct
settings the techniques asked for (``tap_settings``), and the pipeline raises
:class:`~tctorch.core.errors.SettingsError` if a frame computed more sets than that. A technique that
reprojects its own motion (the supersampler: the jitter difference of the two frames added, so its taps
are exact for its sub-pixel buffers, which no other technique's are) computes its sets itself; the
record counts them per technique (``own_tap_sets``, from
:func:`~tctorch.core.reproject.tap_sets_computed`), so every reprojection of the frame is accounted for.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import torch

from .core import kernels
from .core.accumulate import (
    DEFAULT_REFRESH_FRACTION,
    LENGTH_CAP_SLACK,
    REFRESH_HASH,
    VARIANCE_DENOM_MIN,
    AccumulateSettings,
    Accumulation,
    refresh_mask,
    refresh_phase,
    resampling_error,
)
from .core.cache import ReprojectionCache, shade_misses
from .core.camera import Camera
from .core.checks import all_true, any_true, check_bool, check_range, resolve_settings
from .core.errors import DTypeError, SettingsError
from .core.frame import Frame, FrameStream, TemporalTechnique
from .core.gbuffer import GBuffer
from .core.reproject import ReprojectSettings, is_static, tap_sets_computed

__all__ = ["DEFAULT_CONVERGED_ERROR", "CONVERGED_TESTS", "DEFAULT_REFRESH_FRACTION", "REFRESH_HASH", "CACHE_NAME",
           "CACHED", "SAMPLE", "FRESH", "PipelineSettings", "FrameRecord", "FramePipeline", "refresh_mask",
           "blur_frames"]

DEFAULT_CONVERGED_ERROR = 0.5 / 255.0  # sample units: half an 8-bit display step of a signal in [0, 1]
CACHE_NAME = "cache"  # the cache's name among the outputs and in the record
CONVERGED_TESTS = ("change", "error")


class _Input:
    """The type of :data:`CACHED`, :data:`SAMPLE` and :data:`FRESH`: a name in ``FramePipeline.finish``'s inputs
    for a tensor of the frame the pipeline makes."""

    def __init__(self, name: str):
        self.name = name

    def __repr__(self) -> str:
        return self.name


CACHED = _Input("CACHED")  # in FramePipeline.finish's inputs: this frame's cache output (module notes)
SAMPLE = _Input("SAMPLE")  # ... the caller's sample where the shade mask shaded, the cache's output elsewhere
FRESH = _Input("FRESH")  # ... the pixels whose SAMPLE value is this frame's (the shade mask and the background)


def _small_change(state: Accumulation, settings: AccumulateSettings, bound: float) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: the history is at its cap and one more sample would move its mean by less
    than ``bound`` in every channel (sample units), in expectation.

    At the cap a new sample gets the weight ``a = max(alpha, 1 / max_length)``, and its squared
    distance from the history's mean is, in expectation, the sample's variance plus the mean's own
    squared error: ``a * sqrt(variance + standard_error^2) < bound``, compared squared. The variance read through a
    moving camera's bilinear taps also holds the spread of the neighbours' means (the resampling
    blur), which a new sample would correct as well, so it counts.
    """
    capped = state.capped(settings.max_length)
    var = state.variance()
    # compared squared, a^2 (var + se^2) < bound^2 (no square root), as the compiled decision does
    return capped & ((var + var * state.weight_sq) < _change_bound2(settings, bound)).all(1, keepdim=True)


def _change_bound2(settings: AccumulateSettings, bound: float) -> float:
    """The squared bound of :func:`_small_change` on ``var + se^2``: ``(bound / a)^2``, ``a`` the capped weight."""
    a = max(float(settings.alpha), 1.0 / float(settings.max_length)) if settings.use_length else float(settings.alpha)
    return (bound / a) ** 2


def blur_frames(refresh_fraction: float) -> float:
    """The factor of the blur test: ``sqrt((P + 1) (2 P + 1) / 6)`` with ``P = ceil(1 / refresh_fraction)``.

    A pixel kept without a sample through a moving camera is resampled again every frame, and
    resamplings by similar fractional motions add their blur: after ``n`` kept frames its error is
    about ``n`` times one frame's (:func:`~tctorch.core.accumulate.resampling_error`). The refresh
    reshades it within ``P`` frames, at a phase uniform over them, so over its kept run the RMS of
    ``n`` is ``sqrt(mean(n^2)) = sqrt((P + 1) (2 P + 1) / 6)`` (``n = 1 .. P``): the pixel counts as
    converged only while that many frames of its resampling error stay below ``converged_error``,
    so its mean squared error over the run does too.

    >>> round(blur_frames(1 / 16), 3)
    9.67
    """
    p = math.ceil(1.0 / check_range(refresh_fraction, "refresh_fraction", 0.0, 1.0, lo_open=True))
    return math.sqrt((p + 1) * (2 * p + 1) / 6.0)


@dataclass(frozen=True)
class PipelineSettings:
    """The skips of :class:`FramePipeline` (module notes) and their thresholds."""

    static: bool = True  # camera and objects still -> scene_static=True (the taps are the identity)
    camera_only: bool = True  # camera moving, no object moving -> scene_static=True (no invalidation)
    converged: bool = True  # converged pixels are not reshaded (needs a cache with moments)
    converged_error: float = DEFAULT_CONVERGED_ERROR  # sample units: the bound of the convergence test
    converged_test: str = "error"  # "error" (the standard error) or "change" (what one more sample would move)
    refresh_fraction: float = DEFAULT_REFRESH_FRACTION  # share of pixels reshaded every frame regardless
    converged_blur: bool = True  # under motion, also bound the resampling blur a kept pixel piles up (blur_frames)

    def __post_init__(self):
        check_bool(self.static, "static")
        check_bool(self.camera_only, "camera_only")
        check_bool(self.converged, "converged")
        check_bool(self.converged_blur, "converged_blur")
        check_range(self.converged_error, "converged_error", 0.0, lo_open=True)
        check_range(self.refresh_fraction, "refresh_fraction", 0.0, 1.0, lo_open=True)
        if self.converged_test not in CONVERGED_TESTS:
            raise SettingsError(f"converged_test: expected one of {CONVERGED_TESTS}, got {self.converged_test!r}")
        if not math.isfinite(self.converged_error):
            raise SettingsError(f"converged_error: expected a finite number > 0, got {self.converged_error!r}")


@dataclass
class FrameRecord:
    """What one frame of a :class:`FramePipeline` did."""

    index: int  # the frame's position in the pipeline's stream
    pixels: int  # B * H * W
    static: bool | None = None  # camera and every motion still (None: not tested: no previous frame, skip off)
    objects_moving: bool | None = None  # some object moved (None: not tested)
    scene_static: bool | None = None  # what the techniques were told (Frame.scene_static)
    ran: list[str] = field(default_factory=list)  # the techniques that ran, in order
    skipped: dict[str, str] = field(default_factory=dict)  # work not done -> why
    background: int = 0  # pixels that show no surface (G-buffer hit False): never shaded
    shaded: int = 0  # pixels the shade mask asked the caller to shade (surface pixels only)
    misses: int = 0  # of them: cache misses
    refreshed: int = 0  # of them: converged pixels reshaded by the periodic refresh
    converged: int = 0  # pixels not reshaded (converged, not refreshed)
    reused: dict[str, int] = field(default_factory=dict)  # technique -> pixels it kept without new work
    #                                                      (its ``reused`` attribute, e.g. TemporalSSAO's)
    tap_sets: int = 0  # reprojection tap sets computed this frame (shared by the techniques)
    tap_settings: int = 0  # distinct ReprojectSettings the techniques use
    own_tap_sets: dict[str, int] = field(default_factory=dict)  # technique -> tap sets it computed from its
    #                                                            own motion (not through Frame.taps)
    seconds: dict[str, float] = field(default_factory=dict)  # wall time per step ("decide", each technique)


class FramePipeline:
    """Techniques on the frame protocol, run frame by frame with the skips the scene allows (module notes).

    Args:
        techniques: ``{name: technique}`` (or a sequence, named by class), each a
            :class:`~tctorch.core.frame.TemporalTechnique` called as ``technique.update(frame, *inputs)``
            in order, after the cache.
        cache: the :class:`~tctorch.core.cache.ReprojectionCache` of the caller's shaded signal (the one
            the shade mask is for), or ``None`` (then every pixel is shaded). Its output is named
            ``"cache"``.
        settings: :class:`PipelineSettings`, or keyword overrides of its fields, not both.
        copy: copy every G-buffer layer on entry (:class:`~tctorch.core.frame.FrameStream`).
    """

    def __init__(self, techniques: Mapping[str, TemporalTechnique] | Sequence[TemporalTechnique] | None = None,
                 cache: ReprojectionCache | None = None, settings: PipelineSettings | None = None, *,
                 copy: bool = False, **overrides):
        self.settings = resolve_settings(PipelineSettings, settings, overrides, exclusive="FramePipeline")
        if techniques is None:
            techniques = {}
        if not isinstance(techniques, Mapping):
            techniques = {type(t).__name__: t for t in techniques}
        self.techniques = dict(techniques)
        for name, t in self.techniques.items():
            if not isinstance(t, TemporalTechnique):
                raise DTypeError(f"techniques[{name!r}]: expected a TemporalTechnique, got {type(t).__name__}")
            if isinstance(t, ReprojectionCache):
                raise SettingsError(f"techniques[{name!r}]: pass the ReprojectionCache of the shaded signal as cache=")
        if cache is not None and not isinstance(cache, ReprojectionCache):
            raise DTypeError(f"cache: expected a ReprojectionCache or None, got {type(cache).__name__}")
        if CACHE_NAME in self.techniques:
            raise SettingsError(f"techniques: the name {CACHE_NAME!r} is the cache's")
        if self.settings.converged and cache is not None and not cache.accumulate_settings.moments:
            raise SettingsError("FramePipeline: the converged skip needs the cache's moments (AccumulateSettings("
                                "moments=True)), or converged=False")
        self.cache = cache
        self.stream = FrameStream(copy=copy)
        self.frame: Frame | None = None
        self.mask: torch.Tensor | None = None
        # (mask, its version) as begin made it: while both hold, the record's counts describe the mask
        self._mask_made: tuple[torch.Tensor, int] | None = None
        self._sample_buffer: torch.Tensor | None = None  # the sample with 0 at background (finish), reused
        self.record: FrameRecord | None = None
        self.records: list[FrameRecord] = []

    def reset(self) -> None:
        """Forget every history: the next frame starts afresh (as a cut)."""
        self.stream.reset()
        if self.cache is not None:
            self.cache.reset()
        for t in self.techniques.values():
            t.reset()
        self.frame = self.mask = self.record = self._mask_made = None

    def _tap_settings(self) -> set[ReprojectSettings]:
        """The distinct reprojection settings of the techniques (those that name one)."""
        found = set()
        if self.cache is not None:
            found.add(self.cache.reproject_settings)
        for t in self.techniques.values():
            rs = getattr(t.settings, "reproject", None)
            if isinstance(rs, ReprojectSettings):
                found.add(rs)
        return found

    # ------------------------------------------------------------------ the frame
    def begin(self, gbuffer: GBuffer, camera: Camera | None = None, cut: bool = False) -> torch.Tensor:
        """Start a frame: make it, decide its skips, look the cache up; returns the shade mask.

        Returns ``(B, 1, H, W)`` bool: the pixels whose sample the caller must compute (the cache's
        misses, its unconverged hits and the refreshed pixels; every pixel without a cache, at the first
        frame, after a cut and with the converged skip off). Also :attr:`mask`.
        """
        t0 = time.perf_counter()
        frame = self.stream.next(gbuffer, camera, cut=cut)
        b, h, w = frame.shape
        rec = FrameRecord(index=frame.index, pixels=b * h * w)
        s = self.settings
        prev = frame.previous
        if prev is None:
            rec.skipped["reprojection"] = "first frame or cut: no history"
        else:
            # None lets each technique find the moving objects itself (on the frame's shared mask);
            # False (a skip off) makes them assume that anything may have moved
            scene_static = None if s.camera_only else False
            motion = frame.gbuffer.motion
            if not s.static:
                rec.skipped["static test"] = "switched off"
            elif motion is not None:
                # the frame's taps kind (made once: the cache reads it too) settles a still pair; only a
                # "general" one needs the static test of its own (a still motion recording a gradient)
                rec.static = bool(motion.numel() == 0 or frame.taps_kind() != "general"
                                  or is_static(motion, frame.camera, prev.camera))
                if rec.static:
                    scene_static, rec.objects_moving = True, False
                    rec.skipped["invalidation"] = "static frame: camera and objects still"
            if not s.camera_only:
                rec.skipped["object-motion test"] = "switched off"
            elif not rec.static:
                if frame.camera is not None and prev.camera is not None and frame.gbuffer.depth is not None:
                    rec.objects_moving = any_true(frame.moving_objects())
                    if not rec.objects_moving:
                        scene_static = True
                        rec.skipped["invalidation"] = "only the camera moved"
                else:
                    rec.skipped["object-motion test"] = "needs depth and both frames' cameras"
            frame.scene_static = scene_static
        rec.scene_static = frame.scene_static
        mask = self._shade_mask(frame, rec)
        rec.seconds["decide"] = time.perf_counter() - t0
        self.frame, self.mask, self.record = frame, mask, rec
        self._mask_made = (mask, mask._version)
        return mask

    def _shade_mask(self, frame: Frame, rec: FrameRecord) -> torch.Tensor:
        b, h, w = frame.shape
        hit = frame.gbuffer.hit
        dev = hit.device
        cache = self.cache
        if cache is None or not self.settings.converged:
            self._count_background(rec, hit)
            rec.shaded = rec.pixels - rec.background
            if cache is not None:
                rec.skipped["converged pixels"] = "switched off"
            return hit.clone()  # every pixel that shows a surface
        lookup = cache.lookup(frame)
        if lookup.taps is None or lookup.values is None:
            self._count_background(rec, hit)
            rec.shaded = rec.misses = rec.pixels - rec.background
            return hit.clone()
        s = self.settings
        state = cache.fetched_state()
        hit = frame.gbuffer.hit
        acc = cache.accumulate_settings
        # a still pair's taps (its motion read as zero, as the identity's) resample nothing either
        blur = s.converged_blur and not lookup.taps.own_pixel \
            and cache.reproject_settings.filter == "bilinear" and frame.gbuffer.motion is not None
        fetched = cache.fetched_buffer()
        motion = frame.gbuffer.motion.to(state.mean.dtype).contiguous() if blur else None
        if fetched is not None and kernels.usable(fetched, lookup.valid, hit, motion):
            # one compiled pass: the same comparisons, the counts from its per-pixel codes
            phase, period = refresh_phase(h, w, s.refresh_fraction, dev)
            error = s.converged_test == "error"
            # the counts of the pixels' codes come from the same pass (no code plane, no bincount, no hit sum)
            mask, counts = kernels.converged_decide_counts(
                fetched, state.mean.shape[1], 0 if error else 1, lookup.valid.contiguous(), hit.contiguous(),
                phase, (-frame.index) % period, acc.max_length - LENGTH_CAP_SLACK,
                s.converged_error ** 2 if error else _change_bound2(acc, s.converged_error), VARIANCE_DENOM_MIN,
                motion, blur_frames(s.refresh_fraction), s.converged_error)
            self._count_background(rec, hit, counts[0])
            rec.misses, rec.refreshed = counts[1], counts[3]
            rec.shaded = counts[1] + counts[2] + counts[3]
        else:
            self._count_background(rec, hit)
            if s.converged_test == "error":
                converged = state.converged(acc.max_length, s.converged_error)
            else:
                converged = _small_change(state, acc, s.converged_error)
            if blur:
                error = resampling_error(state.mean, motion)
                converged &= (error * blur_frames(s.refresh_fraction) < s.converged_error).all(1, keepdim=True)
            converged &= lookup.valid
            refresh = refresh_mask((b, h, w), frame.index, s.refresh_fraction, dev) & converged
            mask = (~converged | refresh) & hit
            rec.misses = int((~lookup.valid & hit).sum())
            rec.refreshed = int(refresh.sum())
            rec.shaded = int(mask.sum())
        rec.converged = rec.pixels - rec.background - rec.shaded
        if rec.converged:
            rec.skipped["converged pixels"] = f"{rec.converged} pixels: history at its cap, standard error below " \
                                              f"{s.converged_error:g}"
        return mask  # a new tensor on either path: the caller's to keep

    @staticmethod
    def _count_background(rec: FrameRecord, hit: torch.Tensor, background: int | None = None) -> None:
        """``rec.background`` (``background``: counted already, e.g. by the compiled decision) and its reason."""
        rec.background = rec.pixels - int(hit.sum()) if background is None else int(background)
        if rec.background:
            rec.skipped["background"] = f"{rec.background} pixels show no surface: nothing to shade"

    def shade(self, shader: Callable[[dict, torch.Tensor], torch.Tensor], out: torch.Tensor,
              layers: Sequence[str] | None = None) -> torch.Tensor:
        """Run ``shader`` on the pixels of the shade mask only, into ``out`` ``(B, C, H, W)`` (in place).

        The shader's contract is :func:`~tctorch.core.cache.shade_misses`'s: ``(N, C_l)`` rows of the
        requested G-buffer layers and the ``(N, 3)`` ``(b, i, j)`` pixels in, ``(N, C)`` values out.
        """
        if self.frame is None or self.mask is None:
            raise SettingsError("FramePipeline.shade: call begin(gbuffer, camera) first")
        return shade_misses(shader, ~self.mask, self.frame.gbuffer, out, layers)

    def finish(self, sample: torch.Tensor | None = None,
               inputs: Mapping[str, Sequence] | None = None) -> dict[str, torch.Tensor]:
        """Run the techniques on the frame :meth:`begin` started; returns ``{name: output}``.

        Args:
            sample: ``(B, C, H, W)`` float, the caller's shading, computed at least where the shade mask
                is True (elsewhere it is not read); required with a cache.
            inputs: ``{name: (args...)}``, the per-frame inputs of each technique after the frame
                (e.g. ``{"shadows": (shadow_map,)}``); a technique not named gets none. An argument
                :data:`CACHED` is replaced by the cache's output of this frame (``(B, C, H, W)``, its
                mean, 0 at background), :data:`SAMPLE` by ``sample`` where the shade mask shaded and
                the cache's output elsewhere (``(B, C, H, W)``, 0 at background), :data:`FRESH` by the
                ``(B, 1, H, W)`` bool pixels of :data:`SAMPLE` shaded this frame or background.
        """
        frame, rec = self.frame, self.record
        if frame is None or rec is None or self.mask is None:
            raise SettingsError("FramePipeline.finish: call begin(gbuffer, camera) first")
        inputs = {} if inputs is None else dict(inputs)
        unknown = set(inputs) - set(self.techniques)
        if unknown:
            raise SettingsError(f"inputs: no technique named {sorted(unknown)} (have {sorted(self.techniques)})")
        named = {a for args in inputs.values() for a in args if isinstance(a, _Input)}
        if self.cache is None and named:
            raise SettingsError(f"inputs: {', '.join(sorted(map(repr, named)))} name the cache's output or the "
                                f"sample it took, but the pipeline has no cache")
        out = {}
        if self.cache is not None:
            if sample is None:
                raise SettingsError("FramePipeline.finish: the cache needs the shaded sample")
            t0 = time.perf_counter()
            rs = self.cache.reproject_settings
            if frame.previous is not None and any(getattr(t.settings, "reproject", None) == rs
                                                  for t in self.techniques.values()):
                # shared with the techniques below: the cache's compiled step publishes the taps it
                # computes inside (else the first to ask makes them), never a second set
                frame.request_taps(rs)
            # background pixels are misses the caller did not shade: the cache takes 0 there
            hit = frame.gbuffer.hit
            # the mask as begin made it: then the record's counts answer what whole-image reductions would (a
            # layer changed in place since begin makes the cache's update raise StaleInputError)
            made = self._mask_made is not None and self._mask_made[0] is self.mask \
                and self._mask_made[1] == self.mask._version
            if rec.background:
                sample = self._zero_background(sample, hit)
            every = rec.converged == 0 if made else all_true(self.mask | ~hit)
            shaded = None if every else self.mask | ~hit
            out[CACHE_NAME] = self.cache.update(frame, sample, shaded)
            if named & {SAMPLE, FRESH}:
                fresh = torch.ones_like(hit) if shaded is None else shaded
                # the cache's output is a view of its buffers, valid until its next update: a tensor of its own
                marked = {SAMPLE: sample if shaded is None else torch.where(shaded, sample, out[CACHE_NAME]),
                          FRESH: fresh}
            rec.seconds[CACHE_NAME] = time.perf_counter() - t0
            rec.ran.append(CACHE_NAME)
        elif sample is not None:
            raise SettingsError("FramePipeline.finish: a sample without a cache to take it")
        for name, t in self.techniques.items():
            args = tuple((out[CACHE_NAME] if a is CACHED else marked[a]) if isinstance(a, _Input) else a
                         for a in inputs.get(name, ()))
            t0 = time.perf_counter()
            sets, shared = tap_sets_computed(), len(frame.computed_taps())
            out[name] = t.update(frame, *args)
            rec.seconds[name] = time.perf_counter() - t0
            own = tap_sets_computed() - sets - (len(frame.computed_taps()) - shared)
            if own:
                rec.own_tap_sets[name] = own
            rec.ran.append(name)
            reused = getattr(t, "reused", 0)
            if reused:
                rec.reused[name] = int(reused)
                why = getattr(t, "reused_reason", "static frame, history at its cap")
                rec.skipped[f"{name} samples"] = f"{int(reused)} pixels kept: {why}"
        rec.tap_sets = self._count_tap_sets(frame)
        rec.tap_settings = len(self._tap_settings())
        if rec.tap_sets > max(rec.tap_settings, 1):
            raise SettingsError(f"FramePipeline: frame {frame.index} computed {rec.tap_sets} reprojection tap sets "
                                f"for {rec.tap_settings} distinct ReprojectSettings (a technique bypassed Frame.taps)")
        self.records.append(rec)
        self.mask = None
        return out

    def _zero_background(self, sample: torch.Tensor, hit: torch.Tensor) -> torch.Tensor:
        """``torch.where(hit, sample, 0.0)``: one compiled pass into a buffer the pipeline keeps (the cache does
        not hold its sample past the update) for a float32 / float64 sample of the frame's ``(B, C, H, W)`` on
        the CPU; the torch expression elsewhere."""
        b, _, h, w = hit.shape
        if isinstance(sample, torch.Tensor) and sample.dim() == 4 and sample.shape[0] == b \
                and tuple(sample.shape[2:]) == (h, w) and sample.dtype in (torch.float32, torch.float64) \
                and not sample.requires_grad and sample.is_contiguous() and kernels.usable(sample, hit):
            buf = self._sample_buffer
            if buf is None or buf.shape != sample.shape or buf.dtype != sample.dtype:
                buf = self._sample_buffer = torch.empty_like(sample, memory_format=torch.contiguous_format)
            return kernels.masked_copy(sample, hit.contiguous(), buf)
        return torch.where(hit, sample, 0.0)

    def _count_tap_sets(self, frame: Frame) -> int:
        """Tap sets this frame computed: those in its memo, plus the one the cache's compiled step made
        inside (when the cache ran it, no shared taps of its settings exist)."""
        if frame.previous is None:
            return 0
        n = len(frame.computed_taps())
        if self.cache is not None and not frame.has_taps(self.cache.reproject_settings):
            n += 1
        return n

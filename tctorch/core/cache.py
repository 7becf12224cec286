"""The reprojection cache: a ``C``-channel signal accumulated over frames by reverse reprojection.

API summary (images ``(B, C, H, W)``; per-pixel scalars ``(B, 1, H, W)``):

* ``CacheSettings(reproject=ReprojectSettings(), accumulate=AccumulateSettings())`` — the miss
  tests and the exponential smoothing.
* ``ReprojectionCache(settings=None, *, dtype=torch.float32, device=None, **overrides)`` — a
  :class:`~tctorch.core.frame.TemporalTechnique`: ``update(frame, sample) -> mean`` once per
  frame; ``lookup(frame) -> Reprojection`` first when only the misses are to be shaded;
  ``reset()``; ``mean``, ``length``, ``variance()``, ``standard_error()``, ``valid``, ``alpha``,
  ``state()``.
* ``shade_misses(shader, valid, gbuffer, out, layers=None)`` — call ``shader`` on the missed
  pixels only, gathered to ``(N, C_l)`` rows, and scatter its result into ``out``.

Per frame, the history is reprojected through the taps of the frame pair
(:meth:`Frame.taps <tctorch.core.frame.Frame.taps>`, shared with every other technique that
asks for the same :class:`~tctorch.core.reproject.ReprojectSettings`) and blended with the sample
by :func:`~tctorch.core.accumulate.accumulate`. On the CPU, with float32/float64 buffers, no
blur/signal alpha bound and no taps of the frame asked for yet, one compiled pass
(:func:`tctorch.core.kernels.cache_step`) computes the taps, fetches the packed history and
blends, with the same results. That pass also writes this frame's depth-slope map (the next
frame's depth test reads it; its sign bit carries this frame's hits), kept on the frame
(:meth:`Frame.remember <tctorch.core.frame.Frame.remember>`) so that the next frame finds it on
its ``previous``. Where another technique asked for the frame's taps first, one compiled pass
(:func:`tctorch.core.kernels.fetch_blend`) fetches through those taps and blends; after a
:meth:`ReprojectionCache.lookup` the blend alone is compiled (:func:`tctorch.core.kernels.blend_step`).
The torch path (:func:`~tctorch.core.reproject.fetch` + :func:`~tctorch.core.accumulate.accumulate`)
is the reference and runs everywhere else.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from . import kernels
from .accumulate import AccumulateSettings, Accumulation, accumulate
from .checks import FLOAT_DTYPES, any_true, check_dtype, check_finite_sample, check_float, check_shape, check_tensor
from .errors import DTypeError, SettingsError, ShapeError
from .frame import Frame, TemporalTechnique
from .gbuffer import GBuffer
from .reproject import Reprojection, ReprojectionTaps, ReprojectSettings, fetch, geometry_dtype, still_taps, taps_kind

__all__ = ["SLOPE_MAP_KEY", "KERNEL_LAYER_KEY", "CacheSettings", "ReprojectionCache", "shade_misses", "kernel_layers",
           "slope_key", "frame_slope_map"]

SLOPE_MAP_KEY = "depth_slope_map"  # memo key prefix: (prefix, kernel dtype, slope scale, ids used, hits in the sign)
KERNEL_LAYER_KEY = "kernel_layer"  # memo key prefix: (prefix, layer name, kernel dtype)


@dataclass(frozen=True)
class CacheSettings:
    """The cache's two halves: how the history is reprojected, and how it is blended."""

    reproject: ReprojectSettings = field(default_factory=ReprojectSettings)  # filter and miss tests
    accumulate: AccumulateSettings = field(default_factory=AccumulateSettings)  # alpha, length, moments, bounds

    def __post_init__(self):
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")
        if not isinstance(self.accumulate, AccumulateSettings):
            raise SettingsError(f"accumulate: expected AccumulateSettings, got {type(self.accumulate).__name__}")


class ReprojectionCache(TemporalTechnique):
    """Frame-to-frame history of a ``C``-channel signal: preallocated, updated in place.

    Holds the accumulated mean, second moment, history length and squared-weight sum (one packed
    buffer), allocated at the first :meth:`update` from the sample's ``(B, C, H, W)``; a later
    frame of another shape raises :class:`~tctorch.core.errors.ShapeError` until :meth:`reset`.
    The previous frame's G-buffer and camera are ``frame.previous``'s (a
    :class:`~tctorch.core.frame.FrameStream` links the frames; ``FrameStream(copy=True)`` for a
    renderer that reuses its tensors). Per frame::

        mean = cache.update(frame, sample)        # reproject, test, blend

    or, to shade only the misses::

        rep = cache.lookup(frame)                 # reprojected mean, hit mask, taps
        ...shade the pixels where rep.valid is False (shade_misses)...
        mean = cache.update(frame, sample)        # the same taps and fetch, then the blend

    The history is used when ``frame.previous`` is the frame the cache last processed; otherwise
    (the first frame, a cut, a skipped frame) every pixel misses. The returned tensors are views
    of internal buffers, valid until the next call.

    Args:
        settings: :class:`CacheSettings`, or keyword overrides of its fields
            (``reproject=...``, ``accumulate=...``), not both.
        dtype: of the buffers and outputs (any float dtype; the compiled step needs float32 or float64
            and a G-buffer whose motion dtype promotes to it). A bfloat16 history is kept in float32
            (its rounding would stall the small steps of a slowly changing signal), the outputs of
            :meth:`update` in bfloat16; float16 histories stay float16.
        device: of the buffers (default: the CPU).

    >>> from tctorch.core.frame import FrameStream
    >>> cache = ReprojectionCache(reproject=ReprojectSettings(depth=False, normal=False, object_id=False))
    >>> gb = GBuffer(hit=torch.ones(1, 1, 2, 4, dtype=torch.bool), motion=torch.zeros(1, 2, 2, 4))
    >>> stream = FrameStream()
    >>> cache.update(stream.next(gb), torch.ones(1, 3, 2, 4)).shape
    torch.Size([1, 3, 2, 4])
    >>> cache.update(stream.next(gb), torch.zeros(1, 3, 2, 4))[0, 0, 0, 0].item()
    0.5
    """

    settings_class = CacheSettings

    def __init__(self, settings: CacheSettings | None = None, *, dtype: torch.dtype = torch.float32, device=None,
                 **overrides):
        super().__init__(settings, **overrides)
        if dtype not in FLOAT_DTYPES:
            raise DTypeError(f"dtype: expected a floating dtype, got {dtype}")
        self.dtype = dtype
        # a bfloat16 history stalls: its 8-bit mantissa rounds the small steps of an EMA of a slowly
        # changing signal away (a bias above 1e-3); it is kept in float32, the outputs in bfloat16
        self._storage = torch.float32 if dtype == torch.bfloat16 else dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.shape: tuple[int, int, int, int] | None = None  # (B, C, H, W) of the buffers
        self._shape_fixed = False  # False until the first update after construction / reset()
        self._sizes: list[int] = []
        self._state: torch.Tensor | None = None  # (B, S, H, W) packed: mean C | m2 C | length | weight_sq
        self._fetched: torch.Tensor | None = None  # the state reprojected into the current frame
        self._alpha: torch.Tensor | None = None
        self._valid: torch.Tensor | None = None
        self._fetched_for: Frame | None = None  # the frame whose lookup() filled _fetched / _valid
        # a static frame's lookup leaves the fetched history in _state itself (its misses zeroed in place)
        # instead of copying it into _fetched; the update then blends in place (the compiled blend: the
        # pixels that keep their history untouched) or from _state into _fetched and swaps (the torch path)
        self._in_place = False

    # ------------------------------------------------------------------ views
    @property
    def reproject_settings(self) -> ReprojectSettings:
        return self.settings.reproject

    @property
    def accumulate_settings(self) -> AccumulateSettings:
        return self.settings.accumulate

    def _require_buffers(self) -> None:
        if self._state is None:
            raise SettingsError("ReprojectionCache: no frame yet; update(frame, sample) allocates the buffers")

    def _parts(self, t: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The packed buffer ``t`` split into ``[mean, second_moment (if moments), length, weight_sq]`` views."""
        self._require_buffers()
        return torch.split(t, self._sizes, 1)

    @property
    def mean(self) -> torch.Tensor:
        """``(B, C, H, W)`` the accumulated signal (view)."""
        return self._parts(self._state)[0]

    @property
    def second_moment(self) -> torch.Tensor | None:
        """``(B, C, H, W)`` the accumulated square (view), ``None`` without moments."""
        return self._parts(self._state)[1] if self.accumulate_settings.moments else None

    @property
    def length(self) -> torch.Tensor:
        """``(B, 1, H, W)`` history length n, samples (view)."""
        return self._parts(self._state)[-2]

    @property
    def weight_sq(self) -> torch.Tensor:
        """``(B, 1, H, W)`` sum of the squared sample weights (view)."""
        return self._parts(self._state)[-1]

    @property
    def valid(self) -> torch.Tensor:
        """``(B, 1, H, W)`` bool: the hits of the last :meth:`lookup` / :meth:`update`."""
        self._require_buffers()
        return self._valid

    @property
    def alpha(self) -> torch.Tensor:
        """``(B, 1, H, W)`` the weight the sample got at the last :meth:`update` (1 at misses)."""
        self._require_buffers()
        return self._alpha

    def state(self) -> Accumulation:
        """The current :class:`~tctorch.core.accumulate.Accumulation` (views of the buffers)."""
        return Accumulation(self.mean, self.second_moment, self.length, self.weight_sq, self._alpha)

    def variance(self) -> torch.Tensor:
        """``(B, C, H, W)`` unbiased per-pixel sample variance (needs moments)."""
        return self.state().variance()

    def standard_error(self) -> torch.Tensor:
        """``(B, C, H, W)`` standard error of :attr:`mean` (needs moments)."""
        return self.state().standard_error()

    # ------------------------------------------------------------------ history bookkeeping
    def reset(self) -> None:
        """Forget the history (every pixel misses at the next frame); the next frame may have a new shape."""
        super().reset()
        if self._state is not None:
            self._state.zero_()
            self._fetched.zero_()
            self._alpha.fill_(1.0)
            self._valid.zero_()

    def _reset_history(self) -> None:
        self._fetched_for = None
        self._in_place = False

    def _release_shape(self) -> None:
        self._shape_fixed = False

    def _buffers_for(self, shape: tuple[int, int, int, int]) -> None:
        """Allocate the buffers for ``shape`` unless they have it (a new shape only after reset(): _check_inputs)."""
        if self.shape == shape:
            self._shape_fixed = True
            return
        b, c, h, w = shape
        self._sizes = [c] + ([c] if self.accumulate_settings.moments else []) + [1, 1]
        z = dict(dtype=self._storage, device=self.device)
        self._state = torch.zeros(b, sum(self._sizes), h, w, **z)
        self._fetched = torch.zeros_like(self._state)
        self._alpha = torch.ones(b, 1, h, w, **z)
        self._valid = torch.zeros(b, 1, h, w, dtype=torch.bool, device=self.device)
        self.shape, self._shape_fixed = shape, True

    def _check_layers(self, gb: GBuffer) -> None:
        """Raise unless ``gb`` has the layers the enabled miss tests read of a previous frame."""
        rs = self.reproject_settings
        for k, on in (("depth", rs.depth), ("normal", rs.normal), ("object_id", rs.object_id)):
            if on and getattr(gb, k) is None:
                raise SettingsError(f"ReprojectionCache: the G-buffer lacks {k!r}, which the {k} test of its "
                                    f"ReprojectSettings needs (or switch it off)")

    def _fetch(self, frame: Frame) -> ReprojectionTaps:
        """Reproject the packed history into ``frame`` through its shared taps; returns them. Where
        no technique made the taps yet and the compiled step applies to a moving frame, one pass
        computes them, fetches through them and publishes them (:meth:`Frame.publish_taps`)."""
        rs = self.reproject_settings
        previous = frame.previous
        if not frame.has_taps(rs) and previous is not None \
                and self._fused_mode(frame, previous, self._state) == "general":
            args, keep, taps = self._compiled_args(frame, previous, identity=False, publish=True)
            kernels.lookup_step(args, self._state, self._fetched, self._valid.view(torch.uint8))
            del keep
            frame.publish_taps(rs, taps)
            return taps
        taps = frame.taps(rs)
        # a still pair's taps read each pixel itself too (with weight 1 at its hits: the same values)
        self._in_place = taps.own_pixel and tuple(taps.source_size) == tuple(self._state.shape[2:]) \
            and self._state.dtype in (torch.float32, torch.float64) and kernels.usable(self._state, taps.valid)
        if self._in_place:
            # nothing moves: the history is already where this frame reads it; only its misses change
            # (to 0, as the fetch leaves them)
            kernels.zero_misses(self._state, taps.valid)
        else:
            fetch(self._state, taps, out=self._fetched)
        self._valid.copy_(taps.valid)
        return taps

    def _fetched_buf(self) -> torch.Tensor:
        """The packed history of the last fetch, reprojected into its frame (0 at misses)."""
        return self._state if self._in_place else self._fetched

    # ------------------------------------------------------------------ frame steps
    def lookup(self, frame: Frame) -> Reprojection:
        """The history reprojected into ``frame``, before its sample is known.

        Returns ``Reprojection(values, valid, taps)``: ``values`` ``(B, C, H, W)`` the reprojected
        mean (a view; 0 at misses), ``valid`` ``(B, 1, H, W)`` bool, ``taps`` the frame's shared
        taps (``None`` when the history does not belong to ``frame.previous``: all pixels miss).
        ``values`` is ``None`` before the cache holds buffers of the frame's size (its channel
        count comes with the first sample). The following :meth:`update` of the same frame reuses
        the fetch. On a static frame (identity taps) nothing is copied: ``values`` is a view of the
        history itself, whose misses are set to 0 (:attr:`mean` shows them so until the update).
        """
        previous = self.continues(frame)
        self._check_layers(frame.gbuffer)
        b, h, w = frame.shape
        fits = self.shape is not None and (self.shape[0], self.shape[2], self.shape[3]) == (b, h, w)
        if previous is not None:
            if not fits:
                raise ShapeError(f"ReprojectionCache.lookup: expected a frame of (B, H, W) = "
                                 f"{(self.shape[0], self.shape[2], self.shape[3])} like the history, got {(b, h, w)}; "
                                 f"call reset() before a frame of another shape")
            taps = self._fetch(frame)
            self._fetched_for = frame
            return Reprojection(self._parts(self._fetched_buf())[0], self._valid, taps)
        if not fits:
            return Reprojection(None, torch.zeros(b, 1, h, w, dtype=torch.bool, device=self.device), None)
        self._in_place = False
        self._fetched.zero_()
        self._valid.zero_()
        return Reprojection(self._parts(self._fetched)[0], self._valid, None)

    def fetched_buffer(self) -> torch.Tensor | None:
        """The packed fetched history of the last :meth:`lookup`, ``(B, 2C + 2, H, W)`` (mean, second moment,
        length, weight_sq, as :meth:`fetched_state` views it), contiguous float32 / float64; ``None`` without
        moments or buffers. Read-only: the following :meth:`update` blends from it."""
        if self._fetched is None or not self.accumulate_settings.moments or \
                self._fetched.dtype not in (torch.float32, torch.float64):
            return None
        return self._fetched_buf()

    def fetched_state(self) -> Accumulation:
        """The history of the frame of the last :meth:`lookup`, reprojected into it (views; 0 at misses).

        ``Accumulation(mean, second_moment, length, weight_sq, alpha)`` of the current frame's pixels
        before its sample is blended, e.g. for ``.converged(...)`` (which pixels need no new sample).
        """
        parts = self._parts(self._fetched_buf())
        moments = self.accumulate_settings.moments
        return Accumulation(parts[0], parts[1] if moments else None, parts[-2], parts[-1], self._alpha)

    def update(self, frame: Frame, sample: torch.Tensor, shaded: torch.Tensor | None = None) -> torch.Tensor:
        """Blend ``sample`` ``(B, C, H, W)`` float (finite everywhere) into the history; return the mean.

        ``shaded``: optional ``(B, 1, H, W)`` bool, the pixels whose sample was computed this frame;
        elsewhere the sample is not read and every pixel that hits keeps its reprojected history
        unchanged (mean, moments, length; ``alpha`` 0). ``shaded`` must include every miss (else
        :class:`~tctorch.core.errors.SettingsError`, the history unchanged). ``None``: every pixel
        was shaded. The returned tensor is a view, valid until the next call.
        """
        return super().update(frame, sample, shaded)

    def _check_inputs(self, frame: Frame, sample: torch.Tensor, shaded: torch.Tensor | None = None) -> None:
        check_float(sample, "sample")
        b, h, w = frame.shape
        check_shape(sample, [b, "C", h, w], "sample")
        if shaded is None:
            check_finite_sample(sample, "ReprojectionCache")
        else:
            check_dtype(shaded, [torch.bool], "shaded")
            check_shape(shaded, [b, 1, h, w], "shaded")
            # only the shaded pixels are read: the rest may hold anything
            check_finite_sample(sample, "ReprojectionCache", where=shaded)
        self._check_layers(frame.gbuffer)
        shape = tuple(sample.shape)
        if self._shape_fixed and shape != self.shape:
            raise ShapeError(f"ReprojectionCache: expected a sample of shape {self.shape} like the earlier frames, "
                             f"got {shape}; call reset() before a frame of another shape")

    def _step(self, frame: Frame, previous: Frame | None, sample: torch.Tensor,
              shaded: torch.Tensor | None = None) -> torch.Tensor:
        self._buffers_for(tuple(sample.shape))
        fetched = self._fetched_for is frame
        self._fetched_for = None
        if not fetched:
            self._in_place = False  # an earlier frame's lookup: its fetch is not this frame's
        if shaded is not None:
            if previous is not None and not fetched:
                self._fetch(frame)
            unshaded_misses = ~shaded & ~self._valid if previous is not None else ~shaded
            if any_true(unshaded_misses):
                raise SettingsError(f"ReprojectionCache.update: shaded leaves out {int(unshaded_misses.sum())} "
                                    f"pixels that miss the history (lookup(frame).valid is False there), which "
                                    f"have no value without their sample; shade every miss")
            sample = sample.to(self._storage)
            if previous is None or not self._blend_compiled(sample, shaded):
                sample = torch.where(shaded, sample, 0.0)  # the compiled blend reads no unshaded sample
            return self._blend(frame, previous, sample, shaded)
        if previous is not None and not fetched:
            # taps another technique already asked for are reused (fetch + blend), not recomputed
            # by the compiled step
            shared = frame.has_taps(self.reproject_settings)
            mode = None if shared else self._fused_mode(frame, previous, sample)
            if mode is not None:
                return self._fused_step(frame, previous, sample, identity=mode != "general", still=mode == "still")
            if shared:
                mean = self._shared_step(frame, sample)
                if mean is not None:
                    return mean
            self._fetch(frame)
        return self._blend(frame, previous, sample)

    def _blend(self, frame: Frame, previous: Frame | None, sample: torch.Tensor,
               shaded: torch.Tensor | None = None) -> torch.Tensor:
        """:func:`accumulate` of ``sample`` into the fetched history (none without ``previous``);
        hits outside ``shaded`` keep the fetched history."""
        s = self.accumulate_settings
        smp = sample.to(self._storage)
        in_place, self._in_place = self._in_place and previous is not None, False
        src = self._state if in_place else self._fetched  # the fetched history
        dst = self._fetched if in_place else self._state  # the new state (swapped in below when in place)
        if previous is not None and self._blend_compiled(smp, shaded):
            # in place, the compiled blend writes the history where it lies: the pixels that keep it
            # (a still frame's converged ones) are neither read nor written
            if in_place and shaded is not None:  # pixel by pixel: a refresh pattern leaves no run wholly kept
                kernels.blend_sparse(src, smp.contiguous(), self._valid, shaded.contiguous(), self.shape[1], s.moments,
                                     s.alpha, s.use_length, s.max_length, self._alpha)
                return self._output(self.mean)
            kernels.blend_step(src, smp.contiguous(), self._valid, shaded if shaded is None else
                               shaded.contiguous(), self.shape[1], s.moments, s.alpha, s.use_length, s.max_length,
                               src if in_place else dst, self._alpha)
            return self._output(self.mean)
        if previous is None:
            self._valid.zero_()
            acc = accumulate(smp, None, None, s)
        else:
            parts = self._parts(src)
            hist = Accumulation(parts[0], parts[1] if s.moments else None, parts[-2], parts[-1], self._alpha)
            motion = frame.gbuffer.motion if s.blur_tolerance is not None else None
            acc = accumulate(smp, hist, self._valid, s, motion)
        out = self._parts(dst)
        if shaded is not None and previous is not None:
            keep = self._valid & ~shaded
            for d, a, hist in zip(out, acc.packed(), self._parts(src)):
                d.copy_(torch.where(keep, hist, a))
            self._alpha.copy_(torch.where(keep, 0.0, acc.alpha))
        else:
            for d, a in zip(out, acc.packed()):
                d.copy_(a)
            self._alpha.copy_(acc.alpha)
        if in_place:
            self._state, self._fetched = dst, src
        return self._output(self.mean)

    def _blend_compiled(self, sample: torch.Tensor, shaded: torch.Tensor | None) -> bool:
        """True when :meth:`_blend` may run the compiled blend (``kernels.blend_step``): float32 /
        float64 buffers on the CPU, no blur / signal alpha bound, nothing recording a gradient."""
        s = self.accumulate_settings
        if s.blur_tolerance is not None or s.signal_tolerance is not None:
            return False
        if self._storage not in (torch.float32, torch.float64) or sample.dtype != self._storage:
            return False
        return kernels.size_ok(self.shape[2] * self.shape[3]) and kernels.usable(sample, shaded, self._fetched)

    def _shared_step(self, frame: Frame, sample: torch.Tensor) -> torch.Tensor | None:
        """The frame in one compiled pass on the frame's shared taps (fetch and blend,
        ``kernels.fetch_blend``; the identity: the blend alone); ``None`` where it does not apply
        (then the torch path runs)."""
        smp = sample.to(self._storage)
        if not self._blend_compiled(smp, None):
            return None
        taps = frame.taps(self.reproject_settings)
        if tuple(taps.source_size) != tuple(self.shape[2:]) or not kernels.usable(taps.weight):
            return None  # the torch fetch names the mismatch
        s = self.accumulate_settings
        smp, valid = smp.contiguous(), taps.valid.contiguous()
        if taps.own_pixel:  # each pixel reads itself: the blend alone
            kernels.blend_step(self._state, smp, valid, None, self.shape[1], s.moments, s.alpha, s.use_length,
                               s.max_length, self._fetched, self._alpha)
            self._valid.copy_(valid)
        else:
            kernels.fetch_blend(self._state, taps.index.contiguous(), taps.weight.to(self._storage).contiguous(),
                                valid, smp, self.shape[1], s.moments, s.alpha, s.use_length, s.max_length,
                                self._fetched, self._valid, self._alpha)
        self._state, self._fetched = self._fetched, self._state
        return self._output(self.mean)

    # ------------------------------------------------------------------ the compiled step
    def _fused_mode(self, frame: Frame, previous: Frame, sample: torch.Tensor) -> str | None:
        """``None`` (the torch path), ``"identity"`` (a static frame: no gather), ``"still"`` (a static frame whose
        jitter changed: no gather, the slope allowance) or ``"general"`` (:func:`~tctorch.core.reproject.taps_kind`)."""
        s, rs = self.accumulate_settings, self.reproject_settings
        gb, pgb = frame.gbuffer, previous.gbuffer
        if s.blur_tolerance is not None or s.signal_tolerance is not None:
            return None
        motion = gb.motion
        if self._storage not in (torch.float32, torch.float64) or motion is None or motion.numel() == 0:
            return None
        if geometry_dtype(motion.dtype) != self._storage or pgb.shape != gb.shape:
            return None
        needed = ([(gb, "prev_depth"), (pgb, "depth")] if rs.depth else []) + \
            ([(gb, "normal"), (pgb, "normal")] if rs.normal else []) + \
            ([(gb, "object_id"), (pgb, "object_id")] if rs.object_id else [])
        if any(getattr(g, k) is None for g, k in needed):
            return None  # the torch path names the missing layer
        if not kernels.size_ok(gb.shape[1] * gb.shape[2]):
            return None
        if not kernels.usable(sample, self._state, *(t for _, t in gb.items()), *(t for _, t in pgb.items())):
            return None
        return frame.taps_kind() if previous is frame.previous else taps_kind(motion, frame.camera, previous.camera)

    def _kernel_layers(self, frame: Frame) -> Callable[[str], torch.Tensor | None]:
        return kernel_layers(frame, self._storage)

    def _slope_key(self) -> tuple:
        return slope_key(self.reproject_settings, self._storage)

    def _slope_map(self, frame: Frame) -> torch.Tensor:
        return frame_slope_map(frame, self.reproject_settings, self._storage)

    def _compiled_args(self, frame: Frame, previous: Frame, identity: bool, publish: bool, store=None,
                       still: bool = False):
        """``(args, keep, taps)``: the argument block of a compiled pass over the frame pair (the layers
        converted once per frame, the previous frame's slope map from its memo) and the tensors it points
        into; with ``publish`` (never at the identity) also the empty :class:`ReprojectionTaps` the pass
        fills (else ``taps`` is None); ``store``: what :func:`kernels.cache_step` writes for the next frame;
        ``still`` (with ``identity``): the identity's pass with the slope allowance of a still pair whose jitter
        changed."""
        rs = self.reproject_settings
        with_slope = rs.depth and rs.slope_scale > 0
        prev_slope = self._slope_map(previous) if with_slope and (still or not identity) else None
        size = tuple(previous.gbuffer.shape[1:])
        taps = ReprojectionTaps(*kernels.taps_buffers(frame.shape, rs, self._storage, self.device), False, size) \
            if publish else None
        args, keep = kernels.reprojection_args(
            self._kernel_layers(frame), self._kernel_layers(previous), rs, size, identity=identity,
            prev_slope=prev_slope, prev_slope_hit=rs.background, store=store, store_slope_hit=rs.background,
            export=None if taps is None else (taps.index, taps.weight, taps.valid, taps.coords), still=still)
        return args, keep, taps

    def _fused_step(self, frame: Frame, previous: Frame, sample: torch.Tensor, identity: bool,
                    still: bool = False) -> torch.Tensor:
        s, rs = self.accumulate_settings, self.reproject_settings
        store, slope = None, None
        if rs.depth and rs.slope_scale > 0 and frame.gbuffer.depth is not None and not frame.known(self._slope_key()):
            # this frame's slope map, written by the same pass for the next frame
            cur = self._kernel_layers(frame)
            depth = cur("depth")
            slope = torch.empty_like(depth)
            store = {"cur_depth": depth, "cur_hit": cur("hit"), "slope": slope}
        # taps a later technique of the frame asked for (Frame.request_taps): published, not made again
        publish = not identity and frame.taps_requested(rs)
        args, keep, taps = self._compiled_args(frame, previous, identity, publish, store, still)
        smp = sample.to(self._storage).contiguous()
        kernels.cache_step(args, self.shape[1], s.moments, self._state, smp, s.alpha, s.use_length,
                           s.max_length, self._fetched, self._valid.view(torch.uint8), self._alpha)
        del keep, store
        if slope is not None:
            frame.remember(self._slope_key(), slope)
        if taps is not None:
            frame.publish_taps(rs, taps)
        elif still and frame.taps_requested(rs):  # the still taps follow from the hits the pass wrote
            frame.publish_taps(rs, still_taps(self._valid.clone(), rs, self._storage))
        self._state, self._fetched = self._fetched, self._state
        return self._output(self.mean)

    def _output(self, mean: torch.Tensor) -> torch.Tensor:
        """``mean`` in the cache's dtype (a view of the buffers, a converted copy for bfloat16)."""
        return mean if self._storage == self.dtype else mean.to(self.dtype)


# ---------------------------------------------------------------------------------- shading of misses
def shade_misses(shader: Callable[[dict, torch.Tensor], torch.Tensor], valid: torch.Tensor,
                 gbuffer: GBuffer | dict, out: torch.Tensor, layers: Sequence[str] | None = None) -> torch.Tensor:
    """Shade only the pixels where ``valid`` is False, in place in ``out``.

    The missed pixels are gathered: every requested G-buffer layer ``(B, C_l, H, W)`` becomes
    ``(N, C_l)`` rows (N = number of misses, row order = ``valid``'s flattened order), and
    ``shader(rows: dict[str, Tensor (N, C_l)], pixels: int64 Tensor (N, 3) of (b, i, j))`` must
    return ``(N, C)`` values, which are scattered into ``out`` ``(B, C, H, W)``. Nothing is called
    when nothing misses.

    Args:
        shader: the user's shading function on the subset.
        valid: ``(B, 1, H, W)`` bool cache hits.
        gbuffer: a :class:`GBuffer` or a dict of ``(B, C_l, H, W)`` layers.
        out: ``(B, C, H, W)`` buffer, written at the misses only.
        layers: names to pass (default: every layer present).
    Returns:
        ``out``.

    >>> out = torch.zeros(1, 1, 2, 2)
    >>> v = torch.tensor([[[[True, False], [False, True]]]])
    >>> gb = GBuffer(hit=v, depth=torch.full((1, 1, 2, 2), 3.0))
    >>> shade_misses(lambda r, p: r["depth"] * 2, v, gb, out)[0, 0].tolist()
    [[0.0, 6.0], [6.0, 0.0]]
    """
    check_dtype(valid, [torch.bool], "valid")
    d = check_shape(valid, ["B", 1, "H", "W"], "valid")
    check_shape(out, [d["B"], "C", d["H"], d["W"]], "out")
    src = gbuffer.layers() if isinstance(gbuffer, GBuffer) else dict(gbuffer)
    names = list(src) if layers is None else list(layers)
    b, h, w = d["B"], d["H"], d["W"]
    # the misses' (b, i, j) once; every layer is read and the result written through them (no
    # boolean-mask pass per layer; any strides)
    pix = (~valid[:, 0]).nonzero()
    if pix.shape[0] == 0:
        return out
    bi, ii, jj = pix.unbind(1)
    rows = {}
    for k in names:
        if k not in src or src[k] is None:
            raise SettingsError(f"shade_misses: layer {k!r} not in the G-buffer")
        t = src[k]
        check_shape(t, [b, "*", h, w], k)
        rows[k] = t[bi, :, ii, jj]  # (N, C_l): the advanced indices around a slice come first
    vals = shader(rows, pix)
    check_tensor(vals, "shader result")
    check_shape(vals, [pix.shape[0], out.shape[1]], "shader result")
    out[bi, :, ii, jj] = vals.to(out.dtype)
    return out


def kernel_layers(frame: Frame, dtype: torch.dtype) -> Callable[[str], torch.Tensor | None]:
    """``name -> frame's layer in the kernels' form`` (:func:`tctorch.core.kernels.kernel_layer`, floats in
    ``dtype``), converted once per frame and dtype (the next frame reads the same layers of its previous)."""
    def get(name: str) -> torch.Tensor | None:
        return frame.memo((KERNEL_LAYER_KEY, name, dtype),
                          lambda: kernels.kernel_layer(getattr(frame.gbuffer, name), dtype))

    return get


def slope_key(settings: ReprojectSettings, dtype: torch.dtype) -> tuple:
    """The memo key of a frame's depth-slope map as the compiled taps under ``settings`` read it."""
    return (SLOPE_MAP_KEY, dtype, settings.slope_scale, settings.object_id, settings.background)


def frame_slope_map(frame: Frame, settings: ReprojectSettings, dtype: torch.dtype) -> torch.Tensor:
    """``frame``'s depth-slope map as the compiled taps under ``settings`` read it (``(B, 1, H, W)`` ``dtype``;
    sign bit: the misses when the background test is on), made once per frame (a compiled cache step of
    the frame may have written it already)."""
    layer = kernel_layers(frame, dtype)

    def make() -> torch.Tensor:
        z = layer("depth")
        return kernels.slope_map(z, layer("object_id") if settings.object_id else None, settings.slope_scale,
                                 torch.empty_like(z), hit=frame.gbuffer.hit if settings.background else None)

    return frame.memo(slope_key(settings, dtype), make)


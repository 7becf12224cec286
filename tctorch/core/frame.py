"""The frame protocol: what every temporal technique receives per frame, and the bookkeeping they share.

Every stateful technique (the reprojection cache, the amortized supersampler, temporal SSAO, and the
techniques to come) is driven the same way::

    stream = FrameStream()                        # links successive frames
    cache = ReprojectionCache(accumulate=AccumulateSettings(alpha=0.1))  # settings + keyword overrides
    tssao = TemporalSSAO(samples=8)
    for gbuffer, camera, sample in frames:
        frame = stream.next(gbuffer, camera)      # cut=True at a camera cut
        mean = cache.update(frame, sample)        # one signature: update(frame, *inputs)
        ao = tssao.update(frame)                  # the same frame: the same taps, computed once

* :class:`Frame` — one frame's inputs: the :class:`~tctorch.core.gbuffer.GBuffer`, the
  :class:`~tctorch.core.camera.Camera` (optional), the frame before it (``previous``, ``None`` at
  the first frame and at a cut), and a per-frame memo. :meth:`Frame.taps` gives the reprojection
  taps of the pair (current, previous) for a :class:`~tctorch.core.reproject.ReprojectSettings`,
  computed once per distinct settings and shared by every technique that processes the frame;
  :meth:`Frame.memo` keeps any other per-frame derived data (a slope map, a prepared SSAO frame) so
  that the next frame finds it on its ``previous``.
* :class:`FrameStream` — makes the frames: :meth:`FrameStream.next` links a new frame to the last
  one (only the last two stay referenced), copies the G-buffer when the renderer reuses its
  tensors (``copy=True``), and records the tensors' versions so that an in-place change of a frame
  that is still needed as "previous" raises :class:`~tctorch.core.errors.StaleInputError`.
* :class:`TemporalTechnique` — the base of every stateful technique: ``settings_class`` (a frozen
  settings dataclass; ``Technique(settings=None, **overrides)`` validated once, by
  :func:`~tctorch.core.checks.resolve_settings`), :meth:`~TemporalTechnique.reset`, and
  :meth:`~TemporalTechnique.update` ``(frame, *inputs)``, which decides once whether the technique's
  history belongs to ``frame.previous`` (else the history is dropped: a cut, a skipped frame, a
  frame of another stream) and calls the subclass's ``_step(frame, previous, *inputs)``.

A technique holds its history *for one frame*: the frame it last processed. Processing a frame whose
``previous`` is another frame (or ``None``) starts the technique afresh, as :meth:`reset` does, so a
cut needs no call on every technique: ``stream.next(gb, cam, cut=True)`` is enough.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any, ClassVar

import torch

from . import kernels, reproject
from .camera import Camera
from .checks import check_bool, resolve_settings
from .errors import DTypeError, ShapeError, StaleInputError
from .gbuffer import GBuffer
from .reproject import (
    STATIC_MOTION_TOLERANCE,
    ReprojectionTaps,
    ReprojectSettings,
    motion_from_depth,
    reprojection_taps,
)

__all__ = ["DEFAULT_REPROJECT", "CAMERA_MOTION_KEY", "MOVING_KEY", "TAPS_KIND_KEY", "Frame", "FrameStream",
           "TemporalTechnique"]

DEFAULT_REPROJECT = ReprojectSettings()  # the taps' settings when a technique names none
# Frame.memo keys of the object-motion test (Frame.moving_objects), shared by every technique:
CAMERA_MOTION_KEY = ("motion_from_depth",)  # -> (motion, prev_depth) of a static scene, from the two cameras
MOVING_KEY = ("moving objects",)  # -> (B, 1, H, W) bool pixels whose motion is not the camera's alone
TAPS_KIND_KEY = "taps kind"  # Frame.memo key prefix -> the frame pair's taps_kind (with the gradient flag it read)


class Frame:
    """One frame's inputs, linked to the frame before it, with per-frame derived data computed once.

    Args:
        gbuffer: this frame's :class:`GBuffer`, layers ``(B, C, H, W)`` (``motion`` backward, pixels,
            towards ``previous``; what each technique reads is in its own docstring).
        camera: this frame's ``B`` (or 1) cameras, or ``None`` (techniques that need one say so).
        previous: the frame whose shading the techniques' histories hold, or ``None`` (first frame,
            cut). Made by :meth:`FrameStream.next`; a hand-built chain works the same.
        index: position of the frame in its stream (0, 1, ...; informative).
        scene_static: ``True`` if nothing but the camera moved since ``previous`` (techniques may
            skip work that only moving objects need), ``False`` if something may have moved,
            ``None`` to let each technique decide from the motion.

    The frame does not copy its tensors: do not modify them in place while the frame may still be
    used, as the current frame or as the next frame's ``previous`` (:class:`FrameStream` detects
    torch in-place changes).
    """

    __slots__ = ("gbuffer", "camera", "previous", "index", "scene_static", "_memo", "_versions")

    def __init__(self, gbuffer: GBuffer, camera: Camera | None = None, previous: Frame | None = None,
                 index: int = 0, scene_static: bool | None = None):
        if not isinstance(gbuffer, GBuffer):
            raise DTypeError(f"gbuffer: expected a tctorch.GBuffer, got {type(gbuffer).__name__}")
        if camera is not None and not isinstance(camera, Camera):
            raise DTypeError(f"camera: expected a tctorch.Camera or None, got {type(camera).__name__}")
        if camera is not None:  # every technique projects with it over the G-buffer's pixels
            b, h, w = gbuffer.shape
            if (camera.height, camera.width) != (h, w):
                raise ShapeError(f"camera: expected the G-buffer's image size {w}x{h}, got "
                                 f"{camera.width}x{camera.height}")
            if len(camera) not in (1, b):
                raise ShapeError(f"camera: expected {b} cameras (or 1 for all) like the G-buffer's batch, got "
                                 f"{len(camera)}")
        if previous is not None and not isinstance(previous, Frame):
            raise DTypeError(f"previous: expected a Frame or None, got {type(previous).__name__}")
        if scene_static is not None:
            check_bool(scene_static, "scene_static")
        self.gbuffer = gbuffer
        self.camera = camera
        self.previous = previous
        self.index = int(index)
        self.scene_static = scene_static
        self._memo: dict[Any, Any] = {}
        self._versions = [(name, t, t._version) for name, t in gbuffer.items()]

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(B, H, W)`` of the G-buffer."""
        return self.gbuffer.shape

    def check_unchanged(self) -> None:
        """Raise :class:`StaleInputError` if a torch in-place operation changed one of the frame's layers."""
        for name, t, version in self._versions:
            if t._version != version:
                raise StaleInputError(
                    f"frame {self.index}: the G-buffer layer {name!r} was modified in place after the frame was "
                    f"made (frames keep references, not copies); render each frame into new tensors, or use "
                    f"FrameStream(copy=True)")

    def memo(self, key: Any, make: Callable[[], Any]) -> Any:
        """The value stored under ``key`` for this frame, made by ``make()`` on the first request.

        ``key`` must be hashable and say everything the value depends on besides the frame (e.g.
        ``("slope", scale)``). Values live as long as the frame.
        """
        try:
            return self._memo[key]
        except KeyError:
            value = self._memo[key] = make()
            return value

    def remember(self, key: Any, value: Any) -> None:
        """Store ``value`` under ``key`` (a by-product a technique computed anyway, for later readers)."""
        self._memo[key] = value

    def known(self, key: Any) -> bool:
        """True if :meth:`memo` has a value for ``key`` (nothing is made)."""
        return key in self._memo

    def recall(self, key: Any, default: Any = None) -> Any:
        """The value stored under ``key``, or ``default`` if nothing made it (nothing is made)."""
        return self._memo.get(key, default)

    def has_taps(self, settings: ReprojectSettings | None = None) -> bool:
        """True if :meth:`taps` already computed the taps for ``settings`` (another technique asked first)."""
        return self.known(_taps_key(settings))

    def request_taps(self, settings: ReprojectSettings | None = None) -> None:
        """Say that techniques later in this frame will ask for the taps of ``settings``: a technique
        that computes those taps inside a fused pass of its own (the cache's compiled step) then
        publishes them (:meth:`publish_taps`) instead of leaving them to be computed again."""
        self._memo[("taps requested", _taps_key(settings)[1])] = True

    def taps_requested(self, settings: ReprojectSettings | None = None) -> bool:
        """True if :meth:`request_taps` asked for the taps of ``settings`` and none exist yet."""
        key = _taps_key(settings)
        return ("taps requested", key[1]) in self._memo and key not in self._memo

    def publish_taps(self, settings: ReprojectSettings | None, taps: ReprojectionTaps) -> None:
        """Store ``taps`` as this frame's taps for ``settings``, computed by a technique's own pass;
        they must be what :meth:`taps` would compute (the same bits), for every later reader takes
        them instead."""
        self._memo[_taps_key(settings)] = taps

    def computed_taps(self) -> list[ReprojectSettings]:
        """The settings whose taps :meth:`taps` computed for this frame so far (each once)."""
        return [k[1] for k in self._memo if isinstance(k, tuple) and len(k) == 2 and k[0] == "taps"]

    def taps(self, settings: ReprojectSettings | None = None) -> ReprojectionTaps | None:
        """The reprojection taps of this frame into ``previous`` (``None`` without a previous frame).

        Computed by :func:`~tctorch.core.reproject.reprojection_taps` with this frame's and the previous
        frame's G-buffers and cameras, once per distinct ``settings`` (a frozen dataclass: equal
        settings share one set of taps).
        """
        key = _taps_key(settings)
        prev = self.previous
        if prev is None:
            return None
        s = key[1]
        return self.memo(key, lambda: reprojection_taps(self.gbuffer, prev.gbuffer, s, self.camera, prev.camera))

    def taps_kind(self) -> str:
        """:func:`~tctorch.core.reproject.taps_kind` of this frame's ``motion`` and the two frames' cameras
        (``"identity"``, ``"still"`` or ``"general"``), made once per frame (its scan of the motion is the
        frame's static test, which the pipeline and the cache both read). Needs ``previous`` and a non-empty
        ``motion`` layer."""
        motion, prev = self.gbuffer.motion, self.previous
        # the answer for a still motion that records a gradient depends on the grad mode: part of the key
        key = (TAPS_KIND_KEY, bool(motion.requires_grad and torch.is_grad_enabled()))
        return self.memo(key, lambda: reproject.taps_kind(motion, self.camera, prev.camera))

    def camera_motion(self) -> tuple:
        """``(motion, prev_depth)`` a static scene would have between ``previous`` and this frame
        (:func:`~tctorch.core.reproject.motion_from_depth` of this frame's depth and the two cameras),
        made once per frame. Needs ``depth``, ``camera`` and ``previous.camera``."""
        prev = self.previous
        return self.memo(CAMERA_MOTION_KEY, lambda: motion_from_depth(self.gbuffer.depth, self.camera, prev.camera))

    def moving_objects(self) -> torch.Tensor:
        """``(B, 1, H, W)`` bool: hit pixels (finite positive ``depth``) whose ``motion`` differs from the
        camera's alone (:meth:`camera_motion`) by more than ``STATIC_MOTION_TOLERANCE`` px in a component
        (non-finite motion counts as moving), made once per frame.

        All False without a ``motion`` layer (nothing but the camera is known to move). Needs ``depth``,
        ``camera`` and ``previous.camera``.
        """
        def make() -> torch.Tensor:
            gb = self.gbuffer
            if gb.motion is None:
                return torch.zeros(gb.depth.shape, dtype=torch.bool, device=gb.depth.device)
            cam_motion, _ = self.camera_motion()
            motion, depth = gb.motion.to(cam_motion.dtype), gb.depth
            if cam_motion.dtype in (torch.float32, torch.float64) and depth.dtype == cam_motion.dtype \
                    and kernels.usable(motion, cam_motion, depth):
                # the same comparisons in one compiled pass
                return kernels.moving_mask(motion.contiguous(), cam_motion.contiguous(), depth.contiguous(),
                                           STATIC_MOTION_TOLERANCE)
            hit = torch.isfinite(depth) & (depth > 0)
            diff = (motion - cam_motion).abs().amax(1, keepdim=True)
            return ~(diff <= STATIC_MOTION_TOLERANCE) & hit

        return self.memo(MOVING_KEY, make)

    def next(self, gbuffer: GBuffer, camera: Camera | None = None, scene_static: bool | None = None) -> Frame:
        """The frame after this one (its ``previous`` is this frame, whose own ``previous`` is dropped)."""
        self.check_unchanged()
        self.previous = None  # only the last two frames stay referenced
        return Frame(gbuffer, camera, self, self.index + 1, scene_static)

    def __repr__(self) -> str:
        b, h, w = self.shape
        return (f"Frame(index={self.index}, B={b}, H={h}, W={w}, camera={self.camera is not None}, "
                f"previous={None if self.previous is None else self.previous.index})")


def _taps_key(settings: ReprojectSettings | None) -> tuple[str, ReprojectSettings]:
    """The memo key of the taps for ``settings`` (``None``: the defaults), validated."""
    s = DEFAULT_REPROJECT if settings is None else settings
    if not isinstance(s, ReprojectSettings):
        raise DTypeError(f"settings: expected ReprojectSettings, got {type(s).__name__}")
    return ("taps", s)


class FrameStream:
    """Makes successive :class:`Frame` s, each linked to the one before.

    Args:
        copy: copy every G-buffer layer on entry (for a renderer that writes each frame into the same
            tensors); without it the frames hold the caller's tensors, and an in-place change of the
            previous frame's layers raises :class:`StaleInputError` at the next :meth:`next`.
    """

    def __init__(self, copy: bool = False):
        self.copy = check_bool(copy, "copy")
        self.last: Frame | None = None

    def next(self, gbuffer: GBuffer, camera: Camera | None = None, cut: bool = False,
             scene_static: bool | None = None) -> Frame:
        """This frame, linked to the last one unless ``cut`` (or there is none)."""
        check_bool(cut, "cut")
        if not isinstance(gbuffer, GBuffer):
            raise DTypeError(f"gbuffer: expected a tctorch.GBuffer, got {type(gbuffer).__name__}")
        if self.copy:
            gbuffer = GBuffer(**{k: t.clone() for k, t in gbuffer.items()})
        last = self.last
        if last is None or cut:
            index = 0 if last is None else last.index + 1
            if last is not None:
                last.previous = None
            frame = Frame(gbuffer, camera, None, index, scene_static)
        else:
            frame = last.next(gbuffer, camera, scene_static)
        self.last = frame
        return frame

    def reset(self) -> None:
        """Forget the last frame: the next one starts a new sequence."""
        self.last = None


class TemporalTechnique(ABC):
    """Base of every stateful temporal technique (module notes).

    A subclass sets ``settings_class`` (a frozen dataclass validated in its ``__post_init__``) and
    implements:

    * ``_step(frame, previous, *inputs)`` — one frame. ``previous`` is ``frame.previous`` when the
      technique's history belongs to it, else ``None`` (start afresh: the history was already dropped
      by ``_reset_history``). Returns the technique's output for the frame.
    * ``_reset_history()`` — forget the history (buffers may be kept for reuse).
    * optionally ``_check_inputs(frame, *inputs)`` — validate the inputs before anything changes
      (raise a :mod:`tctorch.core.errors` error); the default accepts anything ``_step`` accepts.

    ``settings`` (an instance of ``settings_class``) or keyword overrides of its fields, not both.
    """

    settings_class: ClassVar[type]

    def __init__(self, settings=None, **overrides):
        self.settings = resolve_settings(self.settings_class, settings, overrides, exclusive=type(self).__name__)
        self._history: Frame | None = None
        self.frames = 0

    @property
    def history_frame(self) -> Frame | None:
        """The frame whose results the history holds (the last one processed; ``None`` after :meth:`reset`)."""
        return self._history

    def reset(self) -> None:
        """Forget the history: the next frame starts afresh and may have another shape."""
        self._history = None
        self.frames = 0
        self._reset_history()
        self._release_shape()

    @abstractmethod
    def _reset_history(self) -> None:
        """Forget the history (the subclass's buffers may stay allocated for reuse)."""

    @abstractmethod
    def _step(self, frame: Frame, previous: Frame | None, *inputs):
        """One frame (class notes); returns the technique's output for it."""

    def _check_inputs(self, frame: Frame, *inputs) -> None:  # noqa: B027 (an optional hook, not abstract)
        """Validate ``inputs`` for ``frame`` before any state changes (subclass hook; accepts all)."""

    def _release_shape(self) -> None:  # noqa: B027 (an optional hook, not abstract)
        """Let the next frame have another shape (subclass hook for techniques that fix their shape at their
        first frame): called by :meth:`reset` and when a frame does not continue the history (a cut, a
        skipped frame), whose history is dropped anyway; what :meth:`reset` restarts beside the history
        (a jitter schedule) goes on at such a frame."""

    def continues(self, frame: Frame) -> Frame | None:
        """``frame.previous`` if the technique's history belongs to it, else ``None`` (checks the frames).

        Raises :class:`DTypeError` if ``frame`` is not a :class:`Frame`, :class:`StaleInputError` if a
        layer of ``frame`` or of the previous frame was changed in place.
        """
        if not isinstance(frame, Frame):
            raise DTypeError(f"{type(self).__name__}: expected a tctorch Frame (FrameStream.next(gbuffer, "
                             f"camera)), got {type(frame).__name__}")
        frame.check_unchanged()
        previous = frame.previous
        if previous is None or previous is not self._history:
            return None
        previous.check_unchanged()
        return previous

    def update(self, frame: Frame, *inputs):
        """Process ``frame`` (with the technique's per-frame ``inputs``, e.g. a shaded sample).

        The history is used only if it belongs to ``frame.previous``; otherwise the technique
        starts afresh (as after :meth:`reset`: the frame may have another shape; a jitter schedule goes
        on). Invalid inputs raise before anything changes (but for the shape such a frame frees).
        """
        previous = self.continues(frame)
        if previous is None and (self._history is not None or self.frames):
            self._release_shape()
        self._check_inputs(frame, *inputs)
        if previous is None and (self._history is not None or self.frames):
            self._reset_history()
            self.frames = 0
        out = self._step(frame, previous, *inputs)
        self._history = frame
        self.frames += 1
        return out

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.settings!r})"


"""The functional ops of :mod:`tctorch.nn`: reprojection, an accumulation step with a tensor alpha, a recurrent cache.

Everything here is a pure function of its tensors (no module state), differentiable with respect to
every float input that can carry a gradient, and follows its inputs' device and dtype (``meta``
included, for shapes). The modules of :mod:`tctorch.nn.modules` hold settings only and call these.

* ``as_gbuffer(layers) -> GBuffer`` — a :class:`~tctorch.core.gbuffer.GBuffer` from a mapping of
  ``(B, C_l, H, W)`` layers (a frame of a :class:`~tctorch.utils.data.SequenceDataset` batch);
  keys that are not G-buffer layers are ignored.
* ``gbuffer_window(layers) -> list[GBuffer]`` — the ``T`` frames of a mapping of
  ``(B, T, C_l, H, W)`` layers (a ``DataLoader`` batch of windows).
* ``reproject_history(history, current, previous, settings=None, camera=None, prev_camera=None)``
  — :func:`tctorch.core.reproject.reproject` with G-buffers given as GBuffers or mappings.
* ``accumulate_step(sample, history, alpha, valid=None, length=None, use_length=True,
  max_length=HISTORY_LENGTH_MAX) -> AccumulationStep(mean, length, alpha)`` — one exponential
  smoothing step whose ``alpha`` is a tensor (per pixel and channel).
* ``CacheStep`` — what a per-frame alpha function receives inside :func:`recurrent_cache`.
* ``CacheState(mean, length, frame)`` — the state carried between windows; ``.detach()``.
* ``recurrent_cache(samples, gbuffers, alpha, state=None, ...) -> (means, state, alphas)`` — the
  cache over a ``(B, T, C, H, W)`` window, with truncated backpropagation through time.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import torch

from ..core.accumulate import HISTORY_LENGTH_MAX, ema, history_alpha, history_length
from ..core.camera import Camera
from ..core.checks import check_bool, check_dtype, check_float, check_int, check_range, check_shape, check_tensor
from ..core.errors import DTypeError, SettingsError, ShapeError
from ..core.frame import Frame
from ..core.gbuffer import GBuffer
from ..core.reproject import Reprojection, ReprojectSettings, fetch, reprojection_taps

__all__ = ["GBufferLike", "as_gbuffer", "gbuffer_window", "reproject_history", "AccumulationStep", "accumulate_step",
           "CacheStep", "CacheState", "recurrent_cache"]

GBufferLike = GBuffer | Mapping[str, torch.Tensor]


def as_gbuffer(layers: GBufferLike) -> GBuffer:
    """A :class:`GBuffer` of the G-buffer layers in ``layers`` (a GBuffer is returned as it is).

    ``layers`` maps names to ``(B, C_l, H, W)`` tensors (the layer names and dtypes of
    :class:`GBuffer`: ``hit`` bool, ids int32/int64, the rest float); other keys (``noisy``,
    ``reference``, ``sequence``, matrices, ...) are ignored. ``hit`` is required.

    >>> as_gbuffer({"hit": torch.ones(1, 1, 2, 3, dtype=torch.bool), "noisy": torch.zeros(1, 3, 2, 3)}).shape
    (1, 2, 3)
    """
    if isinstance(layers, GBuffer):
        return layers
    if not isinstance(layers, Mapping):
        raise DTypeError(f"layers: expected a GBuffer or a mapping of layers, got {type(layers).__name__}")
    if "hit" not in layers:
        raise SettingsError(f"layers: a G-buffer needs 'hit'; got keys {sorted(layers)}")
    return GBuffer(**{k: v for k, v in layers.items() if k in GBuffer.CHANNELS})


def gbuffer_window(layers: Mapping[str, torch.Tensor]) -> list[GBuffer]:
    """The ``T`` per-frame G-buffers of a window: ``layers`` maps names to ``(B, T, C_l, H, W)``.

    The layers are those of :func:`as_gbuffer` (other keys, and keys that are not 5-D, are
    ignored); frame ``t`` holds views ``layers[k][:, t]``. A :class:`~tctorch.utils.data.SequenceDataset`
    item batched by a ``DataLoader`` is such a mapping.

    >>> len(gbuffer_window({"hit": torch.ones(2, 4, 1, 3, 5, dtype=torch.bool)}))
    4
    """
    if not isinstance(layers, Mapping):
        raise DTypeError(f"layers: expected a mapping of (B, T, C, H, W) layers, got {type(layers).__name__}")
    found = {k: v for k, v in layers.items() if k in GBuffer.CHANNELS and isinstance(v, torch.Tensor) and v.dim() == 5}
    if "hit" not in found:
        raise SettingsError(f"layers: a window needs a 5-D 'hit' layer (B, T, 1, H, W); got keys {sorted(layers)}")
    dims: dict[str, int] = {}
    for k, v in found.items():
        check_shape(v, ["B", "T", GBuffer.CHANNELS[k], "H", "W"], k, dims)
    return [GBuffer(**{k: v[:, t] for k, v in found.items()}) for t in range(dims["T"])]


@torch.compiler.disable
def _frame_taps(frame: Frame, settings: ReprojectSettings | None):
    """``frame.taps(settings)`` outside any ``torch.compile`` graph: the taps' data-dependent tests
    (the static frame, the dispatch to the compiled CPU kernels) would only break the graph."""
    return frame.taps(settings)


@torch.compiler.disable
def _taps(current: GBuffer, previous: GBuffer, settings, camera, prev_camera):
    """:func:`reprojection_taps` outside any ``torch.compile`` graph (as :func:`_frame_taps`)."""
    return reprojection_taps(current, previous, settings, camera, prev_camera)


def reproject_history(history: torch.Tensor, current: GBufferLike, previous: GBufferLike,
                      settings: ReprojectSettings | None = None, camera: Camera | None = None,
                      prev_camera: Camera | None = None) -> Reprojection:
    """Reverse-reproject ``history`` into the current frame (taps + fetch of :mod:`tctorch.core.reproject`).

    Args:
        history: ``(B, C, H', W')`` float, any units: the previous frame's values.
        current, previous: G-buffers (or mappings of ``(B, C_l, H, W)`` layers, :func:`as_gbuffer`)
            of this frame and of the history's frame; the layers each miss test reads are listed
            in :mod:`tctorch.core.reproject`.
        settings: :class:`ReprojectSettings` (default: bilinear, every test on).
        camera, prev_camera: optional, for the static-frame test.
    Returns:
        ``Reprojection(values (B, C, H, W) with 0 at misses, valid (B, 1, H, W) bool, taps)``.
        Differentiable w.r.t. ``history`` and, through the bilinear weights, ``current.motion``
        (the hit mask itself is piecewise constant).

    >>> gb = {"hit": torch.ones(1, 1, 2, 2, dtype=torch.bool), "motion": torch.full((1, 2, 2, 2), 0.5)}
    >>> s = ReprojectSettings(depth=False, normal=False, object_id=False)
    >>> reproject_history(torch.arange(4.0).reshape(1, 1, 2, 2), gb, gb, s).values[0, 0].tolist()
    [[1.5, 2.0], [2.5, 3.0]]
    """
    check_tensor(history, "history")
    taps = _taps(as_gbuffer(current), as_gbuffer(previous), settings, camera, prev_camera)
    return Reprojection(fetch(history, taps), taps.valid, taps)


class AccumulationStep(NamedTuple):
    """Result of :func:`accumulate_step`.

    Fields:
        mean: ``(B, C, H, W)`` float, the smoothed signal (sample units).
        length: ``(B, 1, H, W)`` float, the history length, samples (1 at misses; ``None`` when
            no length was given).
        alpha: ``(B, C', H, W)`` float, the weight each sample got (1 at misses); ``C'`` is 1 or
            ``C``, as the given alpha.
    """

    mean: torch.Tensor
    length: torch.Tensor | None
    alpha: torch.Tensor


def _alpha_tensor(alpha, sample: torch.Tensor, name: str = "alpha") -> torch.Tensor:
    """``alpha`` (a float in [0, 1] or a float tensor of ``(B|1, C|1, H|1, W|1)``) as a tensor of the sample's dtype."""
    b, c, h, w = sample.shape
    if isinstance(alpha, torch.Tensor):
        check_float(alpha, name)
        if alpha.dim() != 4 or any(a not in (1, n) for a, n in zip(alpha.shape, (b, c, h, w))):
            raise ShapeError(f"{name}: expected a tensor broadcastable to (B, C, H, W) = {(b, c, h, w)} "
                             f"with 4 dims, got {tuple(alpha.shape)}")
        if alpha.device != sample.device:
            raise DTypeError(f"{name}: expected device {sample.device} like sample, got {alpha.device}")
        return alpha.to(sample.dtype)
    return torch.full((1, 1, 1, 1), check_range(alpha, name, 0.0, 1.0), dtype=sample.dtype, device=sample.device)


def accumulate_step(sample: torch.Tensor, history: torch.Tensor | None, alpha, valid: torch.Tensor | None = None,
                    length: torch.Tensor | None = None, use_length: bool = True,
                    max_length: float = HISTORY_LENGTH_MAX) -> AccumulationStep:
    """One exponential smoothing step, ``mean = lerp(history, sample, a)``, with a tensor ``alpha``.

    The math is :mod:`tctorch.core.accumulate`'s: with ``use_length`` and a ``length``, the weight
    is ``a = max(alpha, 1 / n)`` (:func:`~tctorch.core.accumulate.history_alpha`; ``n`` =
    :func:`~tctorch.core.accumulate.history_length`, the running mean of the first frames), else
    ``a = alpha``; at misses ``a = 1`` and the result is the sample (:func:`~tctorch.core.accumulate.ema`).

    Args:
        sample: ``(B, C, H, W)`` float, this frame's sample (any units).
        history: ``(B, C, H, W)`` float, the reprojected history (0 or anything at misses: never
            read there, NaN included), or ``None``: every pixel misses.
        alpha: float in [0, 1], or a float tensor broadcastable to ``(B, C, H, W)`` (per pixel
            ``(B, 1, H, W)`` or per pixel and channel ``(B, C, H, W)``), values in [0, 1] (not
            checked: a learned alpha is usually a sigmoid's output; a value outside extrapolates).
        valid: ``(B, 1, H, W)`` bool cache hits (``None``: all hit when ``history`` is given).
        length: ``(B, 1, H, W)`` float, the reprojected history length (samples), or ``None``.
        use_length: apply the ``1 / n`` start-up (needs ``length``).
        max_length: cap of the history length (>= 1).
    Returns:
        :class:`AccumulationStep`. Differentiable w.r.t. ``sample``, ``history`` and ``alpha``
        (``length`` carries no gradient: it counts hits).

    >>> s = accumulate_step(torch.ones(1, 3, 2, 2), torch.zeros(1, 3, 2, 2), torch.full((1, 3, 2, 2), 0.25))
    >>> s.mean[0, :, 0, 0].tolist()
    [0.25, 0.25, 0.25]
    """
    check_float(sample, "sample")
    d = check_shape(sample, ["B", "C", "H", "W"], "sample")
    b, _, h, w = d["B"], d["C"], d["H"], d["W"]
    check_bool(use_length, "use_length")
    check_range(max_length, "max_length", 1.0)
    a = _alpha_tensor(alpha, sample)
    if valid is None:
        valid = torch.full((b, 1, h, w), history is not None, dtype=torch.bool, device=sample.device)
    check_dtype(valid, [torch.bool], "valid")
    check_shape(valid, [b, 1, h, w], "valid")
    if history is None:
        history = torch.zeros_like(sample)
        valid = torch.zeros_like(valid)
    check_float(history, "history")
    check_shape(history, list(sample.shape), "history")
    n = None
    if length is not None:
        check_float(length, "length")
        check_shape(length, [b, 1, h, w], "length")
        n = history_length(length.detach().to(sample.dtype), valid, max_length)
        if use_length:
            a = history_alpha(n, a)
    a = torch.where(valid, a, 1.0)
    return AccumulationStep(ema(history, sample, a, valid), n, a)


class CacheStep(NamedTuple):
    """What an alpha function receives for frame ``t`` of :func:`recurrent_cache`.

    Fields:
        t: the frame's index in the window.
        sample: ``(B, C, H, W)`` this frame's sample.
        history: ``(B, C, H, W)`` the reprojected accumulated signal (0 at misses).
        valid: ``(B, 1, H, W)`` bool cache hits.
        length: ``(B, 1, H, W)`` float, this frame's history length if the pixel hits
            (reprojected length + 1, capped; 1 at misses), samples.
        gbuffer: the frame's :class:`GBuffer`.
    """

    t: int
    sample: torch.Tensor
    history: torch.Tensor
    valid: torch.Tensor
    length: torch.Tensor
    gbuffer: GBuffer


class CacheState(NamedTuple):
    """The state :func:`recurrent_cache` carries from one window to the next.

    Fields:
        mean: ``(B, C, H, W)`` float, the last frame's accumulated signal.
        length: ``(B, 1, H, W)`` float, its history length (samples).
        frame: the last :class:`~tctorch.core.frame.Frame` (its G-buffer and camera are what the
            next window's first frame reprojects from).
    """

    mean: torch.Tensor
    length: torch.Tensor
    frame: Frame

    def detach(self) -> CacheState:
        """The same state cut from the autograd graph (between windows of truncated BPTT)."""
        return CacheState(self.mean.detach(), self.length.detach(), Frame(self.frame.gbuffer, self.frame.camera))


AlphaSource = torch.Tensor | float | Callable[[CacheStep], torch.Tensor]


def recurrent_cache(samples: torch.Tensor, gbuffers: Mapping[str, torch.Tensor] | Sequence[GBuffer], alpha: AlphaSource,
                    state: CacheState | None = None, settings: ReprojectSettings | None = None,
                    cut: torch.Tensor | None = None, cameras: Sequence[Camera] | None = None,
                    truncate: int | None = None, use_length: bool = True,
                    max_length: float = HISTORY_LENGTH_MAX) -> tuple[torch.Tensor, CacheState, torch.Tensor]:
    """A reprojection cache run over a window of ``T`` frames, differentiably.

    Per frame ``t``: the carried mean and history length are reverse-reprojected through the taps
    of the frame pair (:meth:`Frame.taps <tctorch.core.frame.Frame.taps>`, one packed
    :func:`~tctorch.core.reproject.fetch`), the weight is ``alpha[:, t]`` or ``alpha(step)``
    (:class:`CacheStep`), and :func:`accumulate_step` blends the sample in.

    Args:
        samples: ``(B, T, C, H, W)`` float, the per-frame samples (any units; finite).
        gbuffers: a mapping of ``(B, T, C_l, H, W)`` layers (:func:`gbuffer_window`: a batch of
            :class:`~tctorch.utils.data.SequenceDataset` windows) or a sequence of ``T``
            :class:`GBuffer` s of ``(B, ., H, W)``; the layers the ``settings``' tests read.
        alpha: a float, a tensor ``(B|1, T, C|1, H, W)`` (one weight per frame, pixel and
            channel; values in [0, 1]), or a function ``alpha(step: CacheStep) -> (B, C|1, H, W)``
            called once per frame (e.g. a network; it sees the reprojected history).
        state: the :class:`CacheState` of the previous window (``None``: the window starts afresh).
        settings: the reprojection's :class:`ReprojectSettings`.
        cut: optional ``(B, T)`` bool; True where frame ``t`` of an element does not continue
            frame ``t - 1`` (a camera cut, a new sequence): every pixel of it misses.
        cameras: optional ``T`` cameras (for the static-frame test of the taps).
        truncate: ``k``: the carried mean is detached every ``k`` frames, so gradients flow
            through at most ``k`` frames of history (truncated BPTT inside the window); ``None``:
            through the whole window (and into ``state.mean`` unless it is detached).
        use_length, max_length: as :func:`accumulate_step`.
    Returns:
        ``(means (B, T, C, H, W), state, alphas (B, T, C', H, W))``: the accumulated signal of every
        frame, the state after the last frame (attached to the graph: call ``state.detach()``
        before the next window to truncate there), and the weights the samples got (1 at misses).

    >>> gb = {"hit": torch.ones(1, 3, 1, 2, 2, dtype=torch.bool), "motion": torch.zeros(1, 3, 2, 2, 2)}
    >>> s = ReprojectSettings(depth=False, normal=False, object_id=False)
    >>> means, state, _ = recurrent_cache(torch.ones(1, 3, 1, 2, 2), gb, 0.5, settings=s)
    >>> means.shape, state.length[0, 0, 0, 0].item()
    (torch.Size([1, 3, 1, 2, 2]), 3.0)
    """
    check_float(samples, "samples")
    d = check_shape(samples, ["B", "T", "C", "H", "W"], "samples")
    b, t_len, c, h, w = d["B"], d["T"], d["C"], d["H"], d["W"]
    if t_len == 0:
        raise ShapeError(f"samples: expected T >= 1 frames, got {tuple(samples.shape)}")
    frames_gb = gbuffer_window(gbuffers) if isinstance(gbuffers, Mapping) else list(gbuffers)
    if len(frames_gb) != t_len or not all(isinstance(g, GBuffer) for g in frames_gb):
        raise ShapeError(f"gbuffers: expected {t_len} G-buffers (one per frame), got {len(frames_gb)}")
    for i, g in enumerate(frames_gb):
        if g.shape != (b, h, w):
            raise ShapeError(f"gbuffers[{i}]: expected (B, H, W) = {(b, h, w)} like samples, got {g.shape}")
    if cameras is not None and len(cameras) != t_len:
        raise ShapeError(f"cameras: expected {t_len} cameras, got {len(cameras)}")
    if truncate is not None:
        check_int(truncate, "truncate", 1)
    if cut is not None:
        check_dtype(cut, [torch.bool], "cut")
        check_shape(cut, [b, t_len], "cut")
    if isinstance(alpha, torch.Tensor):
        check_float(alpha, "alpha")
        check_shape(alpha, ["B'", t_len, "C'", h, w], "alpha")
        if alpha.shape[0] not in (1, b) or alpha.shape[2] not in (1, c):
            raise ShapeError(f"alpha: expected (B|1, T, C|1, H, W) with B = {b}, C = {c}, got {tuple(alpha.shape)}")
    elif not (callable(alpha) or isinstance(alpha, (int, float))):
        raise DTypeError(f"alpha: expected a float, a tensor or a function of a CacheStep, got {type(alpha).__name__}")
    if state is not None:
        if not isinstance(state, CacheState):
            raise DTypeError(f"state: expected a CacheState, got {type(state).__name__}")
        check_shape(state.mean, [b, c, "H'", "W'"], "state.mean")
        check_shape(state.length, [b, 1, "H'", "W'"], "state.length")
    check_tensor(samples, "samples")

    previous = state.frame if state is not None else None
    mean = state.mean if state is not None else None
    length = state.length if state is not None else None
    means, alphas = [], []
    frame = None
    for t in range(t_len):
        if previous is not None:
            previous.previous = None  # only the last two frames stay referenced (as FrameStream.next)
        frame = Frame(frames_gb[t], cameras[t] if cameras is not None else None, previous, t)
        sample = samples[:, t]
        taps = _frame_taps(frame, settings) if previous is not None else None
        if taps is None:
            hist = torch.zeros_like(sample)
            n_hist = torch.zeros(b, 1, h, w, dtype=sample.dtype, device=sample.device)
            valid = torch.zeros(b, 1, h, w, dtype=torch.bool, device=sample.device)
        else:
            if truncate is not None and t % truncate == 0:
                mean = mean.detach()
            packed = fetch(torch.cat((mean.to(sample.dtype), length.detach().to(sample.dtype)), 1), taps)
            hist, n_hist = packed[:, :c], packed[:, c:]
            valid = taps.valid
        if cut is not None:
            valid = valid & ~cut[:, t].view(b, 1, 1, 1)
        if callable(alpha) and not isinstance(alpha, torch.Tensor):
            step = CacheStep(t, sample, torch.where(valid, hist, 0.0), valid,
                             history_length(n_hist, valid, max_length), frames_gb[t])
            a = alpha(step)
            check_tensor(a, "alpha(step)")
        elif isinstance(alpha, torch.Tensor):
            a = alpha[:, t]
        else:
            a = float(alpha)
        res = accumulate_step(sample, hist, a, valid, n_hist, use_length, max_length)
        mean, length = res.mean, res.length
        means.append(mean)
        alphas.append(res.alpha.expand(b, -1, h, w))
        previous = frame
    frame.previous = None  # the carried frame keeps no earlier frame alive
    return torch.stack(means, 1), CacheState(mean, length, frame), torch.stack(alphas, 1)

"""Amortized supersampling (Yang, Nehab, Sander, Sitthi-amorn, Lawrence, Hoppe, SIGGRAPH Asia 2009).

One jittered sample per pixel per frame; the jitter cycles over the four quadrants of the pixel
(``SUBPIXEL_OFFSETS``, the 2x2 grid), and four sub-pixel buffers at screen resolution — a 2x2
higher-resolution cache — each hold the samples of one quadrant. Each frame only the buffer of
this frame's jitter is updated, so every buffer is updated once every four frames. With
``quadrant_jitter > 0`` the sample also moves inside its quadrant (a Halton sequence), so each
buffer entry becomes a running estimate of its quadrant's mean, filed at the quadrant centre; with
0 the samples sit on the 2x2 grid and a static scene converges to 2x2 supersampling.

1. Reprojection, chained. Every buffer keeps its samples where they were taken (in the frame of
   its last update, up to four frames ago). Per frame one set of reverse-reprojection taps
   (:func:`tctorch.core.reproject.reprojection_taps`, the jitter difference of the two frames added to
   the motion so the taps are exact for jittered G-buffers) carries, for every buffer, the
   displacement from the current sample's image position to that frame and a flag that every
   step since hit the cache (:func:`tctorch.core.reproject.fetch`, normalised over the reachable
   taps). The signal itself is resampled only once, when it is read. The default
   :class:`ReprojectSettings` switch the occluder test off (half-pixel jitter shifts put taps
   across every silhouette each frame); the outside test is applied with ``EDGE_SLACK``.
   A still view (the scene and the camera still, only the jitter changed: ``is_static``) has nothing to
   carry: every buffer's entries are filed where they were and its displacement is unchanged, so with
   ``still_chain`` (the default) the state stays as it is and no taps are computed. The taps of the jitter
   change alone would re-test each silhouette at a half-pixel shift and drop a still quadrant's history
   there every frame (``still_chain=False``: that path, for comparison; the PSNR of both against a 2x2
   supersampled reference: benchmarks/pipeline.py ``--supersample``, the README's table). A still view is
   decided from the motion and the cameras alone, as everywhere in tctorch, so ``still_chain`` trusts the
   motion: a surface that appears or changes where the motion says nothing moved (an object spawned in
   place, a geometry switch) keeps the history there, where the chain's depth / normal / id tests would drop
   it; such a frame needs ``still_chain=False`` (or a reset). A per-pixel test cannot tell that case from a
   silhouette's own pixels, whose surface changes with the jitter every frame.
2. Reconstruction. For a target sub-pixel position ``x`` of the current pixel, each buffer's
   sample nearest to ``x + displacement`` is read and weighted with a tent of radius one
   sub-pixel spacing (half a pixel) — the four buffers interleave on the fine grid, so this is a
   bilinear reconstruction on the 2x2 grid: a quarter of the blur variance of resampling at
   screen resolution.
3. Update. The current buffer gets ``lerp(R, sample, alpha)`` with ``R`` reconstructed at the
   current sample's position from all four buffers, by :func:`tctorch.core.accumulate.accumulate`
   (with second moments): history length for the start-up running mean, ``alpha`` raised by
   the blur bound (on the fine grid) and by the signal-residual bound, whose tolerance grows
   by ``signal_sigma`` standard deviations of the entry's own samples (a quadrant crossed by an
   edge sees the edge contrast between its samples: aliasing, not a change).
   Silhouettes: a quadrant there holds several objects, so ``R`` may use the entries of any
   object among the current pixel's 3x3 samples that moves like it (within
   ``MIX_MOTION_TOLERANCE``); others' entries are left out as a disocclusion would be.
   Background pixels keep history too (``background_history``), reprojected with the
   G-buffer's motion there, and a chain broken where three surfaces meet is refilled from a
   neighbour of the same object (``_repair``). Held still, with the signal bound off, >= 99 % of
   the pixels are then exactly the plain mean of their samples (tests/tctorch/test_supersample.py).
4. Output. The mean of the four sub-pixel values of each pixel: the updated buffer's, and the
   three others reconstructed at their positions (the current sample where nothing hits). At a
   background sample next to an object that moves otherwise, the object's entries are read too,
   through a neighbour's chain on the object (``cover_silhouettes``), so the part of the pixel the
   object covers keeps its coverage instead of eroding to background.

With ``dilate=True`` background pixels next to geometry take the reprojection layers of their
nearest-depth 3x3 neighbour (:func:`dilate_background`, the depth/motion dilation FSR 2 uses).
It is off by default: against the 64 spp reference of benchmarks/supersample.py it changes
nothing held still and little in motion.
Disocclusions show the current sample (or the entries of the objects around them).

Cost (figures: benchmarks/supersample_speed.py): the two reconstructions are the bulk of an
update. On CPU tensors without gradients (and the compiled kernels built and switched on,
:func:`tctorch.core.kernels.usable`) each is one compiled pass over the pixels
(:func:`tctorch.core.kernels.ss_reconstruct`, csrc ``supersample_body.h``), and so are the chain
step with its taps (:func:`tctorch.core.kernels.ss_chain_taps`: each pixel's reprojection taps, of the
hit set at hits and of the background set elsewhere, computed chunk by chunk by the kernel of
:func:`~tctorch.core.reproject.reprojection_taps` and used at once, never written out; then the outside
test, the fetch and the normalisation; a static frame pair, whose taps are the identity, runs
:func:`tctorch.core.kernels.ss_chain` on the taps of ``reprojection_taps``), the repair of broken
chains (:func:`tctorch.core.kernels.ss_repair`), the allowed codes
(:func:`tctorch.core.kernels.ss_allowed`), the update of the current buffer
(:func:`tctorch.core.kernels.ss_update`: the signal bound's residual, box and alpha and
:func:`tctorch.core.accumulate.accumulate`, written into the buffer, with the entries' spread in float32: both
paths take its square root correctly rounded, :func:`tctorch.core.kernels.rounded_sqrt`; in float64 it is
torch's root, passed in) and the output
(:func:`tctorch.core.kernels.ss_output`); they follow the torch code operation by operation and give
its bits (its channel means are sums in channel order, :func:`_channel_mean`: ``Tensor.mean`` changes
its order with C), but for the sign of a zero sum where the reconstruction of a still view skips the buffers
of tent weight 0 (the same values). The torch path
stays the reference and the fallback (other devices, gradients, ``kernels.set_enabled(False)``,
``TCTORCH_NATIVE=0``): its reconstructions run in row bands over work tensors kept by the instance (with the chain's,
~40 floats per pixel at C = 3), read only the fields they need (the output only the values of
the other three buffers) and test each pixel's distinct allowed ids (nearly always one). Broken
chains and mixed neighbourhoods are few and handled at those pixels only.

API summary (images ``(B, C, H, W)``; the renderer is the caller's):

* ``SUBPIXEL_OFFSETS``, ``SCHEDULE``, ``subpixel_jitter(frame, quadrant_jitter) -> (jx, jy)`` pixels;
* ``SupersampleSettings`` — alpha, in-quadrant jitter, blur and signal tolerances, history cap,
  reprojection settings, dilation;
* ``dilate_background(gbuffer) -> GBuffer``;
* ``AmortizedSupersampler(settings=None, *, dtype, device, **fields)`` (a
  :class:`~tctorch.core.frame.TemporalTechnique`): ``next_jitter()``,
  ``update(frame, sample) -> (B, C, H, W)``, ``reset()``, ``frames``, ``buffers`` (the four
  sub-pixel buffers), ``last_valid``.

    stream, ss = FrameStream(), AmortizedSupersampler()
    for t in range(T):
        cam = camera(t).with_jitter(ss.next_jitter())
        gb = render(cam, t, prev=...)                       # motion, prev_depth
        image = ss.update(stream.next(gb, cam), shade(gb))

The jitter schedule is the supersampler's own: :meth:`~AmortizedSupersampler.next_jitter` is
asked before the frame is rendered, so it advances with every update and restarts only at
:meth:`~AmortizedSupersampler.reset`; a cut (or a skipped frame) empties the buffers and the
schedule goes on. The processed G-buffer and id codes of a frame are kept on the frame
(:meth:`~tctorch.core.frame.Frame.memo`), where the next frame's update finds them.

Not differentiable across frames: the buffers are written in place (gradients reach the current
sample's contribution within one call only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch

from ..core import kernels, window
from ..core.accumulate import AccumulateSettings, Accumulation, accumulate
from ..core.camera import halton_jitter, pixel_grid
from ..core.checks import (
    all_true,
    any_rows,
    any_true,
    check_bool,
    check_dtype,
    check_finite_sample,
    check_float,
    check_int,
    check_range,
    check_same_device,
    check_shape,
)
from ..core.errors import DeviceError, DTypeError, SettingsError, ShapeError
from ..core.frame import Frame, TemporalTechnique
from ..core.gbuffer import BACKGROUND_ID, GBuffer

# the fused chain (AmortizedSupersampler._chain_fused) computes its taps itself: it checks their layers and
# counts its sets (count_tap_sets, tap_sets_computed) as reprojection_taps does
from ..core.reproject import (
    ReprojectionTaps,
    ReprojectSettings,
    check_taps_inputs,
    count_tap_sets,
    fetch,
    is_static,
    reprojection_taps,
)

__all__ = [
    "SUBPIXEL_OFFSETS", "SCHEDULE", "FINE_SPACING", "MIN_TENT_WEIGHT", "CHAIN_MIN_WEIGHT", "REPROJECTION_LAYERS",
    "UNWRITTEN", "MIN_SIGNAL_SAMPLES", "NO_ID", "EDGE_SLACK", "HALTON_PHASES", "SIGNAL_SIGMA_FACTOR",
    "MIX_MOTION_TOLERANCE", "NEIGHBOURHOOD", "BAND_PIXELS", "subpixel_jitter", "SupersampleSettings",
    "dilate_background", "LAYERS_KEY", "IDS_KEY", "AmortizedSupersampler",
]

# ------------------------------------------------------------------------------------ constants
SUBPIXEL_OFFSETS = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))  # pixels: the 2x2 grid
SCHEDULE = (0, 3, 1, 2)  # buffer updated at frame t is SCHEDULE[t % 4]: diagonal partners follow each other
FINE_SPACING = 0.5  # pixels between neighbouring sub-pixel samples (the tent radius)
MIN_TENT_WEIGHT = 0.01  # a reconstruction hits only if its valid taps keep this much tent weight
CHAIN_MIN_WEIGHT = 0.5  # a buffer stays reachable if its reachable taps hold this much of the bilinear weight
REPROJECTION_LAYERS = ("hit", "depth", "motion", "prev_depth", "normal", "object_id")  # what the chain reads
UNWRITTEN = -2.0  # id code of a sub-pixel buffer entry that holds no sample yet (ids are >= -1)
MIN_SIGNAL_SAMPLES = 4.0  # samples an entry needs before the residual test trusts its spread
NO_ID = -3.0  # id code of the pixels beyond the image edge in a neighbourhood (matches no entry)
EDGE_SLACK = 1e-3  # px: the jitter shift puts taps exactly on the image edge; rounding must not make them "outside"
HALTON_PHASES = 1 << 20  # the in-quadrant Halton sequence never cycles in practice
SIGNAL_SIGMA_FACTOR = 1.0  # the residual must also exceed this many deviations of the entry's samples:
#                            edge aliasing is not a change
MIX_MOTION_TOLERANCE = 0.1  # px/frame: neighbours moving alike within this may share a quadrant's entries
NEIGHBOURHOOD = 3  # px: a buffer entry may hold any object seen in this window of current samples
#                    (silhouettes mix objects)
BAND_PIXELS = 1 << 17  # (target, buffer, pixel) triples per band of the reconstruction: few ops per pixel,
#                        so a band is sized for its temporaries to stay in cache


def subpixel_jitter(frame: int, quadrant_jitter: float = 0.0) -> tuple[float, float]:
    """Jitter (pixels, x and y) of ``frame``: its quadrant's centre plus an offset inside the quadrant.

    The quadrant is ``SUBPIXEL_OFFSETS[SCHEDULE[frame % 4]]``; the offset is the Halton(2, 3)
    point of that quadrant's update count ``frame // 4`` (:func:`tctorch.core.camera.halton_jitter`,
    never repeating), scaled by ``quadrant_jitter`` (0: the quadrant centre, the 2x2 grid; 1: the
    whole quadrant, half a pixel wide).

    >>> [subpixel_jitter(t) for t in range(2)]
    [(-0.25, -0.25), (0.25, 0.25)]
    """
    q = check_range(quadrant_jitter, "quadrant_jitter", 0.0, 1.0)
    cx, cy = SUBPIXEL_OFFSETS[SCHEDULE[int(frame) % 4]]
    if q == 0.0:
        return cx, cy
    dx, dy = halton_jitter(int(frame) // 4, phases=HALTON_PHASES)
    return cx + q * FINE_SPACING * dx, cy + q * FINE_SPACING * dy


def _default_reproject() -> ReprojectSettings:
    # The occluder test (a pixel misses if taps in front of it carry weight) is off: every frame's
    # jitter change shifts the taps by half a pixel, so at each silhouette and on steep floors the
    # taps straddle two depths and the test would refuse history there every frame. The per-tap
    # depth test still drops the taps on other surfaces, and the id codes of the entries keep
    # objects that are not among a pixel's 3x3 current samples (or move otherwise) out of it.
    return ReprojectSettings(occluder_weight=1.0)


@dataclass(frozen=True)
class SupersampleSettings:
    """Amortized supersampling knobs (Yang et al. 2009; values chosen by benchmarks/supersample.py)."""

    alpha: float = 0.05  # minimum weight of a new sample per update of its buffer (one update per 4 frames)
    quadrant_jitter: float = 1.0  # in-quadrant jitter (0: quadrant centres, the 2x2 grid; 1: the whole quadrant)
    #   (the 2x2 grid and a higher alpha lower the error in motion but stop the convergence held still:
    #   the defaults are the best held-still setting measured by benchmarks/supersample.py, which
    #   records both)
    max_length: float = 64.0  # cap of the per-buffer history length (start-up running mean 1/n above alpha)
    blur_tolerance: float | None = 0.03  # tau_b, px^2: raise alpha so resampling blur stays below it (None: off;
    #                                      it acts where the displacements are fractional: not on a view whose
    #                                      motion says it is still, where they are 0)
    signal_tolerance: float | None = 0.05  # tau_eps, sample units: raise alpha where the signal changed (None: off)
    signal_radius: int = 2  # box radius (px) smoothing the residual before the tau_eps test
    background_history: bool = True  # background pixels keep history too (they reproject with the
    #                                  G-buffer's motion there)
    signal_sigma: float = SIGNAL_SIGMA_FACTOR  # tau_eps is raised by this many standard deviations of
    #                                            each entry's own samples
    signal_restart: bool = True  # where the signal bound raises alpha to a (a change), the entry's history length
    #                              is capped at (1 / a - 1) signal_restart_keep first: the samples after the change
    #                              then average as a
    #                              running mean (1/n) instead of letting what is left of it in at the minimum alpha
    #                              (with tau_eps 0.05 and radius 2, chosen together by benchmarks/supersample.py's
    #                              lighting_step: False with 0.1 and 1 is its amortized_no_restart row)
    signal_restart_keep: float = 0.25  # of the restart's cap 1 / a - 1, the fraction kept: 1 lets the bound's own
    #                                    lerp stand (what is left of the change then averages out as 1/n), 0
    #                                    restarts at the new sample; between, a change gets in faster at the cost
    #                                    of noise where the bound fires on noise (benchmarks/supersample.py's notes)
    dilate: bool = False  # background pixels next to geometry reproject with their nearest-depth neighbour
    #                       (off: no gain on benchmarks/supersample.py)
    cover_silhouettes: bool = True  # background samples next to an object moving otherwise also read its
    #                                 entries through its chain (AmortizedSupersampler._cover): no eroded edges
    reproject: ReprojectSettings = field(default_factory=_default_reproject)  # cache-miss tests of each step
    still_chain: bool = True  # a still view (scene and camera still, the jitter aside: is_static) carries
    #                           every buffer's displacement and reach as they are, without the chain's taps
    #                           (False: the taps of the jitter change, as in motion; see _step). It trusts the
    #                           motion: surfaces that change without motion need False (module notes)

    def __post_init__(self):
        check_range(self.alpha, "alpha", 0.0, 1.0, lo_open=True)
        check_range(self.quadrant_jitter, "quadrant_jitter", 0.0, 1.0)
        check_range(self.max_length, "max_length", 1.0)
        if self.blur_tolerance is not None:
            check_range(self.blur_tolerance, "blur_tolerance", 0.0, lo_open=True)
        if self.signal_tolerance is not None:
            check_range(self.signal_tolerance, "signal_tolerance", 0.0, lo_open=True)
            if isinstance(self.signal_tolerance, bool) or not math.isfinite(self.signal_tolerance):
                raise SettingsError("signal_tolerance: expected a finite number > 0 or None, "
                                    f"got {self.signal_tolerance!r}")
        check_int(self.signal_radius, "signal_radius", 0)
        check_bool(self.background_history, "background_history")
        check_range(self.signal_sigma, "signal_sigma", 0.0)
        if isinstance(self.signal_sigma, bool) or not math.isfinite(self.signal_sigma):
            raise SettingsError(f"signal_sigma: expected a finite number >= 0, got {self.signal_sigma!r}")
        check_bool(self.dilate, "dilate")
        check_bool(self.cover_silhouettes, "cover_silhouettes")
        check_bool(self.still_chain, "still_chain")
        check_bool(self.signal_restart, "signal_restart")
        check_range(self.signal_restart_keep, "signal_restart_keep", 0.0, 1.0)
        if not isinstance(self.reproject, ReprojectSettings):
            raise SettingsError(f"reproject: expected ReprojectSettings, got {type(self.reproject).__name__}")

    def accumulate_settings(self) -> AccumulateSettings:
        """The EMA settings of one buffer update, the blur tolerance in fine-grid units (px / 0.5)^2."""
        scale = 1.0 / (FINE_SPACING * FINE_SPACING)
        return AccumulateSettings(
            alpha=self.alpha, use_length=True, max_length=self.max_length, moments=True,
            blur_tolerance=None if self.blur_tolerance is None else self.blur_tolerance * scale,
            # the signal bound is not the accumulator's: AmortizedSupersampler._signal_alpha
            signal_tolerance=None, signal_radius=self.signal_radius)


def _select_taps(pick: torch.Tensor, a: ReprojectionTaps, b: ReprojectionTaps) -> ReprojectionTaps:
    """The (non-identity) taps ``a`` where ``pick`` ``(B, 1, H, W)`` is True, else ``b``; coordinates of
    ``a``. Written into ``a``'s tensors (``a`` is consumed)."""
    for x, y in ((a.index, b.index), (a.weight, b.weight), (a.valid, b.valid)):
        torch.where(pick, x, y, out=x)
    return a


def _moves_alike(a: torch.Tensor, b: torch.Tensor, dim: int) -> torch.Tensor:
    """Bool: motions ``a`` and ``b`` (pixels, components along ``dim``, kept as size 1) differ by at most
    ``MIX_MOTION_TOLERANCE`` in each component (False where either is not finite)."""
    return (a - b).abs_().amax(dim, keepdim=True) <= MIX_MOTION_TOLERANCE


def _motion_at(motion: torch.Tensor, px: torch.Tensor) -> torch.Tensor:
    """``(..., 2)`` the motion ``(B, 2, H, W)`` at flat ``(B, H, W)`` pixel indices ``px``."""
    b, _, h, w = motion.shape
    at = px // (h * w) * (2 * h * w) + px % (h * w)
    flat = motion.reshape(-1)
    return torch.stack((flat[at], flat[at + h * w]), -1)


def _channel_mean(x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, 1, H, W)`` the mean over the channels of ``x`` ``(B, C, H, W)``: their sum in channel order, divided
    by C. A fixed order (``Tensor.mean`` changes its summation order with C), so that the compiled update
    (:func:`tctorch.core.kernels.ss_update`) can give the same bits. ``out``: a ``(B, 1, H, W)`` tensor to
    compute in (returned), else a new one."""
    acc = x[:, :1].clone() if out is None else out.copy_(x[:, :1])
    for i in range(1, x.shape[1]):
        acc += x[:, i:i + 1]
    return acc.div_(x.shape[1])


def _entry_deviation(mean: torch.Tensor, second_moment: torch.Tensor, work: tuple | None = None) -> torch.Tensor:
    """``(B, 1, H, W)`` the channel mean (:func:`_channel_mean`) of the standard deviations
    ``sqrt(max(second_moment - mean^2, 0))`` of entries with ``mean`` and ``second_moment`` ``(B, C, H, W)``
    (sample units).

    ``work``: ``(var, out)`` tensors to compute in instead of new ones, ``var`` of ``mean``'s shape and strides
    (the float64 root runs on a tensor laid out as ``mean * mean`` would be: the same bits), ``out``
    ``(B, 1, H, W)`` contiguous, which is returned."""
    if work is None:
        var = mean * mean
        return _channel_mean(kernels.rounded_sqrt(torch.sub(second_moment, var, out=var).clamp_min_(0.0)))
    var, out = work
    torch.mul(mean, mean, out=var)
    torch.sub(second_moment, var, out=var).clamp_min_(0.0)
    return _channel_mean(kernels.rounded_sqrt(var, out=var), out)


def _signal_residual(sample: torch.Tensor, history: torch.Tensor, valid: torch.Tensor, radius: int) -> torch.Tensor:
    """:func:`tctorch.core.accumulate.signal_residual` with its channel mean in a fixed order
    (:func:`_channel_mean`; the same values up to rounding, the same bits for C <= 4): ``(B, 1, H, W)``
    box-blurred ``|mean_c(sample - history)|`` over the ``valid`` ``(B, 1, H, W)`` bool pixels of the
    ``(2 radius + 1)^2`` window (:func:`tctorch.core.window.masked_mean`), 0 at misses; sample units."""
    r = _channel_mean(torch.where(valid, sample - torch.where(valid, history, sample), 0.0))
    return torch.where(valid, window.masked_mean(r, valid, radius).abs(), 0.0)


# --------------------------------------------------------------------------------- dilation
def dilate_background(gbuffer: GBuffer) -> GBuffer:
    """Background pixels with geometry in their 3x3 neighbourhood take its nearest-depth pixel's layers.

    Every present layer (``hit`` becomes True) is copied from the neighbour of smallest ``depth``;
    pixels that hit, and background pixels with no hit in their 3x3 neighbourhood, are unchanged.
    So a background pixel at a silhouette reprojects with the motion of the object beside it.

    Args:
        gbuffer: with ``hit`` and ``depth`` (``+inf`` at background), any other layers.
    Returns:
        a :class:`GBuffer` of the same layers, shapes and dtypes.

    >>> hit = torch.zeros(1, 1, 1, 3, dtype=torch.bool); hit[..., 0] = True
    >>> d = torch.where(hit, 2.0, float("inf"))
    >>> dilate_background(GBuffer(hit=hit, depth=d)).hit[0, 0, 0].tolist()
    [True, True, False]
    """
    if not isinstance(gbuffer, GBuffer):
        raise DTypeError(f"gbuffer: expected a tctorch.GBuffer, got {type(gbuffer).__name__}")
    if gbuffer.depth is None:
        raise SettingsError("dilate_background: the depth layer is required")
    b, h, w = gbuffer.shape
    if b * h * w == 0:
        return gbuffer
    depth = torch.where(gbuffer.hit, gbuffer.depth, float("inf"))
    pad = torch.nn.functional.pad(depth, (1, 1, 1, 1), value=float("inf"))
    shifts = [(dy, dx) for dy in range(3) for dx in range(3)]
    stack = torch.cat([pad[:, :, dy:dy + h, dx:dx + w] for dy, dx in shifts], 1)  # (B, 9, H, W)
    zmin, arg = stack.min(1, keepdim=True)
    take = ~gbuffer.hit & torch.isfinite(zmin)
    if not any_true(take):
        return gbuffer
    out = {}
    for name, t in gbuffer.items():
        if name == "hit":
            out[name] = gbuffer.hit | take
            continue
        c = t.shape[1]
        tp = torch.nn.functional.pad(t, (1, 1, 1, 1))
        nb = torch.stack([tp[:, :, dy:dy + h, dx:dx + w] for dy, dx in shifts], 1)  # (B, 9, C, H, W)
        picked = torch.gather(nb, 1, arg[:, :, None].expand(b, 1, c, h, w))[:, 0]
        out[name] = torch.where(take, picked, t)
    return GBuffer(**out)


# ---------------------------------------------------------------------------------- the cache
LAYERS_KEY = "supersample reprojection layers"  # Frame.memo: (LAYERS_KEY, dilate) -> the chain's G-buffer
IDS_KEY = "supersample id codes"  # Frame.memo: (IDS_KEY, dilate, dtype) -> (B, 1, H, W) id codes of the samples


class AmortizedSupersampler(TemporalTechnique):
    """Four sub-pixel buffers and their chained reprojection state; one :meth:`update` per frame.

    Args:
        settings: :class:`SupersampleSettings` (or keywords of it, not both).
        dtype, device: of the buffers (the samples are cast to ``dtype``; ``device=None``: the
            first sample's). The buffers are allocated at the first :meth:`update`, from the
            sample's shape ``(B, C, H, W)``; later frames must have that shape until :meth:`reset`.

    Per frame: render with :meth:`next_jitter`, shade one sample per pixel, call :meth:`update`.
    The G-buffer needs ``hit``, ``depth``, ``motion`` (backward, pixels, jitter-free, as
    :class:`tctorch.GBuffer` documents), ``prev_depth``, and the layers of the enabled miss tests
    (``normal``, ``object_id``); ``object_id`` also decides which objects' entries a pixel may use.
    """

    settings_class = SupersampleSettings

    def __init__(self, settings: SupersampleSettings | None = None, *, dtype=torch.float32, device=None,
                 **overrides):
        super().__init__(settings, **overrides)
        if dtype not in (torch.float32, torch.float64):
            raise DTypeError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
        self._acc_settings = self.settings.accumulate_settings()
        self.dtype = dtype
        self.device = None if device is None else torch.device(device)
        self.shape: tuple[int, int, int, int] | None = None  # (B, C, H, W), set by the first update
        self._planes: torch.Tensor | None = None
        self._jitter_index = 0  # position in the jitter schedule: the next frame's jitter
        self._shape_free = True  # the next update may set a new shape (after construction and reset())
        self._reset_history()

    def _allocate(self, shape: tuple[int, int, int, int], device: torch.device) -> None:
        """The buffers and work tensors of samples of ``shape`` ``(B, C, H, W)``, emptied."""
        self.shape = shape
        self.device = device
        b, c, h, w = shape
        z = dict(dtype=self.dtype, device=device)
        # field-major: per field (C values, C second moments, 1 history length, 1 id code: object
        # id, -1 background, UNWRITTEN) a (B, 4, H + 2, W + 2) plane of the four buffers, so that
        # one flat index reads any field of any entry; the one-entry border stays UNWRITTEN, so a
        # read beyond the image edge needs no test of its own. The moments give each entry's sample
        # variance (the residual test)
        self._planes = torch.zeros(2 * c + 2, b, 4, h + 2, w + 2, **z)
        self._buf = self._planes[..., 1:-1, 1:-1]  # (2C+2, B, 4, H, W) view: the entries
        # int32 indices where the planes allow (half the index traffic of int64)
        self._index_dtype = torch.int32 if self._planes[0].numel() < 2 ** 31 else torch.int64
        # per buffer k: displacement (2) from the current sample position to buffer k's frame, pixels
        self._disp = torch.zeros(b, 4, 2, h, w, **z)
        self._reach = torch.zeros(b, 4, 1, h, w, dtype=torch.bool, device=device)
        centres = pixel_grid(h, w, self.dtype, device).permute(2, 0, 1)  # (2, H, W) pixel centres
        self._centres = centres[None].contiguous()  # (1, 2, H, W), as the compiled reconstruction reads it
        self._offsets = torch.tensor(SUBPIXEL_OFFSETS, **z)  # (4, 2)
        self._work: dict[str, torch.Tensor] = {}  # see _scratch
        self._reset_history()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget every sample: the next frame starts the cycle again (jitter 0, all buffers empty)
        and may have another shape."""
        super().reset()
        self._jitter_index = 0

    def _release_shape(self) -> None:
        self._shape_free = True

    def _reset_history(self) -> None:
        """Empty the buffers (kept allocated); the jitter schedule goes on."""
        if self._planes is not None:
            self._planes.zero_()
            self._planes[-1] = UNWRITTEN
            self._disp.zero_()
            self._reach.zero_()
        # per buffer: its displacements are all +0 (zeroed here or by its update, not chained since): the compiled
        # reconstruction then skips their scan for motion (a still view's chunks are read as runs). The flags hold
        # for the tensor and version of _disp marked with them (_still_buffers): any other write voids them
        self._zero_disp = torch.ones(4, dtype=torch.bool)
        self._disp_mark = (self._disp, self._disp._version) if self._planes is not None else (None, -1)
        self._intact: torch.Tensor | None = None
        self._ids_int: list = []  # see _int_ids
        self._prev_jitter: torch.Tensor | None = None
        self.last_valid: torch.Tensor | None = None

    def next_jitter(self) -> tuple[float, float]:
        """The jitter (pixels) to render the next frame with: :func:`subpixel_jitter` of the schedule position.

        The position advances with every :meth:`update` and restarts at :meth:`reset` (not at a cut:
        the frame after a cut was rendered with this jitter already)."""
        return subpixel_jitter(self._jitter_index, self.settings.quadrant_jitter)

    @property
    def buffers(self) -> torch.Tensor | None:
        """``(B, 4, C, H, W)`` the sub-pixel buffers (a view), each in the frame of its last update
        (``None`` before the first update)."""
        if self._planes is None:
            return None
        return self._buf[:self.shape[1]].permute(1, 2, 0, 3, 4)

    def _frame_layers(self, frame: Frame) -> tuple[GBuffer, torch.Tensor]:
        """The frame's G-buffer as the chain reads it (dilated if asked) and its samples' id codes (memoised)."""
        dilate = self.settings.dilate

        def layers():
            g = GBuffer(**{n: t for n, t in frame.gbuffer.items() if n in REPROJECTION_LAYERS})
            return dilate_background(g) if dilate else g

        g = frame.memo((LAYERS_KEY, dilate), layers)
        return g, frame.memo((IDS_KEY, dilate, self.dtype), lambda: self._ids(g))

    # ------------------------------------------------------------------ pieces
    def _ids(self, gb: GBuffer) -> torch.Tensor:
        """``(B, 1, H, W)`` id code of this frame's samples: the object id, -1 at background."""
        bg = torch.full((), float(BACKGROUND_ID), dtype=self.dtype, device=self.device)
        if gb.object_id is not None:
            return torch.where(gb.hit, gb.object_id.to(self.dtype), bg)
        return torch.where(gb.hit, torch.zeros((), dtype=self.dtype, device=self.device), bg)

    def _allowed_codes(self, ids: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        """``(B, D, H, W)`` id codes an update of each pixel may blend: the distinct codes of its 3x3 neighbourhood.

        A neighbour counts only if its motion differs from the pixel's by at most
        ``MIX_MOTION_TOLERANCE`` (:func:`_moves_alike`): another object's entries are carried by
        this pixel's chain, so they stay in place only while the two move alike. Channel 0 is
        the pixel's own code (``NO_ID`` where its motion is not finite: then nothing moves alike),
        the others the other codes, ``NO_ID`` padding; D >= 1 is the largest count in the image.
        A neighbourhood nearly always names one object (at a few silhouette pixels two), so the
        others are looked for at the pixels with another id in their neighbourhood only.
        """
        b, _, h, w = ids.shape
        if NEIGHBOURHOOD == 3 and self._compiled(ids, motion):
            # one compiled pass counts each pixel's other codes; a second one, where some pixel has any,
            # writes them (:func:`tctorch.core.kernels.ss_allowed`: the same codes in the same order)
            # work tensors: the codes are read by this update only
            ids, motion = ids.contiguous(), motion.contiguous()
            own = self._scratch("allowed 0", tuple(ids.shape), ids.dtype)
            count = self._scratch("allowed count", tuple(ids.shape), torch.uint8)
            kernels.ss_allowed(ids, motion, MIX_MOTION_TOLERANCE, NO_ID, own, count)
            d = int(count.max())
            if d == 0:
                return own
            out = self._scratch(f"allowed {d}", (b, 1 + d, h, w), ids.dtype)
            kernels.ss_allowed(ids, motion, MIX_MOTION_TOLERANCE, NO_ID, out, count)
            return out
        r = NEIGHBOURHOOD // 2
        # a pixel moves like itself unless its motion is not finite (a finite sum: all are)
        finite = math.isfinite(float(motion.sum()))
        own = ids if finite else torch.where(_moves_alike(motion, motion, 1), ids, NO_ID)
        # candidates: pixels with another id in the neighbourhood (0/1 float masks: on the CPU
        # comparisons into bool are the slower path, see benchmarks/supersample_speed.py)
        pid = torch.nn.functional.pad(ids, (r, r, r, r), mode="replicate")  # beyond the edge: an id already compared
        offsets = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if (dy, dx) != (0, 0)]
        diff, tmp = torch.zeros_like(ids), torch.empty_like(ids)
        for dy, dx in offsets:
            torch.maximum(diff, torch.ne(pid[:, :, r + dy:r + dy + h, r + dx:r + dx + w], ids, out=tmp), out=diff)
        px = diff.view(-1).nonzero()[:, 0]
        q, inside = self._neighbours_of(px, offsets)  # (8, N)
        flat = ids.view(-1)
        other = inside & (flat[q] != flat[px]) & _moves_alike(_motion_at(motion, q), _motion_at(motion, px), -1)[..., 0]
        if not any_true(other):
            return own
        # distinct values per pixel: sorted, repeats dropped (NO_ID is below every code), sorted again
        codes = torch.where(other, flat[q], NO_ID).sort(0, descending=True).values
        codes[1:] = torch.where(codes[1:] == codes[:-1], NO_ID, codes[1:])
        codes = codes.sort(0, descending=True).values
        d = int((codes != NO_ID).sum(0).max())
        out = torch.full((b, 1 + d, h, w), NO_ID, dtype=ids.dtype, device=ids.device)
        out[:, :1] = own
        out.view(b, 1 + d, h * w)[px // (h * w), 1:, px % (h * w)] = codes[:d].T
        return out

    def _neighbours_of(self, px: torch.Tensor, offsets) -> tuple[torch.Tensor, torch.Tensor]:
        """Neighbours at ``offsets`` ((dy, dx) pairs, M of them) of the pixels ``px`` (N flat
        (B, H, W) indices): ``(M, N)`` flat indices, clamped into the image, and whether each
        neighbour is inside it."""
        _, _, h, w = self.shape
        d = torch.tensor(offsets, device=px.device).T[:, :, None]  # (2, M, 1)
        y, x = px // w % h, px % w
        ny, nx = y + d[0], x + d[1]
        inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
        return px + (ny.clamp(0, h - 1) - y) * w + (nx.clamp(0, w - 1) - x), inside

    def _signal_alpha(self, sample: torch.Tensor, hist: Accumulation, valid: torch.Tensor) -> torch.Tensor | float:
        """Minimum alpha of the update: ``settings.alpha``, raised where the signal changed.

        The change is the box-smoothed residual (:func:`tctorch.core.accumulate.signal_residual`); it
        must exceed ``signal_tolerance`` plus ``signal_sigma`` standard deviations of the entry's
        own samples (from its second moment; channel mean). A quadrant crossed by
        an edge sees the edge contrast between its samples, which is aliasing, not a change; a
        quadrant inside a texture cell or a flat region has no spread and keeps the plain
        ``tau_eps`` test. ``(B, 1, H, W)``, or the float ``settings.alpha`` with no signal bound.
        """
        st = self.settings
        if st.signal_tolerance is None:
            return st.alpha
        eps = _signal_residual(sample, hist.mean, valid, st.signal_radius)
        if st.signal_sigma > 0.0:
            sd = _entry_deviation(hist.mean, hist.second_moment)
            tol = sd.masked_fill_(~valid, 0.0).mul_(st.signal_sigma).add_(st.signal_tolerance)
        else:
            tol = torch.full_like(eps, st.signal_tolerance)
        # a spread measured from a few samples is no estimate: an entry must hold
        # MIN_SIGNAL_SAMPLES before its residual may count as a change
        eps.masked_fill_(~(hist.length >= MIN_SIGNAL_SAMPLES), 0.0)
        a = torch.div(tol, torch.maximum(eps, tol, out=eps), out=eps)
        return a.neg_().add_(1.0).clamp_(0.0, 1.0).clamp_min_(st.alpha)  # 1 - tol / max(eps, tol), at least alpha

    def _update_torch(self, sample: torch.Tensor, fields: torch.Tensor, valid: torch.Tensor, ids: torch.Tensor,
                      k: int) -> None:
        """Buffer ``k``'s update: :func:`tctorch.core.accumulate.accumulate` (second moments, the history length,
        the blur bound on the fine grid, the minimum alpha of :meth:`_signal_alpha`) of ``sample``
        ``(B, C, H, W)`` over the reconstruction at the samples, ``fields`` ``(2C + 1, B, 1, H, W)`` (values,
        second moments, length) and ``valid`` ``(B, 1, H, W)`` bool (:meth:`_reconstruct`), written into the
        buffer's entries with the samples' id codes ``ids`` ``(B, 1, H, W)``. The reference of
        :meth:`_update_compiled`."""
        b, c, h, w = self.shape
        fields, valid = fields[:, :, 0].transpose(0, 1), valid[:, :1]  # (B, 2C+1, H, W), (B, 1, H, W)
        hist, hist_m2, length = fields[:, :c], fields[:, c:2 * c], fields[:, 2 * c:]
        blur_motion = None
        if self._acc_settings.blur_tolerance is not None:
            blur_motion = self._disp[:, k] / FINE_SPACING  # the resampling offset on the fine grid
        ones = torch.ones(b, 1, h, w, dtype=self.dtype, device=self.device)
        state = Accumulation(hist, hist_m2, length, ones, ones)
        a_min = self._signal_alpha(sample, state, valid)
        if self.settings.signal_restart and isinstance(a_min, torch.Tensor):
            # a detected change restarts the running mean: at most (1 / a - 1) keep + 1 samples after this one
            capped = torch.minimum(length, (1.0 / a_min - 1.0) * self.settings.signal_restart_keep)
            state = state._replace(length=torch.where(a_min > self.settings.alpha, capped, length))
        acc = accumulate(sample, state, valid, self._acc_settings, motion=blur_motion, alpha=a_min)
        entry = self._buf[:, :, k].transpose(0, 1)  # (B, 2C+2, H, W) view
        entry[:, :c] = acc.mean
        entry[:, c:2 * c] = acc.second_moment
        entry[:, 2 * c:2 * c + 1] = acc.length
        entry[:, 2 * c + 1:] = ids

    def _update_compiled(self, sample: torch.Tensor, fields: torch.Tensor, valid: torch.Tensor, ids: torch.Tensor,
                         k: int, fresh: torch.Tensor | None = None) -> None:
        """The signal bound (:meth:`_signal_alpha`) and :func:`tctorch.core.accumulate.accumulate` of buffer
        ``k``'s update in two compiled passes (:func:`tctorch.core.kernels.ss_update`), written into its
        entries with the samples' id codes: the values of the torch path, bit for bit.

        ``sample`` ``(B, C, H, W)``; ``fields`` ``(2C + 1, B, 1, H, W)`` and ``valid`` ``(B, 1, H, W)`` bool the
        reconstruction at the samples (:meth:`_reconstruct`); ``ids`` ``(B, 1, H, W)`` the samples' id codes;
        ``fresh`` ``(B, 1, H, W)`` bool or None (:meth:`update`): the valid pixels that are not fresh keep the
        reconstruction, with a residual of 0, as the torch path's two ``torch.where`` do.
        """
        b, _, h, w = self.shape
        st, acc = self.settings, self._acc_settings
        signal, sdev = None, None
        spread = False  # float32: the kernel takes the entries' spread itself, with the correctly rounded root
        if st.signal_tolerance is not None:
            signal = (st.signal_tolerance, st.signal_sigma, st.signal_radius, MIN_SIGNAL_SAMPLES)
            spread = st.signal_sigma > 0.0 and self.dtype == torch.float32
            if st.signal_sigma > 0.0 and not spread:
                # float64: the entries' spread with torch's square root (not always the correctly rounded one)
                c = self.shape[1]
                # work tensors laid out as fields' (C, B, H, W) means: see _entry_deviation
                var = self._scratch("deviation var", (c, b, h, w), self.dtype).transpose(0, 1)
                out = self._scratch("deviation", (b, 1, h, w), self.dtype)
                sdev = _entry_deviation(fields[:c, :, 0].transpose(0, 1), fields[c:2 * c, :, 0].transpose(0, 1),
                                        (var, out))
        residual = self._scratch("residual", (b, 1, h, w), self.dtype)
        kernels.ss_update(sample.contiguous(), fields, valid, ids.contiguous(), self._disp, k, signal, sdev, st.alpha,
                          acc.max_length, acc.blur_tolerance, self._planes, residual,
                          None if fresh is None else fresh.contiguous(), st.signal_restart,
                          st.signal_restart_keep, spread)

    def _chain(self, g: GBuffer, ids: torch.Tensor, jitter: torch.Tensor, previous: Frame) -> torch.Tensor:
        """Carry every buffer's displacement and validity one frame forward; return the taps' valid mask.

        The displacement ``pos_in_buffer_frame(x) - x`` of an image position ``x`` is smooth
        (locally a translation), so it is carried at each pixel's sample: the motion of this
        frame's sample (taken at the pixel centre + ``jitter``) plus the previous field read where
        that point was. The previous G-buffer's samples sit at their pixel centres +
        ``prev_jitter``, so the taps move by the motion plus the jitter difference. ``previous``:
        the frame of the last update.
        """
        b, _, h, w = self.shape
        prev, prev_ids = self._frame_layers(previous)
        motion = g.motion.to(self.dtype)
        shifted = motion + (jitter - self._prev_jitter).view(1, 2, 1, 1)
        rs = self.settings.reproject
        sets = [(replace(g, motion=shifted), prev, replace(rs, outside=False))]
        if self.settings.background_history and not all_true(g.hit):
            # background pixels chain over background taps with the G-buffer's motion there: the
            # id codes (-1 at background) are the only test, the depth of both is +inf
            bg_rs = ReprojectSettings(filter=rs.filter, outside=False, depth=False, normal=False, object_id=True,
                                      background=False, occluder_weight=1.0)
            sets.append((GBuffer(hit=g.hit, motion=shifted, object_id=self._int_ids(ids)),
                         GBuffer(hit=prev.hit, motion=prev.motion, object_id=self._int_ids(prev_ids)), bg_rs))
        if self._fuse_taps(sets, shifted, g.hit):
            return self._chain_fused(sets, prev.shape, g.hit, ids, motion)
        taps = reprojection_taps(*sets[0])
        taps_bg = reprojection_taps(*sets[1]) if len(sets) > 1 else None
        two = taps_bg is not None and not (taps.identity or taps_bg.identity)
        if not taps.identity and (taps_bg is None or two) and taps.coords.dtype == self.dtype \
                and self._compiled(motion, g.hit, taps.weight, None if taps_bg is None else taps_bg.weight):
            return self._chain_compiled(taps, taps_bg, prev.shape, g.hit, ids, motion)
        if two:
            # one set of taps, each pixel's own: one fetch instead of two (the same values)
            taps = _select_taps(g.hit, taps, taps_bg)
            taps_bg = None
        valid = taps.valid if taps_bg is None else torch.where(g.hit, taps.valid, taps_bg.valid)
        if rs.outside:  # the outside test, with EDGE_SLACK (taps on the edge are clamped to it)
            # the taps are in the previous frame's jittered pixel grid; its image spans the
            # unjittered [0, W] x [0, H], i.e. this grid shifted by the previous jitter
            _, ph, pw = prev.shape
            q = taps.coords + self._prev_jitter.view(1, 2, 1, 1)
            lim = torch.tensor([pw, ph], dtype=q.dtype, device=q.device).view(1, 2, 1, 1)
            valid = valid & ((q >= -EDGE_SLACK) & (q <= lim + EDGE_SLACK)).all(1, keepdim=True)
        # normalised convolution: the displacement is read from the reachable taps only
        packed = self._scratch("packed", (b, 12, h, w), self.dtype)
        torch.mul(self._disp, self._reach, out=packed[:, :8].view(b, 4, 2, h, w))
        packed[:, 8:].copy_(self._reach.view(b, 4, h, w))
        got = fetch(packed, taps, out=self._scratch("fetched", (b, 12, h, w), self.dtype))
        if taps_bg is not None:
            got = torch.where(g.hit, got, fetch(packed, taps_bg))
        wsum = got[:, 8:].view(b, 4, 1, h, w)
        ok = torch.ge(wsum, CHAIN_MIN_WEIGHT, out=self._reach)
        ok &= valid[:, None]
        disp = torch.div(got[:, :8].view(b, 4, 2, h, w), torch.where(ok, wsum, 1.0), out=self._disp)
        disp += motion[:, None]
        disp.masked_fill_(~ok, 0.0)
        self._intact = ok & g.hit[:, None]  # hits whose own surface was followed back: any object's entry may be read
        if not all_true(ok):
            self._repair(disp, ok, ids, motion)
        return valid

    def _int_ids(self, ids: torch.Tensor) -> torch.Tensor:
        """``ids`` (a frame's id codes, :meth:`_frame_layers`) as int32, the background taps' object ids; the
        last two frames' conversions are kept (this frame's is the next frame's previous one)."""
        for key, value in self._ids_int:
            if key is ids:
                return value
        value = ids.to(torch.int32)
        self._ids_int = [(ids, value)] + self._ids_int[:1]
        return value

    def _fuse_taps(self, sets: list, shifted: torch.Tensor, hit: torch.Tensor) -> bool:
        """True when the chain's taps are computed inside its compiled pass (:meth:`_chain_fused`): the
        compiled passes compute this update, the taps kernel would compute every set (``sets``: the
        ``(current, previous, settings)`` of :func:`tctorch.core.reproject.reprojection_taps`), the previous
        frame has this frame's size, and the frame pair moves (``shifted`` (B, 2, H, W), the taps' motion,
        pixels: a static pair has the identity taps, which the chain takes from
        :func:`~tctorch.core.reproject.reprojection_taps`). The sets' layers are checked as
        ``reprojection_taps`` checks them (the same errors)."""
        b, _, h, w = self.shape
        for cur, prev, st in sets:
            check_taps_inputs(cur, prev, st)
        _, ph, pw = sets[0][1].shape
        layers = [t for cur, prev, _ in sets for gb in (cur, prev) for _, t in gb.items()]
        if not (self._compiled(shifted, hit) and kernels.size_ok(ph * pw) and kernels.usable(*layers)):
            return False
        # the pass reads the state through taps into the previous frame's plane, which has this frame's size
        return (ph, pw) == (h, w) and not is_static(shifted)

    def _chain_outputs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The compiled chain's outputs ``(disp, reach, intact, valid)``: work tensors of the state's shapes (the
        other of the two displacement / reach buffers, kept between frames)."""
        b, _, h, w = self.shape
        disp = self._scratch("chain disp", tuple(self._disp.shape), self.dtype)
        ok = self._scratch("chain reach", tuple(self._reach.shape), torch.bool)
        return disp, ok, self._scratch("chain intact", tuple(ok.shape), torch.bool), \
            self._scratch("chain valid", (b, 1, h, w), torch.bool)

    def _chain_done(self, disp, ok, intact, valid, ids: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        """After a compiled chain pass: its outputs become the state (the old buffers the next frame's work
        tensors), broken chains repaired; returns ``valid``."""
        self._work["chain disp"], self._work["chain reach"] = self._disp, self._reach
        self._disp, self._reach, self._intact = disp, ok, intact
        if not all_true(ok):
            self._repair(disp, ok, ids, motion)
        return valid

    def _chain_fused(self, sets: list, prev_shape: tuple, hit: torch.Tensor, ids: torch.Tensor,
                     motion: torch.Tensor) -> torch.Tensor:
        """:meth:`_chain` in one compiled pass, its taps included (:func:`tctorch.core.kernels.ss_chain_taps`:
        each pixel's taps, of the hit set at hits and of the background set elsewhere, computed and used
        chunk by chunk, never written out; then the outside test, the fetch and the normalisation), into the
        other of two state buffers; then the repair. ``sets`` as :meth:`_fuse_taps`; the values of the
        taps path, bit for bit."""
        _, ph, pw = prev_shape
        disp, ok, intact, valid = self._chain_outputs()
        bg = sets[1] if len(sets) > 1 else (None, None, None)
        edge = EDGE_SLACK if self.settings.reproject.outside else None
        kernels.ss_chain_taps(*sets[0], *bg, self._prev_jitter.tolist(), (pw, ph), edge, self._disp, self._reach,
                              motion.contiguous(), hit.contiguous(), CHAIN_MIN_WEIGHT, disp, ok, intact, valid)
        count_tap_sets(len(sets))
        return self._chain_done(disp, ok, intact, valid, ids, motion)

    def _chain_compiled(self, taps: ReprojectionTaps, taps_bg: ReprojectionTaps | None, prev_shape: tuple,
                        hit: torch.Tensor, ids: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        """:meth:`_chain` after its taps (non-identity; ``taps_bg`` the background pixels' or None) in one
        compiled pass (:func:`tctorch.core.kernels.ss_chain`: the taps' selection, the outside test, the
        fetch and the normalisation), into the other of two state buffers; then the repair."""
        _, ph, pw = prev_shape
        disp, ok, intact, valid = self._chain_outputs()

        def parts(t):
            return t.index.contiguous(), t.weight.to(self.dtype).contiguous(), t.valid.contiguous()

        coords = taps.coords.contiguous() if self.settings.reproject.outside else None
        kernels.ss_chain(parts(taps), None if taps_bg is None else parts(taps_bg), coords, self._prev_jitter.tolist(),
                         (pw, ph), EDGE_SLACK, self._disp, self._reach, motion.contiguous(), hit.contiguous(),
                         CHAIN_MIN_WEIGHT, disp, ok, intact, valid)
        return self._chain_done(disp, ok, intact, valid, ids, motion)

    def _repair(self, disp: torch.Tensor, ok: torch.Tensor, ids: torch.Tensor, motion: torch.Tensor) -> None:
        """Fill broken chains from a 3x3 neighbour of the same object that moves alike.

        Where three surfaces meet, the jitter change can leave a sample with no tap of its own
        object in the previous frame although its surface was in view; the displacement field is
        smooth over an object, so the first neighbour (4-neighbours first) with the same id code,
        a motion within ``MIX_MOTION_TOLERANCE`` (:func:`_moves_alike`) and a chain of its own
        lends its displacement. A real disocclusion gains nothing: the entries it then reads
        belong to the occluder, whose id code (or motion) neither the update nor the output
        accepts. ``disp`` ``(B, 4, 2, H, W)`` and ``ok`` ``(B, 4, 1, H, W)`` are repaired in place.

        Broken chains are few (a small fraction of the pixels on benchmarks/supersample.py), so only
        they are visited, and only in the buffers where some chain is intact (none is before a
        buffer's first update); on the compiled path (:func:`tctorch.core.kernels.ss_repair`) in one
        pass over the entries, the same decisions and values.
        """
        b, _, h, w = self.shape
        hw = h * w
        lenders = any_rows(ok.view(b * 4, hw)).view(b, 4, 1, 1, 1)  # buffers with some intact chain
        if self._compiled(ids, motion):
            fixed = self._scratch("repaired", tuple(ok.shape), torch.bool)
            kernels.ss_repair(lenders.contiguous(), ids.contiguous(), motion.contiguous(), ok, MIX_MOTION_TOLERANCE,
                              disp, fixed)
            ok |= fixed
            return
        broken = (~ok & lenders).view(-1).nonzero().squeeze(1)  # flat (B, 4, H, W) indices
        px = broken // (4 * hw) * hw + broken % hw  # the pixel, flat (B, H, W)
        q, inside = self._neighbours_of(px, ((-1, 0), (0, -1), (0, 1), (1, 0), (-1, -1), (-1, 1), (1, -1), (1, 1)))
        entry = broken[None] + (q - px)  # the neighbours' entries of the same buffer
        flat = ids.view(-1)
        alike = inside & ok.view(-1)[entry] & (flat[q] == flat[px]) & \
            _moves_alike(_motion_at(motion, q), _motion_at(motion, px), -1)[..., 0]
        found = alike.any(0)
        first = alike.T.to(torch.uint8).argmax(1)  # the first lender in the order above
        to, frm = broken[found], entry.gather(0, first[None])[0][found]
        d = disp.view(b * 4, 2, hw)
        d[to // hw, :, to % hw] = d[frm // hw, :, frm % hw]
        ok.view(-1)[to] = True

    def _cover(self, buffers: list[int], allowed: torch.Tensor, ids: torch.Tensor, hit: torch.Tensor,
               rj: torch.Tensor, vj: torch.Tensor) -> None:
        """Add a moving object's coverage to the output at background samples next to it.

        A pixel whose sample is background reads its quadrants through the background's chain and
        the allowed codes of its 3x3 neighbourhood, which leave out an object that moves otherwise
        (its entries there would trail behind it): where that object covers part of the pixel, its
        coverage is lost and the silhouette erodes. At those pixels a second tent reconstruction
        reads the entries of the object alone through the chain of a neighbour of the object's
        (the first of the 3x3 neighbours, 4-neighbours first, that hits an object whose code is not
        allowed at the pixel), with that neighbour's displacement (the object's motion, smooth over
        it) and intact chains; its tent-weighted values and weights are added to the pixel's own
        reconstruction's before normalising. Held still the object's entries lie a pixel or more
        from the pixel's targets, outside the tent: nothing changes. ``rj`` ``(B, 3, C, H, W)`` and
        ``vj`` ``(B, 3, H, W)`` (the output reconstruction of ``buffers`` at their own targets) are
        updated in place at those pixels.
        """
        b, c, h, w = self.shape
        hw = h * w
        bg = ~hit
        near = window.dilate(hit)  # a hit in the 3x3 window
        px = (bg & near).view(-1).nonzero()[:, 0]
        if px.numel() == 0:
            return
        q, inside = self._neighbours_of(px, ((-1, 0), (0, -1), (0, 1), (1, 0), (-1, -1), (-1, 1), (1, -1), (1, 1)))
        flat = ids.view(-1)
        codes_p = allowed.view(b, allowed.shape[1], hw)[px // hw, :, px % hw]  # (N, D)
        foreign = (flat[q][..., None] != codes_p[None]).all(-1)  # (8, N): a code not allowed at the pixel
        lend = inside & hit.view(-1)[q] & foreign
        found = lend.any(0)
        if not any_true(found):
            return
        first = lend.T.to(torch.uint8).argmax(1)
        px, codes_p = px[found], codes_p[found]
        q = q.gather(0, first[None])[0][found]
        own = self._tent(px, px, buffers, lambda code: (code[..., None] == codes_p[:, None, None]).any(-1),
                         self._reach, self._intact)
        other = self._tent(px, q, buffers, lambda code: code == flat[q][:, None, None], self._intact, None)
        num = own[0] + other[0]  # (C, N, T)
        wsum = own[1] + other[1]  # (N, T)
        ok = wsum >= MIN_TENT_WEIGHT
        val = num / wsum.clamp_min(MIN_TENT_WEIGHT) * ok
        bi, pix = px // hw, px % hw
        rj.view(b, len(buffers), c, hw)[bi, :, :, pix] = val.permute(1, 2, 0)
        vj.view(b, len(buffers), hw)[bi, :, pix] = ok

    def _tent(self, px: torch.Tensor, src: torch.Tensor, buffers: list[int], accept, reach: torch.Tensor,
              free: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The tent reconstruction of :meth:`_reconstruct` at N pixels, unnormalised.

        At pixel ``px`` (N flat (B, H, W) indices), targets = the sub-pixel positions of
        ``buffers`` (T = K), each read from every buffer of ``buffers`` through the displacement
        and ``reach`` (``(B, 4, 1, H, W)`` bool) of pixel ``src`` (N; the pixel itself, or a
        neighbour lending its chain); an entry counts if ``accept(codes)`` (``(N, T, K)`` codes ->
        bool) or, where ``free`` (``(B, 4, 1, H, W)``) is True at ``src``, if it is written.
        Returns ``(numerator (C, N, T), weight (N, T))``.
        """
        b, c, h, w = self.shape
        hw, pw = h * w, w + 2
        dev = px.device
        k = torch.tensor(buffers, device=dev)
        bi, sp = src // hw, src % hw
        off = self._offsets[buffers]  # (K, 2)
        # (N, T, K, 2): target t of the pixel moved into buffer k's frame, in k's pixel-centre grid
        centre = self._centres.view(2, hw)[:, px % hw].T[:, None, None]
        disp = self._disp.view(b, 4, 2, hw)[bi[:, None], k[None], :, sp[:, None]]  # (N, K, 2)
        z = centre + off[None, :, None] + disp[:, None] - off[None, None]
        cell = torch.floor(z)
        u = (z - cell - 0.5).abs_().div_(FINE_SPACING).neg_().add_(1.0)
        wk = u[..., 0] * u[..., 1]  # (N, T, K)
        cx = cell[..., 0].clamp(-1.0, float(w)).to(torch.int64)
        cy = cell[..., 1].clamp(-1.0, float(h)).to(torch.int64)
        plane = (bi[:, None] * 4 + k[None]) * ((h + 2) * pw) + pw + 1  # (N, K)
        idx = plane[:, None] + cy * pw + cx  # (N, T, K) into the planes
        code = self._planes[-1].view(-1)[idx]
        ok = accept(code)
        sel = (bi[:, None], k[None], sp[:, None])  # (N, K) of a (B, 4, H * W) mask
        if free is not None:
            ok = ok | (free.view(b, 4, hw)[sel][:, None] & (code != UNWRITTEN))
        ok = ok & reach.view(b, 4, hw)[sel][:, None]
        wk = wk * ok
        vals = self._planes[:c].reshape(c, -1)[:, idx]  # (C, N, T, K)
        return (vals * wk).sum(-1), wk.sum(-1)

    def _scratch(self, key: str, shape: tuple, dtype: torch.dtype) -> torch.Tensor:
        """A per-instance work tensor, reused every frame (a large allocation faults its pages in each time)."""
        t = self._work.get(key)
        if t is None or t.shape != torch.Size(shape) or t.dtype != dtype:
            t = self._work[key] = torch.empty(shape, dtype=dtype, device=self.device)
        return t

    def _valid_out(self, key: str, shape: tuple, new: bool) -> torch.Tensor:
        """A bool tensor of ``shape`` for a reconstruction's hits: a new one (``new``), else a work tensor."""
        if new:
            return torch.empty(shape, dtype=torch.bool, device=self.device)
        return self._scratch(f"{key} valid", shape, torch.bool)

    def _compiled(self, *tensors) -> bool:
        """True when the compiled passes (:mod:`tctorch.core.kernels`) compute this update: CPU buffers, no
        gradient recorded, the kernels built and switched on (:func:`tctorch.core.kernels.set_enabled`), the
        planes indexable with int32."""
        return kernels.size_ok(self._planes[0].numel()) and kernels.usable(self._planes, self._disp, *tensors)

    def _still_buffers(self) -> torch.Tensor | None:
        """``(4,)`` bool, True for the buffers whose displacements are all +0, or None where ``_disp`` is not the
        tensor, or not at the version, that the flags were set for (a chain step, any other write)."""
        tensor, version = self._disp_mark
        return self._zero_disp if tensor is not None and tensor is self._disp and tensor._version == version else None

    def _reconstruct(self, targets: list[int], buffers: list[int], channels: int,
                     allowed: torch.Tensor, free: torch.Tensor | None = None, new_valid: bool = False):
        """Tent reconstruction at the sub-pixel positions ``targets`` (T of them) from ``buffers`` (K of them).

        For each target position ``x`` of every pixel and each buffer ``k``: the entry of buffer
        ``k`` nearest to ``x + displacement_k`` (where ``x`` was in that buffer's frame), weighted
        by the tent ``(1 - |u_x| / 0.5) (1 - |u_y| / 0.5)`` of its offset ``u``; entries outside
        the image, unwritten, unreachable or of an object none of the ``allowed`` codes
        (``(B, M, H, W)``) names get weight 0, except for the buffers and pixels where ``free``
        (``(B, 4, 1, H, W)`` bool) is True. Only the first ``channels`` entry fields (values, then
        second moments, then length) are read.

        Returns ``(fields (channels, B, T, H, W), valid (B, T, H, W) bool)``, 0 where nothing
        valid contributes; ``fields`` is a work tensor of this instance, overwritten by the next
        call with the same T, K and ``channels``, and so is ``valid`` unless ``new_valid``.

        The work runs in bands of rows whose temporaries stay in cache, and the masks are 0/1
        floats: on the CPU comparisons into bool and ``torch.where`` are the slower path
        (benchmarks/supersample_speed.py), and a weight times 1.0 or 0.0 is exactly the weight or 0.
        """
        b, c, h, w = self.shape
        t, nk = len(targets), len(buffers)
        dev, dt, it = self.device, self.dtype, self._index_dtype
        key = f"reconstruct {t} {nk} {channels}"
        if self._compiled(allowed, free):
            out = self._scratch(key, (channels, b, t, h, w), dt)
            valid = self._valid_out(key, (b, t, h, w), new_valid)
            kernels.ss_reconstruct(self._planes, channels, self._planes[-1], self._centres[0], self._disp, self._reach,
                                   None if free is None else free.contiguous(), allowed.contiguous(),
                                   self._offsets[targets].contiguous(),
                                   self._offsets[buffers].contiguous(), torch.tensor(buffers, dtype=torch.int64),
                                   MIN_TENT_WEIGHT, UNWRITTEN, out, valid, self._still_buffers())
            return out, valid
        pw = w + 2
        # flat index of entry (buffer k, row y, column x) of batch element i in the (B, 4, H+2, W+2) planes
        plane = (torch.arange(b, device=dev).view(b, 1) * 4 + torch.tensor(buffers, device=dev)) * ((h + 2) * pw)
        plane = (plane + pw + 1).to(it).view(b, 1, nk, 1, 1)
        off = self._offsets[buffers].view(1, 1, nk, 2, 1, 1)
        tgt = self._offsets[targets].view(1, t, 1, 2, 1, 1)
        src = self._planes[:channels].view(channels, -1)
        codes = self._planes[-1].view(-1)
        out = self._scratch(key, (channels, b, t, h, w), dt)
        valid = self._valid_out(key, (b, t, h, w), new_valid)
        rows = max(1, min(h, BAND_PIXELS // (w * t * nk)))
        rows = -(-h // -(-h // rows))  # as many bands, of equal height (the last may overlap by a few rows)
        two, pair = (b, t, nk, 2, rows, w), (b, t, nk, rows, w)  # the work tensors of one band
        z, cell = (self._scratch(f"{key} {name}", two, dt) for name in ("z", "cell"))
        ci, idx = self._scratch(f"{key} ci", two, it), self._scratch(f"{key} idx", pair, it)
        wk, code, ok, tmp = (self._scratch(f"{key} {name}", pair, dt) for name in ("wk", "code", "ok", "tmp"))
        got = self._scratch(f"{key} got", (channels,) + pair, dt)
        hit = self._scratch(f"{key} hit", (b, t, rows, w), dt)

        def band(x, ys):  # rows ys of the K buffers of a (B, 4, ., H, W) state tensor
            return x[..., ys, :] if nk == 4 else x[..., ys, :][:, buffers]

        for r0 in range(0, h, rows):
            r0 = min(r0, h - rows)  # the last band ends at the last row (rows done twice come out the same)
            ys = slice(r0, r0 + rows)
            torch.add(self._centres[..., ys, :] + tgt, band(self._disp, ys)[:, None], out=z)
            z -= off  # (B, T, K, 2, R, W) in buffer k's pixel-centre grid
            torch.floor(z, out=cell)
            u = z.sub_(cell).sub_(0.5)  # offset from that entry, in [-0.5, 0.5) px
            u.abs_().div_(FINE_SPACING).neg_().add_(1.0)  # 1 - |u| / 0.5
            torch.mul(u[:, :, :, 0], u[:, :, :, 1], out=wk)
            # an entry beyond the image edge is read from the planes' border (UNWRITTEN): clamp to it
            cell[:, :, :, 0].clamp_(-1.0, float(w))
            cell[:, :, :, 1].clamp_(-1.0, float(h))
            ci.copy_(cell)
            torch.mul(ci[:, :, :, 1], pw, out=idx)
            idx += ci[:, :, :, 0]
            idx += plane
            flat = idx.view(-1)  # (B T K R W) into the planes
            torch.index_select(codes, 0, flat, out=code.view(-1))
            # ok: the code is allowed (UNWRITTEN never is), or the entry is free and written
            torch.eq(code, allowed[:, None, None, 0, ys], out=ok)
            for m in range(1, allowed.shape[1]):
                torch.maximum(ok, torch.eq(code, allowed[:, None, None, m, ys], out=tmp), out=ok)
            if free is not None:
                torch.ne(code, UNWRITTEN, out=tmp).mul_(band(free, ys)[:, None, :, 0])
                torch.maximum(ok, tmp, out=ok)
            ok.mul_(band(self._reach, ys)[:, None, :, 0])
            wk *= ok
            wsum = wk.sum(2)
            torch.index_select(src, 1, flat, out=got.view(channels, -1))
            num = got.mul_(wk).sum(3)
            torch.ge(wsum, MIN_TENT_WEIGHT, out=valid[:, :, ys])
            torch.ge(wsum, MIN_TENT_WEIGHT, out=hit)
            # num / wsum where valid, else 0 (the clamp changes no valid wsum)
            torch.mul(num.div_(wsum.clamp_min_(MIN_TENT_WEIGHT)), hit, out=out[:, :, :, ys])
        return out, valid

    # ------------------------------------------------------------------ the frame step
    def update(self, frame: Frame, sample: torch.Tensor, fresh: torch.Tensor | None = None) -> torch.Tensor:
        """Add this frame's samples (rendered with :meth:`next_jitter`); return the supersampled image.

        Args:
            frame: this frame (:meth:`tctorch.core.frame.FrameStream.next`); its G-buffer
                (``(B, ., H, W)``, layers as the class doc says) rendered with the same jitter and
                with ``prev`` = the previous frame. A frame whose ``previous`` is not the last
                frame updated (a cut, a skipped frame) starts with empty buffers.
            sample: ``(B, C, H, W)`` float, one shaded sample per pixel at the pixel centre plus
                :meth:`next_jitter` (any units; background pixels hold the background shading).
            fresh: optional ``(B, 1, H, W)`` bool, the pixels whose sample was shaded this frame;
                elsewhere ``sample`` holds an estimate kept from earlier frames (a cache's mean: the
                pipeline's :data:`~tctorch.pipeline.SAMPLE`), which is no new observation, so the
                current buffer takes its reconstruction there with ``alpha`` 0 (values, moments and
                history length unchanged, filed at this sample's position), and the sample only where
                that reconstruction misses. ``None``: every pixel is fresh.
        Returns:
            ``(B, C, H, W)`` in the buffers' dtype: the mean of the four sub-pixel values (a new
            tensor). :attr:`last_valid` holds the ``(B, 1, H, W)`` hits of the current buffer's
            reconstruction. Invalid input raises before anything changes.
        """
        return super().update(frame, sample, fresh)  # the base class checks, then calls _step

    def _check_inputs(self, frame: Frame, sample: torch.Tensor, fresh: torch.Tensor | None = None) -> None:
        check_float(sample, "sample")
        if sample.dim() != 4 or min(sample.shape) < 1:
            raise ShapeError(f"sample: expected (B, C, H, W) with every size >= 1, got {tuple(sample.shape)}")
        if fresh is not None:
            check_dtype(fresh, [torch.bool], "fresh")
            check_shape(fresh, [sample.shape[0], 1, sample.shape[2], sample.shape[3]], "fresh")
            check_same_device(("sample", sample), ("fresh", fresh))
        check_finite_sample(sample, "AmortizedSupersampler")
        shape = tuple(sample.shape)
        if not self._shape_free and shape != self.shape:
            raise ShapeError(f"sample: expected shape {self.shape} like the earlier frames, got {shape}; "
                             f"call reset() first to change it")
        gbuffer = frame.gbuffer
        b, c, h, w = shape
        if gbuffer.shape != (b, h, w):
            raise ShapeError(f"gbuffer: expected (B, H, W) = {(b, h, w)} like the sample, got {gbuffer.shape}")
        for name in ("depth", "motion"):
            if getattr(gbuffer, name) is None:
                raise SettingsError(f"gbuffer: the {name!r} layer is required")
        check_same_device(("sample", sample), ("gbuffer.hit", gbuffer.hit))
        if self.device is not None and sample.device != self.device:
            raise DeviceError(f"sample is on {sample.device} but the buffers are on {self.device}")

    def _step(self, frame: Frame, previous: Frame | None, sample: torch.Tensor,
              fresh: torch.Tensor | None = None) -> torch.Tensor:
        shape = tuple(sample.shape)
        if self._planes is None or shape != self.shape:  # a new shape only after reset (_check_inputs)
            self._allocate(shape, sample.device if self.device is None else self.device)
        self._shape_free = False
        b, c, h, w = shape
        sample = sample.to(self.dtype)
        k = SCHEDULE[self._jitter_index % 4]
        jitter = torch.tensor(self.next_jitter(), dtype=self.dtype, device=self.device)
        g, ids = self._frame_layers(frame)
        still = previous is not None and is_static(g.motion, frame.camera, previous.camera)
        if still and self.settings.still_chain:
            # nothing moved, only the jitter: every buffer's entries are still filed where they were, and the
            # displacement to its frame is what it was (no motion to add). The chain's taps would move by the
            # jitter change alone, re-test every silhouette at a half-pixel shift and drop the history there
            # each frame (a still quadrant's estimate is as good as before); so the state stays as it is. The
            # layers the taps would read are checked all the same (a frame is valid or not whatever it shows)
            check_taps_inputs(g, self._frame_layers(previous)[0], self.settings.reproject)
            self._intact = self._reach & g.hit[:, None]
        elif previous is not None:
            self._zero_disp.zero_()
            self._chain(g, ids, jitter, previous)
        # a silhouette's quadrant mixes objects: the entries of any object among the 3x3 current
        # samples may be blended (other objects' are left out, as a disocclusion would be)
        allowed = self._allowed_codes(ids, g.motion.to(self.dtype))
        fields, valid = self._reconstruct([k], list(range(4)), 2 * c + 1, allowed, new_valid=True)  # last_valid
        fresh = None if fresh is None else fresh.to(self.device)
        # the current buffer now holds this frame's samples, where they were taken
        if self._compiled(sample, ids, valid, fields):
            self._update_compiled(sample, fields, valid, ids, k, fresh)  # the lines below inside its passes
        else:
            kept = None if fresh is None else valid & ~fresh  # a repeated estimate over a reconstruction
            if kept is not None and any_true(kept):
                # the reconstruction's mean as the sample: a residual of 0 there, so the signal bound of the
                # fresh neighbours does not see the repeated estimate's difference to the quadrant
                sample = torch.where(kept, fields[:c, :, 0].transpose(0, 1), sample)
            else:
                kept = None
            self._update_torch(sample, fields, valid, ids, k)
            if kept is not None:  # alpha 0 there: the reconstruction's values, moments and length, as they were
                entry = self._buf[:2 * c + 1, :, k]  # (2C+1, B, H, W) view
                entry.copy_(torch.where(kept[:, 0], fields[:, :, 0], entry))
        mean = self._buf[:c, :, k].transpose(0, 1)  # (B, C, H, W) view: the updated entries
        marked = self._still_buffers() is not None
        self._disp[:, k].zero_()
        if not marked:
            self._zero_disp.zero_()
        self._zero_disp[k] = True
        self._disp_mark = (self._disp, self._disp._version)
        self._reach[:, k] = True
        others = [j for j in range(4) if j != k]
        # the output reads any object's entries only through chains that followed the pixel's own
        # surface (a silhouette's quadrant mixes objects); repaired chains and background pixels
        # keep the update's ids: no trail of an object that moved on. The updated buffer is not
        # read: its entries sit exactly one fine spacing from the other targets, where the tent is 0
        fields_j, vj = self._reconstruct(others, others, c, allowed, self._intact)  # (C, B, 3, H, W)
        rj = fields_j.permute(1, 2, 0, 3, 4)  # (B, 3, C, H, W) view of a work tensor
        # a still frame has no cover to add: every motion is within STATIC_MOTION_TOLERANCE, so every neighbour moves
        # alike and each pixel's allowed codes name all of its neighbours' (the cover's lenders are none)
        if previous is not None and self.settings.cover_silhouettes and not still:
            self._cover(others, allowed, ids, g.hit, rj, vj)
        self._prev_jitter = jitter
        self._jitter_index += 1
        self.last_valid = valid
        if self._compiled(fields_j, vj):  # the lines below in one pass (kernels.ss_output: their bits)
            total = torch.empty(b, c, h, w, dtype=self.dtype, device=self.device)
            kernels.ss_output(fields_j, vj, self._planes, k, total)
            return total
        total = torch.where(vj[:, :, None], rj, mean[:, None], out=rj).sum(1)
        total += mean
        return total.mul_(0.25)

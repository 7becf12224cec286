"""Optional native CPU kernels for :mod:`tctorch.core.reproject` (taps + fetch in one pass each),
the shadow-map test of :mod:`tctorch.techniques.shadows` (:func:`shadow_test`), the nearest-sample selection
and the settled-pixel passes of its ``PixelCorrectShadows`` (:func:`shadow_nearest`, :func:`shadow_settle_rows`,
:func:`shadow_settle_update`, :func:`shadow_equal`), the joint
bilateral upsampling of :mod:`tctorch.techniques.upsample` (:func:`joint_bilateral`), SSAO's sampling
loop and frame preparation (:func:`ssao_occluded`; :func:`ssao_prepare_points`, :func:`ssao_prepare_frame`,
:func:`ssao_prepare_cut`, csrc ``prepare_body.h``), temporal SSAO's invalidation loop and convergence filter
(:func:`tssao_confidence`, :func:`tssao_region`, :func:`tssao_filter_radius`, :func:`tssao_filter`; csrc
``ssao_body.h``, ``tssao_body.h``) and the amortized supersampler's tent reconstruction, chain step, chain
repair, allowed codes and buffer update (:func:`ss_reconstruct`, :func:`ss_chain`, :func:`ss_repair`,
:func:`ss_allowed`, :func:`ss_update`; csrc ``supersample_body.h``).

The torch implementation in :mod:`tctorch.core.reproject` is the reference: portable, any device,
differentiable. These kernels compute exactly the same thing (same operation order, no FMA
contraction, so the results agree to the last bit in practice) for contiguous CPU float32 /
float64 tensors without gradients, in one pass over the pixels (in row bands, handed out to
torch's thread count as the threads come free) instead of ~100 tensor passes. In the AVX-512
and AVX2 variants the float32 kernels read the previous frame's planes through small windows
(two loads and a permute per 16 or 8 taps instead of a gather) and write full output chunks,
and the taps they publish, with streaming stores; the baseline variant and float64 read and
write the same elements with plain C loops.
The C source is ``tctorch/core/csrc`` (``reproject_body.h``, ``shadows_body.h``), compiled when the package is
installed into the extension ``tctorch.core._kernels`` and loaded with ``ctypes`` by
:mod:`tctorch.core.native`, which also picks the ISA variant; when it was not built, or
``TCTORCH_NATIVE=0`` is set, :func:`available` is False and callers use the torch path.

Nothing here is public API; :func:`tctorch.core.reproject.native_available` reports the state.
"""

from __future__ import annotations

import ctypes
import itertools
import os
import threading

import torch

from .native import NativeLibrary, address

__all__ = [
    "available", "error", "INDEX_MAX", "size_ok", "ROWS_PER_TASK_MIN", "BANDS_PER_THREAD", "BAND_ROWS_MIN",
    "all_within", "slope_map", "make_args", "taps", "fetch", "cache_step", "lookup_step", "enabled", "set_enabled",
    "usable",
    "kernel_layer", "reprojection_args", "gbuffer_taps", "MOTION_PARAMS", "motion_from_depth", "shadow_nearest",
    "NEAREST_BLOCK", "JBU_TAPS_MAX", "joint_bilateral",
]
__all__ += ["SHADOW_CAM_PARAMS", "shadow_test", "shadow_settle_rows",
            "shadow_settle_update", "shadow_equal"]  # tctorch.techniques.shadows: the shadow test and the settled path
__all__ += ["SSAO_TILE", "ssao_occluded"]  # the SSAO sampling loop (tctorch.techniques.ssao.occluded)
__all__ += ["PREP_PARAMS", "ssao_prepare_points", "ssao_prepare_frame",
            "ssao_prepare_cut"]  # tctorch.techniques.ssao.prepare_frame
__all__ += ["TSSAO_FILTER_TAPS", "TSSAO_CAM", "tssao_confidence", "tssao_region", "tssao_filter_radius",
            "tssao_filter"]  # tctorch.techniques.tssao's passes
__all__ += ["lod_combine"]  # the combination pass of tctorch.techniques.lod.AlternateFrameDissolve
__all__ += ["ss_reconstruct", "ss_chain", "ss_chain_taps", "ss_repair", "ss_update", "ss_allowed",
            "ss_output"]  # tctorch.techniques.supersample
__all__ += ["rounded_sqrt"]  # the square root the kernels and their torch references agree on


def rounded_sqrt(x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """``sqrt(x)`` of a float tensor (any shape; into ``out``, of its shape and dtype, which may be ``x``, else a new
    tensor); float32 through float64, which rounds it correctly: torch's float32 root is not always the correctly
    rounded one (and its bits depend on the tensor's layout), while the double root rounded to float32 is, for
    every float32 (checked exhaustively), as the compiled kernels take it (csrc ``sh_root``). float64: torch's own
    root."""
    if x.dtype == torch.float32:
        r = x.double().sqrt()
        return r.to(x.dtype) if out is None else out.copy_(r)
    return x.sqrt() if out is None else torch.sqrt(x, out=out)


def _args_struct(ctype):
    vp = ctypes.c_void_p

    class Args(ctypes.Structure):
        _fields_ = [("B", ctypes.c_int64), ("H", ctypes.c_int64), ("W", ctypes.c_int64),
                    ("PH", ctypes.c_int64), ("PW", ctypes.c_int64), ("K", ctypes.c_int64),
                    ("motion", vp), ("ze", vp), ("ncur", vp), ("idcur", vp), ("hcur", vp),
                    ("pz", vp), ("pslope", vp), ("pn", vp), ("pid", vp), ("phit", vp),
                    ("outside", ctypes.c_int), ("tol", ctype), ("slope_scale", ctype),
                    ("cosmin", ctype), ("thresh", ctype), ("occmax", ctype), ("identity", ctypes.c_int),
                    ("slope_hit", ctypes.c_int),
                    ("cur_depth", vp), ("cur_hit", vp), ("st_depth", vp), ("st_normal", vp),
                    ("st_slope", vp), ("st_id", vp), ("st_hit", vp), ("st_slope_hit", ctypes.c_int),
                    ("ex_index", vp), ("ex_weight", vp), ("ex_valid", vp), ("ex_coords", vp),
                    ("identity_slope", ctypes.c_int)]

    return Args


_ArgsF32 = _args_struct(ctypes.c_float)
_ArgsF64 = _args_struct(ctypes.c_double)


def _jbu_struct(ctype):
    vp, i64 = ctypes.c_void_p, ctypes.c_int64

    class JbuArgs(ctypes.Structure):
        _fields_ = [(n, i64) for n in ("h", "w", "H", "W", "C", "f", "k", "pad_y", "start_y", "pad_x", "start_x")] + \
                   [(n, vp) for n in ("low", "lhit", "lz", "ln", "lid", "hhit", "hz", "hn", "hid", "dist_y",
                                      "dist_x")] + \
                   [("sigma", ctypes.c_double)] + \
                   [(n, ctype) for n in ("a_n", "c_d", "log_floor", "log_range")] + [("out", vp)]

    return JbuArgs


_JbuF32 = _jbu_struct(ctypes.c_float)
_JbuF64 = _jbu_struct(ctypes.c_double)
JBU_TAPS_MAX = 8  # taps per axis the kernel holds (JBU_TAPS_MAX in csrc/upsample_body.h)


class _ShadowTestArgs(ctypes.Structure):
    """``tc_shadow_test_args`` of csrc/shadows_body.h (:func:`shadow_test`)."""

    _fields_ = ([(n, ctypes.c_int64) for n in ("B", "HWi", "HWo", "Bc", "Bm", "hs", "ws", "L", "l")]
                + [(n, ctypes.c_int32) for n in ("ortho", "cone", "pcf", "stage")]
                + [(n, ctypes.c_double) for n in ("min_depth", "cos_cone", "normal_scale", "constant", "slope_reach",
                                                  "max_slope", "tiny", "outside")]
                + [(n, ctypes.c_void_p) for n in ("pts", "nrm", "hit", "rows", "cam", "map", "sq_norm", "sq_sin", "vis",
                                                  "offset", "inside", "texel", "bias", "foot", "depth", "facing")])


def _signatures() -> dict:
    i64, i32, dbl, vp = ctypes.c_int64, ctypes.c_int, ctypes.c_double, ctypes.c_void_p
    sig = {}
    for suf, args in (("f32", _ArgsF32), ("f64", _ArgsF64)):
        ap = ctypes.POINTER(args)
        sig["slope_map_" + suf] = ([i64] * 3 + [vp, vp, vp, dbl, vp, i64, i64], None)
        sig["taps_" + suf] = ([ap, vp, vp, vp, vp, i64, i64], None)
        sig["fetch_" + suf] = ([i64] * 7 + [vp] * 5 + [i64, i64], None)
        sig["cache_step_" + suf] = ([ap, i64, i32, vp, vp, dbl, i32, dbl, vp, vp, vp, i64, i64], None)
        sig["lookup_step_" + suf] = ([ap, i64, vp, vp, vp, i64, i64], None)
        sig["fetch_blend_" + suf] = ([i64] * 6 + [i32] + [vp] * 5 + [dbl, i32, dbl, vp, vp, vp, i64, i64], None)
        sig["blend_step_" + suf] = ([i64] * 3 + [i32] + [vp] * 4 + [dbl, i32, dbl, vp, vp, i64, i64], None)
        sig["all_within_" + suf] = ([vp, i64, dbl], ctypes.c_int)
        sig["motion_from_depth_" + suf] = ([i64] * 3 + [vp, vp, i32, vp, vp, i64, i64], None)
        sig["shadow_nearest_" + suf] = ([i64] * 8 + [i32] + [vp] * 15 + [dbl, vp, vp, vp, vp, i64, i64], None)
        sig["shadow_settle_rows_" + suf] = ([i64] + [vp] * 3 + [i64] + [vp] * 4 + [i64, i64], None)
        sig["shadow_settle_update_" + suf] = ([i64] * 4 + [vp] * 16 + [dbl, i64], None)
        sig["shadow_equal_" + suf] = ([vp, vp, i64], ctypes.c_int)
        sig["shadow_same_bytes_" + suf] = ([vp, vp, i64], ctypes.c_int)
        sig["shadow_test_" + suf] = ([ctypes.POINTER(_ShadowTestArgs), i64, i64], None)
        sig["lod_combine_" + suf] = ([i64] * 5 + [i32, i64] + [vp] * 4 + [i64, dbl] + [vp] * 4 + [ap, i64] + [vp] * 3
                                     + [i32, vp, vp, dbl, dbl, vp, vp, i64, i64], None)
        sig["ssao_occluded_" + suf] = ([i64] * 6 + [i32] * 2 + [vp] * 8 + [dbl] * 4 + [vp, i64, i64], ctypes.c_int)
        sig["ssao_prepare_points_" + suf] = ([i64] * 4 + [i32] * 2 + [vp] * 13 + [i64, i64], None)
        sig["ssao_prepare_frame_" + suf] = ([i64] * 4 + [i32] * 2 + [i64] + [vp] * 5 + [dbl] + [vp] * 10 + [i64, i64],
                                            None)
        sig["ssao_prepare_norms_" + suf] = ([i64] * 3 + [i32] + [vp] * 6 + [i64, i64], None)
        sig["ssao_prepare_planes_" + suf] = ([i64] * 3 + [i32] * 2 + [vp] * 4 + [dbl] + [vp] * 6 + [i64, i64], None)
        sig["ssao_prepare_entries_" + suf] = ([i64] * 4 + [i32] * 2 + [i64] + [vp] * 6 + [dbl] + [vp] * 7
                                              + [i64, i64], None)
        sig["tssao_confidence_pre_" + suf] = ([i64] * 6 + [i32] * 2 + [vp] * 15 + [dbl] * 2 + [vp] * 3 + [i64] * 2,
                                              ctypes.c_int)
        sig["tssao_confidence_post_" + suf] = ([i64] * 4 + [vp] * 5 + [dbl] * 3 + [vp] + [i64] * 2, None)
        sig["tssao_region_stats_" + suf] = ([i64] * 4 + [vp] * 5, None)
        sig["tssao_filter_ratio_" + suf] = ([vp, dbl, vp, i64, i64], None)
        sig["tssao_filter_radius_" + suf] = ([vp, vp] + [dbl] * 3 + [vp] * 4 + [i64, i64], ctypes.c_int64)
        sig["tssao_filter_" + suf] = ([i64] * 3 + [i32] * 2 + [vp] * 7 + [dbl] + [vp] * 3 + [i64, i64], None)
        sig["masked_copy_" + suf] = ([i64] * 2 + [vp] * 3 + [i64, i64], None)
        sig["zero_misses_" + suf] = ([i64] * 2 + [vp] * 2 + [i64, i64], None)
        sig["blend_sparse_" + suf] = ([i64, i64, i32] + [vp] * 4 + [dbl, i32, dbl, vp, i64, i64], None)
        sig["moving_mask_" + suf] = ([i64] + [vp] * 3 + [dbl, vp, i64, i64], None)
        sig["converged_decide_" + suf] = ([i64] * 3 + [i32] + [vp] * 5 + [i64] + [dbl] * 5 + [vp] * 3 + [i64, i64],
                                          None)
        sig["ss_chain_" + suf] = ([i64] * 4 + [vp] * 7 + [dbl] * 5 + [vp] * 4 + [dbl] + [vp] * 4 + [i64, i64], None)
        sig["ss_chain_taps_" + suf] = ([ap, ap, i32] + [dbl] * 5 + [vp] * 4 + [dbl] + [vp] * 4 + [i64, i64], None)
        sig["ss_output_" + suf] = ([i64] * 4 + [vp] * 3 + [i64, vp, i64, i64], None)
        sig["ss_repair_" + suf] = ([i64] * 3 + [vp] * 4 + [dbl, vp, vp, i64, i64], None)
        sig["ss_reconstruct_" + suf] = ([i64] * 7 + [vp, i64] + [vp] * 10 + [dbl, dbl, vp, vp, i64, i64], None)
        sig["ss_allowed_" + suf] = ([i64] * 3 + [vp, vp, dbl, dbl, i64, vp, vp, i64, i64], None)
        sig["ss_residual_" + suf] = ([i64] * 4 + [vp, vp, i64, vp, vp, vp, i64, i64], None)
        sig["ss_update_" + suf] = ([i64] * 5 + [vp, vp, i64] + [vp] * 6 + [i64, i32] + [dbl] * 5
                                   + [i32, dbl, i32, dbl, i32, vp] + [i64, i64], None)
    for suf, args in (("f32", _JbuF32), ("f64", _JbuF64)):
        sig["jbu_" + suf] = ([ctypes.POINTER(args), i64, i64], ctypes.c_int)
    return sig


# built by setup.py from tctorch/core/csrc, loaded by the shared loader (tctorch.core.native)
_LIBRARY = NativeLibrary("tctorch.core._kernels", _signatures())


def available() -> bool:
    """True when the compiled kernels are installed and loaded (see :mod:`tctorch.core.native`)."""
    return _LIBRARY.available()


def error() -> str | None:
    """Why the kernels are unavailable (None when they are, or were not tried)."""
    return _LIBRARY.error()


INDEX_MAX = 2 ** 31 - 1  # the kernels index an image plane with int32


def size_ok(*sizes: int) -> bool:
    """True when every image plane (H * W pixels) can be indexed by the kernels."""
    return all(int(s) <= INDEX_MAX for s in sizes)


def _suffix(dtype: torch.dtype) -> str:
    return "f32" if dtype == torch.float32 else "f64"


_lock = threading.Lock()  # guards the band thread pool
_pool = None
_pool_size = 0
ROWS_PER_TASK_MIN = 64  # rows below which a frame is not worth splitting across threads
BANDS_PER_THREAD = 8  # a split frame is cut into this many bands per thread, handed out as the
#                       threads come free: a thread slowed by another process does less of it
BAND_ROWS_MIN = 32  # but no band is thinner than this (each call has a fixed cost a thin band would not repay)


def _forget_pool_after_fork() -> None:
    # a forked child (DataLoader workers) inherits the pool object but not its threads
    global _pool, _pool_size, _lock
    _pool, _pool_size = None, 0
    _lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool_after_fork)


def _run(fn, rows: int, *args) -> None:
    """Call ``fn(*args, r0, r1)`` over the ``rows`` image rows, split across torch's thread count.

    The bands run on Python threads (ctypes drops the GIL), not OpenMP: no second OpenMP runtime
    beside torch's, and no spinning worker threads left behind between frames. Each thread takes
    the next band when it is done with one (the bands are disjoint; results do not depend on
    which thread computed which band).
    """
    global _pool, _pool_size
    n = max(1, min(torch.get_num_threads(), rows // ROWS_PER_TASK_MIN))
    if n == 1:
        fn(*args, 0, rows)
        return
    with _lock:
        if _pool is None or _pool_size < n - 1:
            from concurrent.futures import ThreadPoolExecutor
            _pool, _pool_size = ThreadPoolExecutor(max_workers=n - 1, thread_name_prefix="tctorch-reproject"), n - 1
        pool = _pool
    bands = max(n, min(n * BANDS_PER_THREAD, rows // BAND_ROWS_MIN))
    bounds = [rows * k // bands for k in range(bands + 1)]
    next_band = itertools.count().__next__  # atomic under the GIL

    def work():
        while (k := next_band()) < bands:
            fn(*args, bounds[k], bounds[k + 1])

    futures = [pool.submit(work) for _ in range(n - 1)]
    work()  # the calling thread works too
    for f in futures:
        f.result()


def all_within(x: torch.Tensor, tol: float) -> bool:
    """``bool(|x| <= tol everywhere)`` (NaN: False; ``tol`` compared exactly, as a float64) for a
    contiguous CPU float32/float64 ``x``, stopping at the first block of values beyond ``tol``."""
    t = torch.tensor(tol, dtype=x.dtype)
    if float(t) > tol:  # the largest value of x's dtype <= tol: the same decision as in float64
        t = torch.nextafter(t, torch.zeros((), dtype=x.dtype))
    return bool(_LIBRARY.function("all_within_" + _suffix(x.dtype))(address(x), x.numel(), float(t)))


def slope_map(z: torch.Tensor, ids: torch.Tensor | None, scale: float, out: torch.Tensor,
              hit: torch.Tensor | None = None) -> torch.Tensor:
    """``out = scale * depth slope`` of ``z`` (B, 1, H, W) (ids int32 or None), as
    ``tctorch.core.reproject._depth_slope``.

    With ``hit`` ((B, 1, H, W) bool), the sign bit of ``out`` is set where ``hit`` is False (the
    slope is >= +0, so ``|out|`` is still the slope bit for bit): the form ``make_args(...,
    slope_hit=True)`` reads, which then needs no separate hit gather."""
    b, _, h, w = z.shape
    hp = None if hit is None else address(hit.contiguous().view(torch.uint8))
    _run(_LIBRARY.function("slope_map_" + _suffix(z.dtype)), b * h, b, h, w, address(z), address(ids), hp,
         float(scale), address(out))
    return out


def make_args(motion, ze, ncur, idcur, hcur, pz, pslope, pn, pid, phit, outside: bool, tol: float,
              slope: float, cosmin: float, thresh: float, occ: float, k: int, prev_size, identity: bool = False,
              store=None, slope_hit: bool = False, store_slope_hit: bool = False, export=None):
    """The kernel's argument block. Every tensor contiguous, on the CPU, of the kernel dtype
    (ids int32, hits viewed as uint8), ``None`` for a disabled test; the caller keeps them alive.
    ``slope_hit``: ``pslope`` carries the previous hits in its sign (:func:`slope_map` with
    ``hit``); ``store_slope_hit``: the stored slope map of this frame is made that way.
    ``export``: ``(index, weight, valid, coords)`` (a ``ReprojectionTaps``' tensors, :func:`taps_buffers`)
    that :func:`cache_step` / :func:`lookup_step` fill with the taps they compute, or None."""
    b, _, h, w = motion.shape
    cls = _ArgsF32 if motion.dtype == torch.float32 else _ArgsF64
    a = cls(b, h, w, prev_size[0], prev_size[1], k, address(motion), address(ze), address(ncur), address(idcur),
            address(hcur), address(pz), address(pslope), address(pn), address(pid), address(phit), int(outside), tol,
            slope, cosmin, thresh, occ, int(identity), int(slope_hit))
    if store:  # {"cur_depth", "cur_hit", "depth", "normal", "slope", "object_id", "hit"} -> tensors
        for field, key in (("cur_depth", "cur_depth"), ("cur_hit", "cur_hit"), ("st_depth", "depth"),
                           ("st_normal", "normal"), ("st_slope", "slope"), ("st_id", "object_id"), ("st_hit", "hit")):
            setattr(a, field, address(store.get(key)))
        a.st_slope_hit = int(store_slope_hit)
    if export is not None:
        index, weight, valid, coords = export
        a.ex_index, a.ex_weight, a.ex_coords = address(index), address(weight), address(coords)
        a.ex_valid = address(valid.view(torch.uint8))
    return a


def taps(args, dtype, out):
    """Fill ``out = (index, weight, valid as uint8, coords)``."""
    index, weight, valid, coords = out
    _run(_LIBRARY.function("taps_" + _suffix(dtype)), args.B * args.H, ctypes.byref(args), address(index),
         address(weight), address(valid), address(coords))


def fetch(hist: torch.Tensor, index: torch.Tensor, weight: torch.Tensor, valid: torch.Tensor, out: torch.Tensor):
    """``out`` (B, C, H, W) = the history (B, C, H', W') read through the taps (all contiguous)."""
    b, c, ph, pw = hist.shape
    k = index.shape[1]
    h, w = valid.shape[-2:]
    _run(_LIBRARY.function("fetch_" + _suffix(hist.dtype)), b * h, b, c, h, w, ph, pw, k, address(hist), address(index),
         address(weight), address(valid), address(out))


def cache_step(args, channels: int, moments: bool, state, sample, alpha: float, use_length: bool,
               max_length: float, out, valid, alpha_out):
    """One fused ReprojectionCache frame (taps + packed fetch + EMA); see ``cache_step`` in csrc/reproject_body.h."""
    _run(_LIBRARY.function("cache_step_" + _suffix(state.dtype)), args.B * args.H, ctypes.byref(args), channels,
         int(moments), address(state), address(sample), float(alpha), int(use_length), float(max_length), address(out),
         address(valid), address(alpha_out))


def lookup_step(args, state, fetched, valid):
    """ReprojectionCache.lookup's taps and fetch in one pass (``lookup_step`` in csrc/reproject_body.h):
    ``state`` (B, S, H', W') read through the taps of ``args`` into ``fetched`` (B, S, H, W), 0 at misses;
    ``valid`` (B, 1, H, W) uint8 the hits; the taps written where ``args`` has export buffers."""
    _run(_LIBRARY.function("lookup_step_" + _suffix(state.dtype)), args.B * args.H, ctypes.byref(args),
         state.shape[1], address(state), address(fetched), address(valid))


def fetch_blend(state, index, weight, valid, sample, channels: int, moments: bool, alpha: float, use_length: bool,
                max_length: float, out, valid_out, alpha_out):
    """One ReprojectionCache frame on precomputed taps (``fetch_blend`` in csrc/reproject_body.h):
    ``state`` (B, S, H', W') packed, read through ``index`` (B, K, H, W) int64 / ``weight`` (B, K, H, W)
    / ``valid`` (B, 1, H, W) bool, blended with ``sample`` (B, C, H, W) into ``out`` (B, S, H, W),
    ``valid_out`` (B, 1, H, W) bool and ``alpha_out`` (B, 1, H, W); floats of one dtype, all contiguous
    on the CPU, ``out`` not ``state``."""
    b, _, ph, pw = state.shape
    k, h, w = index.shape[1:]
    _run(_LIBRARY.function("fetch_blend_" + _suffix(state.dtype)), b * h, h, w, ph, pw, k, channels, int(moments),
         address(state), address(index), address(weight), address(valid.view(torch.uint8)), address(sample),
         float(alpha), int(use_length), float(max_length), address(out), address(valid_out.view(torch.uint8)),
         address(alpha_out))


def blend_step(fetched, sample, valid, shaded, channels: int, moments: bool, alpha: float, use_length: bool,
               max_length: float, out, alpha_out):
    """ReprojectionCache's blend over a history fetched through shared taps (``blend_step`` in
    csrc/reproject_body.h): ``fetched`` / ``out`` (B, S, H, W) packed, ``sample`` (B, C, H, W),
    ``alpha_out`` (B, 1, H, W) of one float dtype; ``valid`` and ``shaded`` (or ``None``) (B, 1, H, W)
    bool; all contiguous on the CPU. ``out`` may be ``fetched`` itself (in place: runs of pixels that keep
    their history, valid and not shaded, are then neither read nor written)."""
    b, _, h, w = fetched.shape
    sp = None if shaded is None else address(shaded.view(torch.uint8))
    _run(_LIBRARY.function("blend_step_" + _suffix(fetched.dtype)), b * h, h, w, channels, int(moments),
         address(fetched), address(sample), address(valid.view(torch.uint8)), sp, float(alpha), int(use_length),
         float(max_length), address(out), address(alpha_out))


def joint_bilateral(low, lhit, lz, ln, lid, hhit, hz, hn, hid, dist_y, dist_x, geometry, sigma: float, a_n: float,
                    c_d: float, log_floor: float, log_range: float, out) -> bool:
    """``out`` (C, H, W) = the joint bilateral upsampling of ``low`` (C, h, w), one batch element, as
    ``tctorch.techniques.upsample.joint_bilateral_upsample`` (see ``jbu`` in csrc/upsample_body.h).

    The guides as the G-buffers hold them: low-resolution ``lhit`` (h, w) uint8, ``lz`` (h, w) view
    depth, ``ln`` (3, h, w), ``lid`` (h, w) int32, the same at full resolution ``(H, W)``; ``None``
    for a term that is off. ``dist_y`` / ``dist_x`` (f, k) float64: the distance from block pixel m
    to tap t, low-resolution pixels; ``geometry`` = ``(f, k, pad_y, start_y, pad_x, start_x)``.
    Floats of one dtype (float32 / float64), every tensor contiguous on the CPU. No torch operation
    runs here: torch's idle worker threads, which spin for a while after a parallel operation,
    would take the cores from the bands.

    Returns False (``out`` incomplete) when ``low`` holds a value that is not finite.
    Raises:
        MemoryError: a band's scratch rows could not be allocated.
    """
    c, h, w = low.shape
    hh, ww = out.shape[-2:]
    f, k, pad_y, start_y, pad_x, start_x = geometry
    cls = _JbuF32 if low.dtype == torch.float32 else _JbuF64
    a = cls(h, w, hh, ww, c, f, k, pad_y, start_y, pad_x, start_x, address(low), address(lhit), address(lz),
            address(ln), address(lid), address(hhit), address(hz), address(hn), address(hid), address(dist_y),
            address(dist_x), sigma, a_n, c_d, log_floor, log_range, address(out))
    fn = _LIBRARY.function("jbu_" + _suffix(low.dtype))
    codes = []

    def band(args, r0, r1):
        rc = fn(args, r0, r1)
        if rc:
            codes.append(rc)

    _run(band, hh, ctypes.byref(a))
    if -1 in codes:
        raise MemoryError(f"joint_bilateral: no memory for the scratch rows of {codes.count(-1)} band(s)")
    return not codes


MOTION_PARAMS = 27  # per batch element: see motion_from_depth in csrc/reproject_body.h


def motion_from_depth(depth: torch.Tensor, params: torch.Tensor, orthographic: bool, motion: torch.Tensor,
                      prev_depth: torch.Tensor) -> None:
    """Fill ``motion`` (B, 2, H, W) and ``prev_depth`` (B, 1, H, W) from ``depth`` (B, 1, H, W), as
    ``tctorch.core.reproject.motion_from_depth``; ``params`` (B, MOTION_PARAMS) of the same float32 /
    float64 dtype (the cameras, laid out as the kernel reads them). All contiguous CPU tensors."""
    b, _, h, w = depth.shape
    _run(_LIBRARY.function("motion_from_depth_" + _suffix(depth.dtype)), b * h, b, h, w, address(depth),
         address(params), int(orthographic), address(motion), address(prev_depth))


NEAREST_BLOCK = 1024  # pixels per task of shadow_nearest (csrc/shadows_body.h splits each batch element's plane so)


def shadow_nearest(texel, offset, inside, facing, valid, bias, footprint, depth, vis, depth_map, map_width: int, jitter,
                   hist,
                   index, weight, identity: bool, constant_bias: float, out, sample, dist=None, kept=None,
                   rows=None) -> None:
    """``update="nearest"`` of ``tctorch.techniques.shadows.PixelCorrectShadows`` in one pass (see
    ``shadow_nearest`` in csrc/shadows_body.h): fill ``out`` (B, 1, H, W) and ``sample`` (B, 3, H, W),
    and where given ``dist`` (B, 1, H, W) (the max-norm distance, texels, of the stored sample from
    the pixel's own map coordinate) and ``kept`` (B, 1, H, W) bool (the history's sample decided).

    ``texel`` (B, 1, H, W) int64; ``offset`` (B, 2, H, W); ``inside``, ``facing``, ``valid``
    (B, 1, H, W) bool; ``bias``, ``footprint``, ``depth``, ``vis`` (B, 1, H, W); ``depth_map``
    (Bm, N) (Bm 1 or B) the map's depths, rows of ``map_width`` texels; ``jitter`` (Bj, 2) the
    map camera's jitter + 0.5 (Bj 1 or B); ``hist`` (B, 3, H', W') the stored samples, or None
    (no history); ``index`` (B, K, H, W) int64 and ``weight`` (B, K, H, W) the taps into ``hist``
    (None with ``identity``: pixel p reads p). ``rows`` (B, N) int64 (with ``identity``; the outputs then
    (B, C, 1, N)): output pixel p reads the stored sample and ``valid`` (B, 1, H', W') at the flat pixel
    ``rows[b, p]``. Every tensor contiguous, on the CPU, floats of one float32 / float64 dtype."""
    b, _, h, w = vis.shape
    hw = h * w
    k = 1 if index is None else index.shape[1]
    phw = hw if hist is None else hist.shape[-2] * hist.shape[-1]

    def u8(t):
        return None if t is None else t.view(torch.uint8)

    _run(_LIBRARY.function("shadow_nearest_" + _suffix(vis.dtype)), b * ((hw + NEAREST_BLOCK - 1) // NEAREST_BLOCK),
         b, hw, int(map_width), depth_map.shape[1], depth_map.shape[0],
         jitter.shape[0], k, phw, int(identity), address(texel), address(offset), address(u8(inside)),
         address(u8(facing)), address(u8(valid)), address(bias), address(footprint), address(depth), address(vis),
         address(depth_map), address(jitter), address(hist), address(index), address(weight), address(rows),
         float(constant_bias), address(out), address(sample), address(dist), address(u8(kept)))


def shadow_settle_rows(hit, settled, phase, phase_value: int, todo, rows, counts, hits) -> None:
    """The pixels a settled frame of PixelCorrectShadows tests (``shadow_settle_rows`` in csrc/shadows_body.h):
    ``todo`` (B, 1, H, W) bool = ``hit and (not settled or phase == phase_value)`` (``hit``, ``settled``
    (B, 1, H, W) bool; ``phase`` (H, W) int64, :func:`tctorch.core.accumulate.refresh_phase`), ``rows``
    (B, H * W) int64 their flat indices in raster order (the first ``counts[b]``), ``counts`` and ``hits``
    (B,) int64 the todo and hit pixels per batch element. All contiguous CPU tensors; the dtype suffix is
    float32's (the kernel reads no float)."""
    b, _, h, w = hit.shape
    _run(_LIBRARY.function("shadow_settle_rows_f32"), b, h * w, address(hit.view(torch.uint8)),
         address(settled.view(torch.uint8)), address(phase), int(phase_value), address(todo.view(torch.uint8)),
         address(rows), address(counts), address(hits))


def shadow_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    """``torch.equal(a, b)`` of two contiguous CPU tensors of one shape and dtype, stopping at the first block
    that differs (``shadow_equal`` / ``shadow_same_bytes`` in csrc/shadows_body.h): float32 / float64 compared
    as floats (NaN differs, -0 equals +0), other dtypes byte for byte."""
    if a.dtype in (torch.float32, torch.float64):
        return bool(_LIBRARY.function("shadow_equal_" + _suffix(a.dtype))(address(a), address(b), a.numel()))
    return bool(_LIBRARY.function("shadow_same_bytes_f32")(address(a), address(b), a.numel() * a.element_size()))


def equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    """``torch.equal(a, b)``, compiled (:func:`shadow_equal`: it stops at the first block that differs) for two
    contiguous CPU tensors of one shape and dtype; ``torch.equal`` elsewhere. The exact proof that a frame's
    layer is the previous frame's (the still frames of PixelCorrectShadows and TemporalSSAO)."""
    if a is b and not a.is_floating_point():
        return True
    # float32 / float64 by value (NaN unequal, -0 == +0), other floats through torch; integers and bools by bytes
    exact = a.dtype in (torch.float32, torch.float64) or not a.is_floating_point()
    if exact and a.shape == b.shape and a.dtype == b.dtype and a.is_contiguous() and b.is_contiguous() \
            and a.numel() and usable(a, b):
        return shadow_equal(a, b)
    return torch.equal(a, b)


def shadow_settle_update(rows, counts, out, vis, sample, dist, kept, shadow, sample_full, dist_full, kept_full,
                         agree_full, hit, edge, settled, settle_distance: float, settle_frames: int) -> None:
    """The state after a settled frame of PixelCorrectShadows tested ``rows`` (B, N) int64 (the first
    ``counts[b]`` of them, ``counts`` (B,) int64; ``shadow_settle_update`` in csrc/shadows_body.h): the rows'
    ``out``, ``vis``, ``dist`` (B, 1, 1, N), ``sample`` (B, 3, 1, N), ``kept`` (B, 1, 1, N) bool written into
    ``shadow``, ``sample_full``, ``dist_full``, ``kept_full`` (full planes, (B, C, H, W)), the agreement streak
    ``agree_full`` (B, 1, H, W) uint8 counted, and the edge guard ``edge`` and ``settled`` (B, 1, H, W) bool
    evaluated again where the output changed (``hit`` (B, 1, H, W) bool). Floats of one float32 / float64
    dtype, every tensor contiguous on the CPU; one thread."""
    b, _, h, w = shadow.shape
    changed = torch.empty(rows.shape, dtype=torch.uint8)
    _LIBRARY.function("shadow_settle_update_" + _suffix(shadow.dtype))(
        b, h, w, rows.shape[1], address(rows), address(counts), address(out), address(vis), address(sample),
        address(dist), address(kept.view(torch.uint8)), address(shadow), address(sample_full), address(dist_full),
        address(kept_full.view(torch.uint8)), address(agree_full), address(hit.view(torch.uint8)),
        address(edge.view(torch.uint8)), address(settled.view(torch.uint8)), address(changed), float(settle_distance),
        int(settle_frames))


SHADOW_CAM_PARAMS = 25  # per light camera: see shadow_test in csrc/shadows_body.h


def shadow_test(pts, nrm, hit, rows, cam, depth_map, map_size, light, outputs, *, orthographic: bool, cone: bool,
                pcf: int, min_depth: float, cos_cone: float, normal_scale: float, constant: float, slope_reach: float,
                max_slope: float, tiny: float, outside: float, stage: int = 0, sq_norm=None, sq_sin=None) -> None:
    """The shadow-map test of one map, ``tctorch.techniques.shadows._test_one`` in one pass (see
    ``shadow_test`` in csrc/shadows_body.h): light ``l`` of ``L`` (``light = (l, L)``) of ``outputs``
    ``(vis, offset, inside, texel, bias, foot, depth, facing)``, each ``(B, L, *out)`` (``offset``
    ``(B, 2L, *out)``; ``inside`` / ``facing`` bool, ``texel`` int64, the others floats).

    ``pts`` (B, 3, H, W) world receivers; ``nrm`` (B, 3, H, W) or None; ``hit`` (B, 1, H, W) bool; ``rows``
    (B, N) int64 the receivers (flat pixel indices) of the N outputs per batch element, or None (every
    pixel, ``out`` = (H, W)); ``cam`` (Bc, SHADOW_CAM_PARAMS) the light camera's parameters (Bc 1 or B);
    ``depth_map`` (Bm, Hs * Ws) (Bm 1 or B) and ``map_size`` ``(Hs, Ws)``. Floats of one float32 /
    float64 dtype, every tensor contiguous on the CPU. ``stage`` 1 / 2 with ``sq_norm`` / ``sq_sin``
    (B, N or H * W): the float64 root arguments (the kernel's notes); 0 computes the outputs."""
    b, _, h, w = pts.shape
    hwo = rows.shape[1] if rows is not None else h * w
    hs, ws = map_size
    vis, offset, inside, texel, bias, foot, depth, facing = outputs
    a = _ShadowTestArgs(b, h * w, hwo, cam.shape[0], depth_map.shape[0], hs, ws, light[1], light[0], int(orthographic),
                        int(cone), int(pcf), int(stage), min_depth, cos_cone, normal_scale, constant, slope_reach,
                        max_slope, tiny, outside, address(pts), address(nrm), address(hit.view(torch.uint8)),
                        address(rows), address(cam), address(depth_map), address(sq_norm), address(sq_sin),
                        address(vis), address(offset), address(inside.view(torch.uint8)), address(texel),
                        address(bias), address(foot), address(depth), address(facing.view(torch.uint8)))
    _run(_LIBRARY.function("shadow_test_" + _suffix(pts.dtype)), b * ((hwo + NEAREST_BLOCK - 1) // NEAREST_BLOCK),
         ctypes.byref(a))


SSAO_TILE = 16  # pixels per side of a task's tile in ssao_occluded (SSAO_TILE in csrc/ssao_body.h)


def ssao_occluded(index, valid, hp, hb, nz, c, planes, kern, size, steps: int, orthographic: bool, fused: bool,
                  bias: float, reach: float, depth_eps: float, grazing: float, count) -> bool:
    """``count`` (B, N) = the occluded samples per hit pixel, as ``tctorch.techniques.ssao.occluded``
    (see ``ssao_occluded`` in csrc/ssao_body.h); padding entries of ``count`` are left as they are.

    ``index`` (B, N) int64 the flat pixel ``i W + j`` of each entry, increasing over the valid
    entries; ``valid`` (B, N) uint8, a run of 1 then 0; ``hp`` (3, B, N) and ``hb`` (3, 3, B, N) the
    entries' points and rotated tangent frames in homogeneous pixels; ``nz`` (B, N) the normals' view
    z (orthographic; else None); ``c`` (B, N) ``n . P``; ``planes`` (B (H + 2) (W + 2), 4) the
    tangent planes ``(m, d)`` interleaved; ``kern`` (K, 3) float64 the unit offsets times the radius;
    ``size`` = ``(H, W)``. Floats of one float32 / float64 dtype, every tensor contiguous on the CPU.
    ``fused``: the point of a step is made with fused multiply-adds (as torch's ``add(..., alpha=)``
    does where its CPU kernels use FMA). Returns False (``count`` incomplete) when a sample
    coordinate was NaN.

    Raises:
        MemoryError: a band's block arrays could not be allocated.
    """
    _, b, n = hp.shape
    h, w = int(size[0]), int(size[1])
    tiles = ((h + SSAO_TILE - 1) // SSAO_TILE) * ((w + SSAO_TILE - 1) // SSAO_TILE)
    fn = _LIBRARY.function("ssao_occluded_" + _suffix(hp.dtype))
    codes = []

    def band(*args):
        rc = fn(*args)
        if rc:
            codes.append(rc)

    _run(band, b * tiles, b, n, h, w, kern.shape[0], int(steps), int(orthographic), int(fused), address(index),
         address(valid), address(hp), address(hb), address(nz), address(c), address(planes), address(kern), float(bias),
         float(reach), float(depth_eps), float(grazing), address(count))
    if -1 in codes:
        raise MemoryError(f"ssao_occluded: no memory for the block arrays of {codes.count(-1)} band(s)")
    return not codes


PREP_PARAMS = 37  # per batch element: the cameras as ssao_prepare_* read them (PREP_PARAMS in csrc/prepare_body.h)


def ssao_prepare_points(z, hit, start, total, normal, view_normals: bool, params, orthographic: bool, out) -> None:
    """Pass 1 of ``tctorch.techniques.ssao.prepare_frame`` (``ssao_prepare_points`` in csrc/prepare_body.h).

    ``z`` (B, H, W) view depth (world units, +inf at background) and ``hit`` (B, H, W) bool its finite
    pixels; ``start`` (B, H) int64 the list position of each row's first hit pixel (the hits of the rows
    before, per batch element), ``total`` (B,) int64 the hits per batch element; ``normal`` (B, 3, H, W)
    world normals, or with ``view_normals`` (B, H, W, 3) view normals facing the eye (final);
    ``params`` (B, PREP_PARAMS) the cameras (``ssao._prepare_params``). Fills ``out`` = ``(index (B, N)
    int64, valid (B, N) bool, points (3, B, N), nrm (3, B, N), ln (B, N), tt (B, N), image_depth
    (B H W,))``: the hit pixels' list, view points, the normals faced toward the eye (world normals: not
    yet normalised; ``ln`` their squared length, ``tt`` that of the direction toward the eye; both left
    as they are with ``view_normals``) and the depth image (0 at background). Floats of one float32 /
    float64 dtype, every tensor contiguous on the CPU."""
    b, h, w = z.shape
    index, valid, points, nrm, ln, tt, image_depth = out
    _run(_LIBRARY.function("ssao_prepare_points_" + _suffix(z.dtype)), b * h, b, h, w, index.shape[1],
         int(orthographic), int(view_normals), address(z), address(hit.view(torch.uint8)), address(start),
         address(total), address(normal), address(params), address(index), address(valid.view(torch.uint8)),
         address(points), address(nrm), address(ln), address(tt), address(image_depth))


def ssao_prepare_frame(hit, start, total, params, rotation, tile: int, view_normals: bool, orthographic: bool,
                       normal_eps: float, ln, inv_n, inv_t, index, points, out) -> None:
    """Pass 2 of ``tctorch.techniques.ssao.prepare_frame`` (``ssao_prepare_frame`` in csrc/prepare_body.h).

    ``hit``, ``start``, ``total``, ``params``, ``index``, ``points`` as in / from
    :func:`ssao_prepare_points`; ``rotation`` (2, tile * tile) the cos and sin of the tile's rotation
    angles; world normals (not ``view_normals``): ``ln`` from pass 1 and ``inv_n``, ``inv_t`` (B, N)
    torch's ``rsqrt`` of ``ln`` and ``tt`` clamped to ``normal_eps`` (else None). ``out`` = ``(basis
    (3, 3, B, N), hpoints (3, B, N), hbasis (3, 3, B, N), planes (4, B (H + 2) (W + 2)), planes_i
    (B (H + 2) (W + 2), 4))``, ``basis[2]`` holding pass 1's ``nrm`` (normalised here in place); the
    rest is filled. Floats of one float32 / float64 dtype, every tensor contiguous on the CPU."""
    b, h, w = hit.shape
    basis, hp, hb, planes, planes_i = out
    _run(_LIBRARY.function("ssao_prepare_frame_" + _suffix(points.dtype)), b * h, b, h, w, index.shape[1],
         int(orthographic), int(view_normals), int(tile), address(hit.view(torch.uint8)), address(start),
         address(total), address(params), address(rotation), float(normal_eps), address(ln), address(inv_n),
         address(inv_t), address(index), address(points), address(basis), address(hp), address(hb), address(planes),
         address(planes_i))


def ssao_prepare_cut(z, hit, normal, view_normals: bool, params, rotation, tile: int, orthographic: bool,
                     normal_eps: float, pix):
    """``tctorch.techniques.ssao.prepare_frame`` cut to the hit pixels ``pix`` (its ``where``; the cut passes
    ``ssao_prepare_norms``, ``ssao_prepare_planes``, ``ssao_prepare_entries`` of csrc/prepare_body.h, with
    torch's ``rsqrt`` of the normals' squared lengths between them, as :func:`ssao_prepare_frame` takes it).

    ``z``, ``hit``, ``normal``, ``view_normals``, ``params`` as :func:`ssao_prepare_points` takes them,
    ``rotation`` and ``tile`` as :func:`ssao_prepare_frame`; ``pix`` (B, M) int64 flat pixel indices of the
    entries. Returns ``(planes (4, B (H + 2) (W + 2)), planes_i (B (H + 2) (W + 2), 4), image_depth (B H W,),
    points (3, B, M), basis (3, 3, B, M), hpoints (3, B, M), hbasis (3, 3, B, M))``, each the bits the
    whole-frame passes give the same pixels. Floats of one float32 / float64 dtype, contiguous on the CPU."""
    b, h, w = z.shape
    m = pix.shape[1]
    suf = _suffix(z.dtype)
    ln = inv_n = inv_t = None
    if not view_normals:
        ln, tt = torch.empty_like(z), torch.empty_like(z)
        _run(_LIBRARY.function("ssao_prepare_norms_" + suf), b * h, b, h, w, int(orthographic), address(z),
             address(hit.view(torch.uint8)), address(normal), address(params), address(ln), address(tt))
        inv_n, inv_t = torch.rsqrt(ln.clamp(min=normal_eps)), torch.rsqrt(tt.clamp(min=normal_eps))
    length = b * (h + 2) * (w + 2)
    planes, planes_i = torch.empty(4, length, dtype=z.dtype), torch.empty(length, 4, dtype=z.dtype)
    image_depth = torch.empty(b * h * w, dtype=z.dtype)
    _run(_LIBRARY.function("ssao_prepare_planes_" + suf), b * h, b, h, w, int(orthographic), int(view_normals),
         address(z), address(hit.view(torch.uint8)), address(normal), address(params), float(normal_eps),
         address(ln), address(inv_n), address(inv_t), address(planes), address(planes_i), address(image_depth))
    points, hp = torch.empty(3, b, m, dtype=z.dtype), torch.empty(3, b, m, dtype=z.dtype)
    basis, hb = torch.empty(3, 3, b, m, dtype=z.dtype), torch.empty(3, 3, b, m, dtype=z.dtype)
    _run(_LIBRARY.function("ssao_prepare_entries_" + suf), b * m, b, h, w, m, int(orthographic), int(view_normals),
         int(tile), address(pix), address(z), address(hit.view(torch.uint8)), address(normal), address(params),
         address(rotation), float(normal_eps), address(ln), address(inv_n), address(inv_t), address(points),
         address(basis), address(hp), address(hb))
    return planes, planes_i, image_depth, points, basis, hp, hb


TSSAO_FILTER_TAPS = 2  # taps each side of the convergence filter's passes (FILTER_R in csrc/tssao_body.h)


TSSAO_CAM = 28  # per-batch camera values of tssao_confidence (TSSAO_CAM in csrc/tssao_body.h)


def tssao_confidence(current, previous, lists, sel, selok, motion, prev_depth, cam, size, kern, orthographic: bool,
                     fused: bool, reach: float, grazing: float, cap: float, floor: float, threshold: float,
                     out) -> bool:
    """``tctorch.techniques.tssao.invalidation_confidence`` after its entry selection, in two compiled
    passes around torch's square roots (``tssao_confidence_pre`` / ``_post`` in csrc/tssao_body.h): each
    selected entry's previous position and rotated basis, its squared occluder distances in both frames,
    their square roots (torch's ``sqrt_``, as the torch loop takes them), the relative change, its maximum
    over the offsets and the confidence, lowered into ``out`` (B, N) at the entry's list position (the
    torch path's ``scatter_reduce_(..., "amin")``; ``out`` holds 1 where nothing was tested).

    ``current`` / ``previous``: ``(planes (B (H + 2) (W + 2), 4) interleaved, flags (B (H + 2) (W + 2),)
    bool or None)`` of this and the previous frame; ``lists``: this frame's ``(index (B, N) int64, points
    (3, B, N), basis (3, 3, B, N), hpoints (3, B, N), hbasis (3, 3, B, N))``; ``sel`` (B, M) int64 and
    ``selok`` (B, M) bool the selected positions (``compact_rows``); ``motion`` (B, 2, H, W) and
    ``prev_depth`` (B, 1, H, W) in the lists' dtype; ``cam`` (B, TSSAO_CAM) the cameras' values (see
    csrc); ``size`` = ``(H, W)``; ``kern`` (K, 3) float64 the offsets times R; ``fused`` as in
    :func:`ssao_occluded`; ``reach``, ``cap``, ``floor`` world units, ``threshold`` the relative change
    where the confidence starts to drop. Floats of one float32 / float64 dtype, every tensor contiguous
    on the CPU. Returns False (``out`` untouched) when a pixel coordinate was NaN.

    Raises:
        MemoryError: a band's block arrays could not be allocated.
    """
    index, *floats = lists
    b, n = index.shape
    m, k = sel.shape[1], kern.shape[0]
    h, w = int(size[0]), int(size[1])
    suf = _suffix(floats[0].dtype)
    pre, post = _LIBRARY.function("tssao_confidence_pre_" + suf), _LIBRARY.function("tssao_confidence_post_" + suf)
    dist = torch.empty(2, k, b, m, dtype=floats[0].dtype)
    moved = torch.empty(k, b, m, dtype=torch.uint8)
    ok = torch.empty(b, m, dtype=torch.uint8)
    selok = selok.view(torch.uint8)
    codes = []

    def band(*args):
        rc = pre(*args)
        if rc:
            codes.append(rc)

    def flags(f):
        return address(None if f is None else f.view(torch.uint8))

    _run(band, b * m, b, n, m, h, w, k, int(orthographic), int(fused), address(sel), address(selok), address(index),
         *(address(t) for t in floats), address(current[0]), flags(current[1]), address(motion), address(prev_depth),
         address(cam), address(previous[0]), flags(previous[1]), address(kern), float(reach), float(grazing),
         address(dist), address(moved), address(ok))
    if -1 in codes:
        raise MemoryError(f"tssao_confidence: no memory for the block arrays of {codes.count(-1)} band(s)")
    if codes:
        return False
    dist.sqrt_()  # torch's square roots (the torch loop's bits), between the two passes
    any_flags = current[1] is not None or previous[1] is not None
    _run(post, b * m, b, n, m, k, address(dist), address(moved if any_flags else None), address(ok), address(selok),
         address(sel), float(cap), float(floor), float(threshold), address(out))
    return True


def tssao_region(moving, depth, motion, blk: int):
    """The reductions of ``tctorch.techniques.tssao.invalidation_region`` in one pass
    (``tssao_region_stats`` in csrc/tssao_body.h): ``(count, z_min, v_max, coarse)``, the number of moving
    pixels, their least ``depth`` (+inf: none), their largest finite motion component (0: none; a pixel with a
    non-finite component counts for none) and the (B, ceil(H / blk), ceil(W / blk)) uint8 blocks holding a
    moving pixel. ``moving`` (B, H, W) bool, ``depth`` (B, H, W), ``motion`` (B, 2, H, W) of one float32 /
    float64 dtype, contiguous on the CPU. One call (no bands: the blocks straddle them)."""
    b, h, w = moving.shape
    coarse = torch.empty(b, -(-h // blk), -(-w // blk), dtype=torch.uint8)
    stats = torch.empty(3, dtype=torch.float64)
    _LIBRARY.function("tssao_region_stats_" + _suffix(depth.dtype))(b, h, w, blk, address(moving.view(torch.uint8)),
                                                                     address(depth), address(motion), address(coarse),
                                                                     address(stats))
    count, z_min, v_max = stats.tolist()
    return int(count), z_min, v_max, coarse


def tssao_filter_radius(n, hit, k: float, floor: float, radius: float, rmin: float):
    """The radii of ``tctorch.techniques.tssao.convergence_filter`` from the sample counts ``n`` (B, H, W)
    (``tssao_filter_ratio`` / ``tssao_filter_radius`` in csrc/tssao_body.h, around torch's square roots):
    ``(todo, inv, e1, e4)``, the (B, H, W) bool pixels to filter (``hit`` (B, H, W) bool and a radius of at
    least ``rmin``), ``1 / (2 sigma^2)`` and the Gaussian weights at 1 and 2 pixels (torch's ``exp``), or
    ``(None,) * 4`` when no pixel is to be filtered. ``k`` the samples per frame, ``floor`` ``sqrt(k / f)``,
    ``radius`` the filter radius at ``n = k``, pixels. ``n`` contiguous float32 / float64 on the CPU."""
    rows = n.numel()
    q = torch.empty_like(n)
    suf = _suffix(n.dtype)
    _run(_LIBRARY.function("tssao_filter_ratio_" + suf), rows, address(n), float(k), address(q))
    q.sqrt_()  # torch's square roots (the torch passes' bits)
    inv, e1, e4 = torch.empty_like(n), torch.empty_like(n), torch.empty_like(n)
    todo = torch.empty(n.shape, dtype=torch.bool)
    counts = []
    fn = _LIBRARY.function("tssao_filter_radius_" + suf)

    def band(*args):
        counts.append(fn(*args))

    _run(band, rows, address(q), address(hit.view(torch.uint8)), float(floor), float(radius), float(rmin),
         address(inv), address(e1), address(e4), address(todo.view(torch.uint8)))
    if not sum(counts):
        return None, None, None, None
    return todo, inv, e1.exp_(), e4.exp_()  # the weights as the torch passes take them: exp(inv * -o^2)


def tssao_filter(planes, depth, inv, e1, e4, value, weight, orthographic: bool, tol: float,
                 masks: tuple = (None, None)):
    """The two 1-D passes of ``tctorch.techniques.tssao.convergence_filter`` (columns, then rows;
    ``tssao_filter`` in csrc/tssao_body.h): ``(value, weight)`` (B, H, W) after both.

    ``planes`` (4, B (H + 2) (W + 2)) the padded tangent planes; ``depth``, ``inv`` (``1 / (2 sigma^2)``),
    ``e1`` = ``exp(-inv)``, ``e4`` = ``exp(-4 inv)``, ``value``, ``weight``: (B, H, W); ``tol`` the plane
    tolerance, world units. ``masks``: per pass None (every pixel) or (B, H, W) bool, the pixels it computes
    (the rest of its output is not written: the second pass reads the first's output two rows either side
    of its pixels, so the first mask must hold the second dilated by two rows, as
    ``convergence_filter`` makes them; ``inv``, ``e1``, ``e4`` are read at the masks' pixels only). Floats of one
    float32 / float64 dtype, contiguous on the CPU."""
    b, h, w = value.shape
    fn = _LIBRARY.function("tssao_filter_" + _suffix(value.dtype))
    for axis, mask in zip((0, 1), masks, strict=True):
        out_v, out_w = torch.empty_like(value), torch.empty_like(weight)
        _run(fn, b * h, b, h, w, axis, int(orthographic), address(planes), address(depth), address(inv), address(e1),
             address(e4), address(value), address(weight), float(tol),
             None if mask is None else address(mask.contiguous().view(torch.uint8)), address(out_v), address(out_w))
        value, weight = out_v, out_w
    return value, weight


PIXEL_BLOCK = 4096  # pixels per unit of work of masked_copy / converged_decide (their "rows")


def masked_copy(hist: torch.Tensor, valid: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``out = where(valid, hist, 0)`` for ``hist`` / ``out`` (B, S, H, W) and ``valid`` (B, 1, H, W) bool
    (``masked_copy`` in csrc/decide_body.h: the identity fetch). Floats of one float32 / float64 dtype,
    contiguous on the CPU, ``out`` not ``hist``."""
    b, s, h, w = hist.shape
    blocks = -(-(h * w) // PIXEL_BLOCK)
    _run(_LIBRARY.function("masked_copy_" + _suffix(hist.dtype)), b * blocks, s, h * w, address(hist),
         address(valid.view(torch.uint8)), address(out))
    return out


def zero_misses(buf: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """``buf[where ~valid] = 0`` in place for ``buf`` (B, S, H, W) and ``valid`` (B, 1, H, W) bool
    (``zero_misses`` in csrc/decide_body.h: the identity fetch without a copy; blocks of hits are not
    touched). Floats of float32 / float64, contiguous on the CPU."""
    b, s, h, w = buf.shape
    blocks = -(-(h * w) // PIXEL_BLOCK)
    _run(_LIBRARY.function("zero_misses_" + _suffix(buf.dtype)), b * blocks, s, h * w, address(buf),
         address(valid.contiguous().view(torch.uint8)))
    return buf


def blend_sparse(buf: torch.Tensor, sample: torch.Tensor, valid: torch.Tensor, shaded: torch.Tensor, channels: int,
                 moments: bool, alpha: float, use_length: bool, max_length: float, alpha_out: torch.Tensor) -> None:
    """:func:`blend_step` in place (``out`` = ``fetched`` = ``buf``) with ``shaded`` given, at the cost of the pixels
    that change (``blend_sparse`` in csrc/decide_body.h: the same bits): a pixel that hits and is not shaded keeps
    its state bit for bit (alpha 0; a run of pixels mostly kept skips them, a run mostly changed blends them all
    branch-free and stores the kept ones back unchanged), as the refresh of a static frame leaves most.
    ``buf`` (B, S, H, W) packed, ``sample`` (B, C, H, W), ``alpha_out`` (B, 1, H, W) of one float32 / float64
    dtype; ``valid``, ``shaded`` (B, 1, H, W) bool; all contiguous on the CPU."""
    b, _, h, w = buf.shape
    blocks = -(-(h * w) // PIXEL_BLOCK)
    _run(_LIBRARY.function("blend_sparse_" + _suffix(buf.dtype)), b * blocks, h * w, int(channels), int(moments),
         address(buf), address(sample), address(valid.view(torch.uint8)), address(shaded.view(torch.uint8)),
         float(alpha), int(use_length), float(max_length), address(alpha_out))


def moving_mask(motion: torch.Tensor, cam_motion: torch.Tensor, depth: torch.Tensor, tol: float) -> torch.Tensor:
    """``(B, 1, H, W)`` bool: ``(depth finite and > 0) & ~(|motion - cam_motion| <= tol in both components)``
    (``moving_mask`` in csrc/decide_body.h: :meth:`tctorch.core.frame.Frame.moving_objects`) for ``motion``,
    ``cam_motion`` ``(B, 2, H, W)`` and ``depth`` ``(B, 1, H, W)`` of one float32 / float64 dtype, contiguous
    on the CPU; ``tol`` compared in that dtype (as a torch comparison with a Python number)."""
    b, _, h, w = motion.shape
    out = torch.empty(b, 1, h, w, dtype=torch.bool, device=motion.device)
    blocks = -(-(h * w) // PIXEL_BLOCK)
    _run(_LIBRARY.function("moving_mask_" + _suffix(motion.dtype)), b * blocks, h * w, address(motion),
         address(cam_motion), address(depth), float(tol), address(out.view(torch.uint8)))
    return out


def converged_decide(state: torch.Tensor, channels: int, kind: int, valid: torch.Tensor, hit: torch.Tensor,
                     phase: torch.Tensor, target: int, cap_min: float, bound2: float,
                     denom_min: float, motion: torch.Tensor | None = None, blur_factor: float = 0.0,
                     bound: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The pipeline's shade decision (``converged_decide`` in csrc/decide_body.h): ``(mask, code)``, both
    (B, 1, H, W), ``mask`` bool (the pixels to shade), ``code`` uint8 (0 background, 1 miss, 2 hit not
    converged, 3 converged and refreshed, 4 converged and kept).

    ``state`` (B, 2 C + 2, H, W) the fetched mean, second moment, length and weight_sq (``C = channels``);
    ``kind`` 0 (standard error) or 1 (one more sample's change); ``valid``, ``hit`` (B, 1, H, W) bool;
    ``phase`` (H, W) int64 the refresh
    phase, refreshed where it equals ``target``; ``cap_min`` the capped length, ``bound2`` the squared
    bound, ``denom_min`` the variance's ``1 - weight_sq`` floor; ``motion`` (B, 2, H, W) pixels, or None:
    the blur test too, ``resampling_error(mean, motion) * blur_factor < bound`` in every channel.
    Contiguous CPU tensors, floats of the state's dtype."""
    mask, code, _ = _converged_decide(state, channels, kind, valid, hit, phase, target, cap_min, bound2, denom_min,
                                      motion, blur_factor, bound, with_code=True)
    return mask, code


def converged_decide_counts(state: torch.Tensor, channels: int, kind: int, valid: torch.Tensor, hit: torch.Tensor,
                            phase: torch.Tensor, target: int, cap_min: float, bound2: float,
                            denom_min: float, motion: torch.Tensor | None = None, blur_factor: float = 0.0,
                            bound: float = 0.0) -> tuple[torch.Tensor, list[int]]:
    """:func:`converged_decide` with the pixels of each code counted in the same pass instead of the codes
    written: ``(mask, counts)``, ``counts`` the five ints ``bincount(code, minlength=5)`` (background, misses,
    hits not converged, converged and refreshed, converged and kept) over the whole batch."""
    mask, _, counts = _converged_decide(state, channels, kind, valid, hit, phase, target, cap_min, bound2, denom_min,
                                        motion, blur_factor, bound, with_code=False)
    return mask, counts.sum(0).tolist()


def _converged_decide(state, channels, kind, valid, hit, phase, target, cap_min, bound2, denom_min, motion,
                      blur_factor, bound, with_code: bool):
    b, _, h, w = state.shape
    mask = torch.empty(b, 1, h, w, dtype=torch.bool, device=state.device)
    code = torch.empty(b, 1, h, w, dtype=torch.uint8, device=state.device) if with_code else None
    blocks = -(-(h * w) // PIXEL_BLOCK)
    counts = torch.empty(b * blocks, 5, dtype=torch.int64)  # one row per block: the threads share none
    _run(_LIBRARY.function("converged_decide_" + _suffix(state.dtype)), b * blocks, int(channels), h, w, int(kind),
         address(state), address(valid.view(torch.uint8)), address(hit.view(torch.uint8)), address(motion),
         address(phase), int(target),
         float(cap_min), float(bound2), float(denom_min), float(blur_factor), float(bound),
         address(mask.view(torch.uint8)), address(code), address(counts))
    return mask, code, counts


# ------------------------------------------------------------------------------------------------
# The interface tctorch.core.reproject and tctorch.core.cache use: the run-time switch, whether
# given tensors may go to the kernels, the G-buffer layers in the form the kernels read, the
# argument block of a frame pair, and the taps of a frame pair.
_SWITCH = {"enabled": True}  # set_enabled(False) sends every caller to the torch reference


def lod_combine(sample, coords, noise, tile, texels_per_unit: float, ids, prev_depth, depth, buf, args, index, weight,
                valid, by_id: bool, table, other, side: int, grow: float, far: float, out, new_buf) -> None:
    """The combination pass of ``AlternateFrameDissolve`` (``lod_combine`` in csrc/lod_body.h): fill ``out``
    (B, C, H, W) and ``new_buf`` (B, C + 3, H, W), the buffer the next frame reads.

    ``sample`` (B, C, H, W); ``coords`` (B, 3, H, W) object coordinates and ``tile`` (S, S) the default
    visibility tile, or ``noise`` (B, 1, H, W) the values (then ``coords`` and ``tile`` None); ``ids``
    (B, 1, H, W) int32; ``prev_depth``, ``depth`` (B, 1, H, W); ``buf`` (B, C + 3, H', W') the previous
    buffer or None (no history); its taps: ``args`` the argument block of :func:`reprojection_args` (computed
    in the pass), else ``index`` (B, K, H, W) int64 and ``weight`` (B, K, H, W) (K = 1 or 4; None: the
    identity) and ``valid`` (B, 1, H, W) bool (a frame's shared taps); ``table`` / ``other`` (B, O + 2) the
    bounds of this side's and the other side's threshold tests (``lod._side_table``); ``out`` None without
    ``buf`` (not written: the sample is the output). Floats of one float32 / float64 dtype, every tensor
    contiguous on the CPU, ``new_buf`` not ``buf``."""
    b, c, h, w = sample.shape
    ph, pw = (h, w) if buf is None else buf.shape[-2:]
    n = table.shape[1] - 2
    s = 0 if tile is None else tile.shape[-1]
    k = 1 if index is None else index.shape[1]
    ap = None if args is None else ctypes.byref(args)
    _run(_LIBRARY.function("lod_combine_" + _suffix(sample.dtype)), b * h, h, w, ph, pw, c, int(side), n,
         address(sample), address(coords), address(noise), address(tile), s, float(texels_per_unit), address(ids),
         address(prev_depth), address(depth), address(buf), ap, k, address(index), address(weight),
         address(None if valid is None else valid.view(torch.uint8)), int(by_id), address(table), address(other),
         float(grow), float(far), address(out), address(new_buf))


def ss_reconstruct(fields, channels: int, codes, centres, disp, reach, free, allowed, targets, offsets, buffers,
                   min_weight: float, unwritten: float, out, valid, still=None) -> None:
    """The tent reconstruction of ``tctorch.techniques.supersample.AmortizedSupersampler._reconstruct``
    (``ss_reconstruct`` in csrc/supersample_body.h): fill ``out`` (channels, B, T, H, W) and ``valid``
    (B, T, H, W) bool.

    ``fields`` (F, B, 4, H + 2, W + 2) the buffers' planes, of which the first ``channels`` fields are
    read, ``codes`` (B, 4, H + 2, W + 2) the id-code plane; ``centres`` (2, H, W) the pixel centres (x + 0.5,
    y + 0.5, as :func:`~tctorch.core.camera.pixel_grid` makes them: a chunk whose displacements are all 0 relies
    on it);
    ``disp`` (B, 4, 2, H, W) the displacements, pixels; ``reach`` and ``free`` (B, 4, 1, H, W) bool
    (``free`` None: none); ``allowed`` (B, D, H, W) the allowed id codes; ``targets`` (T, 2) and
    ``offsets`` (K, 2) the sub-pixel offsets (pixels) of the targets and of the K <= 4 buffers
    ``buffers`` (K,) int64; ``still`` None or (4,) bool, True for the buffers whose displacements the caller
    knows to be all 0 (not scanned: a wrong True gives wrong results). Floats of one float32 / float64 dtype,
    every tensor contiguous on the CPU."""
    _, b, _, ph, pw = fields.shape
    h, w = ph - 2, pw - 2
    t, k, d = targets.shape[0], buffers.shape[0], allowed.shape[1]
    fp = None if free is None else address(free.view(torch.uint8))
    _run(_LIBRARY.function("ss_reconstruct_" + _suffix(fields.dtype)), b * h, b, h, w, t, k, int(channels), d,
         address(fields), fields[0].numel(), address(codes), address(centres), address(disp),
         address(reach.view(torch.uint8)), fp, address(allowed), address(targets), address(offsets), address(buffers),
         None if still is None else address(still.view(torch.uint8)), float(min_weight), float(unwritten),
         address(out), address(valid.view(torch.uint8)))


def ss_chain(taps, taps_b, coords, jitter, limits, edge: float, disp, reach, motion, hit, chain_min: float,
             disp_out, reach_out, intact, valid_out) -> None:
    """The chain step of ``tctorch.techniques.supersample.AmortizedSupersampler._chain`` after its taps
    (``ss_chain`` in csrc/supersample_body.h). ``taps`` = ``(index (B, K, H, W) int64, weight
    (B, K, H, W), valid (B, 1, H, W) bool)``, at the pixels where ``hit`` (B, 1, H, W) bool, else the
    set ``taps_b`` (None: ``taps`` everywhere); ``valid_out`` (B, 1, H, W) bool = their valid and, with
    ``coords`` (B, 2, H, W) (``taps``' coordinates; None: no test), ``-edge <= coords + jitter <=
    limits + edge`` (``jitter``, ``limits``: (x, y) pixels). The four buffers' displacements ``disp``
    (B, 4, 2, H, W), pixels, and ``reach`` (B, 4, 1, H, W) bool are read through the taps (``fetch`` of
    the reachable ones, normalised), where ``valid_out`` and the fetched reach >= ``chain_min``; plus
    ``motion`` (B, 2, H, W). Fills ``disp_out``, ``reach_out`` and ``intact`` (``reach_out`` & ``hit``),
    none of them an input. Floats of one float32 / float64 dtype, all contiguous on the CPU."""
    index, weight, tvalid = taps
    b, k, h, w = index.shape
    ib, wb, vb = (None, None, None) if taps_b is None else taps_b

    def u8(t):
        return None if t is None else address(t.view(torch.uint8))

    _run(_LIBRARY.function("ss_chain_" + _suffix(disp.dtype)), b * h, b, h, w, k, address(index), address(weight),
         u8(tvalid), address(ib), address(wb), u8(vb), address(coords), float(jitter[0]), float(jitter[1]),
         float(limits[0]), float(limits[1]), float(edge), address(disp), u8(reach), address(motion), u8(hit),
         float(chain_min), address(disp_out), u8(reach_out), u8(intact), u8(valid_out))


def ss_chain_taps(current, previous, s, current_bg, previous_bg, s_bg, jitter, limits, edge: float | None, disp,
                  reach, motion, hit, chain_min: float, disp_out, reach_out, intact, valid_out) -> None:
    """The whole chain step of ``tctorch.techniques.supersample.AmortizedSupersampler._chain``, its taps
    included (``ss_chain_taps`` in csrc/supersample_body.h): :func:`ss_chain` on the taps of ``current``
    into ``previous`` (GBuffers of ``(B, ., H, W)``, ``current.motion`` the motion the taps follow) under
    ``s`` (a ``tctorch.core.reproject.ReprojectSettings`` without the outside test) at the pixels where
    ``hit`` (B, 1, H, W) bool, else those of ``current_bg`` into ``previous_bg`` under ``s_bg`` (None: the
    first set everywhere), computed chunk by chunk inside the pass and never written out: the taps of
    ``reprojection_taps`` (non-identity, not a static frame pair: the caller decides), bit for bit.
    ``edge`` None: no outside test, else ``-edge <= coords + jitter <= limits + edge`` of the taps'
    coordinates (``jitter``, ``limits``: (x, y) pixels). The other arguments as :func:`ss_chain`; floats of
    the geometry dtype of ``motion`` (float32 / float64), all contiguous on the CPU."""
    b, _, h, w = motion.shape
    dt = motion.dtype
    _, ph, pw = previous.shape

    def args(cur, prev, st):
        return reprojection_args(lambda name: kernel_layer(getattr(cur, name), dt),
                                 lambda name: kernel_layer(getattr(prev, name), dt), st, (ph, pw))

    a, keep = args(current, previous, s)
    a_bg, keep_bg = (None, None) if current_bg is None else args(current_bg, previous_bg, s_bg)

    def u8(t):
        return address(t.view(torch.uint8))

    _run(_LIBRARY.function("ss_chain_taps_" + _suffix(dt)), b * h, ctypes.byref(a),
         None if a_bg is None else ctypes.byref(a_bg), int(edge is not None), float(jitter[0]), float(jitter[1]),
         float(limits[0]), float(limits[1]), 0.0 if edge is None else float(edge), address(disp), u8(reach),
         address(motion), u8(hit), float(chain_min), address(disp_out), u8(reach_out), u8(intact), u8(valid_out))
    del keep, keep_bg


def ss_repair(lenders, ids, motion, ok, tol: float, disp, fixed) -> None:
    """``tctorch.techniques.supersample.AmortizedSupersampler._repair`` (``ss_repair`` in
    csrc/supersample_body.h): the broken chains (``ok`` (B, 4, 1, H, W) bool False) of the buffers with
    ``lenders`` (B, 4) bool take the displacement of their first 3x3 neighbour with an intact chain, the
    same id code (``ids`` (B, 1, H, W)) and a motion (``motion`` (B, 2, H, W), pixels) within ``tol``;
    ``disp`` (B, 4, 2, H, W) is repaired in place, ``fixed`` (B, 4, 1, H, W) bool says where. Floats of
    one float32 / float64 dtype, all contiguous on the CPU, ``fixed`` not ``ok``."""
    b, _, h, w = ids.shape
    _run(_LIBRARY.function("ss_repair_" + _suffix(disp.dtype)), b * h, b, h, w,
         address(lenders.view(torch.uint8)), address(ids), address(motion), address(ok.view(torch.uint8)),
         float(tol), address(disp), address(fixed.view(torch.uint8)))


def ss_update(sample, hist, valid, ids, disp, k: int, signal: tuple | None, sdev, alpha: float, max_length: float,
              blur: float | None, planes, residual, fresh=None, restart: bool = False, keep: float = 1.0,
              spread: bool = False) -> None:
    """The update of the current buffer ``k`` of ``tctorch.techniques.supersample.AmortizedSupersampler``
    (``ss_residual`` and ``ss_update`` in csrc/supersample_body.h): its signal bound (``_signal_alpha``)
    and ``tctorch.core.accumulate.accumulate`` with second moments, written into buffer ``k``'s entries.

    ``sample`` (B, C, H, W); ``hist`` (2C + 1, B, 1, H, W) the reconstruction at the sample (C means, C
    second moments, the history length) and ``valid`` (B, 1, H, W) bool its hits; ``ids`` (B, 1, H, W)
    the samples' id codes; ``disp`` (B, 4, 2, H, W) the displacements, pixels (``blur``: the blur
    tolerance on the fine grid, px^2, None: off); ``signal`` = ``(tolerance, sigma, radius,
    min_samples)`` of the signal bound (None: off, the minimum alpha is ``alpha``); ``max_length`` the
    history cap; ``planes`` (2C + 2, B, 4, H + 2, W + 2) the buffers' fields (C means, C second moments,
    the length, the id code), written at buffer ``k``'s entries; ``residual`` (B, 1, H, W) a work tensor;
    ``fresh`` (B, 1, H, W) bool (None: every pixel): where ``valid`` and not ``fresh`` the entry keeps the
    reconstruction (``hist``'s fields, alpha 0) and the residual is 0, as if the sample there were ``hist``'s
    mean; ``restart`` (with ``signal``): where the signal bound raised the minimum alpha ``a`` above ``alpha``, the
    previous length is capped at ``(1 / a - 1) keep`` first (``SupersampleSettings.signal_restart`` and
    ``signal_restart_keep``; ``keep`` in [0, 1], a float32 / float64 multiplier as the torch path's); ``spread``
    (with ``signal`` and ``sdev`` None): the entries' spread, the channel mean of ``sqrt(max(m2_c - h_c h_c, 0))``,
    is computed in the pass from ``hist`` with the correctly rounded root (``rounded_sqrt``: float32). Floats of one
    float32 / float64 dtype, every tensor contiguous on the CPU."""
    b, c, h, w = sample.shape
    fn = _suffix(sample.dtype)
    fstride = b * h * w
    v = address(valid.view(torch.uint8))
    f = None if fresh is None else address(fresh.view(torch.uint8))
    tol, sigma, radius, min_samples = (0.0, 0.0, 0, 0.0) if signal is None else signal
    if signal is not None:
        _run(_LIBRARY.function("ss_residual_" + fn), b * h, b, c, h, w, address(sample), address(hist), fstride, v,
             f, address(residual))
    _run(_LIBRARY.function("ss_update_" + fn), b * h, b, c, h, w, int(radius), address(sample), address(hist),
         fstride, v, f, address(residual), address(sdev), address(ids), address(disp), int(k), int(signal is not None),
         float(tol), float(sigma), float(min_samples), float(alpha), float(max_length), int(blur is not None),
         0.0 if blur is None else float(blur), int(bool(restart) and signal is not None),
         float(keep), int(bool(spread) and sdev is None), address(planes))


def ss_allowed(ids, motion, tol: float, no_id: float, out, count) -> None:
    """``tctorch.techniques.supersample.AmortizedSupersampler._allowed_codes`` (``ss_allowed`` in
    csrc/supersample_body.h): ``out`` (B, 1 + D, H, W) gets each pixel's own id code (``ids`` (B, 1, H, W);
    ``no_id`` where its motion (``motion`` (B, 2, H, W), pixels) is not finite), then, for D > 0, the
    distinct other codes of its 3x3 neighbours that move within ``tol`` of it, in descending order, padded
    with ``no_id``; ``count`` (B, 1, H, W) uint8 how many others each pixel has (for D > 0 it must hold what a
    D = 0 call on the same ``ids`` and ``motion`` wrote: the pixels with none are not scanned again). Floats
    of one float32 / float64 dtype, every tensor contiguous on the CPU."""
    b, _, h, w = ids.shape
    _run(_LIBRARY.function("ss_allowed_" + _suffix(ids.dtype)), b * h, b, h, w, address(ids), address(motion),
         float(tol), float(no_id), out.shape[1] - 1, address(out), address(count))


def ss_output(rj, vj, planes, k: int, out) -> None:
    """The output of ``tctorch.techniques.supersample.AmortizedSupersampler.update`` (``ss_output`` in
    csrc/supersample_body.h): ``out`` (B, C, H, W) = the mean of the four sub-pixel values, the updated buffer
    ``k``'s entries (the first C fields of ``planes`` (F, B, 4, H + 2, W + 2)) and the other three buffers'
    reconstruction ``rj`` (C, B, 3, H, W) where ``vj`` (B, 3, H, W) bool, else the updated entry; the torch
    lines' bits (``torch.where(...).sum(1)``, ``+= mean``, ``* 0.25``). Floats of one float32 / float64
    dtype, every tensor contiguous on the CPU."""
    b, c, h, w = out.shape
    _run(_LIBRARY.function("ss_output_" + _suffix(out.dtype)), b * h, b, c, h, w, address(rj),
         address(vj.view(torch.uint8)), address(planes), int(k), address(out))


def enabled() -> bool:
    """True when the kernels are switched on and available (the installed extension, tctorch.core.native)."""
    return _SWITCH["enabled"] and available()


def set_enabled(flag: bool) -> bool:
    """Switch the kernels on or off for every caller; returns the previous switch."""
    old = _SWITCH["enabled"]
    _SWITCH["enabled"] = bool(flag)
    return old


def usable(*tensors) -> bool:
    """True when the kernels may compute with ``tensors`` (``None`` entries skipped): switched on,
    available, every tensor on the CPU and none recording a gradient."""
    if not _SWITCH["enabled"]:
        return False
    for t in tensors:
        if t is not None and (t.device.type != "cpu" or (t.requires_grad and torch.is_grad_enabled())):
            return False
    return available()


def kernel_layer(t: torch.Tensor | None, dtype: torch.dtype) -> torch.Tensor | None:
    """A G-buffer layer as the kernels read it, contiguous: floats in ``dtype`` (the kernel's
    float32 / float64), ids as int32, hits (bool) viewed as uint8; the tensor itself when it is
    already in that form, ``None`` for ``None``."""
    if t is None:
        return None
    if t.dtype == torch.bool:
        return t.contiguous().view(torch.uint8)
    if t.is_floating_point():
        return t.to(dtype).contiguous()
    return t.to(torch.int32).contiguous()


def reprojection_args(cur, prev, s, prev_size, identity: bool = False, prev_slope=None,
                      prev_slope_hit: bool = False, store=None, store_slope_hit: bool = False, export=None,
                      still: bool = False):
    """The argument block of a frame pair and the tensors it points into (keep them alive while the
    kernel runs).

    ``cur(name)`` / ``prev(name)``: the layer ``name`` of the current / previous G-buffer in the
    kernels' form (:func:`kernel_layer`); only the layers the tests of ``s`` (a
    ``tctorch.core.reproject.ReprojectSettings``) read are asked for. ``prev_size``: ``(H', W')``
    of the previous G-buffer. ``prev_slope``: the previous depth's :func:`slope_map` at
    ``s.slope_scale`` (made here when ``None``); with ``prev_slope_hit`` its sign bit carries the
    previous hits. ``store`` / ``store_slope_hit``: what :func:`cache_step` writes for the next
    frame, ``export`` the taps it publishes (:func:`make_args`). ``still``: the identity taps of a still
    pair whose jitter changed, with the general depth test's slope allowance (``identity_slope`` in
    csrc/reproject_body.h; K = 1 and no export, as the identity: ``tctorch.core.reproject``'s still taps)."""
    keep = dict(motion=cur("motion"), ze=cur("prev_depth") if s.depth else None,
                ncur=cur("normal") if s.normal else None, idcur=cur("object_id") if s.object_id else None,
                hcur=cur("hit") if s.background else None, pz=prev("depth") if s.depth else None,
                pn=prev("normal") if s.normal else None, pid=prev("object_id") if s.object_id else None,
                phit=prev("hit") if s.background else None)
    identity = identity or still
    k = 1 if (s.filter == "nearest" or identity) else 4
    scale = s.slope_scale
    slope_hit = False
    if s.depth and scale > 0 and (still or not identity):
        if prev_slope is None:
            # the previous hits ride in the slope's sign bit: the hit test needs no gather of its own
            phit = keep["phit"]
            prev_slope = slope_map(keep["pz"], keep["pid"], scale, torch.empty_like(keep["pz"]),
                                   None if phit is None else phit.view(torch.bool))
            slope_hit = phit is not None
        else:
            slope_hit = bool(prev_slope_hit)
        keep["pslope"] = prev_slope
    else:
        keep["pslope"] = None
    args = make_args(keep["motion"], keep["ze"], keep["ncur"], keep["idcur"], keep["hcur"], keep["pz"],
                     keep["pslope"], keep["pn"], keep["pid"], keep["phit"], s.outside, s.depth_tolerance,
                     scale, s.normal_cos, s.tap_threshold, s.occluder_weight, k, prev_size, identity, store,
                     slope_hit=slope_hit, store_slope_hit=store_slope_hit, export=export)
    args.identity_slope = int(still)
    return args, keep


def taps_buffers(shape, s, dtype: torch.dtype, device):
    """Empty ``(index (B, K, H, W) int64, weight (B, K, H, W) dtype, valid (B, 1, H, W) bool, coords
    (B, 2, H, W) dtype)`` for the taps of a ``(B, H, W)`` frame under ``s`` (K = 1 nearest, 4 bilinear)."""
    b, h, w = shape
    k = 1 if s.filter == "nearest" else 4
    return (torch.empty(b, k, h, w, dtype=torch.int64, device=device),
            torch.empty(b, k, h, w, dtype=dtype, device=device),
            torch.empty(b, 1, h, w, dtype=torch.bool, device=device),
            torch.empty(b, 2, h, w, dtype=dtype, device=device))


def gbuffer_taps(current, previous, s, dtype: torch.dtype):
    """The taps of ``current`` into ``previous`` (GBuffers) under ``s`` by the kernel, as the
    tensors of a ``tctorch.core.reproject.ReprojectionTaps``: ``(index (B, K, H, W) int64, weight
    (B, K, H, W) dtype, valid (B, 1, H, W) bool, coords (B, 2, H, W) dtype)``."""
    _, ph, pw = previous.shape
    index, weight, valid, coords = taps_buffers(current.shape, s, dtype, current.motion.device)
    args, keep = reprojection_args(lambda name: kernel_layer(getattr(current, name), dtype),
                                   lambda name: kernel_layer(getattr(previous, name), dtype), s, (ph, pw))
    taps(args, dtype, (index, weight, valid.view(torch.uint8), coords))
    del keep
    return index, weight, valid, coords

"""Optional native CPU kernels for :mod:`tctorch.core.reproject` (taps + fetch in one pass each).

The torch implementation in :mod:`tctorch.core.reproject` is the reference: portable, any device,
differentiable. These kernels compute exactly the same thing (same operation order, no FMA
contraction, so the results agree to the last bit in practice) for contiguous CPU float32 /
float64 tensors without gradients, in one pass over the pixels (in row bands, handed out to
torch's thread count as the threads come free) instead of ~100 tensor passes. In the AVX-512
variant the float32 kernels read the previous frame's planes through small windows (two loads
and a permute per 16 taps instead of a gather) and write full output chunks with streaming
stores; the AVX2 and baseline variants read and write the same elements with plain C loops.
The C source is ``tctorch/core/csrc`` (``reproject_body.h``), compiled when the package is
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
                    ("st_slope", vp), ("st_id", vp), ("st_hit", vp), ("st_slope_hit", ctypes.c_int)]

    return Args


_ArgsF32 = _args_struct(ctypes.c_float)
_ArgsF64 = _args_struct(ctypes.c_double)


def _signatures() -> dict:
    i64, i32, dbl, vp = ctypes.c_int64, ctypes.c_int, ctypes.c_double, ctypes.c_void_p
    sig = {}
    for suf, args in (("f32", _ArgsF32), ("f64", _ArgsF64)):
        ap = ctypes.POINTER(args)
        sig["slope_map_" + suf] = ([i64] * 3 + [vp, vp, vp, dbl, vp, i64, i64], None)
        sig["taps_" + suf] = ([ap, vp, vp, vp, vp, i64, i64], None)
        sig["fetch_" + suf] = ([i64] * 7 + [vp] * 5 + [i64, i64], None)
        sig["cache_step_" + suf] = ([ap, i64, i32, vp, vp, dbl, i32, dbl, vp, vp, vp, i64, i64], None)
        sig["all_within_" + suf] = ([vp, i64, dbl], ctypes.c_int)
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
BAND_ROWS_MIN = 32  # but no band is thinner than this (each call has a fixed cost of ~10 us)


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
    """``out = scale * depth slope`` of ``z`` (B, 1, H, W) (ids int32 or None), as ``tctorch.core.reproject._depth_slope``.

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
              store=None, slope_hit: bool = False, store_slope_hit: bool = False):
    """The kernel's argument block. Every tensor contiguous, on the CPU, of the kernel dtype
    (ids int32, hits viewed as uint8), ``None`` for a disabled test; the caller keeps them alive.
    ``slope_hit``: ``pslope`` carries the previous hits in its sign (:func:`slope_map` with
    ``hit``); ``store_slope_hit``: the stored slope map of this frame is made that way."""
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

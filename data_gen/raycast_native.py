"""Optional compiled kernel for :class:`data_gen.raycast.Renderer`: the per-pixel G-buffer math.

After Embree has traced a chunk of camera rays, every G-buffer layer of those pixels is computed
in one pass: per ray one read of its triangle's 64-byte record, the normals, projections and
motion in registers, one write per output plane. It repeats the float32 operations of
:meth:`data_gen.raycast.Renderer._shade_np` (the reference) one by one in the same order, and is
compiled without fused multiply-adds, so both give the same bits (in every ISA variant). The C
source is ``data_gen/csrc`` (``raycast_body.h``), compiled when the package is installed into the
extension ``data_gen._raycast_kernels`` and loaded by :class:`tctorch.core.native.NativeLibrary`
(ctypes, which releases the GIL: the renderer's worker threads run it in parallel); when it is
unavailable the renderer uses numpy.

Nothing here is public API.
"""

from __future__ import annotations

import ctypes

import numpy as np

from tctorch.core.native import NativeLibrary

__all__ = ["MOV_FLOATS", "Args", "LIBRARY", "available", "frame_args", "chunk", "camera_directions"]

MOV_FLOATS = 45  # per moving object: rot 9, ainv 9, binv 3, prev (a 9, b 3), next (a 9, b 3)

_vp, _f, _i32, _i64 = ctypes.c_void_p, ctypes.c_float, ctypes.c_int32, ctypes.c_int64


class Args(ctypes.Structure):
    _fields_ = [("m", _i64), ("stride", _i64), ("dp", _vp), ("base", _vp), ("base_planar", _i32),
                ("t", _vp), ("u", _vp), ("v", _vp), ("prim", _vp), ("owner", _vp),
                ("rec", _vp), ("albedo_tab", _vp), ("mov", _vp), ("tri_offset", _vp), ("centre", _vp),
                ("pm", _f * 9), ("pc", _f * 3), ("org32", _f * 3), ("org64", ctypes.c_double * 3),
                ("ortho", _i32), ("skip", _i32 * 2), ("ortho2", _i32 * 2),
                ("m2", (_f * 9) * 2), ("c2", (_f * 3) * 2), ("prev_depth_min", _f), ("tiny_normal", _f),
                ("hit", _vp), ("object_id", _vp), ("primitive_id", _vp),
                ("depth", _vp), ("distance", _vp), ("position", _vp), ("normal", _vp), ("gnormal", _vp),
                ("albedo", _vp), ("bary", _vp), ("oc", _vp), ("motion", _vp * 2), ("prev_depth", _vp)]


def _signatures() -> dict:
    sig = {"camera_directions": ([_vp, _i64, _i64, _i64, _vp, _vp, _vp], None)}
    for suf in ("f32", "f64"):
        sig["gbuffer_" + suf] = ([ctypes.POINTER(Args)], None)
        sig["gbuffer_rays_" + suf] = ([ctypes.POINTER(Args)], None)
    return sig


# built by setup.py from data_gen/csrc, loaded by tctorch's loader (which also picks the ISA variant)
LIBRARY = NativeLibrary("data_gen._raycast_kernels", _signatures())

# G-buffer layer -> Args field (hit / ids keep their names)
_FIELDS = {"depth": "depth", "distance": "distance", "position": "position", "normal": "normal",
           "geometric_normal": "gnormal", "albedo": "albedo", "barycentric": "bary",
           "object_coordinates": "oc", "prev_depth": "prev_depth", "hit": "hit", "object_id": "object_id",
           "primitive_id": "primitive_id"}


def available() -> bool:
    """True when the compiled kernel is installed and loaded (see :mod:`tctorch.core.native`)."""
    return LIBRARY.available()


def frame_args(n, pm, pc, ortho, others, org32, org64, moving, slots, rec, albedo, tri_offsets, layers, npd,
               prev_depth_min, tiny_normal):
    """The per-frame part of the kernel's arguments: ``(Args, keep-alive arrays, layer addresses)``."""
    a = Args()
    a.stride = n
    a.pm[:] = [float(x) for x in pm.ravel()]
    a.pc[:] = [float(x) for x in pc]
    a.ortho = int(ortho)
    a.org32[:] = [float(x) for x in org32]
    a.org64[:] = [float(x) for x in org64]
    for j, spec in enumerate(others):
        if spec is not None:
            m2, c2, ortho2, _, _ = spec
            a.m2[j][:] = [float(x) for x in m2.ravel()]
            a.c2[j][:] = [float(x) for x in c2]
            a.ortho2[j] = int(ortho2)
    a.prev_depth_min = prev_depth_min
    a.tiny_normal = tiny_normal
    mov = np.zeros((max(len(moving), 1), MOV_FLOATS), np.float32)
    centre = np.zeros((max(len(moving), 1), 3), np.float64)
    moff = np.zeros(max(len(moving), 1), np.int64)
    for k, mv in enumerate(moving):
        mov[k, 0:9] = mv.rot.ravel()
        mov[k, 9:18] = mv.ainv.ravel()
        mov[k, 18:21] = mv.binv
        for j, spec in enumerate(others):
            if spec is not None:
                ra, rb = spec[4][mv.slot]
                mov[k, 21 + 12 * j:30 + 12 * j] = ra.ravel()
                mov[k, 30 + 12 * j:33 + 12 * j] = rb
        centre[k] = slots[mv.slot].centre
        moff[k] = tri_offsets[mv.slot]
    keep = [mov, centre, moff, rec, albedo]
    a.mov, a.centre, a.tri_offset = mov.ctypes.data, centre.ctypes.data, moff.ctypes.data
    a.rec, a.albedo_tab = rec.ctypes.data, albedo.ctypes.data
    addr = {}
    for name, arr in layers.items():
        addr[_FIELDS.get(name, name)] = (arr.ctypes.data, arr.itemsize)
    return a, keep, addr, ("f64" if npd == np.float64 else "f32")


def chunk(frame, sl: slice, dp, base, planar: bool, t, prim, u, v, owner, skip, entry: str = "gbuffer_") -> None:
    """Fill the G-buffer columns ``sl`` of one traced chunk (thread-safe: its own argument block)."""
    proto, _, addr, suf = frame
    a = Args.from_buffer_copy(proto)
    a.m = len(t)
    a.dp, a.base, a.base_planar = dp.ctypes.data, base.ctypes.data, int(planar)
    a.t, a.u, a.v, a.prim = t.ctypes.data, u.ctypes.data, v.ctypes.data, prim.ctypes.data
    a.owner = None if owner is None else owner.ctypes.data
    a.skip[0], a.skip[1] = int(skip[0]), int(skip[1])
    s0 = sl.start
    for field, (ptr, size) in addr.items():
        if field in ("motion", "motion_forward"):
            a.motion[0 if field == "motion" else 1] = ptr + s0 * size
        else:
            setattr(a, field, ptr + s0 * size)
    LIBRARY.function(entry + suf)(ctypes.byref(a))


def camera_directions(d0: np.ndarray, sl: slice, rot: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """``(3, m)`` float32 ``rot @ d0[:, sl] + shift`` (``d0`` (3, N) planar float32), as ``_lin3``."""
    m = sl.stop - sl.start
    out = np.empty((3, m), np.float32)
    LIBRARY.function("camera_directions")(d0.ctypes.data, d0.shape[1], sl.start, m, rot.ctypes.data, shift.ctypes.data,
                                  out.ctypes.data)
    return out

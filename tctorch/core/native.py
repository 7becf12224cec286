"""Shared loader for the optional compiled CPU kernels (one C source per :class:`NativeLibrary`).

A kernel module keeps its C source and its Python reference implementation side by side; this
module compiles the source once with the system C compiler (``$CC``, ``cc`` or ``gcc``) into a
per-user cache directory (``$TCTORCH_CACHE``, else ``$XDG_CACHE_HOME/tctorch``, else
``~/.cache/tctorch``; a temporary directory when that is not writable) and loads it with
``ctypes`` (whose calls release the GIL, so kernels may run on Python worker threads). The cache
file name hashes the source, the flags, the compiler and the CPU, so a changed kernel or another
machine never loads a stale library, and the file is moved into place atomically, so concurrent
processes never load a half-written one.

Any failure (no compiler, a compile error, a load error) or ``TCTORCH_NATIVE=0`` in the
environment leaves :meth:`NativeLibrary.available` False, with the reason in
:meth:`NativeLibrary.error`; callers then use their reference implementation.

Nothing here is public API.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import weakref
from pathlib import Path
from typing import Callable

# -ffp-contract=off: no fused multiply-add, so a kernel that mirrors its reference operation by
# operation gives the same floating-point results; -march=native: the cache key includes the CPU.
DEFAULT_FLAGS = ("-O3", "-march=native", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math", "-std=c11")


def enabled() -> bool:
    """False when ``TCTORCH_NATIVE=0`` is set (every kernel then uses its reference path)."""
    return os.environ.get("TCTORCH_NATIVE", "1") != "0"


def cache_dir() -> Path:
    """Where compiled kernels are kept (see the module doc)."""
    base = os.environ.get("TCTORCH_CACHE") or os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "tctorch"


def _cpu_id() -> str:
    """The CPU model and feature flags (what ``-march=native`` compiles for), '' where unknown."""
    try:
        with open("/proc/cpuinfo") as f:
            lines = [ln for ln in f.read().splitlines() if ln.startswith(("model name", "flags"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return platform.processor()


def compiler() -> str | None:
    """The C compiler that would be used, or None."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def build(name: str, source: str, flags=DEFAULT_FLAGS, libs=("-lm",)) -> ctypes.CDLL:
    """Compile ``source`` (C) into the cache (unless already there) and load it. Raises on failure."""
    cc = compiler()
    if not cc:
        raise RuntimeError("no C compiler (cc/gcc) on PATH")
    key = hashlib.sha256("\0".join([source, " ".join(flags), " ".join(libs), cc, sys.platform,
                                    os.uname().machine, _cpu_id()]).encode()).hexdigest()[:16]
    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = tempfile.TemporaryDirectory(dir=d)
    except OSError:
        d = Path(tempfile.gettempdir()) / f"tctorch-{os.getuid()}"
        d.mkdir(parents=True, exist_ok=True)
        probe = tempfile.TemporaryDirectory(dir=d)
    lib = d / f"{name}_{key}.so"
    with probe as tmp:
        if not lib.exists():
            src = Path(tmp) / f"{name}.c"
            src.write_text(source)
            tmp_lib = Path(tmp) / lib.name
            r = subprocess.run([cc, *flags, "-o", str(tmp_lib), str(src), *libs], capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"compiling the native {name} kernels failed: {r.stderr[-2000:]}")
            os.replace(tmp_lib, lib)  # atomic: concurrent processes never load a half-written file
    return ctypes.CDLL(str(lib))


class NativeLibrary:
    """A C source compiled and loaded on first use (thread-safe), or the reason it is not.

    Args:
        name: file-name stem of the compiled library.
        source: the C source.
        declare: called once with the loaded ``ctypes.CDLL`` to set ``argtypes`` / ``restype``.
        flags, libs: compiler flags and link libraries.
    """

    def __init__(self, name: str, source: str, declare: Callable[[ctypes.CDLL], None] | None = None,
                 flags=DEFAULT_FLAGS, libs=("-lm",)):
        self.name, self.source, self.declare = name, source, declare
        self.flags, self.libs = tuple(flags), tuple(libs)
        self._lock = threading.Lock()
        self._lib: ctypes.CDLL | None = None
        self._tried = False
        self._error: str | None = None
        _LIBRARIES.add(self)

    def available(self) -> bool:
        """True when the library is compiled and loaded (compiles on the first call)."""
        if not enabled():
            return False
        if not self._tried:
            with self._lock:
                if not self._tried:
                    try:
                        h = build(self.name, self.source, self.flags, self.libs)
                        if self.declare is not None:
                            self.declare(h)
                        self._lib = h
                    except Exception as e:  # any failure leaves the reference path in charge
                        self._error = f"{type(e).__name__}: {e}"
                        self._lib = None
                    self._tried = True
        return self._lib is not None

    def error(self) -> str | None:
        """Why the library is unavailable (None when it is, or was not tried yet)."""
        if not enabled():
            return "disabled by TCTORCH_NATIVE=0"
        return self._error

    @property
    def lib(self) -> ctypes.CDLL:
        """The loaded library; raises RuntimeError when unavailable."""
        if not self.available():
            raise RuntimeError(f"native {self.name} kernels unavailable: {self.error()}")
        return self._lib


_LIBRARIES: "weakref.WeakSet[NativeLibrary]" = weakref.WeakSet()


def _after_fork_in_child() -> None:
    # a forked child (DataLoader workers) may inherit a lock held by a compiling thread
    for lib in list(_LIBRARIES):
        lib._lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def declare(h: ctypes.CDLL, name: str, argtypes, restype=None) -> None:
    """Set a function's ctypes signature."""
    f = getattr(h, name)
    f.argtypes = list(argtypes)
    f.restype = restype


def address(x) -> ctypes.c_void_p | None:
    """Data pointer of a numpy array or torch tensor (None stays None: a NULL pointer)."""
    if x is None:
        return None
    if hasattr(x, "data_ptr"):
        return ctypes.c_void_p(x.data_ptr())
    return ctypes.c_void_p(x.ctypes.data)

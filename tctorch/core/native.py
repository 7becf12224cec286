"""The loader of the compiled CPU kernels, and the switch between their ISA variants.

A compiled library is a shared object built from the C sources in a package's ``csrc/`` folder
when the package is installed (``setup.py``: one setuptools extension per library, optional, so
that an install without a C compiler still succeeds). It holds every kernel in three ISA
variants, each exported as ``<kernel>_<variant>``: ``"avx512"`` (AVX-512 F/CD/BW/DQ/VL),
``"avx2"`` (AVX2 + FMA) and ``"baseline"`` (any x86-64 CPU; on other architectures the only one
built). All are compiled with ``-ffp-contract=off -fno-fast-math``, so they give the same bits.

:class:`NativeLibrary` finds the shared object with importlib, loads it with ``ctypes`` (whose
calls release the GIL, so kernels may run on Python worker threads) and hands out the functions
of the variant in use: the one :func:`set_isa` or the environment variable ``TCTORCH_ISA``
names, else the best this CPU executes (``__builtin_cpu_supports``, compiled into the library).
Naming a variant the CPU cannot execute raises :class:`~tctorch.core.errors.SettingsError`.

``TCTORCH_NATIVE=0`` in the environment leaves every library unavailable; a library that was
not built (no C compiler at install time) or does not load warns once and is unavailable, with
the reason in :meth:`NativeLibrary.error`. Callers then use their reference implementation.

>>> ISAS
('baseline', 'avx2', 'avx512')
"""

from __future__ import annotations

import ctypes
import importlib.machinery
import importlib.util
import os
import threading
import warnings

from .errors import SettingsError

__all__ = ["ISAS", "NativeLibrary", "address", "cpu_isas", "declare", "enabled", "isa", "set_isa"]

ISAS = ("baseline", "avx2", "avx512")  # bit k of the libraries' ISA masks is ISAS[k]

_FORCED: dict[str, str | None] = {"isa": None}  # set_isa's choice
_LIBRARIES: list[NativeLibrary] = []  # every library, in the order they were declared


def enabled() -> bool:
    """False when ``TCTORCH_NATIVE=0`` is set (every kernel then uses its reference path)."""
    return os.environ.get("TCTORCH_NATIVE", "1") != "0"


def _check_isa_name(name, origin: str) -> str:
    if not isinstance(name, str) or name not in ISAS:
        raise SettingsError(f"{origin}: expected one of {', '.join(ISAS)}, got {name!r}")
    return name


def _requested() -> tuple[str, str] | None:
    """The forced variant and where it was asked for (set_isa first, then TCTORCH_ISA), or None."""
    if _FORCED["isa"] is not None:
        return _FORCED["isa"], "set_isa"
    env = os.environ.get("TCTORCH_ISA", "")
    return (_check_isa_name(env, "TCTORCH_ISA"), "TCTORCH_ISA") if env else None


def _first_loaded() -> NativeLibrary | None:
    for lib in _LIBRARIES:
        if lib._load():
            return lib
    return None


def cpu_isas() -> tuple[str, ...]:
    """The variants the installed libraries hold and this CPU executes, weakest first (every
    library is built from the same sources); ``()`` when no compiled library is installed."""
    lib = _first_loaded()
    return lib.isas() if lib is not None else ()


def isa() -> str | None:
    """The variant the compiled kernels run (see the module doc); None when no library is installed.

    Raises:
        SettingsError: ``TCTORCH_ISA`` names an unknown variant or one this CPU cannot execute.
    """
    lib = _first_loaded()
    return lib.variant() if lib is not None else None


def set_isa(name: str | None) -> str | None:
    """Force the ISA variant of every compiled library (``"baseline"``, ``"avx2"``, ``"avx512"``),
    over ``TCTORCH_ISA``; None goes back to ``TCTORCH_ISA``, else the best the CPU executes.
    Returns the previously forced name (None if none was), so a caller can restore it.

    Raises:
        SettingsError: an unknown name, or a variant the installed libraries cannot run on this
            CPU (where no library is installed, any valid name is accepted: nothing runs it).
    """
    if name is not None:
        _check_isa_name(name, "set_isa")
        runnable = cpu_isas()
        if runnable and name not in runnable:
            raise SettingsError(f"set_isa: this CPU cannot execute the {name} kernels; "
                                f"it executes {', '.join(runnable)}")
    old = _FORCED["isa"]
    _FORCED["isa"] = name
    return old


class NativeLibrary:
    """A compiled library (an extension module built by ``setup.py``), loaded on first use.

    Args:
        module: the extension's dotted module name, e.g. ``"tctorch.core._kernels"``.
        signatures: kernel name (without the variant suffix) -> ``(argtypes, restype)``; every
            variant of each is declared with it when the library loads.
    """

    def __init__(self, module: str, signatures: dict[str, tuple[list, object]]):
        self.module = module
        self.signatures = dict(signatures)
        self._lock = threading.Lock()
        self._tried = False
        self._lib: ctypes.CDLL | None = None
        self._error: str | None = None
        self._isas: tuple[str, ...] = ()
        self._functions: dict[str, object] = {}
        _LIBRARIES.append(self)

    def _find(self) -> str:
        spec = importlib.util.find_spec(self.module)
        suffixes = tuple(importlib.machinery.EXTENSION_SUFFIXES)
        if spec is None or not spec.origin or not spec.origin.endswith(suffixes):
            raise ImportError(f"the compiled module {self.module} is not installed: the package was installed "
                              "without a working C compiler (or imported from a source tree that was never "
                              "built); reinstall it where one exists, e.g. `pip install -e .` in the source tree")
        return spec.origin

    def _load(self) -> bool:
        """Load the library once (thread-safe; a failure warns once); True when it is loaded."""
        if not self._tried:
            with self._lock:
                if not self._tried:
                    try:
                        h = ctypes.CDLL(self._find())
                        for name in ("tctorch_isa_built", "tctorch_isa_cpu"):
                            declare(h, name, [], ctypes.c_int)
                        mask = h.tctorch_isa_built() & h.tctorch_isa_cpu()
                        isas = tuple(v for k, v in enumerate(ISAS) if mask >> k & 1)
                        functions = {}
                        for v in isas:
                            for name, (argtypes, restype) in self.signatures.items():
                                functions[f"{name}_{v}"] = declare(h, f"{name}_{v}", argtypes, restype)
                        self._lib, self._isas, self._functions = h, isas, functions
                    except (ImportError, OSError, AttributeError) as e:
                        self._error = f"{type(e).__name__}: {e}"
                        warnings.warn(f"tctorch: the compiled kernels {self.module} are unavailable, so the much "
                                      f"slower reference code is used ({self._error})", RuntimeWarning, stacklevel=4)
                    self._tried = True
        return self._lib is not None

    def available(self) -> bool:
        """True when the library is loaded and not disabled by ``TCTORCH_NATIVE=0``.

        Raises:
            SettingsError: the forced variant (:func:`set_isa`, ``TCTORCH_ISA``) is unknown or
                this CPU cannot execute it.
        """
        if not enabled() or not self._load():
            return False
        self.variant()
        return True

    def error(self) -> str | None:
        """Why the library is unavailable (None when it is, or was not tried yet)."""
        if not enabled():
            return "disabled by TCTORCH_NATIVE=0"
        return self._error

    def isas(self) -> tuple[str, ...]:
        """The variants this library holds and this CPU executes, weakest first (``()`` until loaded)."""
        return self._isas

    def variant(self) -> str:
        """The variant this library's kernels run now (the library must be loaded; see :func:`isa`)."""
        req = _requested()
        if req is None:
            return self._isas[-1]
        name, origin = req
        if name not in self._isas:
            raise SettingsError(f"{origin}={name}: this CPU cannot execute the {name} kernels of {self.module}; "
                                f"it executes {', '.join(self._isas)}")
        return name

    def function(self, name: str):
        """The ctypes function ``name`` (no variant suffix) of the variant in use (see :meth:`variant`)."""
        return self._functions[f"{name}_{self.variant()}"]


def _after_fork_in_child() -> None:
    # a forked child (DataLoader workers) may inherit a lock held by a loading thread
    for lib in _LIBRARIES:
        lib._lock = threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def declare(h: ctypes.CDLL, name: str, argtypes, restype=None):
    """Set the ctypes signature of ``h``'s function ``name``; returns the function."""
    f = getattr(h, name)
    f.argtypes = list(argtypes)
    f.restype = restype
    return f


def address(x) -> ctypes.c_void_p | None:
    """Data pointer of a numpy array or torch tensor (None stays None: a NULL pointer)."""
    if x is None:
        return None
    if hasattr(x, "data_ptr"):
        return ctypes.c_void_p(x.data_ptr())
    return ctypes.c_void_p(x.ctypes.data)

"""The shared native-kernel loader (tctorch.core.native): compile, cache, load, failure and opt-out."""

from __future__ import annotations

import ctypes

import numpy as np
import pytest
import torch

from tctorch.core import native as _native

SRC = "int add_i(int a, int b) { return a + b; }\nvoid scale_f(float* x, long n, float s) { for (long i = 0; i < n; ++i) x[i] *= s; }\n"


def _declare(h):
    _native.declare(h, "add_i", [ctypes.c_int, ctypes.c_int], ctypes.c_int)
    _native.declare(h, "scale_f", [ctypes.c_void_p, ctypes.c_long, ctypes.c_float])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("TCTORCH_CACHE", str(tmp_path))
    monkeypatch.delenv("TCTORCH_NATIVE", raising=False)
    if _native.compiler() is None:
        pytest.skip("no C compiler")
    return tmp_path


def test_compiles_loads_and_reuses_the_cache(cache):
    lib = _native.NativeLibrary("t_add", SRC, _declare)
    assert lib.available() and lib.error() is None
    assert lib.lib.add_i(2, 40) == 42
    x = np.arange(4, dtype=np.float32)
    lib.lib.scale_f(_native.address(x), 4, 0.5)
    assert x.tolist() == [0.0, 0.5, 1.0, 1.5]
    t = torch.ones(3)
    lib.lib.scale_f(_native.address(t), 3, 3.0)
    assert t.tolist() == [3.0, 3.0, 3.0]
    files = sorted((cache / "tctorch").glob("t_add_*.so"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    again = _native.NativeLibrary("t_add", SRC, _declare)  # same source: loaded from the cache
    assert again.available() and again.lib.add_i(1, 1) == 2
    assert files[0].stat().st_mtime_ns == stamp
    other = _native.NativeLibrary("t_add", SRC.replace("a + b", "a + b + 1"), _declare)  # changed source: new file
    assert other.available() and other.lib.add_i(1, 1) == 3
    assert len(list((cache / "tctorch").glob("t_add_*.so"))) == 2
    assert _native.address(None) is None


def test_compile_error_leaves_it_unavailable(cache):
    lib = _native.NativeLibrary("t_bad", "this is not C;", _declare)
    assert not lib.available()
    assert "failed" in lib.error()
    with pytest.raises(RuntimeError):
        lib.lib


def test_missing_symbol_leaves_it_unavailable(cache):
    lib = _native.NativeLibrary("t_sym", "int other(void) { return 1; }\n", _declare)
    assert not lib.available()
    assert "add_i" in lib.error()


def test_opt_out(cache, monkeypatch):
    monkeypatch.setenv("TCTORCH_NATIVE", "0")
    lib = _native.NativeLibrary("t_off", SRC, _declare)
    assert not _native.enabled() and not lib.available()
    assert "TCTORCH_NATIVE" in lib.error()
    assert not list((cache / "tctorch").glob("t_off_*.so"))  # nothing was compiled


def test_shipped_kernels_build_where_a_compiler_exists():
    """A compile error in a shipped kernel must fail here, not turn the native tests into skips."""
    if not _native.enabled() or _native.compiler() is None:
        pytest.skip("no C compiler or TCTORCH_NATIVE=0: the torch/numpy paths are used")
    from tctorch.core import kernels as _reproject_native
    assert _reproject_native._LIBRARY.available(), _reproject_native._LIBRARY.error

"""The compiled-kernel loader (tctorch.core.native): built at install, ISA variants, switches, fallback."""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from tctorch.core import kernels, native
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.cache import ReprojectionCache
from tctorch.core.errors import SettingsError
from tctorch.core.frame import FrameStream
from tctorch.core.reproject import ReprojectSettings, native_available, reproject, set_native
from tctorch.techniques.upsample import joint_bilateral_upsample, phase_jitter

from analytic import camera_at, default_scene

ROOT = Path(__file__).resolve().parents[2]


def _loaded_or_skip():
    if not native.enabled():
        pytest.skip("TCTORCH_NATIVE=0: the torch paths are used")
    if not kernels.available():
        pytest.skip(f"compiled kernels not installed: {kernels.error()}")


@pytest.fixture
def no_forced_isa(monkeypatch):
    """No variant forced by the environment or an earlier set_isa (restored afterwards)."""
    monkeypatch.delenv("TCTORCH_ISA", raising=False)
    monkeypatch.delenv("TCTORCH_NATIVE", raising=False)
    old = native.set_isa(None)
    yield
    native.set_isa(old)


def test_shipped_libraries_are_built_where_a_compiler_exists():
    """An install with a C compiler builds both libraries; a compile error in a shipped kernel (an
    optional extension only warns at install) must fail here, not turn the native tests into skips."""
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if not native.enabled() or shutil.which(cc) is None:
        pytest.skip("no C compiler or TCTORCH_NATIVE=0: the torch/numpy paths are used")
    from data_gen import raycast_native
    for lib in (kernels._LIBRARY, raycast_native.LIBRARY):
        assert lib.available(), (f"{lib.module} is not built: install the package (pip install -e .) or run "
                                 f"`python setup.py build_ext --inplace`: {lib.error()}")
        assert "baseline" in lib.isas()
        assert lib.isas() == native.cpu_isas()


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            return {w for ln in f if ln.startswith("flags") for w in ln.split(":", 1)[1].split()}
    except OSError:
        return set()


def test_cpu_detection_matches_the_cpu_flags(no_forced_isa):
    _loaded_or_skip()
    flags = _cpu_flags()
    if not flags or os.uname().machine not in ("x86_64", "i686", "i386"):
        pytest.skip("no x86 /proc/cpuinfo flags to compare with")
    want = ["baseline"]
    if {"avx2", "fma", "bmi1", "bmi2"} <= flags:
        want.append("avx2")
        if {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"} <= flags:
            want.append("avx512")
    assert native.cpu_isas() == tuple(want)
    assert native.isa() == want[-1]  # the best one runs by default


def test_set_isa_and_the_environment_force_a_variant(no_forced_isa, monkeypatch):
    _loaded_or_skip()
    best = native.cpu_isas()[-1]
    for v in native.cpu_isas():
        monkeypatch.delenv("TCTORCH_ISA", raising=False)
        assert native.set_isa(v) is None
        assert native.isa() == v and kernels._LIBRARY.variant() == v
        assert native.set_isa(None) == v
        assert native.isa() == best
        monkeypatch.setenv("TCTORCH_ISA", v)
        assert native.isa() == v
    monkeypatch.setenv("TCTORCH_ISA", "baseline")
    native.set_isa(best)  # set_isa wins over the environment
    assert native.isa() == best
    native.set_isa(None)
    assert native.isa() == "baseline"
    # each variant is its own code: distinct function addresses
    addrs = set()
    for v in native.cpu_isas():
        native.set_isa(v)
        addrs.add(ctypes.cast(kernels._LIBRARY.function("taps_f32"), ctypes.c_void_p).value)
    assert len(addrs) == len(native.cpu_isas())


def test_unknown_or_unrunnable_variant_is_an_error(no_forced_isa, monkeypatch):
    _loaded_or_skip()
    with pytest.raises(SettingsError, match="expected one of"):
        native.set_isa("sse2")
    with pytest.raises(SettingsError, match="expected one of"):
        native.set_isa(2)
    monkeypatch.setenv("TCTORCH_ISA", "neon")
    with pytest.raises(SettingsError, match="TCTORCH_ISA"):
        kernels.available()
    monkeypatch.delenv("TCTORCH_ISA")
    # a CPU without AVX-512 (simulated where this one has it): forcing it is an error, from
    # set_isa and from the environment at the first kernel call; nothing else changes
    from data_gen import raycast_native
    libs = [lib for lib in native._LIBRARIES if lib._load()]
    for lib in libs:
        monkeypatch.setattr(lib, "_isas", tuple(v for v in lib.isas() if v != "avx512"))
    with pytest.raises(SettingsError, match="cannot execute the avx512"):
        native.set_isa("avx512")
    assert native.set_isa(None) is None  # the failed call forced nothing
    monkeypatch.setenv("TCTORCH_ISA", "avx512")
    _, (g0, g1) = _frames(2, 16, 12)
    with pytest.raises(SettingsError, match="TCTORCH_ISA=avx512: this CPU cannot execute"):
        reproject(torch.rand(1, 3, 12, 16), g1, g0)
    if raycast_native.LIBRARY in libs:
        with pytest.raises(SettingsError, match="avx512"):
            raycast_native.available()
    monkeypatch.setenv("TCTORCH_NATIVE", "0")  # the torch path asks for no variant
    assert not kernels.available()
    reproject(torch.rand(1, 3, 12, 16), g1, g0)


def test_really_unrunnable_variant_is_an_error(no_forced_isa):
    _loaded_or_skip()
    missing = [v for v in native.ISAS if v not in native.cpu_isas()]
    if not missing:
        pytest.skip("this CPU executes every variant")
    for v in missing:
        with pytest.raises(SettingsError, match=f"cannot execute the {v}"):
            native.set_isa(v)


def test_opt_out_uses_the_torch_path(no_forced_isa, monkeypatch, recwarn):
    monkeypatch.setenv("TCTORCH_NATIVE", "0")
    assert not native.enabled() and not kernels.available() and not native_available()
    assert "TCTORCH_NATIVE" in kernels.error()
    from data_gen import raycast_native
    assert not raycast_native.available()
    assert not [w for w in recwarn if "compiled kernels" in str(w.message)]  # an opt-out is no failure


def test_missing_library_or_symbol_warns_once_and_is_unavailable(monkeypatch):
    monkeypatch.delenv("TCTORCH_NATIVE", raising=False)
    missing = native.NativeLibrary("tctorch.core._no_such_kernels", {})
    bad_symbol = native.NativeLibrary(kernels._LIBRARY.module, {"no_such_kernel": ([], None)})
    try:
        with pytest.warns(RuntimeWarning, match=r"tctorch.core._no_such_kernels are unavailable.*not installed"):
            assert not missing.available()
        assert "C compiler" in missing.error()
        if kernels.available():
            with pytest.warns(RuntimeWarning, match="no_such_kernel"):
                assert not bad_symbol.available()
            assert "no_such_kernel" in bad_symbol.error()
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert not missing.available() and not bad_symbol.available()  # once: no second warning
    finally:
        native._LIBRARIES.remove(missing)
        native._LIBRARIES.remove(bad_symbol)


_WITHOUT_LIBRARIES = r"""
import json, sys, warnings
# an editable install's finder maps the packages to their source tree (and its shared objects):
# only the copy on PYTHONPATH may be found
sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
warnings.simplefilter("always")
with warnings.catch_warnings(record=True) as caught:
    import torch
    import tctorch.core.kernels as k
    from tctorch.core import native
    from tctorch.core.reproject import ReprojectSettings, native_available, reproject
    from data_gen import raycast_native
    first = [k.available(), raycast_native.available(), native_available()]
    again = [k.available(), raycast_native.available()]
    from tctorch import GBuffer
    torch.manual_seed(0)
    z = torch.rand(1, 1, 6, 8) + 1
    g = GBuffer(depth=z, hit=torch.ones(1, 1, 6, 8, dtype=torch.bool), motion=torch.zeros(1, 2, 6, 8), prev_depth=z)
    ok = bool(reproject(torch.rand(1, 3, 6, 8), g, g, ReprojectSettings(normal=False, object_id=False)).valid.all())
print(json.dumps({"first": first, "again": again, "ok": ok, "cpu": list(native.cpu_isas()), "isa": native.isa(),
                  "warnings": [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]}))
"""


def test_uninstalled_libraries_fall_back_with_one_warning_each(tmp_path):
    """A package installed without a C compiler (simulated: the sources without the shared objects)
    imports, warns once per library (naming it and why), and runs the reference paths."""
    for pkg in ("tctorch", "data_gen"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("*.so", "__pycache__", "csrc"))
    env = {k: v for k, v in os.environ.items() if k not in ("TCTORCH_NATIVE", "TCTORCH_ISA")}
    env["PYTHONPATH"] = str(tmp_path)
    r = subprocess.run([sys.executable, "-c", _WITHOUT_LIBRARIES], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["first"] == [False, False, False] and out["again"] == [False, False] and out["ok"]
    assert out["cpu"] == [] and out["isa"] is None
    assert len(out["warnings"]) == 2, out["warnings"]
    for w, module in zip(sorted(out["warnings"]), ("data_gen._raycast_kernels", "tctorch.core._kernels")):
        assert module in w and "not installed" in w and "C compiler" in w


# ------------------------------------------------------------------ every variant gives the same bits
def _frames(n, w, h, dtype=torch.float32):
    """A camera moving over the analytic scene: cameras and G-buffers (with motion after the first)."""
    sc = default_scene()
    cams = [camera_at((0.1 * k, -1.0, 0.05 * k), (0.1 * k, 0.0, 8.0), w, h) for k in range(n)]
    gbs = [sc.render(cams[0], 0.0, dtype=dtype)]
    gbs += [sc.render(cams[k], float(k), prev=(cams[k - 1], k - 1.0), dtype=dtype) for k in range(1, n)]
    return cams, gbs


def _every_kernel(seed: int = 3) -> list:
    """The outputs of every kernel entry (slope map, static scan, taps + fetch, the fused cache
    step) on inputs that cross the kernels' 64-pixel chunks and unaligned rows, both dtypes."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for (b, h, w) in ((1, 5, 130), (2, 7, 64), (1, 3, 1)):
        for dt in (torch.float32, torch.float64):
            z = (torch.rand(b, 1, h, w, generator=g, dtype=torch.float64) * 4 + 1).to(dt)
            z[torch.rand(z.shape, generator=g) < 0.1] = float("inf")
            z[torch.rand(z.shape, generator=g) < 0.05] = float("nan")
            ids = torch.randint(0, 3, (b, 1, h, w), generator=g, dtype=torch.int32)
            hit = torch.rand(z.shape, generator=g) < 0.7
            out.append(kernels.slope_map(z, ids, 1.5, torch.empty_like(z), hit=hit))
            out.append(torch.tensor([kernels.all_within(z, t) for t in (0.5, 5.0, float("inf"))]))
    for dt in (torch.float32, torch.float64):
        cams, gbs = _frames(4, 150, 40, dt)
        g0, g1 = gbs[0], gbs[1]
        noise = (torch.rand(g1.motion.shape, generator=g) - 0.5).to(dt)
        cur = g1.__class__(**{**g1.layers(), "motion": g1.motion + noise})
        hist = torch.rand(1, 4, 40, 150, generator=g).to(dt)
        for s in (ReprojectSettings(), ReprojectSettings(filter="nearest"), ReprojectSettings(outside=False)):
            r = reproject(hist, cur, g0, s)
            out += [r.values, r.valid, r.taps.index, r.taps.weight]
        for moments in (True, False):
            cache = ReprojectionCache(dtype=dt, accumulate=AccumulateSettings(alpha=0.15, moments=moments))
            stream = FrameStream()
            for k, gb in enumerate(gbs):
                out += [cache.update(stream.next(gb, cams[k]), torch.rand(1, 3, 40, 150, generator=g).to(dt)).clone(),
                        cache.valid.clone(), cache.weight_sq.clone(), cache.alpha.clone()]
        # the joint bilateral upsampling kernel (tctorch.techniques.upsample), 2x2 to 150x40, taps 2 and 3
        lg = g1.__class__(**{k: v[:, :, 1::2, 0::2].contiguous() for k, v in g1.layers().items()})
        low = torch.rand(1, 3, lg.shape[1], lg.shape[2], generator=g).to(dt)
        for taps in (2, 3):
            out.append(joint_bilateral_upsample(low, lg, g1, 2, phase_jitter((1, 0), 2), taps=taps))
    return out


def _bits(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous().view(torch.uint8) if t.is_floating_point() else t


def test_every_variant_gives_the_baseline_bits(isa):
    """Each ISA variant this CPU executes gives the baseline variant's outputs bit for bit (NaN
    payloads and signed zeros included); the torch comparisons are in test_reproject/accumulate."""
    _loaded_or_skip()
    old = set_native(True)
    try:
        got = _every_kernel()
        native.set_isa("baseline")
        ref = _every_kernel()
    finally:
        set_native(old)
    assert len(got) == len(ref)
    for k, (a, b) in enumerate(zip(got, ref)):
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(_bits(a), _bits(b)), (isa, k)


def test_ctypes_helpers():
    assert native.address(None) is None
    x = np.arange(4, dtype=np.float32)
    t = torch.ones(3)
    assert native.address(x).value == x.ctypes.data and native.address(t).value == t.data_ptr()
    h = ctypes.CDLL(None)  # the C library of this process
    f = native.declare(h, "abs", [ctypes.c_int], ctypes.c_int)
    assert f(-3) == 3 and f.restype is ctypes.c_int


def test_rounded_sqrt_is_the_correctly_rounded_root():
    """``kernels.rounded_sqrt`` of every float32 in [1, 4) (two binades: both exponent parities, 2^24 values), of
    zero, subnormals and the largest floats is numpy's float32 root (IEEE: correctly rounded); float64 is torch's
    own root. (Checked once for every non-negative finite float32: no exception.)"""
    from tctorch.core.kernels import rounded_sqrt
    lo, hi = np.float32(1.0).view(np.uint32), np.float32(4.0).view(np.uint32)
    for start in range(int(lo), int(hi), 1 << 22):
        x = np.arange(start, min(start + (1 << 22), int(hi)), dtype=np.uint32).view(np.float32)
        got = rounded_sqrt(torch.from_numpy(x)).numpy()
        assert np.array_equal(got.view(np.uint32), np.sqrt(x).view(np.uint32))
    edge = np.array([0.0, 1e-45, 1e-40, 1.1754942e-38, 3.4028235e38, 2.0, 1e30], dtype=np.float32)
    for n in range(1, len(edge) + 1):  # short tensors: torch's scalar tail path
        got = rounded_sqrt(torch.from_numpy(edge[:n].copy())).numpy()
        assert np.array_equal(got.view(np.uint32), np.sqrt(edge[:n]).view(np.uint32))
    d = torch.rand(10, dtype=torch.float64)
    assert torch.equal(rounded_sqrt(d), d.sqrt())

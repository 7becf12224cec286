"""The compiled CPU kernels, built when the package is installed (the metadata is in pyproject.toml).

Each library is one setuptools extension: a shared object holding every kernel in three ISA
variants (tctorch/core/csrc/isa.h), loaded with ctypes by :mod:`tctorch.core.native`. The
extensions are optional: where no C compiler works, the install still succeeds, and at run time
the missing library warns once and the torch / numpy reference paths are used.
"""

from __future__ import annotations

from pathlib import Path

from setuptools import Extension, setup

CORE = Path("tctorch/core/csrc")
DATA = Path("data_gen/csrc")
VARIANTS = ("baseline", "avx2", "avx512")

# -ffp-contract=off -fno-fast-math: no fused multiply-add and IEEE rounding of every operation,
# so that every ISA variant and the torch / numpy references give the same bits. -fno-wrapv:
# Python's CFLAGS carry -fwrapv, under which int loop counters may not be widened (slower
# loops); the kernels never overflow a signed integer. No -march: the variants set their own
# instruction sets, so the one build runs on every CPU of the architecture.
COMMON = ["-O3", "-std=c11", "-ffp-contract=off", "-fno-fast-math", "-fno-wrapv"]


def _sources(folder: Path, stem: str, module: str) -> list[str]:
    return [str(folder / f"{module}.c")] + [str(folder / f"{stem}_{v}.c") for v in VARIANTS]


def _headers(*folders: Path) -> list[str]:
    return sorted(str(p) for f in folders for p in f.glob("*.h"))


setup(
    # the C sources travel in the sdist (MANIFEST.in), not in wheels, which hold the built objects
    # (csrc is a namespace package where package discovery finds namespaces, else a data folder)
    exclude_package_data={"": ["csrc/*"], "tctorch.core.csrc": ["*"], "data_gen.csrc": ["*"]},
    ext_modules=[
        Extension(
            "tctorch.core._kernels",
            sources=_sources(CORE, "reproject", "kernels_module"),
            include_dirs=[str(CORE)],
            depends=_headers(CORE),
            libraries=["m"],
            # -fno-trapping-math: no FP traps are enabled, so selects on float compares may be
            # vectorized (results unchanged); -fno-math-errno: sqrt need not set errno (never read),
            # so its loops vectorize (the same correctly rounded roots)
            extra_compile_args=COMMON + ["-fno-math-errno", "-fno-trapping-math"],
            optional=True,
        ),
        Extension(
            "data_gen._raycast_kernels",
            sources=_sources(DATA, "raycast", "raycast_module"),
            include_dirs=[str(DATA), str(CORE)],
            depends=_headers(DATA, CORE),
            libraries=["m"],
            # -fno-math-errno: sqrtf need not set errno, so its loops vectorize (same results);
            # -fno-trapping-math: no FP traps are enabled, so the divisions and square roots under
            # a select (misses, orthographic cameras) may be vectorized (results unchanged);
            # -Werror=pointer-arith: no arithmetic on the void* layer pointers (GNU C counts bytes)
            extra_compile_args=COMMON + ["-fno-math-errno", "-fno-trapping-math", "-Werror=pointer-arith"],
            optional=True,
        ),
    ],
)

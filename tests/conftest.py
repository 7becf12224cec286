"""Shared test helpers: per-dtype tolerances in one place.

Test modules import them with ``from conftest import TOL, assert_close`` (pytest puts this
directory on ``sys.path`` when it loads this file). The ``isa`` fixture runs a test once per ISA
variant of the compiled kernels.
"""

from __future__ import annotations

import pytest
import torch

from tctorch.core import native

# Tolerances per dtype for results that should agree up to rounding of a short chain of ops.
TOL = {
    torch.float16: dict(atol=2e-3, rtol=2e-3),  # 11-bit mantissa: ~5e-4 per op, a few ops
    torch.bfloat16: dict(atol=2e-2, rtol=2e-2),  # 8-bit mantissa: ~4e-3 per op, a few ops
    torch.float32: dict(atol=1e-5, rtol=1e-5),  # ~6e-8 per op, values of order 1..100
    torch.float64: dict(atol=1e-10, rtol=1e-10),  # ~1e-16 per op, values up to ~1e5
}


def tol(dtype: torch.dtype, scale: float = 1.0) -> dict:
    """``dict(atol=, rtol=)`` for ``dtype``, both multiplied by ``scale`` (for longer op chains)."""
    t = TOL[dtype]
    return dict(atol=t["atol"] * scale, rtol=t["rtol"] * scale)


def assert_close(actual, expected, dtype: torch.dtype | None = None, scale: float = 1.0, **kw):
    """``torch.testing.assert_close`` with the tolerance of ``dtype`` (default: ``actual``'s dtype).

    ``expected`` may be a tensor of another dtype or a Python number/list; it is cast to
    ``actual``'s dtype and device. Extra keywords go to ``torch.testing.assert_close``.
    """
    actual = torch.as_tensor(actual)
    dtype = dtype or (actual.dtype if actual.is_floating_point() else torch.float64)
    if not isinstance(expected, torch.Tensor) and actual.is_floating_point():
        expected = torch.as_tensor(expected, dtype=torch.float64)  # Python floats are doubles
    expected = torch.as_tensor(expected, device=actual.device)
    if actual.is_floating_point():
        expected = expected.to(actual.dtype)
    kw = {**tol(dtype, scale), **kw}
    torch.testing.assert_close(actual, expected, **kw)


@pytest.fixture(params=native.ISAS)
def isa(request):
    """Force each ISA variant of the compiled kernels in turn (``tctorch.core.native.set_isa``);
    a variant this CPU cannot execute, or any where no compiled library is installed, is skipped."""
    if request.param not in native.cpu_isas():
        pytest.skip(f"the {request.param} kernels cannot run here (CPU, or no compiled library installed)")
    old = native.set_isa(request.param)
    yield request.param
    native.set_isa(old)

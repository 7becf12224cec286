"""The renderer's compiled G-buffer kernel must build wherever a C compiler exists (else the
native-vs-numpy tests would silently skip)."""

from __future__ import annotations

import pytest

from tctorch.core import native as _native


def test_raycast_kernel_builds_where_a_compiler_exists():
    if not _native.enabled() or _native.compiler() is None:
        pytest.skip("no C compiler or TCTORCH_NATIVE=0: the numpy path is used")
    from data_gen import _raycast_native
    assert _raycast_native.LIBRARY.available(), _raycast_native.LIBRARY.error

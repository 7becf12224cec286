"""Tests of tctorch.core.checks and tctorch.core.errors."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch

from tctorch.core.checks import (
    FLOAT_DTYPES,
    check_dtype,
    check_finite,
    check_float,
    check_range,
    check_same_device,
    check_shape,
    check_tensor,
    settings_from,
)
from tctorch.core.errors import DeviceError, DTypeError, NonFiniteError, SettingsError, ShapeError, TctorchError


def test_error_hierarchy():
    for e in (ShapeError, DeviceError, NonFiniteError, SettingsError):
        assert issubclass(e, ValueError) and issubclass(e, TctorchError)
    assert issubclass(DTypeError, TypeError) and issubclass(DTypeError, TctorchError)


def test_check_tensor():
    x = torch.zeros(2)
    assert check_tensor(x, "x") is x
    with pytest.raises(DTypeError, match="x: expected a torch.Tensor, got list"):
        check_tensor([1.0], "x")


def test_check_shape_binding():
    d = check_shape(torch.zeros(2, 3, 4, 5), ["B", 3, "H", "W"], "image")
    assert d == {"B": 2, "H": 4, "W": 5}
    d2 = check_shape(torch.zeros(2, 1, 4, 5), ["B", 1, "H", "W"], "depth", d)
    assert d2 is d
    check_shape(torch.zeros(7, 4), ["*", "H"], "x", d)  # '*' binds nothing
    assert "*" not in d
    # a name may repeat inside one spec (square matrices)
    check_shape(torch.zeros(3, 3), ["N", "N"], "m")
    with pytest.raises(ShapeError, match=r"m: dim 1 \('N'\) must be 3"):
        check_shape(torch.zeros(3, 4), ["N", "N"], "m")


def test_check_shape_messages():
    d = {"B": 2, "H": 4, "W": 5}
    with pytest.raises(ShapeError, match=r"depth: expected shape \(B, 1, H, W\), got \(2, 4, 5\)"):
        check_shape(torch.zeros(2, 4, 5), ["B", 1, "H", "W"], "depth", d)
    with pytest.raises(ShapeError, match=r"depth: expected size 1 at dim 1 of \(B, 1, H, W\), got \(2, 2, 4, 5\)"):
        check_shape(torch.zeros(2, 2, 4, 5), ["B", 1, "H", "W"], "depth", d)
    with pytest.raises(ShapeError,
                       match=r"depth: dim 2 \('H'\) must be 4 to match the other inputs, got \(2, 1, 3, 5\)"):
        check_shape(torch.zeros(2, 1, 3, 5), ["B", 1, "H", "W"], "depth", d)
    with pytest.raises(DTypeError, match="expected a torch.Tensor"):
        check_shape(None, ["B"], "x")


def test_check_shape_zero_sizes():
    assert check_shape(torch.zeros(0, 3, 4, 5), ["B", 3, "H", "W"], "x") == {"B": 0, "H": 4, "W": 5}


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_check_float_accepts(dtype):
    x = torch.zeros(2, dtype=dtype)
    assert check_float(x, "x") is x


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64, torch.bool, torch.uint8, torch.complex64])
def test_check_float_rejects(dtype):
    with pytest.raises(DTypeError, match=f"x: expected a floating tensor .* got {dtype}"):
        check_float(torch.zeros(2, dtype=dtype), "x")


def test_check_float_no_half():
    check_float(torch.zeros(1, dtype=torch.float64), "x", allow_half=False)
    for dt in (torch.float16, torch.bfloat16):
        with pytest.raises(DTypeError, match="float32"):
            check_float(torch.zeros(1, dtype=dt), "x", allow_half=False)


def test_check_dtype():
    check_dtype(torch.zeros(1, dtype=torch.int32), [torch.int32, torch.int64], "ids")
    with pytest.raises(DTypeError, match=r"ids: expected dtype in \['torch.int32'\], got torch.float32"):
        check_dtype(torch.zeros(1), [torch.int32], "ids")


def test_check_finite():
    x = torch.tensor([[1.0, float("nan")], [float("inf"), 2.0]])
    with pytest.raises(NonFiniteError, match="x: expected finite values, found 2 NaN/Inf"):
        check_finite(x, "x")
    mask = torch.tensor([[True, False], [False, True]])
    assert check_finite(x, "x", where=mask) is x
    with pytest.raises(NonFiniteError, match="found 1 "):
        check_finite(x, "x", where=torch.tensor([[True, True], [False, False]]))
    # a broadcast mask: (B, 1, H, W) over (B, C, H, W)
    img = torch.zeros(2, 3, 4, 4)
    img[1, 2, 0, 0] = float("inf")
    m = torch.ones(2, 1, 4, 4, dtype=torch.bool)
    with pytest.raises(NonFiniteError, match="found 1 "):
        check_finite(img, "img", where=m)
    m[1, 0, 0, 0] = False
    check_finite(img, "img", where=m)
    check_finite(torch.zeros(0), "empty")
    check_finite(torch.zeros(3, dtype=torch.int64), "ints")


def test_check_same_device():
    a, b = torch.zeros(1), torch.zeros(2)
    assert check_same_device(("a", a), ("b", b), ("none", None)) == torch.device("cpu")
    assert check_same_device(("none", None)) is None
    with pytest.raises(DeviceError, match="b is on meta but a is on cpu"):
        check_same_device(("a", a), ("b", torch.zeros(1, device="meta")))


def test_check_range():
    assert check_range(0.5, "a", 0.0, 1.0) == 0.5
    assert check_range(0.0, "a", 0.0, 1.0) == 0.0
    with pytest.raises(SettingsError, match="a: expected > 0.0, got 0.0"):
        check_range(0.0, "a", 0.0, 1.0, lo_open=True)
    with pytest.raises(SettingsError, match="a: expected <= 1.0, got 2"):
        check_range(2, "a", 0.0, 1.0)
    with pytest.raises(SettingsError, match="a: expected < 1.0"):
        check_range(1.0, "a", hi=1.0, hi_open=True)
    with pytest.raises(SettingsError, match="NaN"):
        check_range(float("nan"), "a", 0.0, 1.0)
    assert check_range(-5.0, "a") == -5.0


@dataclass
class _Settings:
    alpha: float = 0.1
    """EMA weight."""
    n_max: int = 32
    """history cap."""


def test_settings_from():
    s = settings_from(_Settings, {"alpha": 0.2}, n_max=8)
    assert s == _Settings(0.2, 8)
    assert settings_from(_Settings) == _Settings()
    assert settings_from(_Settings, {"alpha": 0.2}, alpha=0.3).alpha == 0.3  # keywords win
    with pytest.raises(SettingsError, match=r"_Settings: unknown field\(s\) \['alhpa'\]; known: \['alpha', 'n_max'\]"):
        settings_from(_Settings, alhpa=0.2)
    with pytest.raises(ValueError):
        settings_from(_Settings, {"beta": 1})


def test_any_true_all_true_are_any_and_all():
    """``any_true`` / ``all_true`` give ``Tensor.any`` / ``all`` on bool masks of any shape and strides, empty
    ones included, and on other dtypes (through torch's own)."""
    from tctorch.core.checks import all_true, any_true
    g = torch.Generator().manual_seed(0)
    masks = [torch.zeros(0, dtype=torch.bool), torch.zeros(3, 4, dtype=torch.bool), torch.ones(2, 5, dtype=torch.bool),
             torch.rand(4, 6, 7, generator=g) > 0.5, (torch.rand(5, 8, generator=g) > 0.9).t(),
             torch.ones(1, 1, dtype=torch.bool).expand(6, 6), torch.tensor(True), torch.tensor(False)]
    one = torch.zeros(4, 4, dtype=torch.bool)
    one[2, 3] = True
    masks += [one, ~one, one[::2, ::2], (~one)[::2, 1::2]]
    for m in masks:
        assert any_true(m) == bool(m.any()) and all_true(m) == bool(m.all()), m
    x = torch.tensor([0.0, 2.0])
    assert any_true(x) and not all_true(x)
    from tctorch.core.checks import any_rows
    for m in (torch.rand(5, 9, generator=g) > 0.8, torch.zeros(3, 0, dtype=torch.bool), one, one.t(), ~one):
        assert torch.equal(any_rows(m), m.any(1))

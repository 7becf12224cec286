"""Validation of user input: shapes, dtypes, devices and finiteness.

Every public tctorch function validates its tensors here, never with ``assert`` (stripped by
``python -O``). The checks read only metadata, except :func:`check_finite`, which reads the data
once and is meant for inputs that are not in a per-pixel hot path or that must be finite.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import fields

import torch

from .errors import DeviceError, DTypeError, NonFiniteError, SettingsError, ShapeError

__all__ = [
    "FLOAT_DTYPES", "check_tensor", "check_shape", "check_float", "check_dtype", "check_same_device",
    "check_finite", "check_finite_sample", "check_range", "settings_from", "resolve_settings", "check_bool",
    "check_int", "check_float_dtype", "any_true", "all_true", "any_rows",
]

FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def check_tensor(x: object, name: str) -> torch.Tensor:
    """Raise ``TypeError`` unless ``x`` is a tensor; return it."""
    if not isinstance(x, torch.Tensor):
        raise DTypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    return x


def check_shape(
    x: torch.Tensor,
    spec: Sequence[str | int],
    name: str,
    dims: dict[str, int] | None = None,
) -> dict[str, int]:
    """Check ``x.shape`` against a symbolic spec and return the bound sizes.

    ``spec`` holds ints (that exact size) and names (any size, but one name must have one size
    across all tensors that share ``dims``). ``"*"`` matches any size without binding it.

    >>> d = check_shape(torch.zeros(2, 3, 4, 5), ["B", 3, "H", "W"], "image")
    >>> d
    {'B': 2, 'H': 4, 'W': 5}
    >>> check_shape(torch.zeros(2, 1, 4, 5), ["B", 1, "H", "W"], "depth", d)["H"]
    4
    """
    check_tensor(x, name)
    dims = {} if dims is None else dims
    want = "(" + ", ".join(str(s) for s in spec) + ")"
    if x.dim() != len(spec):
        raise ShapeError(f"{name}: expected shape {want}, got {tuple(x.shape)}")
    for axis, (s, n) in enumerate(zip(spec, x.shape)):
        if s == "*":
            continue
        if isinstance(s, int):
            if n != s:
                raise ShapeError(f"{name}: expected size {s} at dim {axis} of {want}, got {tuple(x.shape)}")
        elif s in dims:
            if dims[s] != n:
                raise ShapeError(
                    f"{name}: dim {axis} ('{s}') must be {dims[s]} to match the other inputs, "
                    f"got {tuple(x.shape)}"
                )
        else:
            dims[s] = n
    return dims


def check_float(x: torch.Tensor, name: str, allow_half: bool = True) -> torch.Tensor:
    """Raise :class:`DTypeError` unless ``x`` has a floating dtype."""
    check_tensor(x, name)
    ok = FLOAT_DTYPES if allow_half else (torch.float32, torch.float64)
    if x.dtype not in ok:
        raise DTypeError(f"{name}: expected a floating tensor ({', '.join(map(str, ok))}), got {x.dtype}")
    return x


def check_float_dtype(dtype: torch.dtype | None, name: str = "dtype") -> torch.dtype | None:
    """A technique's optional state dtype: ``None`` (follow the inputs) or one of :data:`FLOAT_DTYPES`."""
    if dtype is not None and dtype not in FLOAT_DTYPES:
        raise DTypeError(f"{name}: expected a floating dtype, got {dtype}")
    return dtype


def check_dtype(x: torch.Tensor, dtypes: Iterable[torch.dtype], name: str) -> torch.Tensor:
    """Raise :class:`DTypeError` unless ``x.dtype`` is one of ``dtypes``."""
    check_tensor(x, name)
    dtypes = tuple(dtypes)
    if x.dtype not in dtypes:
        raise DTypeError(f"{name}: expected dtype in {[str(d) for d in dtypes]}, got {x.dtype}")
    return x


def check_same_device(*named: tuple[str, torch.Tensor | None]) -> torch.device | None:
    """Raise :class:`DeviceError` unless all given (name, tensor) pairs share a device."""
    device, first = None, None
    for name, t in named:
        if t is None:
            continue
        if device is None:
            device, first = t.device, name
        elif t.device != device:
            raise DeviceError(f"{name} is on {t.device} but {first} is on {device}")
    return device


def any_true(mask: torch.Tensor) -> bool:
    """``bool(mask.any())`` of a bool tensor (any shape and strides; False when empty). On the CPU it reads the
    mask as bytes and takes their maximum, a vectorized reduction (torch's bool ``any`` / ``all`` read about a
    nanosecond per element: milliseconds on a 1080p mask, every frame)."""
    if mask.numel() == 0:
        return False
    if mask.dtype == torch.bool and mask.device.type == "cpu":
        return bool(mask.view(torch.uint8).max())
    return bool(mask.any())


def any_rows(mask: torch.Tensor) -> torch.Tensor:
    """``mask.any(1)`` of a ``(N, M)`` bool mask: ``(N,)`` bool, each row's bytes' maximum on the CPU (:func:`any_true`;
    False for an empty row)."""
    if mask.dtype == torch.bool and mask.device.type == "cpu" and mask.shape[1] > 0:
        return mask.view(torch.uint8).amax(1).bool()
    return mask.any(1)


def all_true(mask: torch.Tensor) -> bool:
    """``bool(mask.all())`` of a bool tensor (True when empty): the bytes' minimum on the CPU (:func:`any_true`)."""
    if mask.numel() == 0:
        return True
    if mask.dtype == torch.bool and mask.device.type == "cpu":
        return bool(mask.view(torch.uint8).min())
    return bool(mask.all())


def _all_finite(x: torch.Tensor) -> bool:
    """True if no entry of ``x`` is NaN or Inf (True when empty)."""
    if x.numel() == 0:
        return True
    # a finite sum proves every entry finite in one read (the common case); a NaN/Inf entry, or an
    # overflowing sum of finite ones, falls through to the exact test
    if x.is_floating_point() and bool(torch.isfinite(x.sum())):
        return True
    return bool(torch.isfinite(x).all())


def check_finite(x: torch.Tensor, name: str, where: torch.Tensor | None = None) -> torch.Tensor:
    """Raise :class:`NonFiniteError` if ``x`` (restricted to the bool mask ``where``) has NaN/Inf."""
    vals = x if where is None else x[where.expand_as(x)]
    if not _all_finite(vals):
        bad = int((~torch.isfinite(vals)).sum())
        raise NonFiniteError(f"{name}: expected finite values, found {bad} NaN/Inf entries")
    return x


def check_finite_sample(sample: torch.Tensor, technique: str, where: torch.Tensor | None = None) -> torch.Tensor:
    """The non-finite rule of every temporal technique: a shaded sample must be finite at every pixel
    (with ``where``, a ``(B, 1, H, W)`` bool mask: at every pixel it marks; the rest may hold anything).

    A NaN or Inf entry raises :class:`NonFiniteError` before the technique's state changes (its
    history stays as it was, so the frame can be given again, e.g. through ``torch.nan_to_num``).
    Treating such a pixel as a miss would still put the value into this frame's output there and
    into the history that the next frame's bilinear taps read at the neighbours; refusing it keeps
    every pixel of every later frame finite. ``sample`` is ``(B, C, H, W)`` float, any units.
    """
    # the whole sample finite (one read, the common case) settles a masked check too
    if not _all_finite(sample) and (where is None or not _all_finite(torch.where(where, sample, 0.0))):
        bad = ~torch.isfinite(sample) if where is None else ~torch.isfinite(sample) & where
        b, c, i, j = (int(v) for v in bad.nonzero()[0])
        raise NonFiniteError(f"{technique}: sample: expected finite values at every pixel, found {int(bad.sum())} "
                             f"NaN/Inf entries (first at b={b}, c={c}, row {i}, column {j}); the history is "
                             f"unchanged: give the frame again with the pixel repaired (e.g. torch.nan_to_num)")
    return sample


def check_range(value: float, name: str, lo: float | None = None, hi: float | None = None,
                lo_open: bool = False, hi_open: bool = False) -> float:
    """Raise :class:`SettingsError` unless ``lo <= value <= hi`` (bounds optional, open if asked); a value that is
    not a number (a string, a list) raises it too."""
    if isinstance(value, str | bytes):
        raise SettingsError(f"{name}: expected a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise SettingsError(f"{name}: expected a number, got {value!r}") from None
    if v != v:
        raise SettingsError(f"{name}: expected a number, got NaN")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise SettingsError(f"{name}: expected {'>' if lo_open else '>='} {lo}, got {value}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise SettingsError(f"{name}: expected {'<' if hi_open else '<='} {hi}, got {value}")
    return v


def settings_from(cls, overrides: dict | None = None, **kwargs):
    """Build settings dataclass ``cls`` from a dict and keywords, rejecting unknown fields."""
    values = dict(overrides or {}, **kwargs)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise SettingsError(f"{cls.__name__}: unknown field(s) {unknown}; known: {sorted(known)}")
    return cls(**values)


def resolve_settings(cls, settings=None, overrides: dict | None = None, exclusive: str | None = None):
    """``settings`` (an instance of dataclass ``cls``, or its defaults) with ``overrides`` applied.

    Unknown override fields are rejected. With ``exclusive`` (the caller's name), giving both a
    settings object and overrides is an error instead of a field-by-field replacement.
    """
    overrides = overrides or {}
    if exclusive is not None and settings is not None and overrides:
        raise SettingsError(f"{exclusive}: pass settings or keywords, not both")
    if settings is None:
        return settings_from(cls, overrides)
    if not isinstance(settings, cls):
        raise SettingsError(f"settings: expected {cls.__name__}, got {type(settings).__name__}")
    if overrides:
        return settings_from(cls, {f.name: getattr(settings, f.name) for f in fields(settings)}, **overrides)
    return settings


def check_bool(value: object, name: str) -> bool:
    """Raise :class:`SettingsError` unless ``value`` is a ``bool`` (not merely truthy)."""
    if not isinstance(value, bool):
        raise SettingsError(f"{name}: expected a bool, got {value!r}")
    return value


def check_int(value: object, name: str, lo: int | None = None, hi: int | None = None) -> int:
    """Raise :class:`SettingsError` unless ``value`` is an ``int`` (``bool`` excluded) in ``[lo, hi]``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise SettingsError(f"{name}: expected an int, got {value!r}")
    if lo is not None and value < lo:
        raise SettingsError(f"{name}: expected an int >= {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise SettingsError(f"{name}: expected an int <= {hi}, got {value!r}")
    return value

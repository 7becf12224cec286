"""Exceptions raised for bad user input.

Each subclasses the builtin a caller would expect (``ValueError`` or ``TypeError``), so code that
catches the builtin keeps working, and the message always says what was expected and what came.
"""

from __future__ import annotations

__all__ = [
    "TctorchError", "ShapeError", "DTypeError", "DeviceError", "NonFiniteError", "SettingsError", "StaleInputError",
]


class TctorchError(Exception):
    """Base class of every error tctorch raises on purpose."""


class ShapeError(TctorchError, ValueError):
    """A tensor has the wrong number of dimensions or a wrong size."""


class DTypeError(TctorchError, TypeError):
    """A tensor has a dtype the operation does not support."""


class DeviceError(TctorchError, ValueError):
    """Tensors that must share a device do not."""


class NonFiniteError(TctorchError, ValueError):
    """A tensor holds NaN or Inf where only finite values are allowed."""


class SettingsError(TctorchError, ValueError):
    """A settings dataclass got an unknown field or an out-of-range value."""


class StaleInputError(TctorchError, RuntimeError):
    """A tensor an object holds by reference between calls (e.g. the previous frame's G-buffer
    layers of ``ReprojectionCache``) was modified in place before it was read again."""

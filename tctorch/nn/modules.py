"""Thin ``nn.Module`` s over :mod:`tctorch.nn.functional`: each holds settings only, ``forward`` is the function.

* ``HistoryReprojection(settings=None, **overrides)`` — ``forward(history, current, previous,
  camera=None, prev_camera=None) == reproject_history(..., settings)``.
* ``AlphaAccumulation(use_length=True, max_length=HISTORY_LENGTH_MAX)`` — ``forward(sample,
  history, alpha, valid=None, length=None) == accumulate_step(...)``.
* ``RecurrentCache(alpha=None, settings=None, truncate=None, use_length=True, max_length=...)``
  — ``forward(samples, gbuffers, alpha=None, state=None, cut=None, cameras=None) ==
  recurrent_cache(...)``; an ``alpha`` module given at construction (a network predicting the
  weight from a :class:`~tctorch.nn.functional.CacheStep`) is a submodule, so its parameters are
  the cache's.

``torch.compile`` works on all three (tested with the ``aot_eager`` backend): the reprojection
taps run outside the graph (``torch.compiler.disable``: their data-dependent branches, the
static-frame test and the dispatch to the compiled CPU kernels, would only break it), so
``fullgraph=True`` raises torch's ``torch._dynamo.exc.Unsupported`` ("Skip calling
``torch.compiler.disable()``'d function") for :class:`HistoryReprojection` and
:class:`RecurrentCache`; :class:`AlphaAccumulation` compiles to one graph.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from ..core.accumulate import HISTORY_LENGTH_MAX
from ..core.camera import Camera
from ..core.checks import check_bool, check_int, check_range, resolve_settings
from ..core.errors import DTypeError
from ..core.gbuffer import GBuffer
from ..core.reproject import Reprojection, ReprojectSettings
from .functional import (
    AccumulationStep,
    AlphaSource,
    CacheState,
    GBufferLike,
    accumulate_step,
    recurrent_cache,
    reproject_history,
)

__all__ = ["HistoryReprojection", "AlphaAccumulation", "RecurrentCache"]


class HistoryReprojection(nn.Module):
    """Reverse reprojection of a history: :func:`~tctorch.nn.functional.reproject_history` with fixed settings.

    >>> gb = {"hit": torch.ones(1, 1, 2, 2, dtype=torch.bool), "motion": torch.zeros(1, 2, 2, 2)}
    >>> layer = HistoryReprojection(depth=False, normal=False, object_id=False)
    >>> layer(torch.rand(1, 3, 2, 2), gb, gb).values.shape
    torch.Size([1, 3, 2, 2])
    """

    def __init__(self, settings: ReprojectSettings | None = None, **overrides):
        super().__init__()
        self.settings = resolve_settings(ReprojectSettings, settings, overrides, exclusive="HistoryReprojection")

    def forward(self, history: torch.Tensor, current: GBufferLike, previous: GBufferLike,
                camera: Camera | None = None, prev_camera: Camera | None = None) -> Reprojection:
        return reproject_history(history, current, previous, self.settings, camera, prev_camera)

    def extra_repr(self) -> str:
        return repr(self.settings)


class AlphaAccumulation(nn.Module):
    """One smoothing step with a tensor alpha: :func:`~tctorch.nn.functional.accumulate_step`.

    >>> step = AlphaAccumulation()
    >>> step(torch.ones(1, 3, 2, 2), torch.zeros(1, 3, 2, 2), torch.full((1, 1, 2, 2), 0.5)).mean.shape
    torch.Size([1, 3, 2, 2])
    """

    def __init__(self, use_length: bool = True, max_length: float = HISTORY_LENGTH_MAX):
        super().__init__()
        self.use_length = check_bool(use_length, "use_length")
        self.max_length = check_range(max_length, "max_length", 1.0)

    def forward(self, sample: torch.Tensor, history: torch.Tensor | None, alpha, valid: torch.Tensor | None = None,
                length: torch.Tensor | None = None) -> AccumulationStep:
        return accumulate_step(sample, history, alpha, valid, length, self.use_length, self.max_length)

    def extra_repr(self) -> str:
        return f"use_length={self.use_length}, max_length={self.max_length}"


class RecurrentCache(nn.Module):
    """A reprojection cache over ``(B, T, C, H, W)`` windows with truncated BPTT (:func:`.recurrent_cache`).

    Args:
        alpha: the weight when ``forward`` gets none: a float, or a module / function of a
            :class:`~tctorch.nn.functional.CacheStep` returning ``(B, C|1, H, W)`` (a module is
            registered as the submodule ``alpha_model``).
        settings: :class:`ReprojectSettings` of the taps.
        truncate: gradients flow through at most this many frames of history (``None``: the
            whole window).
        use_length, max_length: the ``1 / n`` start-up and the length cap.

    >>> gb = {"hit": torch.ones(1, 4, 1, 2, 2, dtype=torch.bool), "motion": torch.zeros(1, 4, 2, 2, 2)}
    >>> cache = RecurrentCache(0.5, ReprojectSettings(depth=False, normal=False, object_id=False))
    >>> means, state, alphas = cache(torch.rand(1, 4, 3, 2, 2), gb)
    >>> means.shape, alphas.shape
    (torch.Size([1, 4, 3, 2, 2]), torch.Size([1, 4, 1, 2, 2]))
    """

    def __init__(self, alpha: AlphaSource | None = None, settings: ReprojectSettings | None = None,
                 truncate: int | None = None, use_length: bool = True, max_length: float = HISTORY_LENGTH_MAX):
        super().__init__()
        if settings is not None and not isinstance(settings, ReprojectSettings):
            raise DTypeError(f"settings: expected ReprojectSettings, got {type(settings).__name__}")
        self.settings = settings
        self.alpha_model = alpha if isinstance(alpha, nn.Module) else None
        self.alpha = None if isinstance(alpha, nn.Module) else alpha
        self.truncate = None if truncate is None else check_int(truncate, "truncate", 1)
        self.use_length = check_bool(use_length, "use_length")
        self.max_length = check_range(max_length, "max_length", 1.0)

    def forward(self, samples: torch.Tensor, gbuffers: Mapping[str, torch.Tensor] | Sequence[GBuffer],
                alpha: AlphaSource | None = None, state: CacheState | None = None, cut: torch.Tensor | None = None,
                cameras: Sequence[Camera] | None = None) -> tuple[torch.Tensor, CacheState, torch.Tensor]:
        if alpha is None:
            alpha = self.alpha_model if self.alpha_model is not None else self.alpha
        if alpha is None:
            raise DTypeError("RecurrentCache: no alpha: pass one to the constructor or to forward")
        return recurrent_cache(samples, gbuffers, alpha, state, self.settings, cut, cameras, self.truncate,
                               self.use_length, self.max_length)

    def extra_repr(self) -> str:
        return (f"settings={self.settings!r}, truncate={self.truncate}, use_length={self.use_length}, "
                f"max_length={self.max_length}")

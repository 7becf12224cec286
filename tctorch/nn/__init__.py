"""Layers for learning pipelines, kornia style: functional ops (:mod:`tctorch.nn.functional`) plus thin modules.

* :func:`reproject_history` / :class:`HistoryReprojection` — reverse reprojection of a history
  (the taps and fetch of :mod:`tctorch.core.reproject`), differentiable w.r.t. the history and
  the motion.
* :func:`accumulate_step` / :class:`AlphaAccumulation` — one exponential smoothing step whose
  alpha is a tensor (per pixel and channel), the math of :mod:`tctorch.core.accumulate`.
* :func:`recurrent_cache` / :class:`RecurrentCache` — the cache over a ``(B, T, C, H, W)`` window
  with truncated backpropagation through time; :class:`CacheState` is carried (and detached)
  between windows; the alpha may come from a network that sees each frame's :class:`CacheStep`.

Gradients flow to the samples, the history and alpha (``torch.autograd.gradcheck`` in float64 in
``tests/tctorch/test_nn.py``). Every op follows its inputs' device and dtype (``meta`` included).
``torch.compile``: :mod:`tctorch.nn.modules`.
"""

from . import functional
from .functional import (
    AccumulationStep,
    CacheState,
    CacheStep,
    accumulate_step,
    as_gbuffer,
    gbuffer_window,
    recurrent_cache,
    reproject_history,
)
from .modules import AlphaAccumulation, HistoryReprojection, RecurrentCache

__all__ = ["functional", "AccumulationStep", "CacheState", "CacheStep", "accumulate_step", "as_gbuffer",
           "gbuffer_window", "recurrent_cache", "reproject_history", "AlphaAccumulation", "HistoryReprojection",
           "RecurrentCache"]

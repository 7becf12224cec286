"""tctorch: temporal coherence for PyTorch — reverse reprojection caching and its applications.

The core (``tctorch.core``: cameras, G-buffers, reprojection, accumulation, the cache, the frame
protocol), the techniques built on it (``tctorch.techniques``) and helpers (``tctorch.utils``);
the names below are the public API, each also importable from its module.
"""

from .core.accumulate import DEFAULT_ALPHA, AccumulateSettings, Accumulation, accumulate, ema
from .core.cache import CacheSettings, ReprojectionCache, shade_misses
from .core.camera import Camera, halton_jitter, look_at, ndc_to_pixel, pixel_grid, pixel_to_ndc
from .core.errors import (
    DeviceError,
    DTypeError,
    NonFiniteError,
    SettingsError,
    ShapeError,
    StaleInputError,
    TctorchError,
)
from .core.frame import Frame, FrameStream, TemporalTechnique
from .core.gbuffer import GBuffer
from .core.reproject import (
    Reprojection,
    ReprojectionTaps,
    ReprojectSettings,
    fetch,
    motion_from_depth,
    reproject,
    reprojection_taps,
)
from .pipeline import FramePipeline, FrameRecord, PipelineSettings
from .techniques.multipass import MultipassResult, MultipassSettings, StereoResult, depth_of_field, motion_blur, stereo
from .techniques.ssao import SSAO, SSAOSettings, ssao
from .techniques.supersample import AmortizedSupersampler, SupersampleSettings
from .techniques.taa import TAASettings, TemporalAA
from .techniques.tssao import TemporalSSAO, TSSAOSettings

__version__ = "0.1.0"

__all__ = [
    # core
    "Camera", "GBuffer", "halton_jitter", "look_at", "pixel_grid", "pixel_to_ndc", "ndc_to_pixel",
    "ReprojectSettings", "ReprojectionTaps", "Reprojection", "reprojection_taps", "fetch", "reproject",
    "motion_from_depth", "DEFAULT_ALPHA", "AccumulateSettings", "Accumulation", "accumulate", "ema",
    "Frame", "FrameStream", "TemporalTechnique", "ReprojectionCache", "CacheSettings", "shade_misses",
    # techniques
    "AmortizedSupersampler", "SupersampleSettings", "SSAO", "SSAOSettings", "ssao", "TemporalSSAO",
    "TSSAOSettings", "TemporalAA", "TAASettings", "MultipassSettings", "MultipassResult", "StereoResult", "stereo",
    "motion_blur",
    "depth_of_field",
    # the pipeline
    "FramePipeline", "PipelineSettings", "FrameRecord",
    # errors
    "TctorchError", "ShapeError", "DTypeError", "DeviceError", "NonFiniteError", "SettingsError",
    "StaleInputError",
]

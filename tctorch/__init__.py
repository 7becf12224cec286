"""tctorch: temporal coherence for PyTorch — reverse reprojection caching and its applications."""

from .core.cache import CacheSettings, ReprojectionCache
from .core.camera import Camera, halton_jitter, look_at, pixel_grid, pixel_to_ndc, ndc_to_pixel
from .core.errors import DeviceError, DTypeError, NonFiniteError, SettingsError, ShapeError, StaleInputError, TctorchError
from .core.frame import Frame, FrameStream, TemporalTechnique
from .core.gbuffer import GBuffer

__version__ = "0.1.0"

__all__ = [
    "Camera", "GBuffer", "halton_jitter", "look_at", "pixel_grid", "pixel_to_ndc", "ndc_to_pixel",
    "TctorchError", "ShapeError", "DTypeError", "DeviceError", "NonFiniteError", "SettingsError",
    "StaleInputError", "Frame", "FrameStream", "TemporalTechnique", "ReprojectionCache", "CacheSettings",
]

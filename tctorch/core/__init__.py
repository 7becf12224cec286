"""The core of tctorch: cameras, G-buffers, reprojection, accumulation, the cache, the frame protocol, kernels."""

__all__ = []

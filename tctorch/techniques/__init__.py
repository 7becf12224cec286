"""The temporal techniques built on the core: amortized supersampling, SSAO and temporal SSAO, multi-pass reuse."""

__all__ = []

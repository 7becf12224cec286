"""Helpers around the techniques: procedural shading, image and temporal metrics, dataset loading."""

__all__ = []

"""GBuffer: the per-pixel layers a renderer produces for a batch of frames.

Every layer is ``(B, C, H, W)`` with ``B`` frames (or views). Background pixels (``hit`` False)
hold the documented background value of each layer, never NaN.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields, replace

import torch

from .checks import check_dtype, check_float, check_same_device, check_shape
from .errors import ShapeError

__all__ = ["BACKGROUND_ID", "GBuffer"]

BACKGROUND_ID = -1  # object_id / primitive_id of background pixels


@dataclass(frozen=True)
class GBuffer:
    """Per-pixel layers of ``B`` frames; every layer but ``hit`` may be ``None`` if not rendered.

    Layers (shape, dtype, space / units, value at background pixels):

    * ``hit``: ``(B, 1, H, W)`` bool; True where a primary ray hit geometry.
    * ``depth``: ``(B, 1, H, W)`` float; view-space z, world units; ``+inf``.
    * ``distance``: ``(B, 1, H, W)`` float; Euclidean eye-to-surface ray distance; ``+inf``.
    * ``position``: ``(B, 3, H, W)`` float; world space (minus ``origin``), world units; ``0``.
    * ``normal``: ``(B, 3, H, W)`` float; world-space unit shading normal (interpolated vertex
      normals), facing the camera; ``0``.
    * ``geometric_normal``: ``(B, 3, H, W)`` float; world-space unit face normal facing the
      camera; ``0``.
    * ``albedo``: ``(B, 3, H, W)`` float; linear RGB reflectance in [0, 1]; ``0``.
    * ``object_id``: ``(B, 1, H, W)`` int32; index of the scene object; ``-1``.
    * ``primitive_id``: ``(B, 1, H, W)`` int32; triangle index within the object; ``-1``.
    * ``barycentric``: ``(B, 2, H, W)`` float; (u, v) of the hit in its triangle; ``0``.
    * ``object_coordinates``: ``(B, 3, H, W)`` float; the surface point in its object's rest frame
      (invariant under the object's motion), object units; ``0``.
    * ``motion``: ``(B, 2, H, W)`` float; backward motion, pixels: the point seen at pixel centre
      ``p`` now was at ``p + motion`` in the previous frame (jitter excluded); ``0``.
    * ``motion_forward``: ``(B, 2, H, W)`` float; forward motion, pixels, to the next frame; ``0``.
    * ``prev_depth``: ``(B, 1, H, W)`` float; view-space z of this pixel's surface point at the
      previous frame's time, in the previous frame's camera, world units: what the previous depth
      buffer should hold at ``p + motion`` if the point was visible (the disocclusion test compares
      the two); ``+inf``.
    """

    hit: torch.Tensor
    depth: torch.Tensor | None = None
    distance: torch.Tensor | None = None
    position: torch.Tensor | None = None
    normal: torch.Tensor | None = None
    geometric_normal: torch.Tensor | None = None
    albedo: torch.Tensor | None = None
    object_id: torch.Tensor | None = None
    primitive_id: torch.Tensor | None = None
    barycentric: torch.Tensor | None = None
    object_coordinates: torch.Tensor | None = None
    motion: torch.Tensor | None = None
    motion_forward: torch.Tensor | None = None
    prev_depth: torch.Tensor | None = None

    CHANNELS = {
        "hit": 1, "depth": 1, "distance": 1, "position": 3, "normal": 3, "geometric_normal": 3,
        "albedo": 3, "object_id": 1, "primitive_id": 1, "barycentric": 2,
        "object_coordinates": 3, "motion": 2, "motion_forward": 2, "prev_depth": 1,
    }
    INT_LAYERS = ("object_id", "primitive_id")

    def __post_init__(self):
        dims: dict[str, int] = {}
        check_dtype(self.hit, [torch.bool], "hit")
        for name, t in self.items():
            check_shape(t, ["B", self.CHANNELS[name], "H", "W"], name, dims)
            if name in self.INT_LAYERS:
                check_dtype(t, [torch.int32, torch.int64], name)
            elif name != "hit":
                check_float(t, name)
        check_same_device(*self.items())

    def items(self) -> Iterator[tuple[str, torch.Tensor]]:
        """``(name, tensor)`` of every layer that is present."""
        for f in fields(self):
            t = getattr(self, f.name)
            if t is not None:
                yield f.name, t

    def layers(self) -> dict[str, torch.Tensor]:
        return dict(self.items())

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(B, H, W)``."""
        b, _, h, w = self.hit.shape
        return b, h, w

    def __len__(self) -> int:
        return self.hit.shape[0]

    def __getitem__(self, index) -> GBuffer:
        """Frames by index or slice; an int keeps the batch dim (``gb[3]`` has B = 1)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return replace(self, **{k: v[index] for k, v in self.items()})

    def to(self, device=None, dtype: torch.dtype | None = None) -> GBuffer:
        """Move every layer to ``device``; cast the float layers (only) to ``dtype``."""
        out = {}
        for k, v in self.items():
            cast = dtype if (dtype is not None and v.is_floating_point()) else None
            out[k] = v.to(device=device, dtype=cast)
        return replace(self, **out)

    @staticmethod
    def cat(buffers: list[GBuffer]) -> GBuffer:
        """Concatenate along the batch; layers must be present in all or none."""
        if len(buffers) == 0:
            raise ShapeError("GBuffer.cat: expected at least one GBuffer, got none")
        names = [k for k, _ in buffers[0].items()]
        for i, b in enumerate(buffers[1:], 1):
            other = [k for k, _ in b.items()]
            if other != names:
                raise ShapeError(f"GBuffer.cat: buffer {i} has layers {other}, "
                                 f"expected the layers of buffer 0: {names}")
            if b.shape[1:] != buffers[0].shape[1:]:
                raise ShapeError(f"GBuffer.cat: buffer {i} is (H, W) = {b.shape[1:]}, expected {buffers[0].shape[1:]}")
        return GBuffer(**{k: torch.cat([getattr(b, k) for b in buffers]) for k in names})

"""What a demo-report section is given: the rendered sequence, its scene, ground truth on demand.

:class:`ReportContext` holds the sequence file ``tcgen demo`` wrote and the renderer of its
scene; sections ask it for cameras, full G-buffers and ray-traced references of any frame
(computed once, shared through :attr:`ReportContext.cache`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from tctorch import Camera, GBuffer

from .export import SequenceInfo
from .raycast import Renderer, render_sequence
from .reference import ambient_occlusion, area_shadow, hard_shadow
from .scene import DirectionalLight, PointLight, RectLight, SpotLight

DEFAULT_AO_RAYS = 256  # demo ground truth: per-pixel RMS error <= 0.03, several times less in practice
DEFAULT_AREA_SAMPLES = 256  # 16 x 16 light strata: RMS error <= 0.03
DEFAULT_AO_DISTANCE = 1.0  # world units: the built-in scenes' objects are ~1 unit across


@dataclass
class ReportContext:
    """Everything a section may use.

    Fields:
        out_dir: the report folder (images go here).
        scene_name: the built-in scene's name.
        renderer: the :class:`~data_gen.raycast.Renderer` of the scene (``renderer.scene``).
        info: the :class:`~data_gen.export.SequenceInfo` of the written sequence file.
        tensors, metadata: the sequence file as :func:`~data_gen.export.read_sequence` loaded it.
        frame: index ``t`` (into the sequence) of the frame the ground truth is computed for.
        ao_rays, area_samples, ao_distance: ground-truth settings.
        cache: shared results between sections (name -> anything).
        timings: seconds of named steps, reported by the "Ground truth" section.
    """

    out_dir: str
    scene_name: str
    renderer: Renderer
    info: SequenceInfo
    tensors: dict[str, torch.Tensor]
    metadata: dict[str, str]
    frame: int = 0
    ao_rays: int = DEFAULT_AO_RAYS
    area_samples: int = DEFAULT_AREA_SAMPLES
    ao_distance: float = DEFAULT_AO_DISTANCE
    cache: dict = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def scene(self):
        return self.renderer.scene

    @property
    def frames(self) -> int:
        return int(self.metadata["frames"])

    @property
    def start(self) -> int:
        return int(self.metadata["start"])

    @property
    def width(self) -> int:
        return int(self.metadata["width"])

    @property
    def height(self) -> int:
        return int(self.metadata["height"])

    def time(self, t: int | None = None) -> float:
        """Scene time (seconds) of sequence frame ``t`` (default :attr:`frame`)."""
        return float(self.tensors["time"][self.frame if t is None else t])

    def camera(self, t: int | None = None) -> Camera:
        """The camera of sequence frame ``t`` (batch 1, with its jitter), from the file's matrices."""
        t = self.frame if t is None else t
        return Camera.from_matrices(self.tensors["intrinsics"][t], self.tensors["view_from_world"][t],
                                    self.width, self.height, jitter=self.tensors["jitter"][t])

    def gbuffer(self, t: int | None = None) -> GBuffer:
        """The full G-buffer (every layer, incl. geometric normals) of sequence frame ``t``, cached."""
        t = self.frame if t is None else t
        key = ("gbuffer", t)
        if key not in self.cache:
            jitter = self.metadata.get("jitter") == "true"
            (_, _, gb), = render_sequence(self.scene, 1, self.width, self.height, jitter=jitter,
                                          start=self.start + t, renderer=self.renderer)
            self.cache[key] = gb
        return self.cache[key]

    def ground_truth(self) -> dict[str, torch.Tensor | None]:
        """Ray-traced references of :attr:`frame`, computed once: ``ao``, ``area_shadow``, ``hard_shadow``.

        Each ``(1, 1, H, W)`` float32 (see :mod:`data_gen.reference`), or None where the scene has
        no light of that kind (area: the first :class:`RectLight`; hard: the first directional,
        spot or point light).
        """
        if "ground_truth" not in self.cache:
            gb, t = self.gbuffer(), self.time()
            out: dict[str, torch.Tensor | None] = {}
            s = time.perf_counter()
            out["ao"] = ambient_occlusion(self.renderer, gb, t, rays=self.ao_rays, max_distance=self.ao_distance)
            self.timings["ambient occlusion"] = time.perf_counter() - s
            rect = [li for li in self.scene.lights if isinstance(li, RectLight)]
            out["area_shadow"] = None
            if rect:
                s = time.perf_counter()
                out["area_shadow"] = area_shadow(self.renderer, gb, rect[0], t, samples=self.area_samples)
                self.timings["area-light shadow"] = time.perf_counter() - s
            hard = [li for li in self.scene.lights if isinstance(li, (DirectionalLight, SpotLight, PointLight))]
            out["hard_shadow"] = None
            if hard:
                s = time.perf_counter()
                out["hard_shadow"] = hard_shadow(self.renderer, gb, hard[0], t)
                self.timings[f"hard shadow ({type(hard[0]).__name__})"] = time.perf_counter() - s
            self.cache["ground_truth"] = out
        return self.cache["ground_truth"]


__all__ = ["DEFAULT_AO_DISTANCE", "DEFAULT_AO_RAYS", "DEFAULT_AREA_SAMPLES", "ReportContext"]

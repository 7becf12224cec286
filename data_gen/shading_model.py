"""The dataset's shading model: what the ``noisy``, ``reference`` and component layers hold.

Lambertian surfaces under the scene's lights plus an ambient term occluded by ray-traced AO
(:data:`SHADING_MODEL` states it in full and goes into every file's metadata). One frame is
shaded by :func:`shade_frame`: 1 light sample and 1 AO ray per pixel for ``noisy``,
``reference_samples`` of each for ``reference``, so that ``E[noisy] = reference``. Area lights
are integrated (:func:`data_gen.reference.area_irradiance`: each light sample with its own
distance, cosines and shadow ray), so the reference converges to the true area-light
irradiance, not to "the light as a point at its centre times its visible fraction" (format
version 1).
"""

from __future__ import annotations

import math

import torch

from tctorch.utils.shading import lambert

from .raycast import Renderer
from .reference import ambient_occlusion, area_irradiance, hard_shadow
from .scene import DirectionalLight, RectLight, SpotLight
from .seeding import derive_seed

IRRADIANCE_MIN_DISTANCE = 1e-6  # world units: floor of |light - x| when normalising the direction to a light

SHADING_MODEL = (
    "Lambertian. L = albedo * (direct / pi + ambient * (1 - ao)) at hit pixels, 0 at background. "
    "direct = sum over the scene's lights of their shadowed irradiance, n the shading normal: "
    "directional: I max(0, n.-d) V; point/spot: I max(0, n.w) V / r^2, 0 outside a spot cone, V "
    "= data_gen.reference.hard_shadow (exact, 0/1); rect area light of radiance L: the area "
    "integral L * integral V cos cos_L / r^2 dA by data_gen.reference.area_irradiance (stratified "
    "points on the rectangle, each with its own distance, cosines max(0, n.w) and max(0, n_L.-w) "
    "(|n_L.w| two-sided) and its own shadow ray). ao = data_gen.reference.ambient_occlusion "
    "(cosine-weighted, geometric normal, max_distance = ao_distance * scene bounding radius). "
    "noisy: 1 light sample per area light and 1 AO ray per pixel (fresh seeds every frame); "
    "reference: reference_samples of each (stratified); E[noisy] = reference. stable: "
    "tctorch.core.cache.ReprojectionCache(alpha) over noisy with the frame's G-buffer and camera, "
    "reset at every cut."
)  # the metadata "shading_model" of every file: its bytes are part of the file


def light_irradiance(light, position: torch.Tensor, normal: torch.Tensor, hit: torch.Tensor) -> torch.Tensor:
    """Unshadowed irradiance of one light at every hit pixel: ``(B, 3, H, W)`` float32.

    Built on :func:`tctorch.utils.shading.lambert` (with albedo 1 and intensity 1 it is the cosine
    factor, divided by ``r^2`` for a point light), times the light's RGB intensity:

    * :class:`DirectionalLight`: ``E = I max(0, n . -d)``.
    * :class:`PointLight` / :class:`SpotLight`: ``E = I max(0, n . w) / r^2`` (``w`` the unit
      direction to the light, ``r`` its distance; a spot light is 0 outside its cone).
    * :class:`RectLight`: the light as a point at its centre with the area's intensity,
      ``E = L A max(0, n_L . -w) max(0, n . w) / r^2`` (``|n_L . w|`` if ``two_sided``), the
      "unshadowed lighting x visible fraction" split of real-time soft shadows (a cheap
      approximation for previews; the dataset integrates the light instead,
      :func:`data_gen.reference.area_irradiance`).

    ``position`` ``(B, 3, H, W)`` world, ``normal`` ``(B, 3, H, W)`` unit shading normal,
    ``hit`` ``(B, 1, H, W)`` bool; background pixels get 0.
    """
    ones = torch.ones_like(normal)
    if isinstance(light, DirectionalLight):
        e = lambert(normal, ones, light_dir=tuple(-light.direction), hit=hit)
    else:
        centre = light.centre if isinstance(light, RectLight) else light.position
        e = lambert(normal, ones, light_position=tuple(centre), position=position, hit=hit)
        if isinstance(light, (RectLight, SpotLight)):
            v = torch.as_tensor(centre, dtype=position.dtype).view(1, 3, 1, 1) - position
            w = v / torch.linalg.vector_norm(v, dim=1, keepdim=True).clamp_min(IRRADIANCE_MIN_DISTANCE)
            if isinstance(light, RectLight):
                cl = -(w * torch.as_tensor(light.normal, dtype=w.dtype).view(1, 3, 1, 1)).sum(1, keepdim=True)
                e = e * (light.area * (cl.abs() if light.two_sided else cl.clamp_min(0.0)))
            else:
                axis = torch.as_tensor(light.direction, dtype=w.dtype).view(1, 3, 1, 1)
                e = e * ((-(w * axis).sum(1, keepdim=True)) >= math.cos(math.radians(light.cone_angle)))
    rgb = torch.as_tensor(light.intensity, dtype=e.dtype).view(1, 3, 1, 1)
    return torch.where(hit, e * rgb, 0.0).to(torch.float32)


def compose_shading(albedo: torch.Tensor, direct: torch.Tensor, ao: torch.Tensor, ambient: float,
                    hit: torch.Tensor) -> torch.Tensor:
    """The dataset's shading: ``albedo * (direct / pi + ambient * (1 - ao))`` at hits, 0 elsewhere.

    ``albedo`` ``(B, 3, H, W)`` linear RGB; ``direct`` ``(B, 3, H, W)`` shadowed irradiance of
    all lights; ``ao`` ``(B, 1, H, W)`` occluded fraction (1 = fully occluded); ``hit`` bool.
    Returns ``(B, 3, H, W)`` float32 outgoing radiance of a Lambertian surface.
    """
    out = albedo * (direct * (1.0 / math.pi) + ambient * (1.0 - ao))
    return torch.where(hit, out, 0.0).to(torch.float32)


def shade_frame(renderer: Renderer, gbuffer, time: float, seed: int, frame: int, samples: int,
                ao_distance: float, ambient: float) -> dict[str, torch.Tensor]:
    """The dataset's shading of one rendered frame (batch 1): noisy and reference, with components.

    Args:
        renderer: the scene's :class:`~data_gen.raycast.Renderer`.
        gbuffer: the frame's :class:`tctorch.GBuffer` (``B = 1``) from that renderer.
        time: its scene time, seconds.
        seed, frame: the sequence seed and the frame index in the sequence; the random numbers
            of the frame come from :func:`~data_gen.seeding.derive_seed`
            ``(seed, purpose, frame[, light])``.
        samples: ``reference_samples`` (a perfect square): area-light samples and AO rays of the
            reference, each.
        ao_distance: AO ray length, world units.
        ambient: ambient radiance.
    Returns:
        ``{"noisy", "reference", "direct_noisy", "direct_reference"}`` ``(1, 3, H, W)`` and
        ``{"ao_noisy", "ao_reference"}`` ``(1, 1, H, W)``, float32, 0 at background
        (:data:`SHADING_MODEL`).
    """
    _, h, w = gbuffer.shape
    direct_noisy = torch.zeros(1, 3, h, w)
    direct_ref = torch.zeros(1, 3, h, w)
    for li, light in enumerate(renderer.scene.lights):
        if isinstance(light, RectLight):
            rgb = torch.as_tensor(light.intensity, dtype=torch.float32).view(1, 3, 1, 1)
            e1 = rgb * area_irradiance(renderer, gbuffer, light, time, samples=1,
                                       seed=derive_seed(seed, "shadow", frame, li))
            en = rgb * area_irradiance(renderer, gbuffer, light, time, samples=samples,
                                       seed=derive_seed(seed, "shadow-reference", frame, li))
        else:
            e1 = en = light_irradiance(light, gbuffer.position, gbuffer.normal, gbuffer.hit) \
                * hard_shadow(renderer, gbuffer, light, time)
        direct_noisy += e1
        direct_ref += en
    ao1 = ambient_occlusion(renderer, gbuffer, time, rays=1, max_distance=ao_distance,
                            seed=derive_seed(seed, "ao", frame))
    aon = ambient_occlusion(renderer, gbuffer, time, rays=samples, max_distance=ao_distance,
                            seed=derive_seed(seed, "ao-reference", frame))
    return {"noisy": compose_shading(gbuffer.albedo, direct_noisy, ao1, ambient, gbuffer.hit),
            "reference": compose_shading(gbuffer.albedo, direct_ref, aon, ambient, gbuffer.hit),
            "direct_noisy": direct_noisy, "direct_reference": direct_ref,
            "ao_noisy": ao1, "ao_reference": aon}


__all__ = ["IRRADIANCE_MIN_DISTANCE", "SHADING_MODEL", "compose_shading", "light_irradiance", "shade_frame"]

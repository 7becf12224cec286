"""Torch shaders for examples and benchmarks: procedural textures, Lambert, Blinn-Phong, a costly mix.

Every function works channel-first along dim 1 and broadcasts the other dims, so the same code
shades images (G-buffer layers ``(B, C, H, W)``) and pixel rows (``(N, C)``, the contract of
:func:`tctorch.core.cache.shade_misses` and :mod:`tctorch.techniques.multipass`). Per-batch parameters
(a light direction, an eye position) are given as ``(3,)``, ``(B, 3)`` or ``(B, 3, 1, 1)`` /
``(N, 3)`` and broadcast against the layers. dtype and device follow the layers.

API summary:

* ``checker(coords, frequency=8.0, hit=None, dark=0.05, bright=0.9)`` — a fine 3D checker
  (hard edges: aliases badly at one sample per pixel), ``(B, 3, ...)``.
* ``value_noise(coords, frequency=1.0, seed=0)`` — hash-based 3D value noise, ``(B, 1, ...)`` in
  [0, 1], C2-smooth (quintic fade), deterministic for a seed; ``fbm(coords, octaves, lacunarity,
  gain, frequency, seed)`` — its fractal sum: cost grows linearly with ``octaves``.
* ``lambert(normal, albedo, light_dir=None, light_position=None, position=None, intensity=1.0,
  hit=None)`` — diffuse term of a directional or point light.
* ``blinn_phong_specular(normal, view_dir, light_dir, shininess=32.0, intensity=1.0,
  specular=1.0, hit=None)`` — the view-dependent term; ``view_directions(position, eye)``.
* ``ExpensiveShader(settings)`` — fbm-modulated albedo x (ambient + Lambert) + Blinn-Phong with
  ``view_independent`` / ``view_dependent`` parts, callable on rows (``shader(rows, pixels)``) and
  on whole G-buffers (:meth:`ExpensiveShader.image`).

Results are linear RGB, ``0`` at background pixels when ``hit`` is given (via ``torch.where``: no
NaN or Inf in background layers reaches the result), finite wherever the inputs are finite.
Lambert, Blinn-Phong and the noise are differentiable w.r.t. their float inputs (the checker is
piecewise constant: zero gradient).

>>> coords = torch.rand(2, 3, 8, 8)
>>> checker(coords).shape, fbm(coords, octaves=4).shape
(torch.Size([2, 3, 8, 8]), torch.Size([2, 1, 8, 8]))
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..core.camera import Camera
from ..core.checks import (
    check_dtype,
    check_float,
    check_int,
    check_range,
    check_same_device,
    check_shape,
    check_tensor,
    resolve_settings,
)
from ..core.errors import SettingsError, ShapeError
from ..core.gbuffer import GBuffer

__all__ = [
    "CHECKER_PHASE", "NORMALIZE_EPS", "POINT_LIGHT_MIN_DIST2", "HASH_MASK", "HASH_SCALE", "OCTAVE_SHIFT",
    "MAX_OCTAVES", "normalize", "checker", "value_noise", "fbm", "lambert", "view_directions",
    "blinn_phong_specular", "ExpensiveShaderSettings", "ExpensiveShader",
]

# ------------------------------------------------------------------------------------ constants
CHECKER_PHASE = 0.5  # cells: shifts the lattice so planes at integer coordinates (a ground at y = 0)
#                      lie mid-cell, not on a parity boundary where rounding noise would flip colours
NORMALIZE_EPS = 1e-12  # |v| below this normalises to the zero vector (background normals are 0), not NaN
POINT_LIGHT_MIN_DIST2 = 1e-8  # squared distance floor of the inverse-square falloff (light on the surface)
HASH_MASK = 0xFFFFFFFF  # the integer hash works on 32-bit words held in int64
HASH_SCALE = 1.0 / 4294967296.0  # 2^-32: a 32-bit hash to [0, 1)
# lowbias32 (C. Wellons, "Hash function prospector"): a 32-bit integer hash with low bias
_HASH_M1, _HASH_M2 = 0x7FEB352D, 0x846CA68B
_AXIS_SALT = (0x9E3779B9, 0x85EBCA6B, 0xC2B2AE35)  # per-axis constants folded into the hash chain
OCTAVE_SHIFT = (0.3183, 0.5772, 0.1415)  # lattice offset added per octave (cells): the octaves'
#                                          lattices do not all meet at the origin (visible seams)
MAX_OCTAVES = 32  # 2^32 x frequency overflows every float lattice


# ---------------------------------------------------------------------------------- helpers
def _vec3(v, like: torch.Tensor, name: str) -> torch.Tensor:
    """A per-batch 3-vector as a tensor broadcastable against channel-first ``like`` (..., 3 at dim 1)."""
    t = torch.as_tensor(v, dtype=like.dtype, device=like.device)
    if t.dim() == 1:
        check_shape(t, [3], name)
        return t.view((1, 3) + (1,) * (like.dim() - 2))
    if t.dim() == 2:
        check_shape(t, ["B", 3], name)
        if t.shape[0] not in (1, like.shape[0]):
            raise ShapeError(f"{name}: expected a batch of 1 or {like.shape[0]} like the layers {tuple(like.shape)}, "
                             f"got {tuple(t.shape)}")
        return t.view(t.shape + (1,) * (like.dim() - 2))
    if t.dim() == like.dim() and t.shape[1] == 3:
        return t
    raise ShapeError(f"{name}: expected (3,), (B, 3) or a (B, 3, ...) layer like {tuple(like.shape)}, "
                     f"got {tuple(t.shape)}")


def _layer(x: torch.Tensor, name: str, channels: int) -> torch.Tensor:
    check_float(x, name)
    if x.dim() < 2 or x.shape[1] != channels:
        raise ShapeError(f"{name}: expected a channel-first (B, {channels}, H, W) layer or (N, {channels}) rows, "
                         f"got {tuple(x.shape)}")
    return x


def _broadcast(*named: tuple[str, torch.Tensor]) -> None:
    """Raise ShapeError unless the layers broadcast together (outside dim 1)."""
    shapes = [tuple(t.shape[:1]) + tuple(t.shape[2:]) for _, t in named]
    try:
        torch.broadcast_shapes(*shapes)
    except RuntimeError:
        desc = ", ".join(f"{n} {tuple(t.shape)}" for n, t in named)
        raise ShapeError(f"expected layers of broadcastable shapes (outside the channel dim), got {desc}") from None


def _masked(x: torch.Tensor, hit: torch.Tensor | None) -> torch.Tensor:
    """``x`` with 0 where ``hit`` is False (``torch.where``: garbage at background cannot leak)."""
    if hit is None:
        return x
    check_dtype(hit, [torch.bool], "hit")
    if hit.dim() != x.dim() or hit.shape[1] != 1:
        raise ShapeError(f"hit: expected a (B, 1, H, W) bool mask like the result {tuple(x.shape)}, "
                         f"got {tuple(hit.shape)}")
    check_same_device(("hit", hit), ("result", x))
    return torch.where(hit, x, torch.zeros((), dtype=x.dtype, device=x.device))


def normalize(v: torch.Tensor) -> torch.Tensor:
    """Unit vectors along dim 1; the zero vector (background normal) stays 0 instead of NaN.

    >>> normalize(torch.tensor([[3.0, 0.0, 4.0], [0.0, 0.0, 0.0]])).tolist()
    [[0.6000000238418579, 0.0, 0.800000011920929], [0.0, 0.0, 0.0]]
    """
    n = torch.linalg.vector_norm(v, dim=1, keepdim=True)
    return v / n.clamp_min(NORMALIZE_EPS)


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(1, keepdim=True)


# -------------------------------------------------------------------------- procedural textures
def checker(coords: torch.Tensor, frequency: float = 8.0, hit: torch.Tensor | None = None,
            dark: float = 0.05, bright: float = 0.9) -> torch.Tensor:
    """A 3D checkerboard: cells of ``1 / frequency`` units, alternately ``dark`` and ``bright``.

    The parity of ``floor(x f + 0.5) + floor(y f + 0.5) + floor(z f + 0.5)`` (``CHECKER_PHASE``)
    picks the colour, so every surface cut through the volume shows hard-edged squares: a
    deliberately aliasing pattern at one sample per pixel.

    Args:
        coords: ``(B, 3, H, W)`` (or ``(N, 3)``) float, object or world coordinates, world units.
        frequency: cells per unit, ``> 0``.
        hit: optional ``(B, 1, H, W)`` bool; 0 where False.
        dark, bright: the two grey levels (linear).
    Returns:
        ``(B, 3, H, W)`` linear RGB (grey), dtype of ``coords``.

    >>> checker(torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64), frequency=1.0)[:, 0].tolist()
    [0.05, 0.9]
    """
    _layer(coords, "coords", 3)
    f = check_range(frequency, "frequency", lo=0.0, lo_open=True)
    cells = torch.floor(coords * f + CHECKER_PHASE)
    odd = torch.remainder(cells.sum(1, keepdim=True), 2.0) >= 1.0
    lo = torch.full((), float(dark), dtype=coords.dtype, device=coords.device)
    hi = torch.full((), float(bright), dtype=coords.dtype, device=coords.device)
    out = torch.where(odd, hi, lo).expand(coords.shape[:1] + (3,) + coords.shape[2:])
    return _masked(out, hit)


def _hash32(h: torch.Tensor) -> torch.Tensor:
    """lowbias32 on int64 tensors holding 32-bit words (products wrap mod 2^64; the low 32 bits are exact)."""
    h = h ^ (h >> 16)
    h = (h * _HASH_M1) & HASH_MASK
    h = h ^ (h >> 15)
    h = (h * _HASH_M2) & HASH_MASK
    return h ^ (h >> 16)


def _hash_axis(h, i: torch.Tensor, axis: int) -> torch.Tensor:
    """One link of the hash chain: fold lattice coordinate ``i`` (int64) of ``axis`` into ``h``."""
    return _hash32(h ^ ((i + _AXIS_SALT[axis]) & HASH_MASK))


def _seed_word(seed: int) -> int:
    return _hash32(torch.tensor((int(seed) * 0x27D4EB2F) & HASH_MASK, dtype=torch.int64)).item()


def _lattice_value(ix: torch.Tensor, iy: torch.Tensor, iz: torch.Tensor, seed: int, dtype) -> torch.Tensor:
    """Hash of integer lattice points (int64 tensors) to [0, 1) in ``dtype`` (the slow, one-point form).

    ``hash(z, hash(y, hash(x, hash(seed))))``; :func:`value_noise` evaluates the same chain for
    the 8 corners of a cell sharing its prefixes (2 + 4 + 8 links instead of 8 x 3).
    """
    h = _hash_axis(_seed_word(seed), ix, 0)
    h = _hash_axis(h, iy, 1)
    return _hash_axis(h, iz, 2).to(dtype) * HASH_SCALE


def _fade(t: torch.Tensor) -> torch.Tensor:
    """Perlin's quintic 6t^5 - 15t^4 + 10t^3: zero first and second derivative at 0 and 1 (C2 noise)."""
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def value_noise(coords: torch.Tensor, frequency: float = 1.0, seed: int = 0) -> torch.Tensor:
    """3D value noise: hashed random values at the integer lattice of ``coords * frequency``, blended.

    Trilinear interpolation of the 8 corner values with the quintic fade, so the noise is C2
    smooth; each corner value comes from a 32-bit integer hash (lowbias32) of the lattice point
    and ``seed`` — no tables, any coordinate range, the same values on every device.

    Args:
        coords: ``(B, 3, H, W)`` (or ``(N, 3)``) float, any units. Lattice precision follows the
            dtype: float32 resolves the noise up to ``|coords * frequency|`` of ~1e5.
        frequency: lattice cells per unit, ``> 0``.
        seed: int; different seeds give independent noise.
    Returns:
        ``(B, 1, H, W)`` in [0, 1], dtype of ``coords`` (float16/bfloat16 computed in float32);
        differentiable w.r.t. ``coords``.

    >>> value_noise(torch.zeros(1, 3)).shape
    torch.Size([1, 1])
    """
    _layer(coords, "coords", 3)
    f = check_range(frequency, "frequency", lo=0.0, lo_open=True)
    check_int(seed, "seed")
    dt = coords.dtype
    p = coords.to(torch.promote_types(dt, torch.float32)) * f  # half: the lattice and 2^-32 need float32
    cell = torch.floor(p)
    t = _fade(p - cell)
    i = cell.to(torch.int64)
    ix, iy, iz = i[:, 0:1], i[:, 1:2], i[:, 2:3]
    tx, ty, tz = t[:, 0:1], t[:, 1:2], t[:, 2:3]
    s0 = _seed_word(seed)
    hx = [_hash_axis(s0, ix + dx, 0) for dx in (0, 1)]
    hxy = [[_hash_axis(hx[dx], iy + dy, 1) for dy in (0, 1)] for dx in (0, 1)]

    def v(dx, dy, dz):
        return _hash_axis(hxy[dx][dy], iz + dz, 2).to(p.dtype) * HASH_SCALE

    x00 = torch.lerp(v(0, 0, 0), v(1, 0, 0), tx)
    x10 = torch.lerp(v(0, 1, 0), v(1, 1, 0), tx)
    x01 = torch.lerp(v(0, 0, 1), v(1, 0, 1), tx)
    x11 = torch.lerp(v(0, 1, 1), v(1, 1, 1), tx)
    return torch.lerp(torch.lerp(x00, x10, ty), torch.lerp(x01, x11, ty), tz).to(dt)


def fbm(coords: torch.Tensor, octaves: int = 8, lacunarity: float = 2.0, gain: float = 0.5,
        frequency: float = 1.0, seed: int = 0) -> torch.Tensor:
    """Fractal Brownian motion: ``sum_k gain^k noise_k(coords * frequency * lacunarity^k) / sum_k gain^k``.

    Octave ``k`` is :func:`value_noise` with seed ``seed + k`` on a lattice shifted by
    ``k * OCTAVE_SHIFT`` cells. Each octave costs one full noise evaluation: the cost grows
    linearly with ``octaves`` (the knob of an expensive benchmark shader).

    Args:
        coords: ``(B, 3, H, W)`` (or ``(N, 3)``) float.
        octaves: int in [1, 32].
        lacunarity: frequency ratio between octaves, ``> 0`` (2 doubles the detail per octave).
        gain: amplitude ratio between octaves, ``> 0``.
        frequency: base lattice cells per unit, ``> 0``.
        seed: int.
    Returns:
        ``(B, 1, H, W)`` in [0, 1] (a weighted mean of noises), dtype of ``coords``.
    """
    check_int(octaves, "octaves", 1, MAX_OCTAVES)
    lac = check_range(lacunarity, "lacunarity", lo=0.0, lo_open=True)
    g = check_range(gain, "gain", lo=0.0, lo_open=True)
    f = check_range(frequency, "frequency", lo=0.0, lo_open=True)
    _layer(coords, "coords", 3)
    shift = torch.tensor(OCTAVE_SHIFT, dtype=coords.dtype, device=coords.device)
    shift = shift.view((1, 3) + (1,) * (coords.dim() - 2))
    total, amp, norm = None, 1.0, 0.0
    for k in range(octaves):
        fk = f * lac ** k
        n = value_noise(coords + shift * (k / fk), fk, seed + k)
        total = n * amp if total is None else total + n * amp
        norm += amp
        amp *= g
    return total / norm


# ---------------------------------------------------------------------------------- lighting
def lambert(normal: torch.Tensor, albedo: torch.Tensor, light_dir=None, light_position=None,
            position: torch.Tensor | None = None, intensity: float = 1.0,
            hit: torch.Tensor | None = None) -> torch.Tensor:
    """Diffuse reflection ``albedo * E * max(n . l, 0)`` of one directional or point light.

    ``E`` is ``intensity`` for a directional light and ``intensity / |light - x|^2`` for a point
    light (the BRDF's 1/pi folded into the intensity). Give exactly one of ``light_dir`` or
    ``light_position`` (with ``position``).

    Args:
        normal: ``(B, 3, H, W)`` (or ``(N, 3)``) float, world-space unit normals (0 at background).
        albedo: ``(B, 3, H, W)`` float, linear RGB reflectance.
        light_dir: ``(3,)``, ``(B, 3)`` or a ``(B, 3, H, W)`` layer: world direction TOWARD the light
            (normalised here).
        light_position: ``(3,)`` / ``(B, 3)`` world position of a point light, world units.
        position: ``(B, 3, H, W)`` world positions of the surface, same units (point light only).
        intensity: light intensity, ``>= 0`` (irradiance at normal incidence, or at unit distance).
        hit: optional ``(B, 1, H, W)`` bool; 0 where False.
    Returns:
        ``(B, 3, H, W)`` linear RGB radiance, dtype of ``normal``; differentiable w.r.t. every float
        input.

    >>> n = torch.tensor([[0.0, 1.0, 0.0]])
    >>> lambert(n, torch.ones(1, 3), light_dir=(0.0, 2.0, 0.0)).tolist()
    [[1.0, 1.0, 1.0]]
    """
    _layer(normal, "normal", 3)
    _layer(albedo, "albedo", 3)
    _broadcast(("normal", normal), ("albedo", albedo))
    e = check_range(intensity, "intensity", lo=0.0)
    if (light_dir is None) == (light_position is None):
        raise SettingsError("lambert: give exactly one of light_dir (directional) or light_position (point light)")
    if light_dir is not None:
        if position is not None:
            raise SettingsError("lambert: position is only used with light_position (a point light)")
        to_light_dir = normalize(_vec3(light_dir, normal, "light_dir"))
        irradiance = e
    else:
        if position is None:
            raise SettingsError("lambert: a point light (light_position) needs the surface position layer")
        _layer(position, "position", 3)
        _broadcast(("normal", normal), ("position", position))
        to_light = _vec3(light_position, position, "light_position") - position
        d2 = _dot(to_light, to_light)
        to_light_dir = to_light / d2.clamp_min(POINT_LIGHT_MIN_DIST2).sqrt()
        irradiance = e / d2.clamp_min(POINT_LIGHT_MIN_DIST2)
    check_same_device(("normal", normal), ("albedo", albedo), ("position", position))
    cos = _dot(normal, to_light_dir).clamp_min(0.0)
    return _masked(albedo * (cos * irradiance), hit)


def view_directions(position: torch.Tensor, eye) -> torch.Tensor:
    """Unit directions from surface points toward the eye, ``(B, 3, H, W)`` (or ``(N, 3)``).

    Args:
        position: ``(B, 3, H, W)`` world positions (the frame of ``eye``: subtract the same
            origin from both when positions are camera-relative).
        eye: ``(3,)``, ``(B, 3)`` or a ``(B, 3, H, W)`` layer: world-space eye position(s), e.g.
            :attr:`Camera.position`.
    """
    _layer(position, "position", 3)
    return normalize(_vec3(eye, position, "eye") - position)


def blinn_phong_specular(normal: torch.Tensor, view_dir: torch.Tensor, light_dir, shininess: float = 32.0,
                         intensity: float = 1.0, specular: float = 1.0,
                         hit: torch.Tensor | None = None) -> torch.Tensor:
    """Blinn-Phong highlight ``specular * intensity * max(n . h, 0)^shininess`` where ``n . l > 0``.

    ``h = normalize(l + v)``; the view-dependent part of a shading (it changes with the eye).

    Args:
        normal: ``(B, 3, H, W)`` (or ``(N, 3)``) float, world-space unit normals.
        view_dir: ``(B, 3, H, W)`` unit directions toward the eye (:func:`view_directions`).
        light_dir: ``(3,)``, ``(B, 3)`` or a layer, world direction toward the light.
        shininess: the exponent, ``>= 1`` (so the gradient at ``n . h = 0`` stays finite).
        intensity: light intensity, ``>= 0``.
        specular: reflectance of the highlight, ``>= 0`` (grey).
        hit: optional ``(B, 1, H, W)`` bool; 0 where False.
    Returns:
        ``(B, 3, H, W)`` linear RGB (grey), dtype of ``normal``.
    """
    _layer(normal, "normal", 3)
    _layer(view_dir, "view_dir", 3)
    _broadcast(("normal", normal), ("view_dir", view_dir))
    s = check_range(shininess, "shininess", lo=1.0)
    e = check_range(intensity, "intensity", lo=0.0)
    ks = check_range(specular, "specular", lo=0.0)
    check_same_device(("normal", normal), ("view_dir", view_dir))
    to_light_dir = normalize(_vec3(light_dir, normal, "light_dir"))
    h = normalize(to_light_dir + view_dir)
    lit = _dot(normal, to_light_dir) > 0
    nh = _dot(normal, h).clamp_min(0.0)
    spec = torch.where(lit, nh.pow(s), torch.zeros((), dtype=nh.dtype, device=nh.device)) * (ks * e)
    shape = torch.broadcast_shapes(normal.shape, view_dir.shape)
    return _masked(spec.expand(shape[:1] + (3,) + shape[2:]), hit)


# --------------------------------------------------------------------------- the costly shader
@dataclass(frozen=True)
class ExpensiveShaderSettings:
    """Parameters of :class:`ExpensiveShader` (defaults: a visibly textured, glossy look)."""

    octaves: int = 12  # fbm octaves; the cost grows linearly with them
    lacunarity: float = 2.0  # frequency ratio between octaves
    gain: float = 0.5  # amplitude ratio between octaves
    frequency: float = 2.0  # base noise cells per unit of the texture coordinates
    seed: int = 0  # noise seed
    texture_strength: float = 0.8  # albedo x (1 - s + s * 2 fbm): 0 = plain albedo
    coordinates: str = "object_coordinates"  # layer the texture is looked up in ("position" also works)
    light_dir: tuple = (0.4, 1.0, 0.3)  # world direction toward the directional light
    light_intensity: float = 1.0  # irradiance of the light at normal incidence
    ambient: float = 0.15  # constant ambient irradiance added to the Lambert term
    shininess: float = 48.0  # Blinn-Phong exponent (>= 1)
    specular: float = 0.3  # highlight reflectance (grey)

    def __post_init__(self):
        check_int(self.octaves, "octaves", 1, MAX_OCTAVES)
        for name in ("lacunarity", "gain", "frequency"):
            check_range(getattr(self, name), name, lo=0.0, lo_open=True)
        check_range(self.texture_strength, "texture_strength", lo=0.0, hi=1.0)
        for name in ("light_intensity", "ambient", "specular"):
            check_range(getattr(self, name), name, lo=0.0)
        check_range(self.shininess, "shininess", lo=1.0)
        if self.coordinates not in ("object_coordinates", "position"):
            raise SettingsError(f"coordinates: expected 'object_coordinates' or 'position', got {self.coordinates!r}")
        if len(tuple(self.light_dir)) != 3 or not any(float(v) != 0.0 for v in self.light_dir):
            raise SettingsError(f"light_dir: expected a non-zero 3-vector, got {self.light_dir!r}")


class ExpensiveShader:
    """fbm-textured albedo under ambient + Lambert light, plus a Blinn-Phong highlight.

    ``view_independent = albedo * (1 - s + 2 s fbm(coords)) * (ambient + lambert)`` (the costly,
    cacheable part: it does not depend on the eye), ``view_dependent = blinn_phong_specular`` (cheap,
    recomputed per view), and ``shader = view_independent + view_dependent``.

    Two ways to call it:

    * rows (the :func:`tctorch.core.cache.shade_misses` / :mod:`tctorch.techniques.multipass` contract):
      ``shader(rows, pixels) -> (N, 3)`` with ``rows`` a dict of ``(N, C)`` layers holding
      ``normal``, ``albedo``, the texture coordinates (``settings.coordinates``) and, for the
      view-dependent part, ``position`` and ``eye`` (``(N, 3)`` world eye positions);
      ``pixels`` is ignored. :attr:`layers` names the G-buffer layers it reads.
    * images: :meth:`image` ``(gbuffer, camera) -> (B, 3, H, W)``, 0 at background.

    Positions and the eye must be in one frame: a G-buffer exported camera-relative (``position``
    minus an origin) needs an eye with the same origin subtracted.
    """

    def __init__(self, settings: ExpensiveShaderSettings | None = None, **kwargs):
        self.settings = resolve_settings(ExpensiveShaderSettings, settings, kwargs, exclusive="ExpensiveShader")

    @property
    def layers(self) -> tuple[str, ...]:
        """G-buffer layers the shader reads (``eye`` comes from the camera, not the G-buffer)."""
        return tuple(dict.fromkeys(("normal", "albedo", self.settings.coordinates, "position")))

    def _get(self, rows: dict, name: str) -> torch.Tensor:
        t = rows.get(name) if isinstance(rows, dict) else None
        if t is None:
            raise SettingsError(f"ExpensiveShader: the {name!r} layer is required")
        check_tensor(t, name)
        return t

    def view_independent(self, rows: dict, pixels: torch.Tensor | None = None) -> torch.Tensor:
        """``(N, 3)`` or ``(B, 3, H, W)``: textured albedo x (ambient + Lambert); no eye needed."""
        s = self.settings
        normal, albedo = self._get(rows, "normal"), self._get(rows, "albedo")
        coords = self._get(rows, s.coordinates)
        tex = fbm(coords, s.octaves, s.lacunarity, s.gain, s.frequency, s.seed)
        mod = (1.0 - s.texture_strength) + (2.0 * s.texture_strength) * tex
        light = lambert(normal, albedo * mod, light_dir=s.light_dir, intensity=s.light_intensity)
        return light + albedo * mod * s.ambient

    def view_dependent(self, rows: dict, pixels: torch.Tensor | None = None) -> torch.Tensor:
        """``(N, 3)`` or ``(B, 3, H, W)``: the Blinn-Phong highlight toward ``rows["eye"]``."""
        s = self.settings
        normal, position, eye = self._get(rows, "normal"), self._get(rows, "position"), self._get(rows, "eye")
        v = view_directions(position, eye)
        return blinn_phong_specular(normal, v, s.light_dir, s.shininess, s.light_intensity, s.specular)

    def __call__(self, rows: dict, pixels: torch.Tensor | None = None) -> torch.Tensor:
        return self.view_independent(rows, pixels) + self.view_dependent(rows, pixels)

    def image(self, gbuffer: GBuffer, camera: Camera | None = None, part: str = "full") -> torch.Tensor:
        """Shade a whole G-buffer: ``(B, 3, H, W)`` linear RGB, 0 at background.

        Args:
            gbuffer: with ``hit`` and the :attr:`layers` (``position`` only for the view-dependent part).
            camera: gives the eye (:attr:`Camera.position`, batch ``B`` or 1); needed unless
                ``part == "view_independent"``.
            part: ``"full"``, ``"view_independent"`` or ``"view_dependent"``.
        """
        if not isinstance(gbuffer, GBuffer):
            raise SettingsError(f"gbuffer: expected a tctorch.GBuffer, got {type(gbuffer).__name__}")
        parts = ("full", "view_independent", "view_dependent")
        if part not in parts:
            raise SettingsError(f"part: expected one of {parts}, got {part!r}")
        rows = gbuffer.layers()
        if part != "view_independent":
            if not isinstance(camera, Camera):
                raise SettingsError("camera: expected a tctorch.Camera for the view-dependent part, "
                                    f"got {type(camera).__name__}")
            b = len(gbuffer)
            if len(camera) not in (1, b):
                raise ShapeError(f"camera: expected 1 or {b} cameras, got {len(camera)}")
            ref = self._get(rows, "position")
            rows["eye"] = camera.position.to(device=ref.device, dtype=ref.dtype)[:, :, None, None]
        fn = {"full": self, "view_independent": self.view_independent, "view_dependent": self.view_dependent}[part]
        out = fn(rows)
        return _masked(out, gbuffer.hit)

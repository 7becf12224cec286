"""Cameras: intrinsics, pose, projection matrices, pixel <-> NDC <-> view helpers, jitter.

Also the small geometry helpers on ``(..., 3)`` vectors that cameras and techniques share:
:func:`transform_points`, :func:`transform_vectors`, :func:`orthonormal_basis` (tangent frames).

Conventions (docs/ARCHITECTURE.md):

* View space is OpenCV's: x right, y down, z forward; depth is view-space z (positive, linear).
* Pixel ``(row i, column j)`` has its centre at ``x = j + 0.5, y = i + 0.5``.
* NDC is ``x_ndc = 2 x / W - 1``, ``y_ndc = 2 y / H - 1``: -1 at the left/top image edge, +1 at
  the right/bottom edge. It is exactly the coordinate ``grid_sample(..., align_corners=False)``
  expects, so :func:`pixel_to_ndc` is the one helper that talks to ``grid_sample``.
  ``z_ndc`` runs from 0 at ``near`` to 1 at ``far``.
* Matrices are ``a_from_b`` and act on column vectors; they are built and kept in float64.
  Points are cast to the caller's dtype only after the float64 products, and relative transforms
  between two cameras (:meth:`Camera.view_from_view`) are formed in float64 so that a scene far
  from the origin keeps its precision.
* Jitter is a per-camera sub-pixel offset in pixels, ``(B, 2)`` in ``[-0.5, 0.5)``: the ray of
  pixel centre ``p`` passes through ``p + jitter``. It is part of the camera, never of motion.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch

from .checks import check_float, check_int, check_range, check_same_device, check_shape
from .errors import NonFiniteError, SettingsError, ShapeError

__all__ = [
    "DEFAULT_NEAR", "DEFAULT_FAR", "LOOK_AT_PARALLEL_EPS", "RIGID_RTOL", "RIGID_ATOL", "pixel_grid", "pixel_to_ndc",
    "ndc_to_pixel", "halton", "halton_jitter", "thin_lens_offsets", "look_at", "rigid_inverse", "transform_points",
    "transform_vectors", "orthonormal_basis", "Camera", "view_from_world_from", "view_from_world_to",
    "from_pytorch3d_rt", "to_pytorch3d_rt", "opengl_clip_from_view",
]

DEFAULT_NEAR = 1e-2  # near plane for clip-space depth only; ray casting itself has no near plane
DEFAULT_FAR = 1e4  # far plane for clip-space depth only
LOOK_AT_PARALLEL_EPS = 1e-9  # |forward x up| below this means up is parallel to the view direction
RIGID_RTOL = 1e-9  # R^T R within this of s^2 I (relative) counts as a scaled rotation in rigid_inverse
RIGID_ATOL = 1e-12  # absolute slack of that test, times max(s^2, 1)

# View-space axis flips between OpenCV (x right, y down, z forward) and other conventions.
_CV_FROM = {
    "opencv": (1.0, 1.0, 1.0),
    "opengl": (1.0, -1.0, -1.0),  # x right, y up, z backward (camera looks down -z)
    "blender": (1.0, -1.0, -1.0),  # Blender cameras are OpenGL-like
    "pytorch3d": (-1.0, -1.0, 1.0),  # x left, y up, z forward
}


def _f64(x, device=None) -> torch.Tensor:
    return torch.as_tensor(x, dtype=torch.float64, device=device)


def _size(v, name: str) -> int:
    """A positive image size: ints and integer-like objects (numpy ints), not floats or bools."""
    if isinstance(v, bool) or not hasattr(v, "__index__"):
        raise SettingsError(f"Camera.{name}: expected a positive int, got {v!r}")
    return int(v.__index__())


def _batched(x, tail: tuple[int, ...], name: str, device=None) -> torch.Tensor:
    """``x`` as float64 ``(B, *tail)``; a single ``tail``-shaped item gets a batch dim of 1."""
    t = _f64(x, device)
    if t.dim() == len(tail):
        t = t[None]
    check_shape(t, ["B", *tail], name)
    return t


def _expand_batch(t: torch.Tensor, b: int, name: str) -> torch.Tensor:
    """Broadcast a batch of 1 to ``b`` (copied); any other batch size must already be ``b``."""
    if t.shape[0] not in (1, b):
        raise ShapeError(f"{name}: expected a batch of 1 or {b}, got {tuple(t.shape)}")
    return t.expand(b, *t.shape[1:]).clone()


def pixel_grid(height: int, width: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """Pixel-centre coordinates, ``(H, W, 2)`` as ``(x, y)`` in pixels: ``(j + 0.5, i + 0.5)``.

    >>> pixel_grid(2, 3)[1, 2].tolist()
    [2.5, 1.5]
    """
    ys = torch.arange(height, dtype=dtype, device=device) + 0.5
    xs = torch.arange(width, dtype=dtype, device=device) + 0.5
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack((gx, gy), dim=-1)


def pixel_to_ndc(xy: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates ``(..., 2)`` (x, y) to NDC / ``grid_sample`` coordinates (align_corners=False).

    >>> pixel_to_ndc(torch.tensor([[0.0, 0.0], [4.0, 2.0]]), 2, 4).tolist()
    [[-1.0, -1.0], [1.0, 1.0]]
    """
    scale = xy.new_tensor([2.0 / width, 2.0 / height])
    return xy * scale - 1.0


def ndc_to_pixel(ndc: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Inverse of :func:`pixel_to_ndc`: ``(..., 2)`` NDC to pixel coordinates."""
    scale = ndc.new_tensor([width / 2.0, height / 2.0])
    return (ndc + 1.0) * scale


def halton(index: int, base: int) -> float:
    """The ``index``-th element (1-based works best) of the van der Corput sequence in ``base``."""
    if int(base) < 2:
        raise SettingsError(f"halton: expected base >= 2, got {base}")
    if int(index) < 0:
        raise SettingsError(f"halton: expected index >= 0, got {index}")
    f, r, i = 1.0, 0.0, int(index)
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def halton_jitter(frame: int, phases: int = 8) -> tuple[float, float]:
    """Halton(2,3) sub-pixel jitter in pixels, in ``[-0.5, 0.5)``, cycling every ``phases`` frames.

    Index ``frame % phases + 1`` skips the all-zero first point, as FSR 2 and UE4 do.

    >>> halton_jitter(0)
    (0.0, -0.16666666666666669)
    """
    if phases < 1:
        raise SettingsError(f"phases: expected >= 1, got {phases}")
    k = frame % phases + 1
    return (halton(k, 2) - 0.5, halton(k, 3) - 0.5)


def thin_lens_offsets(n: int, aperture_radius: float) -> torch.Tensor:
    """``(n, 2)`` float64 points on a lens disc of ``aperture_radius`` world units (view x, y).

    A Vogel (golden-angle) spiral: point ``k`` at radius ``R sqrt((k + 0.5) / n)`` and angle
    ``k * 137.5 deg``, evenly spread over the disc for every ``n`` (no stratification grid to
    round to). Radius 0 gives ``n`` copies of the lens centre. Use with
    :meth:`Camera.with_lens_offset`.

    >>> thin_lens_offsets(9, 0.1).shape
    torch.Size([9, 2])
    """
    check_int(n, "n (aperture samples)", 1)
    if not float(aperture_radius) >= 0.0 or math.isinf(float(aperture_radius)):
        raise SettingsError(f"aperture_radius: expected a finite number >= 0, got {aperture_radius}")
    k = torch.arange(n, dtype=torch.float64)
    r = float(aperture_radius) * torch.sqrt((k + 0.5) / n)
    a = k * (math.pi * (3.0 - math.sqrt(5.0)))  # the golden angle
    return torch.stack((r * torch.cos(a), r * torch.sin(a)), dim=-1)


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> torch.Tensor:
    """``view_from_world`` ``(4, 4)`` float64 for a camera at ``eye`` looking at ``target``.

    ``up`` is the world direction that appears upward in the image (so view-space -y). The
    default suits a y-up world (trimesh, OpenGL).
    """
    eye, target, up = _f64(eye), _f64(target), _f64(up)
    fwd = target - eye
    n = torch.linalg.norm(fwd)
    if not n > 0:
        raise SettingsError(f"look_at: eye and target coincide ({eye.tolist()})")
    fwd = fwd / n
    right = torch.linalg.cross(fwd, up)
    rn = torch.linalg.norm(right)
    if not rn > LOOK_AT_PARALLEL_EPS:
        raise SettingsError(f"look_at: up {up.tolist()} is parallel to the view direction {fwd.tolist()}")
    right = right / rn
    down = torch.linalg.cross(fwd, right)
    m = torch.eye(4, dtype=torch.float64)
    m[0, :3], m[1, :3], m[2, :3] = right, down, fwd
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def rigid_inverse(m: torch.Tensor) -> torch.Tensor:
    """Inverse of ``(..., 4, 4)`` rigid (rotation, possibly uniformly scaled, + translation) matrices.

    Exact for orthonormal rotations; falls back to a general inverse when the linear part is not
    a scaled rotation or the last row is not ``(0, 0, 0, 1)``, so it is always correct, and exact
    where it matters.
    """
    if m.numel() == 0:
        return m.clone()
    r = m[..., :3, :3]
    rtr = r.transpose(-1, -2) @ r
    s2 = rtr.diagonal(dim1=-2, dim2=-1).mean(-1, keepdim=True)[..., None]
    eye = torch.eye(3, dtype=m.dtype, device=m.device)
    affine = bool((m[..., 3, :3] == 0).all()) and bool((m[..., 3, 3] == 1).all())
    atol = RIGID_ATOL * float(s2.abs().max().clamp_min(1))
    if not affine or not torch.allclose(rtr, s2 * eye, rtol=RIGID_RTOL, atol=atol):
        return torch.linalg.inv(m)
    rinv = r.transpose(-1, -2) / s2
    out = torch.zeros_like(m)
    out[..., :3, :3] = rinv
    out[..., :3, 3] = -(rinv @ m[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def transform_points(a_from_b: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply ``(B, 4, 4)`` (or ``(4, 4)``) affine matrices to points ``(B, ..., 3)`` (or ``(..., 3)``).

    The matrix is cast to the points' dtype; for precision far from the origin pass float64
    points, or form a relative matrix in float64 first (:meth:`Camera.view_from_view`).
    """
    m = a_from_b.to(points.dtype)
    if m.dim() == 2:
        return points @ m[:3, :3].T + m[:3, 3]
    b = m.shape[0]
    shape = points.shape
    p = points.reshape(b, -1, 3)
    return (p @ m[:, :3, :3].transpose(1, 2) + m[:, None, :3, 3]).reshape(shape)


def transform_vectors(a_from_b: torch.Tensor, vectors: torch.Tensor) -> torch.Tensor:
    """Like :func:`transform_points` without the translation (directions, not normals)."""
    m = a_from_b.to(vectors.dtype)
    if m.dim() == 2:
        return vectors @ m[:3, :3].T
    b = m.shape[0]
    return (vectors.reshape(b, -1, 3) @ m[:, :3, :3].transpose(1, 2)).reshape(vectors.shape)



def orthonormal_basis(n: torch.Tensor, dim: int = -1) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit tangents ``(t1, t2)`` completing unit vectors ``n`` to right-handed frames.

    Duff et al. 2017, "Building an orthonormal basis, revisited" (JCGT 6(1)): branch-free (the
    sign of ``n_z`` picks one of two charts), no singularity, exact at ``n = (0, 0, +-1)``; the
    frame is smooth in ``n`` except where ``n_z`` changes sign (the charts' seam, where it jumps).
    ``(t1, t2, n)`` are the columns of a rotation whose third axis is ``n``: ``t1 x t2 = n``, so
    a local direction ``(x, y, z)`` about +z maps to ``x t1 + y t2 + z n`` (hemisphere sampling).

    Args:
        n: ``(..., 3)`` float (any batch shape, float16 to float64, any device): unit vectors in
            any space (normals, world or view), unitless. Not normalised here: a non-unit ``n``
            gives a non-orthonormal frame; the zero vector (a background normal) gives the finite
            ``t1 = (1, 0, 0), t2 = (0, 1, 0)``.
        dim: the dimension of ``n`` that holds the 3 components (``-1``: ``(..., 3)``; ``0``:
            channel first, ``(3, ...)``); the results hold theirs in the same one.
    Returns:
        ``(t1, t2)``, each shaped as ``n`` (contiguous), in ``n``'s dtype, device and space.

    >>> t1, t2 = orthonormal_basis(torch.tensor([[0.0, 0.0, -1.0]]))
    >>> t1.shape, torch.linalg.cross(t1, t2).tolist()
    (torch.Size([1, 3]), [[0.0, 0.0, -1.0]])
    """
    check_float(n, "n")
    check_int(dim, "dim", -n.dim() if n.dim() else -1, max(n.dim() - 1, 0))
    if n.dim() < 1 or n.shape[dim] != 3:
        want = "(..., 3)" if dim == -1 else f"3 components in dimension {dim}"
        raise ShapeError(f"n: expected shape {want}, got {tuple(n.shape)}")
    x, y, z = n.unbind(dim)
    sign = torch.where(z >= 0, torch.ones_like(z), -torch.ones_like(z))
    a = -1.0 / (sign + z)
    b = x * y * a
    t1 = torch.stack((1.0 + sign * x * x * a, sign * b, -sign * x), dim=dim)
    t2 = torch.stack((b, sign + y * y * a, -y), dim=dim)
    return t1, t2

@dataclass(frozen=True)
class Camera:
    """A batch of ``B`` pinhole or orthographic cameras sharing one image size.

    Fields:
        intrinsics: ``(B, 3, 3)`` float64, pixels. ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``; for
            an orthographic camera ``fx, fy`` are pixels per world unit.
        view_from_world: ``(B, 4, 4)`` float64, the world-to-view rigid transform.
        width, height: image size in pixels.
        jitter: ``(B, 2)`` float64, pixels, the sub-pixel offset of every ray this frame.
        orthographic: parallel projection if True.
        near, far: clip-space depth range (only :meth:`clip_from_view` uses it).
    """

    intrinsics: torch.Tensor
    view_from_world: torch.Tensor
    width: int
    height: int
    jitter: torch.Tensor
    orthographic: bool = False
    near: float = DEFAULT_NEAR
    far: float = DEFAULT_FAR

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if check_int(v, f"Camera.{name}") <= 0:
                raise SettingsError(f"Camera.{name}: expected a positive int, got {v!r}")
        check_same_device(("intrinsics", self.intrinsics), ("view_from_world", self.view_from_world),
                          ("jitter", self.jitter))
        d = check_shape(self.intrinsics, ["B", 3, 3], "intrinsics")
        check_shape(self.view_from_world, ["B", 4, 4], "view_from_world", d)
        check_shape(self.jitter, ["B", 2], "jitter", d)
        for name in ("intrinsics", "view_from_world", "jitter"):
            t = getattr(self, name)
            check_float(t, name)
            if t.dtype != torch.float64:
                object.__setattr__(self, name, t.to(torch.float64))
            # a NaN / Inf pose, focal length or jitter would reach every projection of every technique
            if t.device.type != "meta" and not bool(torch.isfinite(t).all()):
                raise NonFiniteError(f"Camera.{name}: expected finite values, got {t.tolist()}")
        if not (0 < self.near < self.far):
            raise SettingsError(f"Camera: expected 0 < near < far, got near={self.near}, far={self.far}")

    # ----------------------------------------------------------------------------------- builders
    @staticmethod
    def from_fov(fov_y_degrees: float, width: int, height: int, view_from_world=None,
                 jitter=None, **kw) -> Camera:
        """A perspective camera from a vertical field of view (degrees), square pixels, centred."""
        if not (0.0 < float(fov_y_degrees) < 180.0):
            raise SettingsError(f"fov_y_degrees: expected in (0, 180), got {fov_y_degrees}")
        f = 0.5 * height / math.tan(math.radians(fov_y_degrees) / 2.0)
        k = [[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]]
        return Camera.from_matrices(k, view_from_world, width, height, jitter=jitter, **kw)

    @staticmethod
    def from_matrices(intrinsics, view_from_world, width: int, height: int, jitter=None,
                      **kw) -> Camera:
        """A camera from a ``(3, 3)``/``(B, 3, 3)`` K and a ``(4, 4)``/``(B, 4, 4)`` pose (default identity)."""
        k = _batched(intrinsics, (3, 3), "intrinsics")
        if view_from_world is None:
            view_from_world = torch.eye(4, dtype=torch.float64, device=k.device)
        v = _batched(view_from_world, (4, 4), "view_from_world", k.device)
        b = max(k.shape[0], v.shape[0])
        k, v = _expand_batch(k, b, "intrinsics"), _expand_batch(v, b, "view_from_world")
        if jitter is None:
            j = torch.zeros(b, 2, dtype=torch.float64, device=k.device)
        else:
            j = _expand_batch(_batched(jitter, (2,), "jitter", k.device), b, "jitter")
        return Camera(k, v, _size(width, "width"), _size(height, "height"), j, **kw)

    @staticmethod
    def orthographic_from_extent(extent_y: float, width: int, height: int, view_from_world=None,
                                 **kw) -> Camera:
        """An orthographic camera whose image spans ``extent_y`` world units vertically."""
        if not extent_y > 0:
            raise SettingsError(f"extent_y: expected > 0, got {extent_y}")
        f = height / float(extent_y)
        k = [[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]]
        return Camera.from_matrices(k, view_from_world, width, height, orthographic=True, **kw)

    @staticmethod
    def stack(cameras: Sequence[Camera]) -> Camera:
        """Concatenate cameras of one image size, projection kind and depth range along the batch."""
        if len(cameras) == 0:
            raise ShapeError("Camera.stack: expected at least one camera, got none")
        c0 = cameras[0]
        key = lambda c: (c.width, c.height, c.orthographic, c.near, c.far)  # noqa: E731
        for c in cameras[1:]:
            if key(c) != key(c0):
                raise ShapeError(f"Camera.stack: cameras differ in (width, height, orthographic, near, far): "
                                 f"{key(c0)} vs {key(c)}")
        return replace(
            c0,
            intrinsics=torch.cat([c.intrinsics for c in cameras]),
            view_from_world=torch.cat([c.view_from_world for c in cameras]),
            jitter=torch.cat([c.jitter for c in cameras]),
        )

    def __getitem__(self, index) -> Camera:
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return replace(self, intrinsics=self.intrinsics[index],
                       view_from_world=self.view_from_world[index], jitter=self.jitter[index])

    def __len__(self) -> int:
        return self.intrinsics.shape[0]

    def with_pose(self, view_from_world) -> Camera:
        """The same cameras with a new ``(4, 4)`` or ``(B, 4, 4)`` ``view_from_world``."""
        v = _batched(view_from_world, (4, 4), "view_from_world", self.device)
        return replace(self, view_from_world=_expand_batch(v, len(self), "view_from_world"))

    def with_jitter(self, jitter) -> Camera:
        """The same cameras with a new ``(2,)`` or ``(B, 2)`` jitter in pixels."""
        j = _batched(jitter, (2,), "jitter", self.device)
        return replace(self, jitter=_expand_batch(j, len(self), "jitter"))

    def with_lens_offset(self, offset, focus_distance: float) -> Camera:
        """The pinhole camera of one thin-lens aperture sample: moved on the lens, image sheared.

        The eye moves by ``offset`` along this camera's view x, y (world units); the principal
        point shifts so that points at depth ``focus_distance`` keep their pixel, as in the
        accumulation-buffer depth of field (Haeberli & Akeley 1990). ``focus_distance = inf``
        shears nothing: a parallel translation (a stereo eye).

        Args:
            offset: ``(2,)`` or ``(B', 2)`` float, world units, view x (right) and y (down);
                ``B'`` and this batch broadcast (one of them 1, or equal).
            focus_distance: view-space depth in focus, world units, ``> 0`` (``inf`` allowed).
        Returns:
            a perspective :class:`Camera` with the broadcast batch size, same jitter.
        """
        if self.orthographic:
            raise SettingsError("with_lens_offset: an orthographic camera has no lens (no depth of field)")
        f = check_range(focus_distance, "focus_distance", lo=0.0, lo_open=True)
        o = _f64(offset, self.device).reshape(-1, 2)
        b = max(len(self), o.shape[0])
        if {len(self), o.shape[0]} - {1, b}:
            raise ShapeError(f"with_lens_offset: offset rows {o.shape[0]} do not broadcast with {len(self)} cameras")
        o = o.expand(b, 2)
        k = self.intrinsics.expand(b, 3, 3).clone()
        shear = 0.0 if math.isinf(f) else 1.0 / f
        k[:, 0, 2] += (k[:, 0, 0] * o[:, 0] + k[:, 0, 1] * o[:, 1]) * shear
        k[:, 1, 2] += k[:, 1, 1] * o[:, 1] * shear
        v = self.view_from_world.expand(b, 4, 4).clone()
        v[:, 0, 3] -= o[:, 0]
        v[:, 1, 3] -= o[:, 1]
        return replace(self, intrinsics=k, view_from_world=v, jitter=self.jitter.expand(b, 2).clone())

    def to(self, device) -> Camera:
        return replace(self, intrinsics=self.intrinsics.to(device),
                       view_from_world=self.view_from_world.to(device), jitter=self.jitter.to(device))

    # ---------------------------------------------------------------------------------- matrices
    @property
    def device(self) -> torch.device:
        return self.intrinsics.device

    @property
    def world_from_view(self) -> torch.Tensor:
        """``(B, 4, 4)`` float64, the camera-to-world transform."""
        return rigid_inverse(self.view_from_world)

    @property
    def position(self) -> torch.Tensor:
        """``(B, 3)`` float64 world-space centre of projection (meaningless for orthographic)."""
        return self.world_from_view[:, :3, 3]

    def clip_from_view(self, jittered: bool = False) -> torch.Tensor:
        """``(B, 4, 4)`` float64 projection to clip space; NDC = clip.xyz / clip.w as the module doc says.

        Perspective: ``w = z``; orthographic: ``w = 1``. With ``jittered`` the sub-pixel jitter
        is included: it is the matrix a rasteriser would use to render this frame, so the image
        moves by ``-jitter`` and the point on the jittered ray of pixel centre ``p`` (whose
        unjittered image is ``p + jitter``) lands on ``p``.
        """
        k = self.intrinsics
        b = k.shape[0]
        sx, sy = 2.0 / self.width, 2.0 / self.height
        n, f = self.near, self.far
        m = torch.zeros(b, 4, 4, dtype=torch.float64, device=self.device)
        m[:, 0, 0] = sx * k[:, 0, 0]
        m[:, 0, 1] = sx * k[:, 0, 1]
        m[:, 1, 1] = sy * k[:, 1, 1]
        cx = sx * (k[:, 0, 2] - (self.jitter[:, 0] if jittered else 0.0)) - 1.0
        cy = sy * (k[:, 1, 2] - (self.jitter[:, 1] if jittered else 0.0)) - 1.0
        if self.orthographic:
            m[:, 0, 3], m[:, 1, 3] = cx, cy
            m[:, 2, 2], m[:, 2, 3] = 1.0 / (f - n), -n / (f - n)
            m[:, 3, 3] = 1.0
        else:
            m[:, 0, 2], m[:, 1, 2] = cx, cy
            m[:, 2, 2], m[:, 2, 3] = f / (f - n), -f * n / (f - n)
            m[:, 3, 2] = 1.0
        return m

    def clip_from_world(self, jittered: bool = False) -> torch.Tensor:
        """``(B, 4, 4)`` float64 ``clip_from_view @ view_from_world``."""
        return self.clip_from_view(jittered) @ self.view_from_world

    def view_from_view(self, other: Camera) -> torch.Tensor:
        """``(B, 4, 4)`` float64 transform from ``other``'s view space into this camera's view space.

        Formed in float64 from the two poses, so its translation is small when the cameras are
        close even if both are 1e5 units from the origin.
        """
        return self.view_from_world @ other.world_from_view

    # ------------------------------------------------------------------ pixel <-> view geometry
    def pixel_to_view(self, xy: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """Back-project pixel coordinates to view-space points.

        Args:
            xy: ``(B, ..., 2)`` float, pixels (x, y), the positions on the image plane.
            depth: ``(B, ...)`` float, view-space z in world units (``+inf`` stays ``+inf``-free
                only where the caller masks it; NaN never comes from a finite input).
        Returns:
            ``(B, ..., 3)`` view-space points, dtype of ``xy``.
        """
        k = self.intrinsics.to(xy.dtype)
        b = k.shape[0]
        shp = [b] + [1] * (xy.dim() - 2)
        fx, fy = k[:, 0, 0].view(shp), k[:, 1, 1].view(shp)
        cx, cy, s = k[:, 0, 2].view(shp), k[:, 1, 2].view(shp), k[:, 0, 1].view(shp)
        yv = (xy[..., 1] - cy) / fy
        xv = (xy[..., 0] - cx - s * yv) / fx
        if self.orthographic:
            return torch.stack((xv, yv, depth), dim=-1)
        return torch.stack((xv * depth, yv * depth, depth), dim=-1)

    def view_to_pixel(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project view-space points ``(B, ..., 3)`` to pixels ``(B, ..., 2)`` and depth ``(B, ...)``.

        Points at or behind the eye (z <= 0) of a perspective camera give non-finite or mirrored
        pixels; callers test ``depth > 0``.
        """
        k = self.intrinsics.to(points.dtype)
        b = k.shape[0]
        shp = [b] + [1] * (points.dim() - 2)
        fx, fy = k[:, 0, 0].view(shp), k[:, 1, 1].view(shp)
        cx, cy, s = k[:, 0, 2].view(shp), k[:, 1, 2].view(shp), k[:, 0, 1].view(shp)
        z = points[..., 2]
        if self.orthographic:
            u, v = points[..., 0], points[..., 1]
        else:
            u, v = points[..., 0] / z, points[..., 1] / z
        return torch.stack((fx * u + s * v + cx, fy * v + cy), dim=-1), z

    def world_to_pixel(self, points_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Project world points ``(B, ..., 3)`` to pixels and depth (see :meth:`view_to_pixel`)."""
        return self.view_to_pixel(transform_points(self.view_from_world, points_world))

    def ray_directions_view(self, jittered: bool = True, dtype=torch.float32) -> torch.Tensor:
        """``(B, H, W, 3)`` view-space ray directions through pixel centres (+ jitter), with ``z = 1``.

        Scaling by depth gives the view-space point, so ``distance = depth * |dir|``. For an
        orthographic camera every direction is ``(0, 0, 1)``.
        """
        b = len(self)
        g = pixel_grid(self.height, self.width, torch.float64, self.device).expand(b, -1, -1, -1)
        if jittered:
            g = g + self.jitter[:, None, None, :]
        if self.orthographic:
            d = torch.zeros(b, self.height, self.width, 3, dtype=torch.float64, device=self.device)
            d[..., 2] = 1.0
            return d.to(dtype)
        return self.pixel_to_view(g, torch.ones(g.shape[:-1], dtype=torch.float64, device=self.device)).to(dtype)

    def rays_world(self, jittered: bool = True, dtype=torch.float32, origin_offset=None):
        """World-space rays of every pixel: origins and unit directions, each ``(B, H, W, 3)``.

        ``origin_offset`` (``(3,)`` world units) is subtracted from the origins, so that a caller
        tracing camera-relative geometry keeps float32 precision far from the origin.
        """
        b = len(self)
        g = pixel_grid(self.height, self.width, torch.float64, self.device).expand(b, -1, -1, -1)
        if jittered:
            g = g + self.jitter[:, None, None, :]
        w = self.world_from_view
        ones = torch.ones(g.shape[:-1], dtype=torch.float64, device=self.device)
        if self.orthographic:
            o_view = self.pixel_to_view(g, torch.zeros_like(ones))
            d_view = torch.zeros_like(o_view)
            d_view[..., 2] = 1.0
        else:
            o_view = torch.zeros(g.shape[:-1] + (3,), dtype=torch.float64, device=self.device)
            d_view = self.pixel_to_view(g, ones)
        o = transform_points(w, o_view)
        if origin_offset is not None:
            o = o - _f64(origin_offset, self.device)
        d = transform_vectors(w, d_view)
        d = d / torch.linalg.norm(d, dim=-1, keepdim=True)
        return o.to(dtype), d.to(dtype)


# ------------------------------------------------------------------ converters to other conventions
def _flip(convention: str, like: torch.Tensor) -> torch.Tensor:
    try:
        s = _CV_FROM[convention]
    except KeyError:
        raise SettingsError(f"unknown convention {convention!r}; known: {sorted(_CV_FROM)}") from None
    return torch.diag(torch.tensor(s + (1.0,), dtype=like.dtype, device=like.device))


def view_from_world_from(matrix: torch.Tensor, convention: str) -> torch.Tensor:
    """OpenCV ``view_from_world`` from another convention's world-to-camera matrix ``(..., 4, 4)``.

    ``convention``: ``"opengl"``, ``"blender"`` (both: camera looks down -z, y up) or
    ``"pytorch3d"`` (x left, y up, z forward; pass the column-vector matrix, see
    :func:`from_pytorch3d_rt` for PyTorch3D's ``R, T``). Blender's ``camera.matrix_world`` is the
    inverse of what this takes: invert it first.
    """
    m = _f64(matrix)
    check_shape(m, ["*"] * (m.dim() - 2) + [4, 4], "matrix")
    return _flip(convention, m) @ m


def view_from_world_to(view_from_world: torch.Tensor, convention: str) -> torch.Tensor:
    """The inverse of :func:`view_from_world_from`: OpenCV pose to ``convention``'s matrix."""
    m = _f64(view_from_world)
    check_shape(m, ["*"] * (m.dim() - 2) + [4, 4], "view_from_world")
    return _flip(convention, m) @ m  # each flip is its own inverse


def from_pytorch3d_rt(r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """OpenCV ``view_from_world`` ``(..., 4, 4)`` from PyTorch3D's row-vector ``R (..., 3, 3)``, ``T (..., 3)``.

    PyTorch3D maps ``X_view = X_world @ R + T`` in its x-left, y-up, z-forward view space.
    """
    r, t = _f64(r), _f64(t)
    check_shape(r, ["*"] * (r.dim() - 2) + [3, 3], "R")
    check_shape(t, list(r.shape[:-2]) + [3], "T")
    m = torch.zeros(r.shape[:-2] + (4, 4), dtype=torch.float64, device=r.device)
    m[..., :3, :3] = r.transpose(-1, -2)
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return view_from_world_from(m, "pytorch3d")


def to_pytorch3d_rt(view_from_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """PyTorch3D ``(R, T)`` from an OpenCV ``view_from_world`` (inverse of :func:`from_pytorch3d_rt`)."""
    m = view_from_world_to(view_from_world, "pytorch3d")
    return m[..., :3, :3].transpose(-1, -2).contiguous(), m[..., :3, 3].contiguous()


def opengl_clip_from_view(camera: Camera) -> torch.Tensor:
    """``(B, 4, 4)`` OpenGL projection (NDC in [-1, 1]^3, y up) for ``camera``'s intrinsics.

    Use with ``view_from_world_to(camera.view_from_world, "opengl")``; the pair maps a world
    point to the same pixel as ``camera`` does.
    """
    k = camera.intrinsics
    w, h, n, f = camera.width, camera.height, camera.near, camera.far
    m = torch.zeros(len(camera), 4, 4, dtype=torch.float64, device=camera.device)
    # GL y = -OpenCV y, so the skew term k[0, 1] (pixels per unit of view y) changes sign
    m[:, 0, 1] = -2 * k[:, 0, 1] / w
    if camera.orthographic:
        m[:, 0, 0] = 2 * k[:, 0, 0] / w
        m[:, 0, 3] = 2 * k[:, 0, 2] / w - 1
        m[:, 1, 1] = 2 * k[:, 1, 1] / h
        m[:, 1, 3] = 1 - 2 * k[:, 1, 2] / h
        m[:, 2, 2] = -2 / (f - n)
        m[:, 2, 3] = -(f + n) / (f - n)
        m[:, 3, 3] = 1
    else:
        m[:, 0, 0] = 2 * k[:, 0, 0] / w
        m[:, 0, 2] = 1 - 2 * k[:, 0, 2] / w
        m[:, 1, 1] = 2 * k[:, 1, 1] / h
        m[:, 1, 2] = 2 * k[:, 1, 2] / h - 1
        m[:, 2, 2] = -(f + n) / (f - n)
        m[:, 2, 3] = -2 * f * n / (f - n)
        m[:, 3, 2] = -1
    return m

"""The sequence file: one safetensors file per rendered sequence of ``T`` frames.

:func:`write_sequence` renders frames of a built-in scene with
:func:`data_gen.raycast.render_sequence` and stores every G-buffer layer and camera matrix
stacked over the frames; :func:`read_sequence` loads it back and checks it. Any safetensors
reader (Python, Rust, numpy, JAX) opens the file; :data:`KEYS` lists its content:

=====================  ==================  =======  ===================================  ==========
key                    shape               dtype    meaning (space, units)               background
=====================  ==================  =======  ===================================  ==========
``depth``              ``(T, 1, H, W)``    float32  view-space z, world units            ``+inf``
``normal``             ``(T, 3, H, W)``    float32  world unit shading normal (to eye)   ``0``
``position``           ``(T, 3, H, W)``    float32  world-space point, world units       ``0``
``albedo``             ``(T, 3, H, W)``    float32  linear RGB reflectance in [0, 1]     ``0``
``object_id``          ``(T, 1, H, W)``    int32    index into the scene's objects       ``-1``
``object_coordinates`` ``(T, 3, H, W)``    float32  point in its object's rest frame     ``0``
``hit``                ``(T, 1, H, W)``    bool     a primary ray hit geometry           ``False``
``motion``             ``(T, 2, H, W)``    float32  backward motion, pixels              ``0``
``motion_forward``     ``(T, 2, H, W)``    float32  forward motion, pixels               ``0``
``prev_depth``         ``(T, 1, H, W)``    float32  view z at the previous frame         ``+inf``
``view_from_world``    ``(T, 4, 4)``       float64  world -> OpenCV view, rigid          --
``clip_from_world``    ``(T, 4, 4)``       float64  world -> clip, WITHOUT jitter        --
``intrinsics``         ``(T, 3, 3)``       float64  K in pixels                          --
``jitter``             ``(T, 2)``          float64  sub-pixel ray offset, pixels         --
``time``               ``(T,)``            float64  scene time of each frame, seconds    --
=====================  ==================  =======  ===================================  ==========

``hit`` is stored as safetensors ``BOOL`` (one byte per pixel), the dtype of
:attr:`tctorch.GBuffer.hit`, so a reader needs no conversion. Conventions (docs/ARCHITECTURE.md, repeated in
the file's metadata under ``conventions``): pixel ``(i, j)`` has its centre at
``(j + 0.5, i + 0.5)``; view space is OpenCV's (x right, y down, z forward); depth is view z;
``motion`` is BACKWARD: the point seen at pixel centre ``p`` in frame ``t`` was at
``p + motion`` in frame ``t - 1``; ``motion_forward`` points to frame ``t + 1``; jitter is never
in motion (frame ``t`` was rendered with rays through ``p + jitter[t]``, and the jittered
projection is ``clip_from_world`` with ``jitter`` added to its principal point). Frames at both
ends have real motion (the renderer evaluates the scene just outside the sequence).

String metadata (safetensors ``__metadata__``, all values str; JSON where structured):
``format`` (``"tctorch-sequence"``), ``format_version``, ``scene``, ``scene_kwargs`` (JSON),
``seed``, ``frames`` (``T``), ``start`` (first frame index), ``width``, ``height``, ``size``
(``"WxH"``), ``fps``, ``times`` (JSON list, seconds), ``jitter`` (``"true"``/``"false"``),
``tctorch_version``, ``conventions``, ``layers`` (JSON: key -> shape, dtype, meaning,
background), ``created_by``.

Writing is crash-safe: the data goes to ``<path>.tmp-<pid>`` in the same folder and is renamed
onto ``path`` (``os.replace``) only when complete, so ``path`` is either absent, the previous
file, or the new complete file. Memory: the ``(T, ...)`` output arrays are allocated once and
filled frame by frame (one frame of G-buffer layers alive at a time), then written key by key
straight from their memory, with no further copy. The file is written by
:class:`StreamingSafetensorsWriter` (through :func:`save_atomic`), the one safetensors writer,
which the dataset generator (:mod:`data_gen.dataset`) streams frames through.
"""

from __future__ import annotations

import json
import os
import struct
import time as _time
from dataclasses import dataclass, field

import torch
from safetensors import SafetensorError, safe_open

import tctorch
from tctorch.core.checks import check_int
from tctorch.core.errors import SettingsError, TctorchError
from tctorch.utils.data import file_sha256

from .raycast import Renderer, render_sequence
from .scenes import get_scene

FORMAT = "tctorch-sequence"  # metadata "format" of a sequence file
FORMAT_VERSION = 1  # layout version this module writes and reads
TEMP_INFIX = ".tmp-"  # temporary file name: "<final name>.tmp-<pid>"

# key -> (channels or None for a camera key, dtype, meaning, background)
IMAGE_KEYS = {
    "depth": (1, torch.float32, "view-space z, world units", "+inf"),
    "normal": (3, torch.float32, "world-space unit shading normal, facing the camera", "0"),
    "position": (3, torch.float32, "world-space surface point, world units", "0"),
    "albedo": (3, torch.float32, "linear RGB reflectance in [0, 1]", "0"),
    "object_id": (1, torch.int32, "index into the scene's objects", "-1"),
    "object_coordinates": (3, torch.float32, "surface point in its object's rest frame, object units", "0"),
    "hit": (1, torch.bool, "True where a primary ray hit geometry", "False"),
    "motion": (2, torch.float32, "backward motion, pixels: point at p was at p + motion in frame t-1", "0"),
    "motion_forward": (2, torch.float32,
                       "forward motion, pixels: point at p is at p + motion_forward in frame t+1", "0"),
    "prev_depth": (1, torch.float32, "view z of the surface point at frame t-1 in camera t-1", "+inf"),
}
CAMERA_KEYS = {
    "view_from_world": ((4, 4), torch.float64, "world -> OpenCV view space, rigid"),
    "clip_from_world": ((4, 4), torch.float64, "world -> clip space (tctorch.Camera.clip_from_world), no jitter"),
    "intrinsics": ((3, 3), torch.float64, "camera matrix K, pixels"),
    "jitter": ((2,), torch.float64, "sub-pixel offset of every ray of the frame, pixels"),
    "time": ((), torch.float64, "scene time of the frame, seconds"),
}
KEYS = tuple(IMAGE_KEYS) + tuple(CAMERA_KEYS)

CONVENTIONS = (
    "images (T, C, H, W), stacked over the T frames; pixel (i, j) centre at x = j + 0.5, y = i + 0.5; "
    "view space OpenCV (x right, y down, z forward); depth = view-space z (positive, linear, world units); "
    "position and normal in world space (y up), normals unit and facing the camera; "
    "motion = BACKWARD motion in pixels (the point seen at pixel centre p in frame t was at p + motion in "
    "frame t-1), motion_forward = to frame t+1, both jitter-free (jitter stored per frame: rays of frame t "
    "pass through p + jitter[t]); matrices a_from_b float64 acting on column vectors; "
    "background (hit False): depth and prev_depth +inf, object_id -1, every other layer 0, never NaN"
)


class SequenceFileError(TctorchError, ValueError):
    """A sequence file is missing, truncated, corrupt or not a tctorch sequence."""


@dataclass
class SequenceInfo:
    """What :func:`write_sequence` wrote.

    Fields:
        path: the final file.
        frames: ``T``; width, height: image size in pixels.
        bytes: file size.
        render_seconds: per frame, wall seconds of the G-buffer render (ray casting + layers).
        total_seconds: wall seconds of the whole call (scene build, render, write).
        metadata: the file's string metadata.
    """

    path: str
    frames: int
    width: int
    height: int
    bytes: int
    render_seconds: list[float] = field(default_factory=list)
    total_seconds: float = 0.0
    metadata: dict[str, str] = field(default_factory=dict)


def sequence_file_name(scene_name: str, seed: int) -> str:
    """The file name ``tcgen render`` uses: ``<scene>_seed<seed>.safetensors``."""
    return f"{scene_name}_seed{int(seed)}.safetensors"


def _allocate(frames: int, height: int, width: int) -> dict[str, torch.Tensor]:
    out = {}
    for k, (c, dtype, _, _) in IMAGE_KEYS.items():
        out[k] = torch.empty(frames, c, height, width, dtype=dtype)
    for k, (shape, dtype, _) in CAMERA_KEYS.items():
        out[k] = torch.empty((frames,) + shape, dtype=dtype)
    return out


def _layers_doc(frames: int, height: int, width: int) -> str:
    doc = {}
    for k, (c, dtype, meaning, bg) in IMAGE_KEYS.items():
        doc[k] = {"shape": [frames, c, height, width], "dtype": str(dtype).replace("torch.", ""),
                  "meaning": meaning, "background": bg}
    for k, (shape, dtype, meaning) in CAMERA_KEYS.items():
        doc[k] = {"shape": [frames, *shape], "dtype": str(dtype).replace("torch.", ""), "meaning": meaning}
    return json.dumps(doc)


def write_sequence(path, scene_name: str, frames: int, width: int, height: int, seed: int = 0,
                   jitter: bool = True, progress: bool = True, start: int | None = None,
                   threads: int = 2, renderer: Renderer | None = None, **scene_kw) -> SequenceInfo:
    """Render ``frames`` frames of a built-in scene and write them to one sequence file.

    Args:
        path: output file (``.safetensors``); its folder must exist. An existing file is replaced
            atomically, and only once the new one is complete.
        scene_name: one of :data:`data_gen.scenes.SCENE_NAMES`.
        frames: ``T >= 1``.
        width, height: image size in pixels.
        seed: picks the clip of the animation when ``start`` is None (the built-in scenes are
            deterministic; nothing else is random); recorded in the metadata and file name.
        jitter: Halton(2, 3) sub-pixel jitter per frame (``tctorch.halton_jitter``), else none.
        progress: show a tqdm progress bar (one step per frame) on stderr.
        start: index of the first frame (frame ``k`` is at time ``k / fps``); default
            ``seed * frames``, so seeds 0, 1, 2, ... give consecutive, non-overlapping clips.
        threads: ray-casting threads (ignored with ``renderer``).
        renderer: a :class:`~data_gen.raycast.Renderer` of this very scene to reuse (skips the
            scene build); its scene must be ``get_scene(scene_name, **scene_kw)``.
        **scene_kw: keywords of the scene builder (e.g. ``subdivisions`` for ``sculpture``).
    Returns:
        :class:`SequenceInfo`.
    """
    t_start = _time.perf_counter()
    frames = check_int(frames, "frames", 1)
    width = check_int(width, "width", 1)
    height = check_int(height, "height", 1)
    check_int(seed, "seed", 0)
    start = seed * frames if start is None else start
    check_int(start, "start")
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise SettingsError(f"write_sequence: folder {folder!r} does not exist")

    if renderer is None:
        scene = get_scene(scene_name, **scene_kw)
        renderer = Renderer(scene, threads=threads)
    else:
        if not isinstance(renderer, Renderer):
            raise SettingsError(f"renderer: expected a data_gen.raycast.Renderer, got {type(renderer).__name__}")
        scene = renderer.scene
    times = [scene.time(k) for k in range(start, start + frames)]
    out = _allocate(frames, height, width)
    render_seconds: list[float] = []

    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=frames, desc=f"render {scene_name} {width}x{height}", unit="frame", leave=False)
    try:
        it = render_sequence(scene, frames, width, height, jitter=jitter, start=start, renderer=renderer)
        t_prev = _time.perf_counter()
        for t, (_, cam, gb) in enumerate(it):
            render_seconds.append(_time.perf_counter() - t_prev)
            for key in IMAGE_KEYS:
                out[key][t] = getattr(gb, key)[0]
            out["view_from_world"][t] = cam.view_from_world[0]
            out["clip_from_world"][t] = cam.clip_from_world(jittered=False)[0]
            out["intrinsics"][t] = cam.intrinsics[0]
            out["jitter"][t] = cam.jitter[0]
            out["time"][t] = times[t]
            del gb
            if bar is not None:
                bar.update(1)
            t_prev = _time.perf_counter()
    finally:
        if bar is not None:
            bar.close()

    metadata = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "scene": scene_name,
        "scene_kwargs": json.dumps(scene_kw, sort_keys=True, default=str),
        "seed": str(seed),
        "frames": str(frames),
        "start": str(start),
        "width": str(width),
        "height": str(height),
        "size": f"{width}x{height}",
        "fps": repr(float(scene.fps)),
        "times": json.dumps(times),
        "jitter": "true" if jitter else "false",
        "tctorch_version": tctorch.__version__,
        "conventions": CONVENTIONS,
        "layers": _layers_doc(frames, height, width),
        "created_by": "data_gen.export.write_sequence",
    }
    save_atomic(out, path, metadata)
    return SequenceInfo(path=path, frames=frames, width=width, height=height, bytes=os.path.getsize(path),
                        render_seconds=render_seconds, total_seconds=_time.perf_counter() - t_start,
                        metadata=metadata)


def _fsync_dir(folder: str) -> None:
    """Make a rename inside ``folder`` durable (skipped where folders cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_name(path: str) -> str:
    """The temporary file a writer of ``path`` fills first: ``<path>.tmp-<pid>`` (same folder)."""
    return f"{path}{TEMP_INFIX}{os.getpid()}"


def _publish(tmp: str, path: str) -> None:
    """Rename the complete, fsynced ``tmp`` onto ``path`` and make the rename durable."""
    os.replace(tmp, path)
    _fsync_dir(os.path.dirname(os.path.abspath(path)))


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` through :func:`temp_name`, fsync and rename (all or nothing).

    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    path = os.fspath(path)
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


ST_DTYPE_NAMES = {
    torch.float64: "F64", torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16",
    torch.int64: "I64", torch.int32: "I32", torch.int16: "I16", torch.int8: "I8",
    torch.uint8: "U8", torch.bool: "BOOL",
}
HEADER_ALIGN = 8  # safetensors pads its JSON header with spaces to a multiple of 8 bytes


class StreamingSafetensorsWriter:
    """Write a safetensors file atomically, key by key or frame by frame, never holding the file.

    The one safetensors writer of ``data_gen``: :func:`save_atomic` (whole tensors, sequence
    files) and the dataset generator (frame by frame, :mod:`data_gen.dataset`) both use it.

    The layout (every key's dtype and shape) is fixed up front, so the header and every
    tensor's byte range are known before any data: the writer writes the header, then each
    ``write(key, t, frame)`` puts frame ``t`` of ``key`` (stacked over dim 0) at its offset and
    ``write_all(key, tensor)`` a whole key. Bytes go straight from the tensor's memory to the
    file (a copy only for a non-contiguous or non-CPU tensor), so memory is one frame or key. The
    data goes to ``<path>.tmp-<pid>``; :meth:`commit` checks every byte was written, fsyncs
    and renames it to ``path`` and returns ``(sha256, bytes)``. A crash leaves only the
    temporary file (the dataset generator deletes it on its next run); :meth:`abort` removes it.

    The file is a standard safetensors file (``safe_open`` reads it). Keys are laid out by
    decreasing item size, then name, so every tensor is aligned to its item size; the header
    JSON has sorted keys and no whitespace, so equal inputs give byte-identical files (whatever
    the order of ``layout``, ``metadata`` or the writes).

    Args:
        path: final file name.
        layout: ``{key: (dtype, shape)}``; ``shape[0]`` is the frame count of a stacked key.
        metadata: ``{str: str}`` stored in the header's ``__metadata__``.
    """

    def __init__(self, path: str, layout: dict[str, tuple[torch.dtype, tuple[int, ...]]],
                 metadata: dict[str, str] | None = None):
        self.path = os.fspath(path)
        self.tmp = temp_name(self.path)
        for k, (dtype, _) in layout.items():
            if dtype not in ST_DTYPE_NAMES:
                raise TypeError(f"{k}: dtype {dtype} cannot be written (supported: {list(ST_DTYPE_NAMES)})")
        order = sorted(layout, key=lambda k: (-torch.empty((), dtype=layout[k][0]).element_size(), k))
        header: dict[str, object] = {}
        if metadata:
            for k, v in metadata.items():
                if not isinstance(k, str) or not isinstance(v, str):
                    raise TypeError(f"metadata: keys and values must be str, got {k!r}: {type(v).__name__}")
            header["__metadata__"] = dict(sorted(metadata.items()))
        self.layout: dict[str, tuple[torch.dtype, tuple[int, ...], int, int]] = {}
        offset = 0
        for k in order:
            dtype, shape = layout[k]
            shape = tuple(int(s) for s in shape)
            n = torch.empty((), dtype=dtype).element_size()
            for s in shape:
                n *= s
            header[k] = {"dtype": ST_DTYPE_NAMES[dtype], "shape": list(shape),
                         "data_offsets": [offset, offset + n]}
            self.layout[k] = (dtype, shape, offset, n)
            offset += n
        raw = json.dumps(header, sort_keys=True, separators=(",", ":")).encode("utf-8")
        raw += b" " * (-len(raw) % HEADER_ALIGN)
        self.data_start = 8 + len(raw)
        self.size = self.data_start + offset
        self._written = {k: set() for k in self.layout}
        self._f = open(self.tmp, "wb")
        self._f.write(struct.pack("<Q", len(raw)))
        self._f.write(raw)
        self._f.truncate(self.size)

    def _put(self, key: str, start: int, tensor: torch.Tensor) -> None:
        dtype, shape, offset, _ = self.layout[key]
        if tensor.dtype != dtype:
            raise TypeError(f"{key}: expected {dtype}, got {tensor.dtype}")
        data = tensor.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy()
        self._f.seek(self.data_start + offset + start)
        self._f.write(memoryview(data))

    def write(self, key: str, t: int, frame: torch.Tensor) -> None:
        """Write frame ``t`` (``shape[1:]``, the key's dtype) of the stacked key ``key``."""
        if key not in self.layout:
            raise KeyError(f"{key!r} is not in the file layout {sorted(self.layout)}")
        dtype, shape, _, n = self.layout[key]
        if not 0 <= t < shape[0]:
            raise IndexError(f"{key}: frame {t} out of range [0, {shape[0]})")
        if tuple(frame.shape) != shape[1:]:
            raise ValueError(f"{key}: expected frame shape {shape[1:]}, got {tuple(frame.shape)}")
        self._put(key, t * (n // shape[0]), frame)
        self._written[key].add(t)

    def write_all(self, key: str, tensor: torch.Tensor) -> None:
        """Write a whole key at once (``shape``, the key's dtype)."""
        if key not in self.layout:
            raise KeyError(f"{key!r} is not in the file layout {sorted(self.layout)}")
        dtype, shape, _, _ = self.layout[key]
        if tuple(tensor.shape) != shape:
            raise ValueError(f"{key}: expected shape {shape}, got {tuple(tensor.shape)}")
        self._put(key, 0, tensor)
        self._written[key].update(range(shape[0]) if shape else [0])

    def commit(self, checksum: bool = True) -> tuple[str | None, int]:
        """Check completeness, fsync, rename to the final name; return ``(sha256, bytes)``.

        ``checksum=False`` skips reading the file back for its sha256 (returned as ``None``).
        """
        for k, (_, shape, _, _) in self.layout.items():
            want = set(range(shape[0])) if shape else {0}
            if self._written[k] != want:
                missing = sorted(want - self._written[k])
                self.abort()
                raise RuntimeError(f"{self.path}: key {k!r} frames {missing[:8]} were never written")
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        digest = file_sha256(self.tmp) if checksum else None
        _publish(self.tmp, self.path)
        return digest, self.size

    def abort(self) -> None:
        """Close and delete the temporary file."""
        if not self._f.closed:
            self._f.close()
        if os.path.exists(self.tmp):
            os.remove(self.tmp)


def save_atomic(tensors: dict[str, torch.Tensor], path, metadata: dict[str, str]) -> None:
    """Write ``tensors`` (any shapes, :data:`ST_DTYPE_NAMES` dtypes) as one safetensors file, atomically.

    :class:`StreamingSafetensorsWriter` with every key written whole: ``<path>.tmp-<pid>``,
    fsync, ``os.replace``. The bytes equal those of the same tensors and metadata written frame
    by frame. On any exception the temporary file is removed and ``path`` is left as it was.
    """
    writer = StreamingSafetensorsWriter(path, {k: (v.dtype, tuple(v.shape)) for k, v in tensors.items()},
                                        metadata)
    try:
        for k, v in tensors.items():
            writer.write_all(k, v)
        writer.commit(checksum=False)
    except BaseException:
        writer.abort()
        raise


def _expected_shape(key: str, frames: int, height: int, width: int) -> tuple[int, ...]:
    if key in IMAGE_KEYS:
        return (frames, IMAGE_KEYS[key][0], height, width)
    return (frames,) + CAMERA_KEYS[key][0]


def _dtype_of(key: str) -> torch.dtype:
    return IMAGE_KEYS[key][1] if key in IMAGE_KEYS else CAMERA_KEYS[key][1]


def read_sequence(path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """Load a sequence file: ``(tensors, metadata)``, checked against the documented layout.

    Returns every key of :data:`KEYS` (shapes and dtypes as in the module table) and the string
    metadata. Raises :class:`SequenceFileError` (a ``ValueError``) with the path and the reason
    when the file is missing, truncated, corrupt, not a tctorch sequence, of another format
    version, or its tensors disagree with its metadata.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise SequenceFileError(f"{path}: no such sequence file")
    try:
        with safe_open(path, framework="pt") as f:
            metadata = dict(f.metadata() or {})
            keys = set(f.keys())
            tensors = {k: f.get_tensor(k) for k in keys}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        size = os.path.getsize(path)
        raise SequenceFileError(f"{path}: not a readable safetensors file ({size} bytes; truncated or "
                                f"corrupt?): {e}") from None
    if metadata.get("format") != FORMAT:
        raise SequenceFileError(f"{path}: not a tctorch sequence file (metadata format "
                                f"{metadata.get('format')!r}, expected {FORMAT!r})")
    if metadata.get("format_version") != str(FORMAT_VERSION):
        raise SequenceFileError(f"{path}: sequence format version {metadata.get('format_version')!r}; this "
                                f"reader understands {FORMAT_VERSION}")
    missing = [k for k in KEYS if k not in keys]
    if missing:
        raise SequenceFileError(f"{path}: missing keys {missing}")
    try:
        frames, width, height = (int(metadata[k]) for k in ("frames", "width", "height"))
    except (KeyError, ValueError) as e:
        raise SequenceFileError(f"{path}: bad frames/width/height metadata ({e})") from None
    for k in KEYS:
        t = tensors[k]
        want = _expected_shape(k, frames, height, width)
        if tuple(t.shape) != want or t.dtype != _dtype_of(k):
            raise SequenceFileError(f"{path}: key {k!r} is {tuple(t.shape)} {t.dtype}, expected {want} "
                                    f"{_dtype_of(k)}")
    return tensors, metadata


def gbuffer_of(tensors: dict[str, torch.Tensor], frame: int | slice | None = None) -> tctorch.GBuffer:
    """The stored layers of a sequence (all frames, or ``frame``) as a :class:`tctorch.GBuffer`."""
    sel = slice(None) if frame is None else (slice(frame, frame + 1) if isinstance(frame, int) else frame)
    return tctorch.GBuffer(**{k: tensors[k][sel] for k in IMAGE_KEYS})


__all__ = [
    "FORMAT", "FORMAT_VERSION", "TEMP_INFIX", "IMAGE_KEYS", "CAMERA_KEYS", "KEYS", "CONVENTIONS",
    "SequenceFileError", "SequenceInfo", "sequence_file_name", "write_sequence", "temp_name", "atomic_write_bytes",
    "ST_DTYPE_NAMES", "HEADER_ALIGN", "StreamingSafetensorsWriter", "save_atomic", "read_sequence", "gbuffer_of",
]

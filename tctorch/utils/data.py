"""Reading exported datasets of temporally stable frames as ``torch.utils.data.Dataset``.

A dataset is a directory with ``manifest.json`` and one safetensors file per sequence, as
``tcgen dataset`` (``data_gen.dataset``) writes it; the README's "Datasets" section lists every
key. This module needs only torch, safetensors and json: it never imports ``data_gen``.

Layout of a sequence file: every per-frame key is stacked over the ``T`` frames of the sequence
along its first dim (images ``(T, C, H, W)``, matrices ``(T, 4, 4)``, jitter ``(T, 2)``, flags
``(T,)``). The per-frame bool key ``cut`` is True at frame 0 and at every frame whose camera
does not continue the previous frame's (a camera cut); a window never spans one.

The manifest (JSON) holds, per sequence: ``file`` (relative path), ``frames``, ``cuts`` (the
frames > 0 where ``cut`` is True), ``bytes`` and ``sha256`` of the file, and ``keys`` (name ->
``{"dtype", "shape"}`` as in the safetensors header), so that windows are planned and files
checked for truncation without opening them.

Files are opened lazily with ``safe_open(..., framework="pt")`` and read with ``get_slice``
(only the window's frames are read); the handles belong to the process that opened them and
are never pickled, so the dataset works with ``DataLoader(num_workers=N)``.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch
from safetensors import safe_open

from ..core.checks import check_int
from ..core.errors import SettingsError, TctorchError

__all__ = [
    "MANIFEST_NAME", "MANIFEST_FORMAT", "MANIFEST_VERSION", "HASH_CHUNK_BYTES", "DatasetError", "file_sha256",
    "SEQUENCE_FORMAT_VERSION", "OLD_FORMAT_NOTES", "DatasetFormatWarning", "sequence_format_version",
    "load_manifest", "verify_sequence", "verify_dataset", "segments", "window_starts", "Window", "SequenceDataset",
]

MANIFEST_NAME = "manifest.json"  # the manifest's file name inside a dataset directory
MANIFEST_FORMAT = "tctorch-dataset"  # the manifest's "format" field
MANIFEST_VERSION = 1  # the manifest layout version this reader understands
HASH_CHUNK_BYTES = 1 << 20  # read size when hashing a file: large enough to be I/O bound
SEQUENCE_FORMAT_VERSION = 2  # the sequence-file version tcgen dataset writes (manifest entries' "format_version")
# older versions this reader still reads (same keys and shapes), with what their layers mean differently
OLD_FORMAT_NOTES = {
    1: "its 'reference', 'noisy', 'direct_reference', 'direct_noisy' and 'stable' layers light every "
       "area light as a point at the light's centre times the light's visible fraction, not the area "
       "integral of format 2; regenerate it with this tcgen (`tcgen dataset` with the same settings "
       "regenerates every file) for physically right references",
}


class DatasetError(TctorchError, ValueError):
    """A dataset directory, manifest or sequence file is missing, truncated or corrupt."""


class DatasetFormatWarning(UserWarning):
    """A dataset's files were written by an older format version, whose layers mean something else."""


def sequence_format_version(entry: dict) -> int:
    """The format version of a manifest entry's file (entries before version 2 carry none: 1)."""
    v = entry.get("format_version", 1)
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise DatasetError(f"{entry.get('file')}: bad format_version {v!r} in the manifest")
    return v


def file_sha256(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in chunks (no whole-file read)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            chunk = f.read(HASH_CHUNK_BYTES)
            if not chunk:
                break
            h.update(chunk)
    return h.hexdigest()


def load_manifest(root: str | os.PathLike) -> dict:
    """Parse and minimally validate ``root/manifest.json``; raise :class:`DatasetError` if bad."""
    path = os.path.join(os.fspath(root), MANIFEST_NAME)
    if not os.path.isfile(path):
        raise DatasetError(f"{os.fspath(root)!r} is not a dataset directory: no {MANIFEST_NAME}")
    try:
        with open(path, encoding="utf-8") as f:
            manifest = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: manifest is not valid JSON ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise DatasetError(f"{path}: expected a manifest with format {MANIFEST_FORMAT!r}")
    if manifest.get("version") != MANIFEST_VERSION:
        raise DatasetError(f"{path}: manifest version {manifest.get('version')!r}, this reader "
                           f"understands {MANIFEST_VERSION}")
    seqs = manifest.get("sequences")
    if not isinstance(seqs, list):
        raise DatasetError(f"{path}: manifest has no 'sequences' list")
    for i, s in enumerate(seqs):
        for field in ("file", "frames", "cuts", "bytes", "sha256", "keys"):
            if field not in s:
                raise DatasetError(f"{path}: sequence {i} lacks field {field!r}")
    return manifest


def verify_sequence(root: str | os.PathLike, entry: dict, checksum: bool = False) -> None:
    """Check one manifest entry's file: present, the recorded size, and (``checksum``) sha256.

    Raises :class:`DatasetError` naming the file and what is wrong.
    """
    path = os.path.join(os.fspath(root), entry["file"])
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: listed in the manifest but missing")
    size = os.path.getsize(path)
    if size != entry["bytes"]:
        what = "truncated" if size < entry["bytes"] else "longer than recorded"
        raise DatasetError(f"{path}: {what}: {size} bytes on disk, manifest says {entry['bytes']}")
    if checksum:
        digest = file_sha256(path)
        if digest != entry["sha256"]:
            raise DatasetError(f"{path}: corrupt: sha256 {digest} does not match the manifest's "
                               f"{entry['sha256']}")


def verify_dataset(root: str | os.PathLike, checksum: bool = True) -> dict:
    """Verify every file of a dataset (sizes, and sha256 if ``checksum``); return the manifest."""
    manifest = load_manifest(root)
    for entry in manifest["sequences"]:
        verify_sequence(root, entry, checksum)
    return manifest


def segments(frames: int, cuts: Iterable[int]) -> list[tuple[int, int]]:
    """Half-open frame ranges ``[a, b)`` of a ``frames``-long sequence split at ``cuts``.

    >>> segments(10, [4, 7])
    [(0, 4), (4, 7), (7, 10)]
    """
    bounds = sorted({0, frames, *(int(c) for c in cuts if 0 < int(c) < frames)})
    return list(zip(bounds[:-1], bounds[1:]))


def window_starts(frames: int, cuts: Iterable[int], window: int, stride: int) -> list[int]:
    """First frames of every ``window``-long window, ``stride`` apart, that crosses no cut.

    Starts restart at each segment's first frame.

    >>> window_starts(10, [4], window=3, stride=1)
    [0, 1, 4, 5, 6, 7]
    """
    out = []
    for a, b in segments(frames, cuts):
        out.extend(range(a, b - window + 1, stride))
    return out


@dataclass(frozen=True)
class Window:
    """One window of a dataset: ``window`` frames of sequence ``sequence`` from frame ``start``."""

    sequence: int
    start: int


class SequenceDataset(torch.utils.data.Dataset):
    """Map-style dataset of windows of ``window`` consecutive frames of exported sequences.

    Args:
        root: dataset directory (holds ``manifest.json``).
        window: ``K``, frames per item (>= 1).
        layers: per-frame keys to return (default: every per-frame key of the first sequence).
        stride: frames between the starts of consecutive windows of one segment (>= 1).
        verify: also check every file's sha256 against the manifest at construction (sizes are
            always checked).
        dtype: floating image layers (4-D per window) are cast to it; ``None`` keeps the stored
            dtype (float16 for layers written with ``--compress``). Matrices, jitter and time
            stay float64, ints and bools keep their dtype.
        sequences: optional subset, as indices into the manifest's sequence list.

    Item ``i`` is a dict: each requested layer as a tensor whose first dim is ``K`` (images
    ``(K, C, H, W)``, matrices ``(K, 4, 4)``, jitter ``(K, 2)``, ``cut`` ``(K,)``), plus
    ``"sequence"`` and ``"start"`` (0-d int64: the manifest index and the first frame). Windows
    are ordered by sequence, then start; none crosses a camera cut (``cut`` is True at most at
    the window's first frame).

    Raises :class:`DatasetError` for a missing/invalid manifest, a missing, truncated or (with
    ``verify``) corrupt file, or a file whose header disagrees with the manifest.
    """

    def __init__(self, root: str | os.PathLike, window: int, layers: Sequence[str] | None = None,
                 stride: int = 1, verify: bool = False, dtype: torch.dtype | None = torch.float32,
                 sequences: Sequence[int] | None = None):
        check_int(window, "window", 1)
        check_int(stride, "stride", 1)
        if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise SettingsError(f"dtype: expected a floating torch.dtype or None, got {dtype!r}")
        self.root = os.fspath(root)
        self.window, self.stride, self.dtype = window, stride, dtype
        manifest = load_manifest(self.root)
        entries = manifest["sequences"]
        if sequences is not None:
            bad = [i for i in sequences if not (isinstance(i, int) and 0 <= i < len(entries))]
            if bad:
                raise SettingsError(f"sequences: indices {bad} out of range [0, {len(entries)})")
        self.sequence_indices = list(range(len(entries))) if sequences is None else list(sequences)
        self.entries = [entries[i] for i in self.sequence_indices]
        if not self.entries:
            raise DatasetError(f"{self.root}: the dataset has no sequences")
        for e in self.entries:
            verify_sequence(self.root, e, checksum=verify)
        self._check_format_versions()
        per_frame = [self._per_frame_keys(e) for e in self.entries]
        if layers is None:
            layers = sorted(per_frame[0])
        else:
            layers = list(layers)
            if not layers:
                raise SettingsError("layers: expected at least one layer name")
        for e, keys in zip(self.entries, per_frame):
            missing = [k for k in layers if k not in keys]
            if missing:
                raise SettingsError(f"layers {missing} are not per-frame keys of {e['file']}; "
                                    f"known: {sorted(keys)}")
        self.layers = layers
        self.windows: list[Window] = []
        for si, e in enumerate(self.entries):
            for t0 in window_starts(e["frames"], e["cuts"], window, stride):
                self.windows.append(Window(si, t0))
        self._handles: dict[int, object] = {}
        self._pid = os.getpid()

    def _check_format_versions(self) -> None:
        """Refuse files of an unknown format version; read older known ones with a warning saying why."""
        old: dict[int, list[str]] = {}
        for e in self.entries:
            v = sequence_format_version(e)
            if v == SEQUENCE_FORMAT_VERSION:
                continue
            if v not in OLD_FORMAT_NOTES:
                raise DatasetError(f"{os.path.join(self.root, e['file'])}: sequence format version {v}; this "
                                   f"reader understands {SEQUENCE_FORMAT_VERSION} and "
                                   f"{sorted(OLD_FORMAT_NOTES)} (update tctorch)")
            old.setdefault(v, []).append(e["file"])
        for v, files in sorted(old.items()):
            warnings.warn(DatasetFormatWarning(
                f"{self.root}: {len(files)} file(s) (e.g. {files[0]}) are sequence format version {v}, "
                f"this tctorch writes {SEQUENCE_FORMAT_VERSION}: {OLD_FORMAT_NOTES[v]}"), stacklevel=3)

    @staticmethod
    def _per_frame_keys(entry: dict) -> set[str]:
        t = entry["frames"]
        return {k for k, spec in entry["keys"].items() if spec["shape"] and spec["shape"][0] == t}

    # ------------------------------------------------------------------ pickling for workers
    def __getstate__(self):
        state = self.__dict__.copy()
        state["_handles"] = {}  # open files never travel to another process
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._pid = os.getpid()

    def _handle(self, si: int):
        if self._pid != os.getpid():  # forked after opening: the parent's handles are not ours
            self._handles, self._pid = {}, os.getpid()
        h = self._handles.get(si)
        if h is None:
            e = self.entries[si]
            path = os.path.join(self.root, e["file"])
            verify_sequence(self.root, e, checksum=False)
            try:
                h = safe_open(path, framework="pt")
                keys = set(h.keys())
            except Exception as err:  # safetensors raises its own SafetensorError
                raise DatasetError(f"{path}: not a readable safetensors file ({err})") from None
            for k in self.layers:
                want = e["keys"][k]
                if k not in keys:
                    raise DatasetError(f"{path}: key {k!r} listed in the manifest is missing")
                sl = h.get_slice(k)
                if list(sl.get_shape()) != list(want["shape"]) or sl.get_dtype() != want["dtype"]:
                    raise DatasetError(f"{path}: key {k!r} is {sl.get_dtype()} {sl.get_shape()}, "
                                       f"the manifest says {want['dtype']} {want['shape']}")
            self._handles[si] = h
        return h

    # ------------------------------------------------------------------------------- access
    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"window {index} out of range for {len(self)} windows")
        w = self.windows[index]
        h = self._handle(w.sequence)
        path = self.entries[w.sequence]["file"]
        out: dict[str, torch.Tensor] = {}
        for k in self.layers:
            try:
                x = h.get_slice(k)[w.start:w.start + self.window]
            except Exception as err:
                raise DatasetError(f"{path}: reading {k!r} frames [{w.start}, "
                                   f"{w.start + self.window}) failed ({err})") from None
            if self.dtype is not None and x.dim() == 4 and x.is_floating_point():
                x = x.to(self.dtype)
            out[k] = x
        out["sequence"] = torch.tensor(self.sequence_indices[w.sequence], dtype=torch.int64)
        out["start"] = torch.tensor(w.start, dtype=torch.int64)
        return out

    def metadata(self, sequence: int = 0) -> dict[str, str]:
        """The string metadata of the ``sequence``-th sequence file (conventions, settings, ...)."""
        return dict(self._handle(sequence).metadata() or {})

    def close(self) -> None:
        """Drop the open file handles (they reopen on the next access)."""
        self._handles = {}

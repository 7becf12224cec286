"""A dataset directory's bookkeeping: ``manifest.json``, its lock, completeness and leftovers.

The manifest (format of :mod:`tctorch.utils.data`) records each finished sequence file's size
and sha256; it is rewritten atomically after every finished sequence, so a killed run loses at
most the sequences in flight. A rerun keeps the files whose entry and bytes match
(:func:`is_complete`) and deletes the temporaries a killed run left (:func:`remove_temporaries`).
An ``flock`` on ``.tcgen.lock`` (:class:`DirectoryLock`) keeps a second run out of the directory.
"""

from __future__ import annotations

import fcntl
import glob
import json
import os

from tctorch.utils.data import MANIFEST_FORMAT, MANIFEST_NAME, MANIFEST_VERSION, file_sha256

from .code_version import code_version
from .export import TEMP_INFIX, atomic_write_bytes

LOCK_NAME = ".tcgen.lock"  # an flock on this file keeps two generators out of one directory


def read_manifest_or_empty(out: str) -> dict:
    """The manifest of ``out`` as a dict, or an empty one if absent or unreadable."""
    path = os.path.join(out, MANIFEST_NAME)
    try:
        with open(path, encoding="utf-8") as f:
            m = json.load(f)
        if m.get("format") == MANIFEST_FORMAT and m.get("version") == MANIFEST_VERSION:
            return m
    except (OSError, ValueError):
        pass
    return {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "sequences": []}


def write_manifest(out: str, settings, entries: list[dict]) -> None:
    """Write ``out/manifest.json`` atomically (temp file, fsync, rename); deterministic bytes.

    ``settings`` is the run's :class:`data_gen.dataset.DatasetSettings` (its ``to_json()`` is
    stored); ``entries`` the finished sequences' entries, in manifest order.
    """
    m = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION,
         "code_version": code_version(), "settings": settings.to_json(), "sequences": entries}
    raw = json.dumps(m, sort_keys=True, indent=1).encode("utf-8") + b"\n"
    atomic_write_bytes(os.path.join(out, MANIFEST_NAME), raw)


def is_complete(spec, entry: dict | None) -> bool:
    """True if ``entry`` (from the manifest) describes ``spec``'s file and the file matches it.

    ``spec`` is a :class:`data_gen.dataset.SequenceSpec` (its ``settings_hash`` and ``path``).
    """
    if not entry or entry.get("settings_hash") != spec.settings_hash:
        return False
    path = spec.path
    if not os.path.isfile(path) or os.path.getsize(path) != entry.get("bytes"):
        return False
    return file_sha256(path) == entry.get("sha256")


def remove_temporaries(out: str) -> int:
    """Delete the temporary files a killed generator left in ``out``; return how many."""
    n = 0
    for p in glob.glob(os.path.join(glob.escape(out), f"*{TEMP_INFIX}*")):
        try:
            os.remove(p)
            n += 1
        except FileNotFoundError:
            pass
    return n


class DirectoryLock:
    """An exclusive ``flock`` on ``out/.tcgen.lock``; the kernel drops it when the process dies."""

    def __init__(self, out: str):
        self.path = os.path.join(out, LOCK_NAME)

    def __enter__(self):
        self.f = open(self.path, "a")
        try:
            fcntl.flock(self.f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.f.close()
            raise RuntimeError(f"{os.path.dirname(self.path)}: another tcgen dataset run holds "
                               f"{LOCK_NAME}; wait for it to finish") from None
        return self

    def __exit__(self, *exc):
        fcntl.flock(self.f.fileno(), fcntl.LOCK_UN)
        self.f.close()


__all__ = ["LOCK_NAME", "DirectoryLock", "is_complete", "read_manifest_or_empty", "remove_temporaries",
           "write_manifest"]

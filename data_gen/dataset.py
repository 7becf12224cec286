"""Datasets of temporally stable frames: deterministic, resumable, crash-safe generation.

``tcgen dataset`` (:func:`generate_dataset`) writes a directory of sequence files plus
``manifest.json``, read back by :class:`tctorch.utils.data.SequenceDataset`. Per frame a file holds the
G-buffer, motion and camera keys of :mod:`data_gen.export`'s sequence file, and on top of them
1-sample noisy shading, its converged reference, the temporally stable frame that
:class:`tctorch.core.accumulate.ReprojectionCache` makes from the noisy samples, the shading's
components, camera-cut flags, every camera matrix, optional decimated low-resolution copies and
string metadata (conventions, scene, seed, code version, settings). The README's "Datasets"
section documents every key and its shape; :data:`SHADING_MODEL` states the shading.

* Deterministic: a sequence's random numbers come from seeds derived from (scene, sequence index,
  base seed) and the frame (:func:`derive_seed`); the file bytes do not depend on the worker
  count, thread count, scheduler or completion order; no timestamps are written.
* Streaming: :class:`data_gen.export.StreamingSafetensorsWriter` (the one safetensors writer,
  also behind :func:`data_gen.export.save_atomic`) writes each frame at its offset as soon as it
  is made, so a worker holds one frame of layers (plus the renderer and the cache's history),
  never the whole sequence or dataset.
* Crash-safe and resumable: files and the manifest go to ``<name>.tmp-<pid>`` and are renamed
  when complete (after fsync); the manifest, rewritten after every finished sequence, records
  each file's size and sha256. A rerun skips every sequence whose entry and file match, deletes
  leftover temporaries and regenerates the rest. An ``flock`` on ``.tcgen.lock`` keeps a second
  run out of the same directory.
* Local (a process pool, ``workers``) or distributed (Dask ``client.map`` with ``retries``).
"""

from __future__ import annotations

import ctypes
import fcntl
import glob
import hashlib
import json
import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, fields
from typing import Callable

import torch

import tctorch
from tctorch import FrameStream, ReprojectionCache
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.checks import check_range
from tctorch.utils.data import MANIFEST_FORMAT, MANIFEST_NAME, MANIFEST_VERSION, file_sha256, segments
from tctorch.core.errors import SettingsError
from tctorch.utils.shading import lambert

from .export import (CAMERA_KEYS, CONVENTIONS, IMAGE_KEYS, ST_DTYPE_NAMES, TEMP_INFIX,
                     StreamingSafetensorsWriter, atomic_write_bytes)
from .raycast import Renderer, render_sequence
from .reference import ambient_occlusion, area_shadow, hard_shadow
from .scene import DirectionalLight, RectLight, SpotLight
from .scenes import get_scene

# ------------------------------------------------------------------------------------- settings
SEED_BITS = 63  # sequence seeds are non-negative int64 (numpy and torch generators take them)
DEFAULT_START_SPREAD = 240  # frames (10 s at 24 fps): range of the seeded start of each sequence
DEFAULT_CUT_JUMP = 97  # scene-clock frames skipped at a cut: prime, so the camera lands elsewhere on a periodic path


DATASET_ONLY_FIELDS = ("scenes", "sequences")  # settings of the whole dataset, not of one sequence


@dataclass(frozen=True)
class DatasetSettings:
    """What a dataset holds (all of it goes into every file's metadata and the manifest)."""

    scenes: tuple[str, ...] = ("orbit",)  # built-in scene names (data_gen.scenes.get_scene)
    sequences: int = 2  # sequences per scene
    frames: int = 8  # frames per sequence, T
    width: int = 64  # image width, pixels
    height: int = 48  # image height, pixels
    seed: int = 0  # base seed; each sequence's seed derives from (scene, sequence index, seed)
    jitter: bool = True  # Halton(2,3) sub-pixel jitter, 8 phases; False: rays through pixel centres
    start_spread: int = DEFAULT_START_SPREAD  # sequence starts at a seeded scene frame in [0, start_spread)
    cut_at: tuple[int, ...] = ()  # frames (0 < f < frames) where every sequence's camera cuts
    cut_probability: float = 0.0  # chance that a sequence gets one more cut, at a seeded frame in [1, T)
    cut_jump: int = DEFAULT_CUT_JUMP  # scene-clock frames skipped at each cut
    reference_samples: int = 256  # light samples and AO rays per pixel (each) of the reference
    ao_distance: float = 0.25  # AO ray length as a fraction of the scene's bounding radius
    ambient: float = 0.3  # ambient (sky) radiance: ambient term = albedo * ambient * AO visibility
    alpha: float = 0.1  # EMA weight of the ReprojectionCache that makes the stable frame
    lowres: int = 0  # f >= 2: also store f-times decimated noisy and G-buffer layers; 0: none
    compress: bool = False  # store shading, albedo and normal layers as float16 (see README)

    def __post_init__(self):
        scenes = (self.scenes,) if isinstance(self.scenes, str) else tuple(self.scenes)
        if not scenes or not all(isinstance(s, str) and s for s in scenes):
            raise SettingsError(f"scenes: expected non-empty scene names, got {self.scenes!r}")
        if len(set(scenes)) != len(scenes):
            raise SettingsError(f"scenes: names repeat in {scenes}")
        object.__setattr__(self, "scenes", scenes)
        for name, lo in (("sequences", 1), ("frames", 1), ("width", 1), ("height", 1),
                         ("start_spread", 1), ("cut_jump", 1), ("reference_samples", 1),
                         ("seed", 0), ("lowres", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise SettingsError(f"{name}: expected an int >= {lo}, got {v!r}")
        if math.isqrt(self.reference_samples) ** 2 != self.reference_samples:
            raise SettingsError(f"reference_samples: expected a perfect square (n x n light strata), "
                                f"got {self.reference_samples}")
        cuts = tuple(sorted(set(int(c) for c in self.cut_at)))
        if any(not 0 < c < self.frames for c in cuts):
            raise SettingsError(f"cut_at: expected frames in (0, {self.frames}), got {self.cut_at!r}")
        object.__setattr__(self, "cut_at", cuts)
        check_range(self.cut_probability, "cut_probability", lo=0.0, hi=1.0)
        if self.cut_probability > 0 and self.frames < 2:
            raise SettingsError("cut_probability > 0 needs frames >= 2 (a cut splits a sequence)")
        if self.lowres == 1 or (self.lowres and (self.width % self.lowres or self.height % self.lowres)):
            raise SettingsError(f"lowres: expected 0 or a factor >= 2 dividing {self.width}x{self.height}, "
                                f"got {self.lowres}")
        check_range(self.ao_distance, "ao_distance", lo=0.0, lo_open=True)
        check_range(self.ambient, "ambient", lo=0.0)
        check_range(self.alpha, "alpha", lo=0.0, hi=1.0, lo_open=True)
        for name in ("jitter", "compress"):
            if not isinstance(getattr(self, name), bool):
                raise SettingsError(f"{name}: expected a bool, got {getattr(self, name)!r}")

    def to_json(self) -> dict:
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in fields(self)}

    def sequence_json(self) -> dict:
        """:meth:`to_json` without ``scenes`` and ``sequences``: what one sequence's bytes depend on.

        So a dataset grown with more sequences or scenes keeps its finished files.
        """
        return {k: v for k, v in self.to_json().items() if k not in DATASET_ONLY_FIELDS}


def derive_seed(*parts) -> int:
    """A 63-bit seed from any labels (sha256 of their ``repr`` joined by ``/``): stable across runs.

    >>> derive_seed("orbit", 0, 0) == derive_seed("orbit", 0, 0) != derive_seed("orbit", 1, 0)
    True
    """
    h = hashlib.sha256("/".join(repr(p) for p in parts).encode("utf-8")).digest()
    return int.from_bytes(h[:8], "little") & ((1 << SEED_BITS) - 1)


CODE_VERSION_ENV = "TCGEN_CODE_VERSION"  # environment override of code_version()
CODE_VERSION_EXCLUDE = (os.path.join("data_gen", "cli.py"),)  # argument parsing only: never changes a file's bytes


def _local_imports(path: str, package: str, roots: dict[str, str]) -> set[str]:
    """Files of the ``roots`` packages that the module at ``path`` imports (statically, via ast)."""
    import ast
    with open(path, "rb") as f:
        tree = ast.parse(f.read(), path)
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            names.append(base)
            names += [f"{base}.{a.name}" for a in node.names]
    out = set()
    for name in names:
        top, _, rest = name.partition(".")
        if top not in roots:
            continue
        stem = os.path.join(roots[top], *rest.split(".")) if rest else roots[top]
        for cand in (stem + ".py", os.path.join(stem, "__init__.py")):
            if os.path.isfile(cand):
                out.add(cand)
    return out


def source_files() -> list[str]:
    """This module's file and every tctorch / data_gen file it imports, transitively, sorted."""
    roots = {"tctorch": os.path.dirname(tctorch.__file__), "data_gen": os.path.dirname(__file__)}
    seen, todo = set(), [os.path.abspath(__file__)]
    while todo:
        path = todo.pop()
        if path in seen or path.endswith(CODE_VERSION_EXCLUDE):
            continue
        seen.add(path)
        top = "tctorch" if path.startswith(roots["tctorch"] + os.sep) else "data_gen"
        rel = os.path.relpath(path, roots[top])[:-3].replace(os.sep, ".")
        package = top if rel.endswith("__init__") or "." not in rel else top + "." + rel.rsplit(".", 1)[0]
        todo += sorted(_local_imports(path, package, roots) - seen)
    return sorted(seen)


def _source_hash() -> str:
    """sha256 (12 hex) of :func:`source_files` (their package-relative names and bytes)."""
    h = hashlib.sha256()
    for path in source_files():
        h.update(f"{os.path.basename(os.path.dirname(path))}/{os.path.basename(path)}".encode())
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:12]


_CODE_VERSION = f"tctorch {tctorch.__version__}+src.{_source_hash()}"  # taken when the code is imported


def code_version() -> str:
    """``"tctorch <version>+src.<12 hex>"``: sha256 of the sources that make the files.

    The hash covers this module and every tctorch / data_gen module it imports, transitively
    (found statically in the sources), so an edit elsewhere in the packages does not invalidate
    a dataset. Taken once, when this module is imported (the code this process runs); it names
    the code in every file without timestamps or git. A worker whose code differs from the
    planner's refuses to write (:func:`generate_sequence`). The environment variable
    ``TCGEN_CODE_VERSION``, if set, replaces it (e.g. a release tag for a whole cluster).
    """
    return os.environ.get(CODE_VERSION_ENV) or _CODE_VERSION


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence to generate: everything a worker needs (picklable, plain data).

    Fields:
        settings: the dataset settings.
        scene: scene name.
        index: sequence index within its scene.
        seed: the sequence's seed (:func:`derive_seed` of scene, index, base seed).
        start_frame: the scene-clock frame of the sequence's frame 0.
        cuts: the frames (0 < f < T) where this sequence's camera cuts: ``cut_at`` plus the
            seeded one of ``cut_probability``.
        out: absolute output directory (shared by all workers).
        file: file name inside ``out``.
        threads: renderer threads in the worker (torch runs with ``GENERATOR_TORCH_THREADS``);
            they do not change the bytes.
        code_version: :func:`code_version` of the process that planned the run.
    """

    settings: DatasetSettings
    scene: str
    index: int
    seed: int
    start_frame: int
    cuts: tuple[int, ...]
    out: str
    file: str
    threads: int = 1
    code_version: str = ""

    @property
    def path(self) -> str:
        return os.path.join(self.out, self.file)

    def scene_frames(self) -> list[int]:
        """Scene-clock frame of every sequence frame: consecutive, jumping at each cut."""
        s = self.settings
        out, jump = [], 0
        for f in range(s.frames):
            if f in self.cuts:
                jump += s.cut_jump
            out.append(self.start_frame + f + jump)
        return out

    def identity(self) -> dict:
        """What determines the file's bytes (threads excluded); hashed into ``settings_hash``."""
        return {"settings": self.settings.sequence_json(), "scene": self.scene, "index": self.index,
                "seed": self.seed, "start_frame": self.start_frame, "cuts": list(self.cuts), "file": self.file,
                "code_version": self.code_version}

    @property
    def settings_hash(self) -> str:
        raw = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(raw.encode("utf-8")).hexdigest()


def plan(settings: DatasetSettings, out: str, threads: int = 1) -> list[SequenceSpec]:
    """The sequences of a dataset, in manifest order (scene by scene, then index)."""
    out = os.path.abspath(out)
    specs, version = [], code_version()
    for scene in settings.scenes:
        for i in range(settings.sequences):
            seed = derive_seed("tcgen-sequence", scene, i, settings.seed)
            start = derive_seed("start", seed) % settings.start_spread
            cuts = set(settings.cut_at)
            if derive_seed("cut", seed) < settings.cut_probability * (1 << SEED_BITS):
                cuts.add(1 + derive_seed("cut-frame", seed) % (settings.frames - 1))
            specs.append(SequenceSpec(settings, scene, i, seed, start, tuple(sorted(cuts)), out,
                                      f"{scene}_{i:04d}.safetensors", threads, version))
    return specs


# --------------------------------------------------------------------------------------- runner
LOCK_NAME = ".tcgen.lock"  # an flock on this file keeps two generators out of one directory


def read_manifest_or_empty(out: str) -> dict:
    """The manifest of ``out`` as a dict, or an empty one if absent or unreadable."""
    path = os.path.join(out, MANIFEST_NAME)
    try:
        with open(path, "r", encoding="utf-8") as f:
            m = json.load(f)
        if m.get("format") == MANIFEST_FORMAT and m.get("version") == MANIFEST_VERSION:
            return m
    except (OSError, ValueError):
        pass
    return {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "sequences": []}


def write_manifest(out: str, settings: DatasetSettings, entries: list[dict]) -> None:
    """Write ``out/manifest.json`` atomically (temp file, fsync, rename); deterministic bytes."""
    m = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION,
         "code_version": code_version(), "settings": settings.to_json(), "sequences": entries}
    raw = json.dumps(m, sort_keys=True, indent=1).encode("utf-8") + b"\n"
    atomic_write_bytes(os.path.join(out, MANIFEST_NAME), raw)


def is_complete(spec: SequenceSpec, entry: dict | None) -> bool:
    """True if ``entry`` (from the manifest) describes ``spec``'s file and the file matches it."""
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


class _DirectoryLock:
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


def _run_local(specs, task, workers, retries, on_done, on_frame=None):
    if workers <= 1:
        for s in specs:
            if task is generate_sequence and on_frame is not None:
                on_done(s, generate_sequence(s, frame_callback=on_frame))
            else:
                on_done(s, task(s))
        return
    todo = list(specs)
    ctx = multiprocessing.get_context("spawn")  # no fork of a process holding Embree/threads
    for attempt in range(retries + 1):
        finished = set()
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)) or 1, mp_context=ctx) as pool:
            futs = {pool.submit(task, s): s for s in todo}
            try:
                for fut in as_completed(futs):
                    on_done(futs[fut], fut.result())
                    finished.add(futs[fut].file)
                return
            except BrokenProcessPool:
                todo = [s for s in todo if s.file not in finished]
                if attempt == retries:
                    raise RuntimeError(f"a worker process died {retries + 1} times; "
                                       f"{len(todo)} sequence(s) not generated (rerun to resume)") from None


def _run_dask(specs, task, scheduler, retries, on_done):
    from distributed import Client
    from distributed import as_completed as dask_completed
    client = Client(scheduler) if isinstance(scheduler, str) else scheduler
    try:
        futs = client.map(task, specs, pure=False, retries=retries,
                          key=[f"tcgen-{s.file}-{s.settings_hash[:12]}" for s in specs])
        index = {f.key: s for f, s in zip(futs, specs)}
        for fut in dask_completed(futs):
            on_done(index[fut.key], fut.result())
    finally:
        if isinstance(scheduler, str):
            client.close()


def generate_dataset(out: str, settings: DatasetSettings, workers: int = 1, scheduler=None,
                     threads: int | None = None, retries: int = 2, progress: bool = True,
                     task: Callable[[SequenceSpec], dict] | None = None) -> dict:
    """Generate (or complete) the dataset ``settings`` describes in directory ``out``.

    Deterministic: every sequence file's bytes depend only on ``settings`` and the code (not on
    ``workers``, ``threads``, the scheduler or the order of completion). Resumable and
    idempotent: a sequence whose manifest entry matches its settings and whose file matches
    the entry's size and sha256 is skipped; anything else is (re)generated. Crash-safe: files
    and the manifest are written to temporary names and renamed; the manifest is rewritten
    after each finished sequence, so a killed run loses at most the sequences in flight.

    Args:
        out: output directory (created; must be shared by all workers for a cluster run).
        settings: the dataset.
        workers: local worker processes (1: in this process); ignored with ``scheduler``.
        scheduler: a Dask scheduler address (``"tcp://host:8786"``) or a
            ``distributed.Client``: one task per sequence via ``client.map``.
        threads: renderer (ray-casting) threads per task; default ``cpu_count // workers`` (at
            least 1) locally, 1 on a Dask cluster (one task per Dask worker thread). torch runs single-threaded in a worker (``GENERATOR_TORCH_THREADS``).
        retries: re-runs of a failed sequence (Dask ``retries=``; a broken local pool is
            restarted this many times). A Dask worker that dies mid-task is rescheduled by the
            scheduler (up to ``distributed.scheduler.allowed-failures``).
        progress: show a tqdm progress bar (frames) on stderr.
        task: the per-sequence function (default :func:`generate_sequence`); a replacement
            must return what it returns (e.g. a wrapper that logs or injects faults).

    Returns:
        a summary dict: ``generated``, ``skipped``, ``frames_generated``, ``seconds``,
        ``frames_per_second``, ``files``, ``bytes``, ``bytes_per_frame``, ``manifest``.
    """
    if not isinstance(settings, DatasetSettings):
        raise SettingsError(f"settings: expected DatasetSettings, got {type(settings).__name__}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SettingsError(f"workers: expected an int >= 1, got {workers!r}")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise SettingsError(f"retries: expected an int >= 0, got {retries!r}")
    if threads is None:
        threads = 1 if scheduler is not None else max(1, (os.cpu_count() or 1) // workers)
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise SettingsError(f"threads: expected an int >= 1, got {threads!r}")
    task = task or generate_sequence
    out = os.path.abspath(out)
    os.makedirs(out, exist_ok=True)
    from tqdm import tqdm

    with _DirectoryLock(out):
        remove_temporaries(out)
        specs = plan(settings, out, threads)
        old = {e["file"]: e for e in read_manifest_or_empty(out)["sequences"]}
        entries: dict[str, dict] = {}
        todo = []
        for s in specs:
            if is_complete(s, old.get(s.file)):
                entries[s.file] = old[s.file]
            else:
                todo.append(s)
        order = [s.file for s in specs]

        def flush():
            write_manifest(out, settings, [entries[f] for f in order if f in entries])

        flush()
        bar = tqdm(total=len(todo) * settings.frames, unit="frame", disable=not progress,
                   desc=f"tcgen dataset {os.path.basename(out)}", file=sys.stderr)

        per_frame = scheduler is None and workers <= 1 and task is generate_sequence

        def on_done(spec, entry):
            entries[spec.file] = entry
            flush()
            if not per_frame:
                bar.update(settings.frames)

        t0 = time.perf_counter()
        try:
            if scheduler is not None:
                _run_dask(todo, task, scheduler, retries, on_done)
            else:
                _run_local(todo, task, workers, retries, on_done,
                           (lambda t: bar.update(1)) if per_frame else None)
        finally:
            bar.close()
        seconds = time.perf_counter() - t0
        remove_temporaries(out)
    total = sum(e["bytes"] for e in entries.values())
    frames = sum(e["frames"] for e in entries.values())
    done = len(todo) * settings.frames
    return {"generated": len(todo), "skipped": len(specs) - len(todo), "frames_generated": done,
            "seconds": seconds, "frames_per_second": done / seconds if done and seconds > 0 else 0.0,
            "files": len(entries), "frames": frames, "bytes": total,
            "bytes_per_frame": total / frames if frames else 0.0,
            "manifest": os.path.join(out, MANIFEST_NAME)}


def format_summary(summary: dict) -> str:
    """A few human-readable lines about a :func:`generate_dataset` run."""
    return (f"generated {summary['generated']} sequence(s), {summary['frames_generated']} frames "
            f"in {summary['seconds']:.1f} s ({summary['frames_per_second']:.2f} frames/s); "
            f"skipped {summary['skipped']} complete\n"
            f"dataset: {summary['files']} files, {summary['frames']} frames, "
            f"{summary['bytes'] / 1e6:.2f} MB ({summary['bytes_per_frame'] / 1e3:.1f} kB/frame)\n"
            f"manifest: {summary['manifest']}")


# ------------------------------------------------------------------------------------ shading
IRRADIANCE_MIN_DISTANCE = 1e-6  # world units: floor of |light - x| when normalising the direction to a light
FLOAT16_LAYERS = ("noisy", "reference", "stable", "direct_noisy", "direct_reference", "ao_noisy",
                  "ao_reference", "history_length", "albedo", "normal")  # stored as float16 with compress


def light_irradiance(light, position: torch.Tensor, normal: torch.Tensor, hit: torch.Tensor) -> torch.Tensor:
    """Unshadowed irradiance of one light at every hit pixel: ``(B, 3, H, W)`` float32.

    Built on :func:`tctorch.utils.shading.lambert` (with albedo 1 and intensity 1 it is the cosine
    factor, divided by ``r^2`` for a point light), times the light's RGB intensity:

    * :class:`DirectionalLight`: ``E = I max(0, n . -d)``.
    * :class:`PointLight` / :class:`SpotLight`: ``E = I max(0, n . w) / r^2`` (``w`` the unit
      direction to the light, ``r`` its distance; a spot light is 0 outside its cone).
    * :class:`RectLight`: the light as a point at its centre with the area's intensity,
      ``E = L A max(0, n_L . -w) max(0, n . w) / r^2`` (``|n_L . w|`` if ``two_sided``), the
      "unshadowed lighting x visible fraction" split of real-time soft shadows.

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


# ------------------------------------------------------------------------------- file layout
GENERATOR_TORCH_THREADS = 1  # torch intra-op threads while generating: the renderer's threads do the
#                              parallel work (ray casting); 2 OpenMP threads made the shading 5-10x
#                              slower in CPU time on a loaded 2-core machine (spin-waiting)
MALLOC_MMAP_THRESHOLD_BYTES = 32 << 20  # glibc's largest dynamic mmap threshold on 64-bit: its steady state
MALLOC_TRIM_THRESHOLD_BYTES = 64 << 20  # glibc keeps trim = 2 x mmap threshold when it adjusts them itself
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # mallopt parameter numbers (glibc malloc.h)
_MALLOC_FIXED = False


def restore_malloc_thresholds() -> bool:
    """Undo ``MALLOC_TRIM_THRESHOLD_`` in this process (glibc only); True if it did.

    Dask's nanny starts workers with ``MALLOC_TRIM_THRESHOLD_=65536``. Setting it disables
    glibc's dynamic mmap threshold, so every array above 128 KiB (ray chunks, per-pixel layers)
    became a fresh ``mmap``: 10x the page faults and ~35% more CPU per frame here. This sets the
    values glibc's own adjustment converges to (``MALLOC_MMAP_THRESHOLD_BYTES``,
    ``MALLOC_TRIM_THRESHOLD_BYTES``) once per process; the file bytes do not depend on it.
    """
    global _MALLOC_FIXED
    if _MALLOC_FIXED or "MALLOC_TRIM_THRESHOLD_" not in os.environ or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        ok = libc.mallopt(_M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD_BYTES) == 1
        ok = libc.mallopt(_M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD_BYTES) == 1 and ok
    except (OSError, AttributeError):
        return False
    _MALLOC_FIXED = ok
    return ok


FORMAT = "tctorch-dataset-sequence"  # metadata "format" of a dataset sequence file
FORMAT_VERSION = 1  # layout version written here
LOWRES_KEYS = ("noisy", "depth", "normal", "albedo", "hit", "object_id", "motion", "motion_forward",
               "prev_depth", "position", "object_coordinates")  # decimated with --lowres
MOTION_KEYS = ("motion", "motion_forward")  # pixel displacements: divided by the factor when decimated

# key -> (channels, meaning, background) of the shading layers this module adds
SHADING_KEYS = {
    "noisy": (3, "1-sample shading: compose(albedo, direct_noisy, ao_noisy) (README, shading model)", "0"),
    "reference": (3, "converged shading: compose(albedo, direct_reference, ao_reference)", "0"),
    "stable": (3, "ReprojectionCache (alpha, history-length start-up) mean of noisy, reset at cuts", "0"),
    "history_length": (1, "frames accumulated in stable at this pixel (1 after a cache miss)", "1"),
    "direct_noisy": (3, "shadowed irradiance of all lights, area lights with 1 light sample", "0"),
    "direct_reference": (3, "shadowed irradiance of all lights, area lights with reference_samples", "0"),
    "ao_noisy": (1, "ambient occlusion (1 = occluded) from 1 cosine-weighted ray", "0"),
    "ao_reference": (1, "ambient occlusion from reference_samples stratified rays", "0"),
}
# key -> (per-frame shape, dtype, meaning) of the camera keys this module adds to export's
EXTRA_FRAME_KEYS = {
    "cut": ((), torch.bool, "True at frame 0 and where the camera cuts (no history from frame t-1)"),
    "scene_frame": ((), torch.int64, "frame index on the scene clock (time = scene_frame / fps)"),
    "world_from_view": ((4, 4), torch.float64, "view -> world (inverse of view_from_world)"),
    "clip_from_view": ((4, 4), torch.float64, "view -> clip, no jitter (tctorch.Camera.clip_from_view)"),
    "clip_from_world_jittered": ((4, 4), torch.float64, "world -> clip with this frame's jitter"),
    "prev_view_from_world": ((4, 4), torch.float64, "camera that motion / prev_depth refer to (scene frame - 1)"),
    "prev_clip_from_world": ((4, 4), torch.float64, "clip of that camera, no jitter"),
    "next_view_from_world": ((4, 4), torch.float64, "camera that motion_forward refers to (scene frame + 1)"),
    "next_clip_from_world": ((4, 4), torch.float64, "clip of that camera, no jitter"),
}

SHADING_MODEL = (
    "Lambertian. L = albedo * (direct / pi + ambient * (1 - ao)) at hit pixels, 0 at background. "
    "direct = sum over the scene's lights of E_k * V_k: E_k the unshadowed irradiance "
    "(directional: I max(0, n.-d); point/spot: I max(0, n.w)/r^2, 0 outside a spot cone; rect area "
    "light: its centre as a point of intensity L*A*max(0, n_L.-w), i.e. L A cos_L cos / r^2), n the "
    "shading normal; V_k the visibility: data_gen.reference.hard_shadow (exact, 0/1) for point, spot "
    "and directional lights, data_gen.reference.area_shadow (visible fraction of the rectangle) for "
    "area lights. ao = data_gen.reference.ambient_occlusion (cosine-weighted, geometric normal, "
    "max_distance = ao_distance * scene bounding radius). noisy: area_shadow with 1 sample and 1 AO "
    "ray per pixel (fresh seeds every frame); reference: reference_samples of each (stratified); "
    "E[noisy] = reference. stable: tctorch.core.accumulate.ReprojectionCache(alpha) over noisy with the "
    "frame's G-buffer and camera, reset at every cut."
)


def sequence_layout(settings: DatasetSettings) -> dict[str, dict]:
    """Every key of a dataset sequence file: ``{key: {"dtype", "shape", "meaning", "background"}}``.

    ``dtype`` is a torch dtype; the first dim of every key is ``T`` (all keys are per frame).
    """
    t, h, w = settings.frames, settings.height, settings.width
    half = settings.compress

    def img_dtype(k, dtype):
        return torch.float16 if half and k in FLOAT16_LAYERS else dtype

    out: dict[str, dict] = {}
    for k, (c, dtype, meaning, bg) in IMAGE_KEYS.items():
        out[k] = {"dtype": img_dtype(k, dtype), "shape": (t, c, h, w), "meaning": meaning, "background": bg}
    for k, (c, meaning, bg) in SHADING_KEYS.items():
        out[k] = {"dtype": img_dtype(k, torch.float32), "shape": (t, c, h, w), "meaning": meaning,
                  "background": bg}
    for k, (shape, dtype, meaning) in {**CAMERA_KEYS, **EXTRA_FRAME_KEYS}.items():
        out[k] = {"dtype": dtype, "shape": (t, *shape), "meaning": meaning, "background": "--"}
    f = settings.lowres
    if f:
        for k in LOWRES_KEYS:
            src = out[k]
            out[f"lowres{f}_{k}"] = {
                "dtype": src["dtype"], "shape": (t, src["shape"][1], h // f, w // f),
                "meaning": f"{k} decimated by {f} (pixel (f i + f//2, f j + f//2))"
                           + (f", divided by {f} (low-res pixels)" if k in MOTION_KEYS else ""),
                "background": src["background"]}
        out[f"lowres{f}_jitter"] = {"dtype": torch.float64, "shape": (t, 2), "background": "--",
                                    "meaning": "jitter of the decimated image in its own pixels"}
        out[f"lowres{f}_intrinsics"] = {"dtype": torch.float64, "shape": (t, 3, 3), "background": "--",
                                        "meaning": "K of the decimated image (K with rows 0-1 divided by f)"}
    return out


def _layers_json(layout: dict[str, dict]) -> str:
    return json.dumps({k: {"dtype": str(v["dtype"]).replace("torch.", ""), "shape": list(v["shape"]),
                           "meaning": v["meaning"], "background": v["background"]}
                       for k, v in sorted(layout.items())}, sort_keys=True, separators=(",", ":"))


def _lights_json(scene) -> str:
    out = []
    for li in scene.lights:
        d = {"type": type(li).__name__}
        for k, v in vars(li).items():
            d[k] = v.tolist() if hasattr(v, "tolist") else v
        out.append(d)
    return json.dumps(out, sort_keys=True, separators=(",", ":"))


def _decimate(x: torch.Tensor, f: int) -> torch.Tensor:
    """Pixel ``(f i + f // 2, f j + f // 2)`` of every ``f x f`` block of ``(C, H, W)``."""
    o = f // 2
    return x[:, o::f, o::f].contiguous()


def lowres_jitter(jitter: torch.Tensor, factor: int) -> torch.Tensor:
    """Jitter ``(..., 2)`` of the decimated image, in its own pixels.

    The decimated pixel ``(i, j)`` is high-res pixel ``(f i + o, f j + o)`` (``o = f // 2``),
    whose ray passes through ``x = f j + o + 0.5 + jx``, i.e. low-res ``x / f = j + 0.5 +
    ((o + 0.5) / f - 0.5 + jx / f)``: exactly a low-res render with that jitter.

    >>> lowres_jitter(torch.zeros(2, dtype=torch.float64), 2).tolist()
    [0.25, 0.25]
    """
    o = factor // 2
    return jitter / factor + ((o + 0.5) / factor - 0.5)


def _metadata(spec: SequenceSpec, scene, layout) -> dict[str, str]:
    s = spec.settings
    return {
        "format": FORMAT, "format_version": str(FORMAT_VERSION),
        "scene": spec.scene, "sequence_index": str(spec.index), "seed": str(spec.seed),
        "base_seed": str(s.seed), "start_frame": str(spec.start_frame),
        "scene_frames": json.dumps(spec.scene_frames()), "cuts": json.dumps(list(spec.cuts)),
        "frames": str(s.frames), "width": str(s.width), "height": str(s.height),
        "size": f"{s.width}x{s.height}", "fps": repr(float(scene.fps)),
        "jitter": "true" if s.jitter else "false",
        "code_version": spec.code_version, "tctorch_version": tctorch.__version__,
        "settings": json.dumps(s.sequence_json(), sort_keys=True, separators=(",", ":")),
        "settings_hash": spec.settings_hash,
        "conventions": CONVENTIONS + "; cut[t] True: frame t does not continue frame t-1 (motion and "
                       "prev_depth still refer to the camera of scene frame - 1, not to frame t-1 of the file)",
        "shading_model": SHADING_MODEL, "lights": _lights_json(scene),
        "ambient": repr(float(s.ambient)), "alpha": repr(float(s.alpha)),
        "reference_samples": str(s.reference_samples),
        "seeds": "per frame t: derive_seed(seed, purpose, t[, light]) with purpose in "
                 "shadow, shadow-reference, ao, ao-reference (data_gen.dataset.derive_seed)",
        "layers": _layers_json(layout),
        "created_by": "data_gen.dataset.generate_sequence",
    }


def shade_frame(renderer: Renderer, gbuffer, time: float, seed: int, frame: int, samples: int,
                ao_distance: float, ambient: float) -> dict[str, torch.Tensor]:
    """The dataset's shading of one rendered frame (batch 1): noisy and reference, with components.

    Args:
        renderer: the scene's :class:`~data_gen.raycast.Renderer`.
        gbuffer: the frame's :class:`tctorch.GBuffer` (``B = 1``) from that renderer.
        time: its scene time, seconds.
        seed, frame: the sequence seed and the frame index in the sequence; the random numbers
            of the frame come from :func:`derive_seed` ``(seed, purpose, frame[, light])``.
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
        e = light_irradiance(light, gbuffer.position, gbuffer.normal, gbuffer.hit)
        if isinstance(light, RectLight):
            v1 = area_shadow(renderer, gbuffer, light, time, samples=1,
                             seed=derive_seed(seed, "shadow", frame, li))
            vn = area_shadow(renderer, gbuffer, light, time, samples=samples,
                             seed=derive_seed(seed, "shadow-reference", frame, li))
        else:
            v1 = vn = hard_shadow(renderer, gbuffer, light, time)
        direct_noisy += e * v1
        direct_ref += e * vn
    ao1 = ambient_occlusion(renderer, gbuffer, time, rays=1, max_distance=ao_distance,
                            seed=derive_seed(seed, "ao", frame))
    aon = ambient_occlusion(renderer, gbuffer, time, rays=samples, max_distance=ao_distance,
                            seed=derive_seed(seed, "ao-reference", frame))
    return {"noisy": compose_shading(gbuffer.albedo, direct_noisy, ao1, ambient, gbuffer.hit),
            "reference": compose_shading(gbuffer.albedo, direct_ref, aon, ambient, gbuffer.hit),
            "direct_noisy": direct_noisy, "direct_reference": direct_ref,
            "ao_noisy": ao1, "ao_reference": aon}


def generate_sequence(spec: SequenceSpec, frame_callback: Callable[[int], None] | None = None) -> dict:
    """Render, shade, accumulate and write one sequence file; return its manifest entry.

    Memory: one frame of G-buffer and shading layers, the cache's history, and the renderer;
    frames go to the file as they are made (:class:`~data_gen.export.StreamingSafetensorsWriter`).
    ``frame_callback(t)`` is called after each written frame (progress bars).
    """
    s = spec.settings
    if spec.code_version and spec.code_version != code_version():
        raise RuntimeError(f"{spec.file}: this worker runs code {code_version()!r} but the run was planned "
                           f"with {spec.code_version!r}; install the same tctorch/data_gen everywhere")
    restore_malloc_thresholds()
    threads_before = torch.get_num_threads()
    torch.set_num_threads(GENERATOR_TORCH_THREADS)
    try:
        scene = get_scene(spec.scene)
        renderer = Renderer(scene, threads=spec.threads)
        layout = sequence_layout(s)
        writer = StreamingSafetensorsWriter(
            spec.path, {k: (v["dtype"], v["shape"]) for k, v in layout.items()}, _metadata(spec, scene, layout))
        try:
            _render_into(spec, scene, renderer, layout, writer, frame_callback)
            digest, size = writer.commit()
        except BaseException:
            writer.abort()
            raise
    finally:
        torch.set_num_threads(threads_before)
    return {"file": spec.file, "scene": spec.scene, "index": spec.index, "seed": spec.seed,
            "start_frame": spec.start_frame, "frames": s.frames, "width": s.width, "height": s.height,
            "cuts": list(spec.cuts), "bytes": size, "sha256": digest, "settings_hash": spec.settings_hash,
            "keys": {k: {"dtype": ST_DTYPE_NAMES[v["dtype"]], "shape": list(v["shape"])}
                     for k, v in sorted(layout.items())}}


def _render_into(spec: SequenceSpec, scene, renderer, layout, writer, frame_callback) -> None:
    """The frame loop of :func:`generate_sequence`: render, shade, accumulate, write."""
    s = spec.settings
    h, w, f_low = s.height, s.width, s.lowres
    cache = ReprojectionCache(accumulate=AccumulateSettings(alpha=s.alpha))
    scene_frames = spec.scene_frames()
    n_ref = s.reference_samples
    ao_distance = s.ao_distance * renderer.scale

    def put(key, t, x):
        writer.write(key, t, x.to(layout[key]["dtype"]))

    for a, b in segments(s.frames, spec.cuts):
        stream = FrameStream()  # a new segment: no history across the cut
        frames = render_sequence(scene, b - a, w, h, jitter=s.jitter, start=scene_frames[a], renderer=renderer)
        for t, (k, cam, gb) in zip(range(a, b), frames):
            time_k = scene.time(k)
            shaded = shade_frame(renderer, gb, time_k, spec.seed, t, n_ref, ao_distance, s.ambient)
            noisy = shaded["noisy"]
            stable = cache.update(stream.next(gb, cam), noisy)
            layers = {**shaded, "stable": stable, "history_length": cache.length}
            for key, x in layers.items():
                put(key, t, x[0])
            for key in IMAGE_KEYS:
                put(key, t, getattr(gb, key)[0])
            prev = scene.camera(k - 1, w, h)
            nxt = scene.camera(k + 1, w, h)
            cams = {
                "view_from_world": cam.view_from_world, "clip_from_world": cam.clip_from_world(False),
                "intrinsics": cam.intrinsics, "jitter": cam.jitter,
                "time": torch.tensor([time_k], dtype=torch.float64),
                "cut": torch.tensor([t == a], dtype=torch.bool),
                "scene_frame": torch.tensor([k], dtype=torch.int64),
                "world_from_view": cam.world_from_view, "clip_from_view": cam.clip_from_view(False),
                "clip_from_world_jittered": cam.clip_from_world(True),
                "prev_view_from_world": prev.view_from_world, "prev_clip_from_world": prev.clip_from_world(False),
                "next_view_from_world": nxt.view_from_world, "next_clip_from_world": nxt.clip_from_world(False),
            }
            for key, v in cams.items():
                put(key, t, v[0])
            if f_low:
                for key in LOWRES_KEYS:
                    x = _decimate((layers[key] if key in layers else getattr(gb, key))[0], f_low)
                    if key in MOTION_KEYS:
                        x = x / f_low
                    put(f"lowres{f_low}_{key}", t, x)
                put(f"lowres{f_low}_jitter", t, lowres_jitter(cam.jitter[0], f_low))
                kl = cam.intrinsics[0].clone()
                kl[:2] /= f_low
                put(f"lowres{f_low}_intrinsics", t, kl)
            del gb
            if frame_callback is not None:
                frame_callback(t)


# ---------------------------------------------------------------------------------- command line
def _int_list(text: str) -> tuple[int, ...]:
    import argparse
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated frame numbers, got {text!r}") from None


def _name_list(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def add_dataset_arguments(p) -> None:
    """Add the ``tcgen dataset`` options to an ``argparse`` parser ``p``."""
    from .cli import non_negative_int, parse_size, positive_float, positive_int
    d = DatasetSettings()
    p.add_argument("--scenes", type=_name_list, default=d.scenes, metavar="A,B",
                   help=f"comma-separated built-in scenes (default {','.join(d.scenes)})")
    p.add_argument("--sequences", type=positive_int, default=d.sequences, metavar="N",
                   help=f"sequences per scene (default {d.sequences})")
    p.add_argument("--frames", type=positive_int, default=d.frames, metavar="T",
                   help=f"frames per sequence (default {d.frames})")
    p.add_argument("--size", type=parse_size, default=(d.width, d.height), metavar="WxH",
                   help=f"image size in pixels (default {d.width}x{d.height})")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory (created)")
    p.add_argument("--seed", type=non_negative_int, default=d.seed, help="base seed (default 0)")
    p.add_argument("--workers", type=positive_int, default=2,
                   help="local worker processes; 1 runs in this process (default 2)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler address (tcp://host:8786): run the sequences on that cluster")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="ray-casting threads per task (default cpu_count // workers; 1 with --scheduler)")
    p.add_argument("--retries", type=non_negative_int, default=2,
                   help="retries of a failed sequence (default 2)")
    p.add_argument("--compress", action="store_true",
                   help="store shading, albedo and normal layers as float16")
    p.add_argument("--lowres", type=non_negative_int, default=d.lowres, metavar="F",
                   help="also store F-times decimated noisy and G-buffer layers (0: none)")
    p.add_argument("--cut-at", type=_int_list, default=d.cut_at, metavar="F1,F2",
                   help="frames where every sequence's camera cuts (default none)")
    p.add_argument("--cut-probability", type=float, default=d.cut_probability, metavar="P",
                   help="chance that a sequence gets one more cut at a seeded random frame (default 0)")
    p.add_argument("--cut-jump", type=positive_int, default=d.cut_jump,
                   help=f"scene frames skipped at a cut (default {d.cut_jump})")
    p.add_argument("--reference-samples", type=positive_int, default=d.reference_samples, metavar="N",
                   help=f"light samples and AO rays of the reference, a perfect square (default {d.reference_samples})")
    p.add_argument("--ao-distance", type=positive_float, default=d.ao_distance,
                   help=f"AO ray length, fraction of the scene radius (default {d.ao_distance:g})")
    p.add_argument("--ambient", type=float, default=d.ambient, help=f"ambient radiance (default {d.ambient:g})")
    p.add_argument("--alpha", type=positive_float, default=d.alpha,
                   help=f"EMA weight of the stable frame (default {d.alpha:g})")
    p.add_argument("--no-jitter", action="store_true", help="no sub-pixel jitter")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def cmd_dataset(args) -> int:
    """Run ``tcgen dataset`` from parsed arguments; prints the summary; returns 0."""
    w, h = args.size
    settings = DatasetSettings(
        scenes=args.scenes, sequences=args.sequences, frames=args.frames, width=w, height=h,
        seed=args.seed, jitter=not args.no_jitter, cut_at=args.cut_at,
        cut_probability=args.cut_probability, cut_jump=args.cut_jump,
        reference_samples=args.reference_samples, ao_distance=args.ao_distance, ambient=args.ambient,
        alpha=args.alpha, lowres=args.lowres, compress=args.compress)
    for name in settings.scenes:
        get_scene(name)  # an unknown scene fails before any work
    summary = generate_dataset(args.out, settings, workers=args.workers, scheduler=args.scheduler,
                               threads=args.threads, retries=args.retries, progress=not args.quiet)
    print(format_summary(summary))
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m data_gen.dataset ...``: the same as ``tcgen dataset ...``."""
    import argparse

    from tctorch.core.errors import TctorchError
    p = argparse.ArgumentParser(prog="tcgen dataset", description=__doc__.split("\n")[0])
    add_dataset_arguments(p)
    args = p.parse_args(argv)
    try:
        return cmd_dataset(args)
    except TctorchError as e:
        print(f"tcgen dataset: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

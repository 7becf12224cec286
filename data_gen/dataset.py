"""Datasets of temporally stable frames: deterministic, resumable, crash-safe generation.

``tcgen dataset`` (:func:`generate_dataset`) writes a directory of sequence files plus
``manifest.json``, read back by :class:`tctorch.utils.data.SequenceDataset`. Per frame a file holds the
G-buffer, motion and camera keys of :mod:`data_gen.export`'s sequence file, and on top of them
1-sample noisy shading, its converged reference, the temporally stable frame that
:class:`tctorch.core.cache.ReprojectionCache` makes from the noisy samples, the shading's
components, camera-cut flags, every camera matrix, optional decimated low-resolution copies and
string metadata (conventions, scene, seed, code version, settings). The README's "Datasets"
section documents every key and its shape (:mod:`data_gen.dataset_file`);
:data:`data_gen.shading_model.SHADING_MODEL` states the shading.

This module is the generation entry: the settings (:class:`DatasetSettings`), the plan of a
dataset (:func:`plan`), one sequence (:func:`generate_sequence`) and a whole dataset
(:func:`generate_dataset`). It stands on :mod:`data_gen.seeding`, :mod:`data_gen.code_version`,
:mod:`data_gen.manifest`, :mod:`data_gen.scheduling`, :mod:`data_gen.shading_model`,
:mod:`data_gen.dataset_file` and :mod:`data_gen.malloc_tuning`; the command line is
:mod:`data_gen.cli`.

* Deterministic: a sequence's random numbers come from seeds derived from (scene, sequence index,
  base seed) and the frame (:func:`~data_gen.seeding.derive_seed`); the file bytes do not depend
  on the worker count, thread count, scheduler or completion order; no timestamps are written.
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

import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, fields

import torch

from tctorch import FrameStream, ReprojectionCache
from tctorch.core.accumulate import DEFAULT_ALPHA, AccumulateSettings
from tctorch.core.checks import check_int, check_range
from tctorch.core.errors import SettingsError
from tctorch.utils.data import MANIFEST_NAME, segments

from .code_version import code_version
from .dataset_file import (
    FORMAT_VERSION,
    LOWRES_KEYS,
    MOTION_KEYS,
    decimate,
    lowres_jitter,
    sequence_layout,
    sequence_metadata,
)
from .export import IMAGE_KEYS, ST_DTYPE_NAMES, StreamingSafetensorsWriter
from .malloc_tuning import restore_malloc_thresholds
from .manifest import DirectoryLock, is_complete, read_manifest_or_empty, remove_temporaries, write_manifest
from .raycast import Renderer, render_sequence
from .scene_file import is_scene_path, load_scene, scene_file_digest, scene_label
from .scenes import get_scene
from .scheduling import run_dask, run_local
from .seeding import SEED_BITS, derive_seed
from .shading_model import shade_frame

# ------------------------------------------------------------------------------------- settings
DEFAULT_START_SPREAD = 240  # frames (10 s at 24 fps): range of the seeded start of each sequence
DEFAULT_CUT_JUMP = 97  # scene-clock frames skipped at a cut: prime, so the camera lands elsewhere on a periodic path
GENERATOR_TORCH_THREADS = 1  # torch intra-op threads while generating: the renderer's threads do the
#                              parallel work (ray casting); more OpenMP threads spin-wait beside them
#                              and multiply the shading's CPU time
DATASET_ONLY_FIELDS = ("scenes", "sequences")  # settings of the whole dataset, not of one sequence


@dataclass(frozen=True)
class DatasetSettings:
    """What a dataset holds (all of it goes into every file's metadata and the manifest)."""

    scenes: tuple[str, ...] = ("orbit",)  # built-in scene names (data_gen.scenes.get_scene) or scene
    #                                       files (data_gen.scene_file: .toml, .json, .glb, .obj, ...)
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
    alpha: float = DEFAULT_ALPHA  # EMA weight of the ReprojectionCache that makes the stable frame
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
            check_int(getattr(self, name), name, lo)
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
        scene_file: absolute path of the scene file when ``scene`` came from one (``scene`` is
            then its label, :func:`data_gen.scene_file.scene_label`), else "".
        scene_sha256: :func:`data_gen.scene_file.scene_file_digest` of that file when planned
            (its bytes and those of the meshes it references), else "".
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
    scene_file: str = ""
    scene_sha256: str = ""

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
        out = {"settings": self.settings.sequence_json(), "scene": self.scene, "index": self.index,
               "seed": self.seed, "start_frame": self.start_frame, "cuts": list(self.cuts), "file": self.file,
               "code_version": self.code_version, "format_version": FORMAT_VERSION}
        if self.scene_sha256:  # an edited scene file is another dataset, wherever the file lives
            out["scene_sha256"] = self.scene_sha256
        return out

    @property
    def settings_hash(self) -> str:
        raw = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(raw.encode("utf-8")).hexdigest()


def plan(settings: DatasetSettings, out: str, threads: int = 1) -> list[SequenceSpec]:
    """The sequences of a dataset, in manifest order (scene by scene, then index)."""
    out = os.path.abspath(out)
    specs, version = [], code_version()
    sources = scene_sources(settings.scenes)
    for scene in settings.scenes:
        label, scene_file, digest = sources[scene]
        for i in range(settings.sequences):
            seed = derive_seed("tcgen-sequence", label, i, settings.seed)
            start = derive_seed("start", seed) % settings.start_spread
            cuts = set(settings.cut_at)
            if derive_seed("cut", seed) < settings.cut_probability * (1 << SEED_BITS):
                cuts.add(1 + derive_seed("cut-frame", seed) % (settings.frames - 1))
            specs.append(SequenceSpec(settings, label, i, seed, start, tuple(sorted(cuts)), out,
                                      f"{label}_{i:04d}.safetensors", threads, version, scene_file, digest))
    return specs


def scene_sources(scenes) -> dict[str, tuple[str, str, str]]:
    """``{entry: (label, absolute scene file or "", its digest or "")}`` for ``DatasetSettings.scenes``.

    A built-in name is its own label; a scene file's label is its stem. Two entries with one label
    would write the same file names: refused.
    """
    out, seen = {}, {}
    for name in scenes:
        if is_scene_path(name):
            path = os.path.abspath(name)
            out[name] = (scene_label(path), path, scene_file_digest(path))
        else:
            out[name] = (name, "", "")
        label = out[name][0]
        if label in seen:
            raise SettingsError(f"scenes: {seen[label]!r} and {name!r} both make files named {label}_NNNN; "
                                f"rename one scene file")
        seen[label] = name
    return out


# ------------------------------------------------------------------------------------ sequence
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
        scene = _scene_of(spec)
        renderer = Renderer(scene, threads=spec.threads)
        layout = sequence_layout(s)
        writer = StreamingSafetensorsWriter(spec.path, {k: (v["dtype"], v["shape"]) for k, v in layout.items()},
                                            sequence_metadata(spec, scene, layout))
        try:
            _render_into(spec, scene, renderer, layout, writer, frame_callback)
            digest, size = writer.commit()
        except BaseException:
            writer.abort()
            raise
    finally:
        torch.set_num_threads(threads_before)
    entry = {"file": spec.file, "scene": spec.scene, "index": spec.index, "seed": spec.seed,
             "start_frame": spec.start_frame, "frames": s.frames, "width": s.width, "height": s.height,
             "cuts": list(spec.cuts), "bytes": size, "sha256": digest, "settings_hash": spec.settings_hash,
             "format_version": FORMAT_VERSION,
             "keys": {k: {"dtype": ST_DTYPE_NAMES[v["dtype"]], "shape": list(v["shape"])}
                      for k, v in sorted(layout.items())}}
    if spec.scene_file:
        entry["scene_sha256"] = spec.scene_sha256
    return entry


def _scene_of(spec: SequenceSpec):
    """The scene of a spec: built in, or loaded from its file, which must still be the planned one."""
    if not spec.scene_file:
        return get_scene(spec.scene)
    now = scene_file_digest(spec.scene_file)
    if now != spec.scene_sha256:
        raise SettingsError(f"{spec.scene_file}: the scene file (or a mesh it references) changed after the run "
                            f"was planned (sha256 {now[:12]}, planned {spec.scene_sha256[:12]})")
    return load_scene(spec.scene_file)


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
                    x = decimate((layers[key] if key in layers else getattr(gb, key))[0], f_low)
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


# ------------------------------------------------------------------------------------- dataset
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
            least 1) locally, 1 on a Dask cluster (one task per Dask worker thread). torch runs
            single-threaded in a worker (``GENERATOR_TORCH_THREADS``).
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
    check_int(workers, "workers", 1)
    check_int(retries, "retries", 0)
    if threads is None:
        threads = 1 if scheduler is not None else max(1, (os.cpu_count() or 1) // workers)
    check_int(threads, "threads", 1)
    task = task or generate_sequence
    out = os.path.abspath(out)
    os.makedirs(out, exist_ok=True)
    from tqdm import tqdm

    with DirectoryLock(out):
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
                run_dask(todo, task, scheduler, retries, on_done)
            else:
                run_local(todo, task, workers, retries, on_done,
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


__all__ = ["DATASET_ONLY_FIELDS", "DEFAULT_CUT_JUMP", "DEFAULT_START_SPREAD", "GENERATOR_TORCH_THREADS",
           "DatasetSettings", "SequenceSpec", "format_summary", "generate_dataset", "generate_sequence", "plan",
           "scene_sources"]

"""The command line, ``tcgen`` (console script ``data_gen.cli:main``).

Subcommands:

* ``tcgen render --scene orbit --frames 16 --size 320x240 --out DIR [--seed S] [--no-jitter]``
  renders a sequence file ``DIR/<scene>_seed<S>.safetensors`` (see :mod:`data_gen.export`) with
  a progress bar and prints a summary. ``--scene`` is a built-in scene or a scene file
  (:mod:`data_gen.scene_file`: a ``.toml`` / ``.json`` description or a mesh / scene file such
  as ``.glb``, ``.obj``, ``.ply``; ``<scene>`` is then the file's stem).
* ``tcgen demo --out DIR [--scene orbit] [--frames 8] [--size 320x240]``: the main job. Renders
  the default animated scene to a sequence file, reads it back, and writes
  ``DIR/contact_sheet.png`` and ``DIR/report.md`` (:mod:`data_gen.report`: G-buffer layers,
  motion, ray-traced AO and shadows, timings).
* ``tcgen info FILE``: the keys, shapes and metadata of a sequence file.
* ``tcgen dataset --scenes orbit,cornell --sequences N --frames T --size WxH --out DIR`` (options:
  :func:`add_dataset_arguments`; generation: :mod:`data_gen.dataset`): a resumable dataset of
  noisy / reference / stable frames; ``--scenes`` takes built-in names and scene files.

Bad input (unknown scene, a size such as ``0x5`` or ``abc``, frames < 1) exits with code 2 and
an argparse message; library errors about settings (``tctorch.core.errors.TctorchError``) also exit
with 2 and a one-line message, as do paths that cannot be created or read and a full disk
(``OSError``), and a size or frame count too large for the memory. ``main(argv)`` returns the exit
code, so tests call it directly.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

from tctorch.core.errors import TctorchError

__all__ = [
    "DEFAULT_SIZE", "DEFAULT_RENDER_FRAMES", "DEFAULT_DEMO_FRAMES", "parse_size", "positive_int",
    "non_negative_int", "positive_float", "perfect_square", "scene_arg", "scene_name_or_file", "int_list",
    "name_list",
    "add_dataset_arguments", "build_parser", "cmd_render", "cmd_demo", "cmd_info", "cmd_dataset", "main",
]

DEFAULT_SIZE = (320, 240)
DEFAULT_RENDER_FRAMES = 16
DEFAULT_DEMO_FRAMES = 8


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> ``(W, H)``, both positive ints; raises ``argparse.ArgumentTypeError``.

    >>> parse_size("320x240")
    (320, 240)
    """
    parts = text.lower().split("x")
    try:
        if len(parts) != 2:
            raise ValueError
        w, h = int(parts[0]), int(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 320x240, got {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"width and height must be positive, got {text!r}")
    return w, h


def positive_int(text: str) -> int:
    """An int >= 1 for argparse."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {v}")
    return v


def non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {v}")
    return v


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return v


def perfect_square(text: str) -> int:
    """A positive perfect square (n x n light strata) for argparse."""
    v = positive_int(text)
    if math.isqrt(v) ** 2 != v:
        raise argparse.ArgumentTypeError(f"expected a perfect square (16, 64, 256, ...), got {v}")
    return v


def scene_arg(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` for a scene builder keyword; VALUE is parsed as JSON if it can be."""
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (e.g. subdivisions=5), got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def scene_name_or_file(text: str) -> str:
    """A built-in scene name or the path of a scene file (:func:`data_gen.scene_file.is_scene_path`)."""
    from .scene_file import is_scene_path
    from .scenes import SCENE_NAMES
    if text in SCENE_NAMES or is_scene_path(text):
        return text
    raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {', '.join(SCENE_NAMES)}, or a "
                                     f"scene file: .toml, .json, .glb, .gltf, .obj, .ply, .stl, .off)")


def int_list(text: str) -> tuple[int, ...]:
    """``"3,8"`` -> ``(3, 8)`` (frame numbers) for argparse; empty items are skipped."""
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated frame numbers, got {text!r}") from None


def name_list(text: str) -> tuple[str, ...]:
    """``"orbit, cornell"`` -> ``("orbit", "cornell")`` for argparse; empty items are skipped."""
    return tuple(x.strip() for x in text.split(",") if x.strip())


def add_dataset_arguments(p) -> None:
    """Add the ``tcgen dataset`` options to an ``argparse`` parser ``p`` (defaults: :class:`DatasetSettings`)."""
    from .dataset import DatasetSettings
    d = DatasetSettings()
    p.add_argument("--scenes", type=name_list, default=d.scenes, metavar="A,B",
                   help=f"comma-separated built-in scenes and scene files (.toml, .json, .glb, .obj, "
                        f".ply, ...; default {','.join(d.scenes)})")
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
    p.add_argument("--cut-at", type=int_list, default=d.cut_at, metavar="F1,F2",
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


def build_parser() -> argparse.ArgumentParser:
    from .scenes import DEFAULT_SCENE, SCENE_NAMES

    p = argparse.ArgumentParser(
        prog="tcgen",
        description="tctorch data generator: ray-cast G-buffers and motion vectors of animated scenes "
                    "with Embree and write them as safetensors sequence files.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", title="commands")

    def common(sp, frames):
        sp.add_argument("--scene", default=DEFAULT_SCENE, type=scene_name_or_file, metavar="NAME|FILE",
                        help=f"built-in scene ({', '.join(SCENE_NAMES)}; default {DEFAULT_SCENE}) or a "
                             f"scene file: a .toml / .json description or a mesh file (.glb, .obj, .ply, ...)")
        sp.add_argument("--frames", type=positive_int, default=frames, help=f"frames to render (default {frames})")
        sp.add_argument("--size", type=parse_size, default=DEFAULT_SIZE, metavar="WxH",
                        help="image size in pixels (default {}x{})".format(*DEFAULT_SIZE))
        sp.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
        sp.add_argument("--seed", type=non_negative_int, default=0,
                        help="clip of the animation: frames start at seed * frames (default 0)")
        sp.add_argument("--no-jitter", action="store_true", help="no sub-pixel jitter")
        sp.add_argument("--threads", type=positive_int, default=2, help="ray-casting threads (default 2)")
        sp.add_argument("--scene-arg", type=scene_arg, action="append", default=[], metavar="KEY=VALUE",
                        help="scene builder keyword, e.g. subdivisions=5 for sculpture (repeatable)")
        sp.add_argument("--quiet", action="store_true", help="no progress bar")

    r = sub.add_parser("render", help="render a sequence file", description="Render a sequence file "
                       "DIR/<scene>_seed<S>.safetensors and print a summary.")
    common(r, DEFAULT_RENDER_FRAMES)
    d = sub.add_parser("demo", help="the main job: sequence file, contact sheet and report",
                       description="Render a sequence, then write DIR/contact_sheet.png and DIR/report.md "
                                   "with the G-buffer layers, motion and ray-traced AO and shadows.")
    common(d, DEFAULT_DEMO_FRAMES)
    from .report_context import DEFAULT_AO_DISTANCE, DEFAULT_AO_RAYS, DEFAULT_AREA_SAMPLES
    d.add_argument("--ao-rays", type=positive_int, default=DEFAULT_AO_RAYS,
                   help=f"ground-truth AO rays per pixel (default {DEFAULT_AO_RAYS})")
    d.add_argument("--ao-distance", type=positive_float, default=DEFAULT_AO_DISTANCE,
                   help=f"AO max distance, world units (default {DEFAULT_AO_DISTANCE:g})")
    d.add_argument("--area-samples", type=perfect_square, default=DEFAULT_AREA_SAMPLES,
                   help=f"area-light samples per pixel, a perfect square (default {DEFAULT_AREA_SAMPLES})")
    i = sub.add_parser("info", help="print the keys and metadata of a sequence file")
    i.add_argument("file", help="a .safetensors sequence file")
    add_dataset_arguments(sub.add_parser(
        "dataset", help="generate a dataset of temporally stable frames (resumable, local or Dask)",
        description="Generate DIR/manifest.json and one sequence file per (scene, sequence): G-buffers, "
                    "noisy, reference and temporally stable shading (README, Datasets)."))
    return p


def _summary(info, tensors) -> str:
    import torch
    hit = tensors["hit"]
    mag = torch.linalg.vector_norm(tensors["motion"], dim=1, keepdim=True)[hit]
    rs = sorted(info.render_seconds)
    return "\n".join([
        f"wrote {info.path}",
        f"  {info.frames} frames of {info.width}x{info.height}, {info.bytes / 1e6:.2f} MB",
        f"  render: median {rs[len(rs) // 2] * 1e3:.0f} ms/frame, total {info.total_seconds:.2f} s",
        f"  hit fraction {float(hit.float().mean()):.3f}, mean |motion| "
        f"{float(mag.mean()) if mag.numel() else 0.0:.3f} px",
    ])


def _write(args):
    from .export import read_sequence, sequence_file_name, write_sequence
    from .raycast import Renderer
    from .scene_file import is_scene_path, scene_label
    from .scenes import get_scene
    w, h = args.size
    kw = dict(args.scene_arg)
    renderer = Renderer(get_scene(args.scene, **kw), threads=args.threads)  # bad options fail before any output
    os.makedirs(args.out, exist_ok=True)
    label = scene_label(args.scene) if is_scene_path(args.scene) else args.scene
    path = os.path.join(args.out, sequence_file_name(label, args.seed))
    info = write_sequence(path, args.scene, args.frames, w, h, seed=args.seed, jitter=not args.no_jitter,
                          progress=not args.quiet, renderer=renderer, **kw)
    tensors, metadata = read_sequence(path)
    return renderer, info, tensors, metadata


def cmd_render(args) -> int:
    _, info, tensors, _ = _write(args)
    print(_summary(info, tensors))
    return 0


def cmd_demo(args) -> int:
    from .report import ReportContext, build_report
    t0 = time.perf_counter()
    renderer, info, tensors, metadata = _write(args)
    print(_summary(info, tensors))
    ctx = ReportContext(out_dir=args.out, scene_name=args.scene, renderer=renderer, info=info, tensors=tensors,
                        metadata=metadata, frame=args.frames // 2, ao_rays=args.ao_rays,
                        area_samples=args.area_samples, ao_distance=args.ao_distance)
    report, failed = build_report(ctx)
    print(f"wrote {os.path.join(args.out, 'contact_sheet.png')}")
    print(f"wrote {report}")
    print(f"demo finished in {time.perf_counter() - t0:.1f} s")
    if failed:
        print(f"tcgen: error: report sections failed: {', '.join(failed)} (see {report})", file=sys.stderr)
        return 1
    return 0


def cmd_info(args) -> int:
    from .export import read_sequence
    tensors, meta = read_sequence(args.file)
    print(f"{args.file}: {os.path.getsize(args.file) / 1e6:.2f} MB")
    for k in sorted(tensors):
        t = tensors[k]
        print(f"  {k:20s} {str(tuple(t.shape)):22s} {str(t.dtype).replace('torch.', '')}")
    for k in sorted(meta):
        if k not in ("layers", "conventions"):
            print(f"  {k}: {meta[k]}")
    return 0


def cmd_dataset(args) -> int:
    """Run ``tcgen dataset`` from parsed arguments; prints the summary; returns 0."""
    from .dataset import DatasetSettings, format_summary, generate_dataset
    from .scenes import get_scene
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
    """Entry point; returns the exit code (argparse exits with 2 on bad input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        print("tcgen: error: a command is required (render, demo, info, dataset)", file=sys.stderr)
        return 2
    try:
        return {"render": cmd_render, "demo": cmd_demo, "info": cmd_info, "dataset": cmd_dataset}[args.command](args)
    except TctorchError as e:
        print(f"tcgen {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a path that cannot be created or read, a full disk: the user's to fix
        where = f" {e.filename}" if e.filename else ""
        print(f"tcgen {args.command}: error: cannot write or read{where}: {e.strerror or e}", file=sys.stderr)
        return 2
    except (MemoryError, RuntimeError) as e:
        # a size or frame count too large for this machine; torch reports a failed allocation as a
        # RuntimeError, which is a bug (a traceback) whenever it is anything else
        if isinstance(e, RuntimeError) and not _is_allocation_failure(e):
            raise
        print(f"tcgen {args.command}: error: out of memory ({_first_line(e)}); try a smaller --size or fewer "
              f"--frames", file=sys.stderr)
        return 2


def _is_allocation_failure(e: RuntimeError) -> bool:
    text = str(e).lower()
    return "can't allocate memory" in text or "cannot allocate memory" in text or "out of memory" in text


def _first_line(e: BaseException) -> str:
    """The message of ``e`` on one line, its allocator's preamble (``[enforce fail at ...]``) dropped."""
    text = " ".join(str(e).split()) or type(e).__name__
    return text.split("DefaultCPUAllocator: ", 1)[-1]


if __name__ == "__main__":
    sys.exit(main())

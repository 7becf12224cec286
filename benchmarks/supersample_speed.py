"""Speed of AmortizedSupersampler.update: the working tree against a git revision, in one run.

Run:  .venv/bin/python -m benchmarks.supersample_speed [--quick] [--rev REV] [--threads N] [--no-rss]

The frames: data_gen's ``orbit`` scene rendered with the supersampler's jitter schedule
(data_gen.raycast.Renderer, ``prev`` = the previous frame), shaded with benchmarks/supersample.py's
``fbm`` shader; the G-buffers and samples of every size are rendered once, and only ``update``
is timed over them. The old version is the supersampler module of ``--rev`` (default: the
last commit before the speed-up), loaded beside the current one from ``git show``: it runs on
the working tree's other tctorch modules (``tctorch/techniques/supersample.py`` at a revision that
has it, else ``tctorch/supersample.py``, whose relative imports of its siblings resolve in
``tctorch.core``, where they live now). Without git, or in a clone that lacks the revision (a
shallow clone, a source archive), the benchmark prints one ``SKIPPED:`` line and exits with
status 0 (:func:`benchmarks.common.skip`). Per size, rounds alternate old/new (the order flips
every round) over the whole sequence; the figure is the median over all rounds of the per-frame
wall times of frames 1.. (frame 0 has no history to chain), and the speed-up is also given per
round (median old / median new of that round). Also recorded per size: the largest
``|old - new|`` of the outputs (the speed-up must not change results), a per-piece breakdown of
each version (its methods wrapped with timers, time.perf_counter around each piece), and the
peak resident memory that ``update`` adds (``--no-rss`` skips it: each version runs a few frames in
a fresh process, and the peak RSS beyond the RSS after one warm-up frame is reported; Linux only).
At 160x120 the run also times what the filter is weighed against in benchmarks/supersample.py:
1-spp render + shade, and 4x4 supersampling's render + shade.

The machine is shared with other jobs (a 2-core VM): absolute times drift by tens of percent
between minutes, so only the old/new ratios of one run mean much.

Findings (2026-12-14, 1 thread, old = 8586070): 160x120 38.0 -> 14.2 ms (x2.7), 640x480 807 ->
185 ms (x4.4), 1920x1080 13.3 -> 1.63 s (x8.2); outputs identical (max |old - new| 0 at every
size); peak RSS added at 1080p 3552 -> 458 MiB. At 160x120 amortized render + shade + filter is
0.126 of 4x4 supersampling's render + shade. Of the new update, the two reconstructions take
~45 % (they are elementwise torch passes over (target, buffer, pixel) triples, ~25 ns per
triple here), the chain ~25-30 % (half of it the compiled taps and fetch of tctorch.core.reproject),
the signal bound and tctorch.core.accumulate.accumulate ~15 %.

Compiled passes (issue 17 item 5; AMD EPYC AVX2, shared 2-core machine at load 1-2.6,
``--rev 362d86f`` = the torch path of the same algorithm, ``--name supersample_speed_compiled_t1`` /
``_t2``): the tent reconstructions, the chain step after its taps (tap selection, outside test, fetch,
normalisation) and the chain repair as compiled passes (tctorch/core/csrc/supersample_body.h), the
cover's 3x3 window by shifted ORs; outputs identical (max |old - new| 0 at every size). 1 thread:
160x120 32.6 -> 26.7 ms, 640x480 353 -> 192 ms, 1080p 2.37 -> 1.20 s; 2 threads: 28.0 -> 22.7 ms,
282 -> 156 ms, 1.79 -> 0.81 s. What is left at 1080p, 2 threads (of ~660 ms in the breakdown): the
chain 252 ms (most of it the two sets of compiled reprojection taps of tctorch.core.reproject), the two
reconstructions 155 ms, the signal bound 109 ms and accumulate 74 ms (torch), the allowed codes 30 ms
and the cover 15 ms (torch, sparse). The issue's target (<= 150 ms at 1080p on 2 threads) is not met.

Compiled update (issue 17 item 5, ``--rev 980ebae --threads 2 --no-rss --name supersample_speed_fused_t2``;
AMD EPYC AVX2, the 2-core machine shared with another job, load 4.6-5.6): the update of the current buffer
(the signal bound's residual, box and alpha and ``accumulate``, written into the buffer: kernels.ss_update)
and the allowed codes (kernels.ss_allowed) as compiled passes; outputs identical (max |old - new| 0 at
every size). 160x120 20.8 -> 17.3 ms (x1.21, median of rounds x1.47), 640x480 839 -> 762 ms (x1.10,
x1.14), 1080p 2.60 -> 1.45 s (x1.79, x1.80). In the breakdown at 1080p the signal bound + accumulate go
from 352 + 320 ms to 128 ms and the allowed codes from 473 to 38 ms. Under that load the torch pieces slow
down far more than the compiled ones; an earlier run at load 2.6-4.1 (before the allowed codes' rescan
was narrowed) gave 1080p 407 -> 366 ms, with signal bound + accumulate 59 + 42 -> 38 ms. The issue's
1080p target (<= 150 ms on 2 threads) is not met: what is left there (that quieter run's breakdown, ~350
ms) is the chain ~160-210 ms (of it ~95 ms the two sets of compiled reprojection taps of
tctorch.core.reproject, ~60 ms the compiled chain step), the two reconstructions ~100 ms, the update
~38 ms (~15 ms of it the entries' spread, left to torch: its square root is not always the correctly
rounded one, so the kernel could not give its bits), the allowed codes ~12 ms and the cover ~9 ms.

Chain with its taps (issue 17 item 5, ``--rev 1cc10a7 --threads 2 --no-rss --name supersample_speed_chain_t2``;
AMD EPYC AVX2, the 2-core machine shared with other jobs, load 3.2-4.3): the chain's reprojection taps computed
inside its compiled pass (kernels.ss_chain_taps: no index / weight planes written or read back), update's output
in one compiled pass (kernels.ss_output), streaming stores for the reconstructions' outputs and the chain's
displacements; outputs identical (max |old - new| 0 at every size). 160x120 132 -> 78 ms (x1.69, median of
rounds x1.56), 640x480 496 -> 396 ms (x1.25, x1.23), 1080p 1.66 -> 1.35 s (x1.23, x1.21). The old version runs
on the working tree's kernels, so the streaming stores speed it up too; the load also made this run's per-piece
breakdown unusable (one thread of two often descheduled: the cover's small torch ops took 0.12-0.36 s at 1080p
against ~10 ms at load 1-2). Measured apart (each version with its own compiled kernels, 1cc10a7's built from
its tree, alternating processes, minimum over 3 runs of the per-frame median, 1080p): 1 thread 859 -> 529 ms,
the chain 431 -> 180 ms, the reconstructions 224 -> 210, the update 75 -> 65, the allowed codes 31 -> 24, the
cover 17 -> 14 ms; 2 threads 1424 -> 1144 ms, the chain 518 -> 264 ms. A rerun of the command (``--name
supersample_speed_chain_t2_rerun``, load 2.5-4.8: quiet at its start, busy again at 1080p) gave 160x120 12.7 ->
9.3 ms (x1.37), 640x480 124 -> 97 ms (x1.28), 1080p 1.24 -> 1.20 s (x1.04, its breakdown the chain 673 -> 250
ms); outputs identical. The issue's 1080p target (<= 150 ms on 2 threads) is not met.

Reconstruction loads (issue 17 item 5, ``--rev cc42987 --threads 2 --no-rss --name supersample_speed_recon_t2``;
AMD EPYC AVX2, 2 cores shared, load 4.2-4.6): ``kernels.ss_reconstruct`` gathers each buffer's id codes in a loop of
its own and tests them in loops that vectorize (the test had been one scalar loop with the gather, ~45 % of the
output reconstruction's time in a perf annotate), and reads the fields in groups of up to four per pass (each entry's
index loaded once per group: the pass is bound by its scalar loads; AVX2 gathers measured slower on this CPU, groups
of eight too); update keeps the entries' spread, the chain's intact / valid, the output reconstruction's hits and the
allowed codes in work tensors and the background taps' int32 ids for the next frame. The old version runs on the
working tree's kernels, so this run compares the Python side only: 160x120 61.4 -> 48.3 ms (x1.27, median of rounds
x1.25), 640x480 424.0 -> 422.9 ms (x1.00, x1.02), 1080p 374 -> 428 ms (x0.87, x0.84: two rounds, load 4.2); outputs
identical (max |old - new| 0 at every size). The kernel alone (the two ss_reconstruct calls of a 1080p frame of this
benchmark's orbit sequence, float32, 1 thread, thread CPU time, cc42987's build and this one alternating in one
process, minimum of 9): the update's reconstruction (T = 1, K = 4, 7 fields, D = 2) 138 -> 112 ms and the output's
(T = 3, K = 3, 3 fields) 132 -> 94 ms with the test suite on the other core; 115 -> 90 and 119 -> 79 ms in an earlier
pair at lower load; the same bits. What is left of it: the field loads (~85 of the update reconstruction's ~112 ms).
The issue's 1080p target (<= 150 ms on 2 threads) is not met.

Results: benchmarks/results/supersample_speed.json and supersample_speed.png (``--quick``: *_quick.*).
"""

from __future__ import annotations

import argparse
import multiprocessing
import queue
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import torch

from benchmarks import supersample as bench
from benchmarks.common import figure_path, machine_info, skip, write_result
from data_gen.raycast import Renderer
from data_gen.scenes import get_scene
from tctorch.core import kernels, native
from tctorch.core.frame import FrameStream, TemporalTechnique
from tctorch.core.gbuffer import GBuffer
from tctorch.techniques import supersample as current

REPO = Path(__file__).resolve().parents[1]
BASELINE_REV = "85860702c0e757e1cc157bedaed6039d61c6fb44"  # the last commit before the speed-up of update()
FULL = ((160, 120, 24, 15), (640, 480, 12, 4), (1920, 1080, 6, 2))  # width, height, frames, rounds
QUICK = ((160, 120, 12, 3), (320, 240, 6, 2))
RSS_FRAMES = 4  # frames each fresh process runs for the memory figure (the buffers are all written by then)
SS_FRAMES = 6  # frames of the 1-spp and 4x4 render + shade timing at 160x120
PIECES = ("_allowed_codes", "_chain", "_reconstruct", "_signal_alpha", "_cover", "_update_compiled")  # methods timed
#                                                                                (not nested)
FUNCTIONS = ("accumulate",)  # module functions timed in the breakdown


# Where the supersampler lived at a revision, and the package its relative imports resolve in
# today: the current layout first, then the flat one of the revisions before tctorch/core.
REVISION_PATHS = (("tctorch/techniques/supersample.py", "tctorch.techniques"),
                  ("tctorch/supersample.py", "tctorch.core"))


class RevisionUnavailable(Exception):
    """The old version cannot be read here: no git, no repository, or no such revision or file."""


def _git(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True)


def revision_source(rev: str) -> tuple[str, str, str]:
    """``(path, package, source)`` of the supersampler module at git revision ``rev``.

    Raises :class:`RevisionUnavailable` with a one-line reason when it cannot be read here.
    """
    if shutil.which("git") is None:
        raise RevisionUnavailable("git is not installed")
    if _git("rev-parse", "--git-dir").returncode != 0:
        raise RevisionUnavailable(f"{REPO} is not a git checkout")
    commit = _git("rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    if commit.returncode != 0:
        raise RevisionUnavailable(f"revision {rev} is not in this clone (a shallow clone? `git fetch --unshallow`)")
    for path, package in REVISION_PATHS:
        shown = _git("show", f"{commit.stdout.strip()}:{path}")
        if shown.returncode == 0:
            return path, package, shown.stdout
    raise RevisionUnavailable(f"revision {rev} has none of {', '.join(p for p, _ in REVISION_PATHS)}")


def load_revision(rev: str) -> types.ModuleType:
    """The supersampler module of git revision ``rev``, as a module inside the tctorch package."""
    path, package, src = revision_source(rev)
    name = f"tctorch._supersample_{rev[:12]}"
    mod = types.ModuleType(name)
    mod.__package__ = package
    mod.__file__ = f"<git {rev}:{path}>"
    sys.modules[name] = mod
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod


def render_frames(w: int, h: int, n: int) -> list:
    """``n`` frames of ``orbit`` at ``w`` x ``h``: ``(G-buffer of the layers update reads, fbm sample)``."""
    scene = get_scene("orbit")
    renderer = Renderer(scene)
    q = current.SupersampleSettings().quadrant_jitter
    frames = []
    for k in range(n):
        cam = scene.camera(k, w, h, current.subpixel_jitter(k, q))
        gb = renderer.render(cam, scene.time(k), prev=(scene.camera(k - 1, w, h), scene.time(k - 1)))
        layers = {name: t for name, t in gb.items() if name in current.REPROJECTION_LAYERS}
        frames.append((GBuffer(**layers), bench.shade(gb)))
    return frames


def _new(module, c: int, h: int, w: int):
    """``module``'s supersampler for ``(1, c, h, w)`` samples (on the frame protocol it takes its shape
    from the first sample)."""
    if issubclass(module.AmortizedSupersampler, TemporalTechnique):
        return module.AmortizedSupersampler()
    return module.AmortizedSupersampler(c, h, w)


def _args(ss, stream: FrameStream, g: GBuffer, s: torch.Tensor) -> tuple:
    """``ss.update``'s arguments: ``(frame, sample)`` on the frame protocol (the frame made here, outside
    the timed call), ``(sample, gbuffer)`` for a version before it."""
    return (stream.next(g), s) if isinstance(ss, TemporalTechnique) else (s, g)


def run_sequence(ss, frames) -> tuple[list[float], list[torch.Tensor]]:
    """Reset ``ss``, update it over ``frames``; per-frame wall seconds (frames 1..) and outputs."""
    ss.reset()
    stream = FrameStream()
    times, outs = [], []
    for i, (g, s) in enumerate(frames):
        args = _args(ss, stream, g, s)
        t0 = time.perf_counter()
        outs.append(ss.update(*args))
        if i > 0:
            times.append(time.perf_counter() - t0)
    return times, outs


def breakdown(module, frames) -> dict:
    """Median ms per frame of the pieces of ``update`` (new version), wrapped with timers."""
    b, c, h, w = frames[0][1].shape
    ss = _new(module, c, h, w)
    spent: dict[str, float] = {}

    def timed(name, f):
        def g(*args, **kwargs):
            t0 = time.perf_counter()
            r = f(*args, **kwargs)
            spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
            return r
        return g

    for name in PIECES:
        if hasattr(ss, name):
            setattr(ss, name, timed(name, getattr(ss, name)))
    saved = {name: getattr(module, name) for name in FUNCTIONS if hasattr(module, name)}
    per_frame = []
    try:
        for name, f in saved.items():
            setattr(module, name, timed(name, f))
        ss.reset()
        stream = FrameStream()
        for i, (g, s) in enumerate(frames):
            spent.clear()
            args = _args(ss, stream, g, s)
            t0 = time.perf_counter()
            ss.update(*args)
            total = time.perf_counter() - t0
            if i > 0:
                per_frame.append(dict(spent, total=total))
    finally:
        for name, f in saved.items():
            setattr(module, name, f)
    names = sorted({k for d in per_frame for k in d})
    return {k: 1e3 * statistics.median(d.get(k, 0.0) for d in per_frame) for k in names}


def _status_mib(field: str) -> float:
    """A memory field of /proc/self/status (VmRSS, VmHWM), MiB."""
    with open("/proc/self/status") as f:
        line = next(ln for ln in f if ln.startswith(field + ":"))
    return int(line.split()[1]) / 1024


def _rss_child(path: str, rev: str | None, frames: int, threads: int, queue) -> None:
    """In a fresh process: peak RSS (MiB) that ``update`` adds over ``frames`` frames.

    The peak is the kernel's high-water mark of this process's memory (VmHWM), reset after a
    warm-up frame (``clear_refs``): getrusage's ru_maxrss would still hold the parent's peak
    from before the exec."""
    torch.set_num_threads(threads)
    data = torch.load(path)
    module = current if rev is None else load_revision(rev)
    seq = [(GBuffer(**g), s) for g, s in data[:frames]]
    b, c, h, w = seq[0][1].shape
    ss = _new(module, c, h, w)
    ss.update(*_args(ss, FrameStream(), *seq[0]))  # loads what the first call loads (compiled kernels, thread pools)
    ss.reset()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # VmHWM := VmRSS
    before = _status_mib("VmRSS")
    stream = FrameStream()
    for g, s in seq:
        ss.update(*_args(ss, stream, g, s))
    queue.put(_status_mib("VmHWM") - before)


def peak_rss(frames, rev: str | None, threads: int) -> float | None:
    """Peak RSS (MiB) ``update`` adds, measured in a fresh process (None without Linux's /proc)."""
    if not Path("/proc/self/clear_refs").exists():
        return None
    with tempfile.TemporaryDirectory() as d:
        path = str(Path(d) / "frames.pt")
        torch.save([(dict(g.items()), s) for g, s in frames[:RSS_FRAMES]], path)
        ctx = multiprocessing.get_context("spawn")
        q = ctx.Queue()
        p = ctx.Process(target=_rss_child, args=(path, rev, RSS_FRAMES, threads, q))
        p.start()
        try:
            while True:
                try:
                    return q.get(timeout=1)
                except queue.Empty:
                    if not p.is_alive():  # the child failed: no figure
                        return None
        finally:
            p.join()


def shading_cost(threads: int) -> dict:
    """Seconds per frame (median) at 160x120 of 1-spp render + shade and of 4x4 supersampling's."""
    scene = get_scene("orbit")
    renderer = Renderer(scene)
    w, h = 160, 120
    one, ss4 = [], []
    for k in range(SS_FRAMES):
        t0 = time.perf_counter()
        cam = scene.camera(k, w, h, current.subpixel_jitter(k, 1.0))
        bench.shade(renderer.render(cam, scene.time(k), prev=(scene.camera(k - 1, w, h), scene.time(k - 1))))
        one.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        big = bench.scaled_camera(scene.camera(k, w, h), bench.SS_FACTOR)
        bench.box_down(bench.shade(renderer.render(big, scene.time(k))), bench.SS_FACTOR)
        ss4.append(time.perf_counter() - t0)
    return dict(render_shade_1spp_s=statistics.median(one), render_shade_ss4x4_s=statistics.median(ss4))


def run(args) -> dict:
    old = load_revision(args.rev)
    sizes = QUICK if args.quick else FULL
    out = []
    for w, h, n, rounds in sizes:
        t0 = time.perf_counter()
        frames = render_frames(w, h, n)
        render_s = time.perf_counter() - t0
        b, c, _, _ = frames[0][1].shape
        versions = {"old": old, "new": current}
        ss = {k: _new(m, c, h, w) for k, m in versions.items()}
        times = {k: [] for k in versions}
        ratios = []  # per round: median old / median new
        max_diff = 0.0
        for r in range(rounds):
            outs, medians = {}, {}
            for k in (list(versions) if r % 2 == 0 else list(versions)[::-1]):
                t, outs[k] = run_sequence(ss[k], frames)
                times[k] += t
                medians[k] = statistics.median(t)
            ratios.append(medians["old"] / medians["new"])
            max_diff = max(max_diff, max(float((a - b).abs().max()) for a, b in zip(outs["old"], outs["new"])))
        del ss
        row = dict(width=w, height=h, frames=n, rounds=rounds, render_seconds=render_s,
                   old_ms=1e3 * statistics.median(times["old"]), new_ms=1e3 * statistics.median(times["new"]),
                   old_all_ms=[1e3 * x for x in times["old"]], new_all_ms=[1e3 * x for x in times["new"]],
                   max_abs_output_difference=max_diff, new_breakdown_ms=breakdown(current, frames),
                   old_breakdown_ms=breakdown(old, frames))
        row["speedup"] = row["old_ms"] / row["new_ms"]
        row["speedup_per_round"] = ratios
        row["speedup_median_of_rounds"] = statistics.median(ratios)
        if args.rss and (w, h) == sizes[-1][:2]:
            row["old_peak_rss_added_mib"] = peak_rss(frames, args.rev, args.threads)
            row["new_peak_rss_added_mib"] = peak_rss(frames, None, args.threads)
        print(f"{w}x{h}: old {row['old_ms']:.1f} ms  new {row['new_ms']:.1f} ms  x{row['speedup']:.2f} "
              f"(rounds x{min(ratios):.2f}..x{max(ratios):.2f})  "
              f"max |old - new| {max_diff:.3g}  " +
              (f"peak RSS added old {row.get('old_peak_rss_added_mib', 0):.0f} MiB new "
               f"{row.get('new_peak_rss_added_mib', 0):.0f} MiB" if "old_peak_rss_added_mib" in row else ""),
              flush=True)
        out.append(row)
    result = dict(rev=args.rev, sizes=out, machine=machine_info(),
                  config=dict(quick=args.quick, shader="fbm", scene="orbit", threads=torch.get_num_threads(),
                              compiled_kernels=kernels.enabled(), kernel_isa=native.isa()))
    small = next((r for r in out if (r["width"], r["height"]) == (160, 120)), None)
    if small is not None:
        cost = shading_cost(args.threads)
        cost["amortized_total_s"] = cost["render_shade_1spp_s"] + small["new_ms"] / 1e3
        cost["amortized_total_over_ss4x4"] = cost["amortized_total_s"] / cost["render_shade_ss4x4_s"]
        result["shading_160x120"] = cost
        print({k: round(v, 4) for k, v in cost.items()}, flush=True)
    return result


def plot(result: dict, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["sizes"]
    labels = [f"{r['width']}x{r['height']}" for r in rows]
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained")
    xs = range(len(rows))
    a0.bar([x - 0.2 for x in xs], [r["old_ms"] for r in rows], 0.4, label=f"old ({result['rev'][:8]})")
    a0.bar([x + 0.2 for x in xs], [r["new_ms"] for r in rows], 0.4, label="new")
    for x, r in zip(xs, rows):
        a0.annotate(f"x{r['speedup']:.1f}", (x + 0.2, r["new_ms"]), ha="center", va="bottom", fontsize=8)
    a0.set_yscale("log")
    a0.set_xticks(list(xs), labels)
    a0.set_ylabel("ms per update (median)")
    a0.set_title("AmortizedSupersampler.update, orbit + fbm")
    a0.legend()
    pieces = sorted({k for r in rows for k in r["new_breakdown_ms"] if k != "total"})
    bottom = [0.0] * len(rows)
    for p in pieces:
        share = [r["new_breakdown_ms"].get(p, 0.0) / r["new_breakdown_ms"]["total"] for r in rows]
        a1.bar(list(xs), share, 0.6, bottom=bottom, label=p.lstrip("_"))  # matplotlib hides "_" labels
        bottom = [b + s for b, s in zip(bottom, share)]
    a1.bar(list(xs), [1.0 - b for b in bottom], 0.6, bottom=bottom, label="rest", color="lightgrey")
    a1.set_xticks(list(xs), labels)
    a1.set_ylabel("share of the new update's time")
    a1.set_title("where the new version spends it")
    a1.legend(fontsize=7)
    fig.suptitle(f"threads {result['machine']['torch_threads']} (shared 2-core machine: compare within one run)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="160x120 and 320x240, few frames (< 60 s)")
    ap.add_argument("--rev", default=BASELINE_REV,
                    help="git revision of the old supersampler (default: the last commit before the speed-up)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1, as benchmarks/supersample.py: two threads on two busy cores "
                         "wait on each other)")
    ap.add_argument("--no-rss", dest="rss", action="store_false", help="skip the peak-memory processes")
    ap.add_argument("--name", default=None,
                    help="result name (default supersample_speed[_quick]): e.g. a comparison with another --rev")
    args = ap.parse_args(argv)
    try:
        revision_source(args.rev)
    except RevisionUnavailable as e:
        skip(f"benchmarks.supersample_speed compares against git revision {args.rev[:12]}: {e}")
    torch.set_num_threads(args.threads)
    bench.SHADER = "fbm"
    result = run(args)
    name = args.name or ("supersample_speed_quick" if args.quick else "supersample_speed")
    write_result(name, result)
    plot(result, figure_path(name))


if __name__ == "__main__":
    main()

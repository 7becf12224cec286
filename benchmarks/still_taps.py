"""The still pair whose jitter changed (a supersampling / TAA frame held still): its taps at the identity's cost
(``still_taps``) against the general taps at zero motion that such pairs took before, in the same run.

    .venv/bin/python -m benchmarks.still_taps            # 640x360, 30 frames, 5 rounds (~2.5 min)
    .venv/bin/python -m benchmarks.still_taps --quick    # 192x108, 16 frames, 3 rounds (~30 s)

Writes ``benchmarks/results/still_taps[_quick].json`` and ``.png``. One torch thread.

The frames: ``benchmarks/pipeline.py``'s ``static`` scene rendered with the supersampler's jitter schedule (its
``render(..., jittered=True)``: the camera and the scene still, the jitter changing every frame). The pipeline:
``benchmarks/pipeline.py``'s ``--supersample`` one (the cache, TSSAO, pixel-correct shadows, the amortized
supersampler on the cache's output), every skip on. Three modes on the same frames, same build, same process:
``still`` (the library as it is: ``taps_kind`` says "still", the taps are ``still_taps``), ``general``
(``taps_kind`` made to answer "general" for those pairs: the general taps at zero motion, the behaviour before
the still taps) and ``identity`` (made to answer "identity": the jitter ignored, the identity's slope-free test,
as before the jitter fixes; other outputs, a cost reference only). Each round runs every mode over the whole
sequence (a fresh pipeline each), frame by frame: each frame in every mode before the next, the order reversed
every other frame. Per mode, from frame ``STEADY`` on, each round's median (the median over rounds, and the
quietest round's: a busy phase of the machine slows whole rounds) of the record's per-step seconds (``decide``:
the frame, its static test, the cache's lookup and the shade mask; each technique), of the frame's CPU time, and
of the pieces of ``decide`` (the cache's lookup: the taps and the fetch of its history;
``kernels.converged_decide``; the rest, per frame). Also the frame pair's taps alone (``reprojection_taps`` of
frame ``STEADY``, ``TAPS_REPEATS`` interleaved repeats per round). Ratios (still over general, still over
identity): of those medians, of the quietest rounds, and the median over frames of the per-frame ratio. Every
output of every frame must be the same in the still and general modes (``outputs_equal``), and the records but
their timings.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import statistics
import time

import torch

from benchmarks.common import figure_path, machine_info, time_interleaved, write_result
from benchmarks.pipeline import make_pipe, render, shade_rows
from tctorch.core import cache as cache_module
from tctorch.core import kernels
from tctorch.core import reproject as reproject_module
from tctorch.core.cache import ReprojectionCache
from tctorch.core.reproject import reprojection_taps, taps_kind
from tctorch.pipeline import CACHED

FULL = dict(width=640, height=360, frames=30, rounds=5)
QUICK = dict(width=192, height=108, frames=16, rounds=3)
STEADY = 10  # frames: the cache's history at its cap (8) and TSSAO's reuse under way
TAPS_REPEATS = 20  # repeats per round of the taps alone
MODES = ("still", "general", "identity")


@contextlib.contextmanager
def still_as(other: str):
    """The still pairs sent to the ``other`` taps: ``taps_kind`` (as ``reprojection_taps`` and the cache's compiled
    step call it) answers ``other`` where it would say "still" ("general": the general taps at zero motion, as
    before ``still_taps``; "identity": the jitter ignored)."""
    real = reproject_module.taps_kind

    def general(motion, camera=None, prev_camera=None):
        kind = real(motion, camera, prev_camera)
        return other if kind == "still" else kind

    reproject_module.taps_kind = cache_module.taps_kind = general
    try:
        yield
    finally:
        reproject_module.taps_kind = cache_module.taps_kind = real


class Pieces:
    """Seconds spent per frame in the pieces of ``decide``: the cache's lookup and the compiled decision."""

    def __init__(self):
        self.now: dict[str, float] = {}
        self._saved = []

    def _wrap(self, owner, name: str, label: str):
        f = getattr(owner, name)

        def timed(*a, **k):
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                self.now[label] = self.now.get(label, 0.0) + time.perf_counter() - t0

        self._saved.append((owner, name, f))
        setattr(owner, name, timed)

    def __enter__(self):
        self._wrap(ReprojectionCache, "lookup", "lookup")
        self._wrap(kernels, "converged_decide", "converged_decide")
        return self

    def __exit__(self, *exc):
        for owner, name, f in reversed(self._saved):
            setattr(owner, name, f)
        self._saved.clear()


def run_round(frames) -> tuple[dict, dict]:
    """One pass over ``frames`` of a fresh pipeline per mode, frame by frame (each frame runs in every mode before
    the next frame, the modes' order reversed every other frame, so that a busy phase of the machine hits them
    alike): per mode, per frame ``(outputs, record without timings)`` and ``dict(seconds per step, cpu_s,
    lookup_s, converged_decide_s, decide_rest)``."""
    pipes = {m: make_pipe(True, True, True) for m in MODES}
    outs, times = {m: [] for m in MODES}, {m: [] for m in MODES}
    with Pieces() as pieces:
        for f, (gb, cam, smap) in enumerate(frames):
            for m in (MODES if f % 2 == 0 else MODES[::-1]):
                pipe = pipes[m]
                with (still_as(m) if m != "still" else contextlib.nullcontext()):
                    pieces.now = {}
                    c0 = time.process_time()
                    pipe.begin(gb, cam)
                    out = torch.zeros(1, 3, *gb.shape[1:])
                    pipe.shade(lambda rows, pix, f=f: shade_rows(rows, f), out, layers=("position", "normal"))
                    res = pipe.finish(out, {"shadows": (smap,), "supersample": (CACHED,)})
                    cpu = time.process_time() - c0
                outs[m].append(({k: v.clone() for k, v in res.items()}, dataclasses.replace(pipe.record, seconds={})))
                sec = pipe.record.seconds
                look, conv = pieces.now.get("lookup", 0.0), pieces.now.get("converged_decide", 0.0)
                times[m].append(dict(sec, cpu_s=cpu, lookup_s=look, converged_decide_s=conv,
                                     decide_rest=sec["decide"] - look - conv))
    return outs, times


def same_outputs(a: list, b: list) -> bool:
    """Every output tensor bit for bit and every record field equal, frame by frame."""
    for (oa, ra), (ob, rb) in zip(a, b):
        if oa.keys() != ob.keys() or ra != rb:
            return False
        if not all(torch.equal(oa[k], ob[k]) for k in oa):
            return False
    return len(a) == len(b)


def summarise(per_round: dict) -> dict:
    """Per mode the median over rounds of each round's median from ``STEADY`` on (``medians_s``; a busy phase of
    the machine slows whole rounds) and the quietest round's (``best_round_s``); the still / other ratios: of
    those medians, and the median of the per-frame ratios (frame f of a round against frame f of the same
    round)."""
    keys = list(per_round["still"][0][0])
    rounds = {m: [{k: statistics.median(t[k] for t in r[STEADY:]) for k in keys} for r in per_round[m]] for m in MODES}
    med = {m: {k: statistics.median(r[k] for r in rounds[m]) for k in keys} for m in MODES}
    best = {m: {k: min(r[k] for r in rounds[m]) for k in keys} for m in MODES}
    flat = {m: [t for r in per_round[m] for t in r[STEADY:]] for m in MODES}
    out = dict(medians_s=med, best_round_s=best)
    for other in ("general", "identity"):
        ratios = {}
        for k in ("decide", "cpu_s", "lookup_s", "converged_decide_s", "ao", "cache", "shadows", "supersample"):
            pairs = [(s[k], g[k]) for s, g in zip(flat["still"], flat[other]) if g[k] > 0]
            ratios[k] = dict(ratio_of_medians=med["still"][k] / med[other][k] if med[other][k] > 0 else None,
                             median_of_ratios=statistics.median(s / g for s, g in pairs) if pairs else None,
                             best_rounds_ratio=best["still"][k] / best[other][k] if best[other][k] > 0 else None)
        out[f"still_over_{other}"] = ratios
    return out


def plot(result: dict, path) -> None:
    """Per mode: the decide pieces and the techniques' medians, ms per frame."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    med = result["medians_s"]
    parts = ["lookup_s", "converged_decide_s", "decide_rest", "cache", "ao", "shadows", "supersample"]
    fig, ax = plt.subplots(1, 2, figsize=(12, 4))
    for i, m in enumerate(MODES):
        left = 0.0
        for j, p in enumerate(parts):
            v = med[m][p] * 1e3
            ax[0].barh(i, v, left=left, color=f"C{j}", label=p if i == 0 else None)
            left += v
    ax[0].set_yticks(range(len(MODES)), MODES), ax[0].set_xlabel("ms per frame (medians, 1 thread)")
    ax[0].set_title("a still jittered frame: where the time goes"), ax[0].legend(fontsize=7)
    for i, m in enumerate(MODES):
        v = [med[m][p] * 1e3 for p in ("lookup_s", "converged_decide_s", "decide_rest")]
        ax[1].bar([j + 0.27 * i for j in range(3)], v, width=0.27, label=m)
    ax[1].set_xticks([j + 0.27 for j in range(3)], ["lookup (taps + fetch)", "converged_decide", "rest"])
    ax[1].set_ylabel("ms per frame"), ax[1].set_title("decide"), ax[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="192x108, 16 frames")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cfg = dict(QUICK if args.quick else FULL)
    frames, _, _ = render("static", dict(width=cfg["width"], height=cfg["height"], frames=cfg["frames"]),
                          jittered=True)
    gb, cam = frames[STEADY][0], frames[STEADY][1]
    prev_gb, prev_cam = frames[STEADY - 1][0], frames[STEADY - 1][1]
    kind = taps_kind(gb.motion, cam, prev_cam)
    if kind != "still":
        raise SystemExit(f"the frames are not a still pair whose jitter changed (taps_kind: {kind!r})")
    per_round = {m: [] for m in MODES}
    equal = True
    for r in range(cfg["rounds"]):
        outs, t = run_round(frames)
        for m in MODES:
            per_round[m].append(t[m])
        equal &= same_outputs(outs["still"], outs["general"])
        d = {m: statistics.median(t["decide"] for t in per_round[m][-1][STEADY:]) * 1e3 for m in MODES}
        print(f"round {r}: decide {d['still']:.2f} / {d['general']:.2f} / {d['identity']:.2f} ms (still / general / "
              f"identity), outputs equal: {equal}", flush=True)

    def taps_as(m):
        with (still_as(m) if m != "still" else contextlib.nullcontext()):
            return reprojection_taps(gb, prev_gb, None, cam, prev_cam)

    taps = time_interleaved({m: (lambda m=m: taps_as(m)) for m in MODES}, rounds=cfg["rounds"] * TAPS_REPEATS)
    result = dict(command="python -m benchmarks.still_taps" + (" --quick" if args.quick else ""), config=cfg,
                  steady_from=STEADY, machine=machine_info(), outputs_equal=bool(equal),
                  **summarise(per_round),
                  taps_alone_s={m: taps[m]["median_s"] for m in MODES},
                  taps_alone_still_over_general_median_of_ratios=statistics.median(
                      a / b for a, b in zip(taps["still"]["all_s"], taps["general"]["all_s"])))
    med = result["medians_s"]
    for m in MODES:
        x = med[m]
        print(f"{m:8s}: quietest round's decide {result['best_round_s'][m]['decide'] * 1e3:.2f} ms (lookup "
              f"{result['best_round_s'][m]['lookup_s'] * 1e3:.2f}, converged_decide "
              f"{result['best_round_s'][m]['converged_decide_s'] * 1e3:.2f})")
        print(f"{m:8s}: frame CPU {x['cpu_s'] * 1e3:.1f} ms, decide {x['decide'] * 1e3:.2f} (lookup "
              f"{x['lookup_s'] * 1e3:.2f}, converged_decide {x['converged_decide_s'] * 1e3:.2f}, rest "
              f"{x['decide_rest'] * 1e3:.2f}), cache {x['cache'] * 1e3:.2f}, ao {x['ao'] * 1e3:.1f}, shadows "
              f"{x['shadows'] * 1e3:.1f}, supersample {x['supersample'] * 1e3:.1f}; taps alone "
              f"{result['taps_alone_s'][m] * 1e3:.2f} ms")
    for other in ("general", "identity"):
        q = result[f"still_over_{other}"]
        print(f"still / {other}: decide {q['decide']['ratio_of_medians']:.3f} (median of ratios "
              f"{q['decide']['median_of_ratios']:.3f}, quietest rounds {q['decide']['best_rounds_ratio']:.3f}), frame "
              f"{q['cpu_s']['ratio_of_medians']:.3f} ({q['cpu_s']['median_of_ratios']:.3f}, "
              f"{q['cpu_s']['best_rounds_ratio']:.3f})")
    print(f"outputs equal (still, general): {equal}")
    name = "still_taps_quick" if args.quick else "still_taps"
    print(f"wrote {write_result(name, result)}")
    plot(result, figure_path(name))
    return result


if __name__ == "__main__":
    main()

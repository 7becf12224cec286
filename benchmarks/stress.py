"""Numerical stress rows: long runs in float32, half-precision histories, non-finite containment.

Run:  .venv/bin/python -m benchmarks.stress [--quick]

Each row is a figure and a pass/fail against its stated target:

1. Long runs through ``ReprojectionCache`` in float32 (static frames: the compiled identity step
   where it is built), ``FRAMES`` frames of 64 x 64 x 3 pixels, alpha = 0.1:
   - ``noisy``: iid Gaussian samples (mean 0.5, sigma 0.1). Drift: the mean over pixels of the
     cache against the float64 recurrence of the same samples (the exact EMA the float32 one
     approximates), < 1e-5 at every checked frame. Variance ratio: the variance of the cache's
     mean about 0.5 over pixels and frames past the start-up, over sigma^2, against
     ``alpha / (2 - alpha)``: within 2%.
   - ``slow``: a noise-free sinusoid (period 2000 frames, amplitude 0.4 about 0.5). Drift: the
     cache against the closed-form steady-state response of an EMA to it,
     ``0.5 + 0.4 |H| sin(w t + arg H)``, ``H = a / (1 - (1 - a) e^{-iw})``: < 1e-5 (max over pixels
     and frames past the transient).
2. float16 and bfloat16 histories: the bias per channel (the cache against the float64 recurrence of
   the same rounded samples, averaged over pixels and the last 500 of 1,000 frames) of a constant
   (0.7, 0.3, 0.05), of that constant plus noise (sigma 0.05) and of it drifting slowly (amplitude
   0.02, period 400 frames), reported; target |bias| <= 1e-3 (a bfloat16 cache keeps its history in
   float32 for that reason: ``ReprojectionCache``'s ``dtype``).
3. Non-finite containment, per technique (cache, supersampler, TSSAO): one NaN / +Inf sample at one
   pixel (refused: ``NonFiniteError``, nothing changes), one NaN / +Inf / 1e30 px motion vector at one
   pixel, one NaN depth at one pixel; counted: the pixels whose output differs from a clean run in
   the bad frame, and the non-finite outputs over the bad frame and the ``AFTER`` frames after it
   (target 0).

Writes benchmarks/results/stress.json (``--quick``: stress_quick.json, fewer frames: the float32
targets then hold over a shorter run).
"""

from __future__ import annotations

import argparse
import cmath
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch

from benchmarks.common import write_result
from tctorch import GBuffer, ReprojectSettings
from tctorch.core import native
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.cache import ReprojectionCache
from tctorch.core.errors import TctorchError
from tctorch.core.frame import Frame, FrameStream
from tctorch.techniques.supersample import AmortizedSupersampler
from tctorch.techniques.tssao import TemporalSSAO

ALPHA = 0.1
SIZE = 64
FRAMES = 10_000
QUICK_FRAMES = 2_000
BURN_IN = 500  # frames: the start-up running mean and (1 - a)^t transients are gone (0.9^500 ~ 1e-23)
CHECK_EVERY = 50  # frames between drift checks (each reads the whole cache)
DRIFT_TARGET = 1e-5
VARIANCE_TARGET = 0.02  # relative
PERIOD = 2000.0  # frames: the slow signal's period
HALF_FRAMES = 1000
HALF_BIAS_TARGET = 1e-3
HALF_NOISE = 0.05  # sigma of the noisy half-precision row
HALF_DRIFT = 0.02  # amplitude of the slowly drifting half-precision row (the EMA's increments are tiny)
HALF_PERIOD = 400.0  # frames
AFTER = 5  # frames after a bad input checked for non-finite outputs
CONSTANT = (0.7, 0.3, 0.05)


def _flat_frames():
    """A motionless, fully hit 1 x 1 x SIZE x SIZE G-buffer (no depth tests needed) and its cache settings."""
    gb = GBuffer(hit=torch.ones(1, 1, SIZE, SIZE, dtype=torch.bool), motion=torch.zeros(1, 2, SIZE, SIZE))
    return gb, dict(reproject=ReprojectSettings(depth=False, normal=False, object_id=False))


def long_runs(frames: int) -> list[dict]:
    gb, kw = _flat_frames()
    acc = AccumulateSettings(alpha=ALPHA)
    rows = []
    # noisy: iid samples
    g = torch.Generator().manual_seed(1)
    cache, stream = ReprojectionCache(accumulate=acc, **kw), FrameStream()
    ref = None
    worst, worst_px, s1, s2, count = 0.0, 0.0, 0.0, 0.0, 0
    t0 = time.perf_counter()
    for t in range(frames):
        smp = 0.5 + 0.1 * torch.randn(1, 3, SIZE, SIZE, generator=g)
        out = cache.update(stream.next(gb), smp)
        s64 = smp.double()
        a = max(ALPHA, 1.0 / (t + 1))  # the cache's start-up running mean, then the EMA
        ref = s64 if ref is None else torch.lerp(ref, s64, a)
        if t % CHECK_EVERY == 0 or t == frames - 1:
            diff = out.double() - ref
            worst = max(worst, abs(float(diff.mean())))
            worst_px = max(worst_px, float(diff.abs().max()))
        if t >= BURN_IN:
            d = out.double() - 0.5
            s1 += float(d.sum())
            s2 += float((d * d).sum())
            count += d.numel()
    var = s2 / count - (s1 / count) ** 2
    ratio = var / 0.01
    expect = ALPHA / (2 - ALPHA)
    rows.append(dict(row="float32 noisy: mean drift vs float64 recurrence", frames=frames, value=worst,
                     max_pixel_drift=worst_px, target=f"< {DRIFT_TARGET:g}", passed=worst < DRIFT_TARGET))
    rows.append(dict(row="float32 noisy: variance ratio / (alpha / (2 - alpha))", frames=frames,
                     value=ratio / expect, target=f"within {VARIANCE_TARGET:.0%} of 1",
                     passed=abs(ratio / expect - 1) <= VARIANCE_TARGET, seconds=time.perf_counter() - t0))
    # slow: a noise-free sinusoid against the EMA's closed-form steady state
    cache, stream = ReprojectionCache(accumulate=acc, **kw), FrameStream()
    w = 2 * math.pi / PERIOD
    h = ALPHA / (1 - (1 - ALPHA) * cmath.exp(-1j * w))
    worst = 0.0
    for t in range(frames):
        smp = torch.full((1, 3, SIZE, SIZE), 0.5 + 0.4 * math.sin(w * t))
        out = cache.update(stream.next(gb), smp)
        if t >= BURN_IN and (t % CHECK_EVERY == 0 or t == frames - 1):
            exact = 0.5 + 0.4 * abs(h) * math.sin(w * t + cmath.phase(h))
            worst = max(worst, float((out.double() - exact).abs().max()))
    rows.append(dict(row="float32 slow sinusoid: max drift vs closed-form EMA", frames=frames, value=worst,
                     target=f"< {DRIFT_TARGET:g}", passed=worst < DRIFT_TARGET))
    return rows


def half_bias() -> list[dict]:
    gb, kw = _flat_frames()
    acc = AccumulateSettings(alpha=ALPHA)
    const = torch.tensor(CONSTANT).view(1, 3, 1, 1).expand(1, 3, SIZE, SIZE)
    rows = []
    signals = {
        "constant": lambda t, g: const,
        f"noise {HALF_NOISE:g}": lambda t, g: const + HALF_NOISE * torch.randn(1, 3, SIZE, SIZE, generator=g),
        f"slow drift {HALF_DRIFT:g}": lambda t, g: const + HALF_DRIFT * math.sin(2 * math.pi * t / HALF_PERIOD),
    }
    for dtype in (torch.float16, torch.bfloat16):
        for label, signal in signals.items():
            g = torch.Generator().manual_seed(2)
            cache, stream = ReprojectionCache(accumulate=acc, dtype=dtype, **kw), FrameStream()
            ref = None
            total = torch.zeros(3, dtype=torch.float64)
            counted = 0
            for t in range(HALF_FRAMES):
                smp = signal(t, g).to(dtype)
                out = cache.update(stream.next(gb), smp)
                s64 = smp.double()  # the samples as the history received them
                a = max(ALPHA, 1.0 / (t + 1))
                ref = s64 if ref is None else torch.lerp(ref, s64, a)
                if t >= HALF_FRAMES // 2:
                    total += (out.double() - ref).mean((0, 2, 3))
                    counted += 1
            bias = (total / counted).tolist()
            worst = max(abs(b) for b in bias)
            rows.append(dict(row=f"{str(dtype).removeprefix('torch.')} history, {label}: bias per channel",
                             frames=HALF_FRAMES, value=worst, per_channel=bias, target=f"<= {HALF_BIAS_TARGET:g}",
                             passed=worst <= HALF_BIAS_TARGET))
    return rows


def _scene_frames(n: int):
    """``[(gbuffer, camera, sample)]``: a tilted plane seen by a camera sliding sideways (motion and
    previous depth from the cameras), a screen-space pattern as the sample."""
    from tctorch import Camera, look_at
    from tctorch.core.reproject import motion_from_depth
    h, w = 32, 48
    out = []
    prev = None
    for f in range(n):
        cam = Camera.from_fov(60.0, w, h, look_at((0.05 * f, -1.0, 0.0), (0.0, 0.5, 8.0), up=(0.0, -1.0, 0.0)))
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                              indexing="ij")
        depth = 6.0 + 0.05 * v + 0.02 * u
        box = (v >= 10) & (v < 22) & (u >= 16) & (u < 32)  # a box nearer the camera: occlusion at its edges
        depth = torch.where(box, 5.2, depth)[None, None]
        if prev is None:
            motion, pz = torch.zeros(1, 2, h, w), depth.clone()
        else:
            motion, pz = motion_from_depth(depth, cam, prev)
        normal = torch.zeros(1, 3, h, w)
        normal[:, 2] = -1.0
        gb = GBuffer(hit=torch.ones(1, 1, h, w, dtype=torch.bool), depth=depth, motion=motion, prev_depth=pz,
                     normal=normal, object_id=box.to(torch.int32)[None, None])
        sample = (0.5 + 0.4 * torch.sin(0.3 * u + 0.2 * v))[None, None].expand(1, 3, h, w).contiguous()
        out.append((gb, cam, sample))
        prev = cam
    return out


PIXEL = (0, 9, 20)  # (b, row, column): on the plane just above the box, where its AO is not 0


def _bad(kind: str, gb: GBuffer, sample: torch.Tensor):
    b, i, j = PIXEL
    value = {"nan": float("nan"), "inf": float("inf"), "1e30": 1e30}[kind.split()[-1]]
    if kind.startswith("sample"):
        s = sample.clone()
        s[b, :, i, j] = value
        return gb, s
    if kind.startswith("motion"):
        m = gb.motion.clone()
        m[b, 0, i, j] = value
        return replace(gb, motion=m), sample
    z = gb.depth.clone()
    z[b, 0, i, j] = value
    return replace(gb, depth=z), sample


def _technique(name: str):
    if name == "ReprojectionCache":
        return ReprojectionCache(), lambda t, fr, s: t.update(fr, s)
    if name == "AmortizedSupersampler":
        return AmortizedSupersampler(), lambda t, fr, s: t.update(fr, s)
    return TemporalSSAO(samples=4, radius=2.0, normal="shading"), lambda t, fr, s: t.update(fr)


def containment() -> list[dict]:
    frames = _scene_frames(4 + AFTER)
    rows = []
    kinds = ["sample nan", "sample inf", "motion nan", "motion inf", "motion 1e30", "depth nan"]
    for name in ("ReprojectionCache", "AmortizedSupersampler", "TemporalSSAO"):
        clean_t, step = _technique(name)
        stream = FrameStream()
        clean = [step(clean_t, stream.next(gb, cam), s).clone() for gb, cam, s in frames]
        for kind in kinds:
            if name == "TemporalSSAO" and kind.startswith("sample"):
                continue  # TSSAO takes no sample
            t, _ = _technique(name)
            stream = FrameStream()
            changed, non_finite, outcome = 0, 0, "accepted"
            for f, (gb, cam, s) in enumerate(frames):
                if f != 3:
                    out = step(t, stream.next(gb, cam), s)
                    non_finite += int((~torch.isfinite(out)).sum()) if f > 3 else 0
                    continue
                g2, s2 = _bad(kind, gb, s)
                prev = stream.last
                frame = stream.next(g2, cam)
                try:
                    out = step(t, frame, s2)
                except TctorchError as e:
                    outcome = f"refused ({type(e).__name__})"
                    frame = Frame(gb, cam, prev, frame.index)  # the frame given again, repaired
                    stream.last = frame
                    out = step(t, frame, s)
                changed = int((out != clean[f]).any(1).sum())
                non_finite += int((~torch.isfinite(out)).sum())
            rows.append(dict(row=f"{name}: one {kind} at one pixel", outcome=outcome, changed_pixels=changed,
                             non_finite_after=non_finite, target="0 non-finite", passed=non_finite == 0))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_FRAMES} frames per long run (~1 min)")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    rows = long_runs(QUICK_FRAMES if args.quick else FRAMES) + half_bias() + containment()
    for r in rows:
        print(f"{'PASS' if r['passed'] else 'FAIL'}  {r['row']}: "
              + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                          for k, v in r.items() if k not in ("row", "passed")))
    result = {
        "command": "python -m benchmarks.stress" + (" --quick" if args.quick else ""),
        "kernel_isa": native.isa(),
        "seconds": time.perf_counter() - t0,
        "rows": rows,
    }
    path = write_result("stress_quick" if args.quick else "stress", result)
    print(f"wrote {Path(path).relative_to(Path.cwd()) if Path(path).is_relative_to(Path.cwd()) else path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

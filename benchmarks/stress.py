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
import statistics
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


def _scene_frames(n: int, shift: float = 0.0):
    """``[(gbuffer, camera, sample)]``: a tilted plane seen by a camera sliding sideways (motion and
    previous depth from the cameras), a screen-space pattern as the sample."""
    from tctorch import Camera, look_at
    from tctorch.core.reproject import motion_from_depth
    h, w = 32, 48
    out = []
    prev = None
    for f in range(n):
        view = look_at((0.05 * f + shift, -1.0, 0.0), (shift, 0.5, 8.0), up=(0.0, -1.0, 0.0))
        cam = Camera.from_fov(60.0, w, h, view)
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


# ------------------------------------------------------------------ far from the origin (Embree)
FAR_OFFSETS = (1e4, 1e5, 1e6)  # world units: the scene and its camera path moved by (d, -d, d) / sqrt(3)
FAR_TARGET = 0.999  # hit-mask and cache-hit agreement with the scene at the origin, up to 1e5
FAR_SIZE = (96, 54)
FAR_FRAMES = 4


def _shifted(scene, d: float):
    """``scene`` with every object and the camera path moved by ``d`` world units along (1, -1, 1)."""
    import numpy as np

    from data_gen.scene import CameraPath, Scene, SceneObject
    o = np.array([1.0, -1.0, 1.0]) * d / math.sqrt(3.0)
    shift, back = np.eye(4), np.eye(4)
    shift[:3, 3], back[:3, 3] = o, -o
    objs = []
    for ob in scene.objects:
        mesh = ob.mesh.copy()
        mesh.apply_translation(o)
        motion = None if ob.motion is None else (lambda t, m=ob.motion: shift @ m(t) @ back)
        objs.append(SceneObject(ob.name, mesh, ob.albedo, motion))
    p = scene.camera_path
    path = CameraPath(eye=lambda t: p.eye_at(t) + o, target=lambda t: p.target_at(t) + o, up=p.up, fov_y=p.fov_y)
    return Scene(objs, path, scene.lights, scene.fps, scene.name)


def _render_sequence(scene, width: int, height: int, frames: int, camera=None):
    """``[(gbuffer, camera)]`` rendered by Embree (``camera(scene, f)`` overrides the scene's cameras)."""
    from data_gen.raycast import Renderer
    renderer = Renderer(scene, threads=2)
    cam_of = camera or (lambda sc, f: sc.camera(f, width, height))
    out = []
    for f in range(frames):
        pf = max(f - 1, 0)
        out.append((renderer.render(cam_of(scene, f), scene.time(f), prev=(cam_of(scene, pf), scene.time(pf))),
                    cam_of(scene, f)))
    return out


def far_from_origin() -> list[dict]:
    from data_gen.scenes import get_scene
    base = get_scene("orbit")
    w, h = FAR_SIZE
    ref = _render_sequence(base, w, h, FAR_FRAMES)
    # the same samples for both scenes (a screen-space pattern): the outputs differ only by the reprojection
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    samples = [(0.5 + 0.4 * torch.sin(0.3 * u + 0.2 * v + f))[None, None].expand(1, 3, h, w).contiguous()
               for f in range(FAR_FRAMES)]

    def through_cache(seq):
        cache, stream, outs, valid = ReprojectionCache(), FrameStream(), [], []
        for (gb, cam), smp in zip(seq, samples):
            outs.append(cache.update(stream.next(gb, cam), smp).clone())
            valid.append(cache.valid.clone())
        return outs, valid

    ref_out, ref_valid = through_cache(ref)
    rows = []
    for d in FAR_OFFSETS:
        seq = _render_sequence(_shifted(base, d), w, h, FAR_FRAMES)
        hit_agree = statistics.mean(float((a[0].hit == b[0].hit).float().mean()) for a, b in zip(seq, ref))
        outs, valid = through_cache(seq)
        valid_agree = statistics.mean(float((a == b).float().mean()) for a, b in zip(valid[1:], ref_valid[1:]))
        both = [(a & b).expand(-1, 3, -1, -1) for a, b in zip(valid[1:], ref_valid[1:])]
        err = max(float((x - y).abs()[m].max()) if bool(m.any()) else 0.0
                  for x, y, m in zip(outs[1:], ref_out[1:], both))
        motion_err = max(float((a[0].motion - b[0].motion).abs().amax(1)[a[0].hit[:, 0] & b[0].hit[:, 0]].max())
                         for a, b in zip(seq[1:], ref[1:]))
        gate = d <= 1e5
        rows.append(dict(row=f"far from the origin, {d:g} units: hit / cache-hit agreement with the origin",
                         value=min(hit_agree, valid_agree), hit_agreement=hit_agree, cache_hit_agreement=valid_agree,
                         max_fetched_error=err, max_motion_error_px=motion_err,
                         target=f">= {FAR_TARGET}" + ("" if gate else " (reported; the target is at 1e5)"),
                         passed=(min(hit_agree, valid_agree) >= FAR_TARGET) if gate else True))
    return rows


# ------------------------------------------------------------------ degenerate inputs
def _pipeline_run(frames, samples=4, cut_at=None):
    """``frames`` ``[(gbuffer, camera)]`` through a FramePipeline (cache + TSSAO, every skip on) with the
    screen-space pattern as the sample; returns the outputs and the records."""
    from tctorch.pipeline import FramePipeline
    pipe = FramePipeline({"ao": TemporalSSAO(samples=samples, radius=1.0, normal="shading")},
                         cache=ReprojectionCache())
    outs = []
    for f, (gb, cam) in enumerate(frames):
        b, h, w = gb.shape
        v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                              indexing="ij")
        smp = (0.5 + 0.4 * torch.sin(0.3 * u + 0.2 * v)).expand(b, 3, h, w).contiguous()
        pipe.begin(gb, cam, cut=f == cut_at)
        outs.append({k: x.clone() for k, x in pipe.finish(smp).items()})
    return outs, pipe.records


def _finite_row(label: str, make) -> dict:
    t0 = time.perf_counter()
    try:
        outs, recs = make()
    except TctorchError as e:
        return dict(row=label, outcome=f"refused ({type(e).__name__}: {e})", target="finite outputs or a clear error",
                    passed=True, seconds=time.perf_counter() - t0)
    bad = sum(int((~torch.isfinite(x)).sum()) for o in outs for x in o.values())
    return dict(row=label, outcome="accepted", non_finite=bad, shaded_last=recs[-1].shaded,
                pixels=recs[-1].pixels, target="0 non-finite", passed=bad == 0, seconds=time.perf_counter() - t0)


def degenerate() -> list[dict]:
    from data_gen.scenes import get_scene
    from tctorch import Camera
    scene = get_scene("orbit")
    rows = []
    for label, fov, w, h in (("fov 0.1 deg", 0.1, 64, 36), ("fov 170 deg", 170.0, 64, 36),
                             ("aspect 1:20 (20 x 400)", 45.0, 20, 400), ("aspect 20:1 (400 x 20)", 45.0, 400, 20),
                             ("1 x 1 image", 45.0, 1, 1)):
        def cam(sc, f, fov=fov, w=w, h=h):
            return Camera.from_fov(fov, w, h, sc.camera_path.view_from_world(sc.time(f)))
        rows.append(_finite_row(f"degenerate camera, {label}: cache + TSSAO pipeline, 3 Embree frames",
                                lambda cam=cam, w=w, h=h: _pipeline_run(_render_sequence(scene, w, h, 3, cam))))
    return rows


def big_frame(width: int, height: int) -> dict:
    """Two frames of a panning camera over a tilted plane at ``width x height`` through the cache
    (a constant sample: the output must be that constant where the history hit)."""
    from tctorch import Camera, look_at
    from tctorch.core.reproject import motion_from_depth
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                          indexing="ij")
    depth = (6.0 + 2.0 * v / height + 1.0 * u / width)[None, None]
    cams = [Camera.from_fov(60.0, width, height, look_at((0.01 * f, 0.0, 0.0), (0.0, 0.0, 8.0), up=(0.0, -1.0, 0.0)))
            for f in range(2)]
    cache, stream = ReprojectionCache(reproject=ReprojectSettings(normal=False, object_id=False)), FrameStream()
    t0 = time.perf_counter()
    err, hits = 0.0, 0
    for f, cam in enumerate(cams):
        motion, pz = motion_from_depth(depth, cam, cams[max(f - 1, 0)])
        gb = GBuffer(hit=torch.ones(1, 1, height, width, dtype=torch.bool), depth=depth, motion=motion, prev_depth=pz)
        out = cache.update(stream.next(gb, cam), torch.full((1, 3, height, width), 0.25))
        err = max(err, float((out - 0.25).abs().max()))
        hits = int(cache.valid.sum())
    return dict(row=f"{width} x {height} frame: cache, 2 frames of a camera pan", value=err,
                cache_hits=hits, pixels=width * height, seconds=time.perf_counter() - t0,
                target="|output - constant| <= 1e-6", passed=err <= 1e-6 and hits > 0)


def big_motion() -> list[dict]:
    """1000 px motion at every pixel (out of the image): every pixel misses; the cache returns the
    sample, TSSAO its first-frame AO, no error."""
    frames = _scene_frames(3)
    rows = []
    gb, cam, s = frames[2]
    far = replace(gb, motion=torch.full_like(gb.motion, 1000.0))
    for name in ("ReprojectionCache", "AmortizedSupersampler", "TemporalSSAO"):
        t, step = _technique(name)
        fresh, _ = _technique(name)
        stream = FrameStream()
        for g2, c2, s2 in frames[:2]:
            step(t, stream.next(g2, c2), s2)
        out = step(t, stream.next(far, cam), s)
        if name == "TemporalSSAO":  # its sample directions follow the frame count: compare the counts
            n = t.samples[far.hit]
            diff = float((n - t.settings.samples).abs().max())
            rows.append(dict(row=f"{name}: 1000 px motion at every pixel", value=diff,
                             non_finite=int((~torch.isfinite(out)).sum()),
                             target="every count back to one frame's samples, finite output",
                             passed=diff == 0.0 and bool(torch.isfinite(out).all())))
            continue
        ref = step(fresh, FrameStream().next(far, cam), s)
        diff = float((out - ref).abs().max())
        rows.append(dict(row=f"{name}: 1000 px motion at every pixel", value=diff,
                         target="equal to a first frame (every pixel a miss)", passed=diff == 0.0))
    return rows


def cuts() -> list[dict]:
    """A cut (FramePipeline.begin(cut=True)) mid-sequence: the frame's outputs equal a fresh pipeline's."""
    frames = [(gb, cam) for gb, cam, _ in _scene_frames(5)]
    outs, recs = _pipeline_run(frames, cut_at=3)
    fresh, _ = _pipeline_run(frames[3:])
    diff = max(float((outs[3][k] - fresh[0][k]).abs().max()) for k in outs[3])
    return [dict(row="cut at frame 3 (cache + TSSAO pipeline): equal to a fresh start", value=diff,
                 shaded=recs[3].shaded, target="0", passed=diff == 0.0 and "reprojection" in recs[3].skipped)]


def batch_equals_singles(n: int = 8) -> dict:
    """B = n sequences in one batch against the n sequences run alone: equal outputs (torch.equal)."""
    from tctorch import Camera
    seqs = [_scene_frames(3, shift=0.1 * i) for i in range(n)]
    singles = [_pipeline_run([(gb, cam) for gb, cam, _ in seq])[0] for seq in seqs]
    batched_frames = []
    for f in range(3):
        gbs = [seq[f][0] for seq in seqs]
        layers = {k: torch.cat([getattr(g, k) for g in gbs]) for k, _ in gbs[0].items()}
        batched_frames.append((GBuffer(**layers), Camera.stack([seq[f][1] for seq in seqs])))
    batched, _ = _pipeline_run(batched_frames)
    worst, unequal = 0.0, 0
    for f in range(3):
        for k in batched[f]:
            got = batched[f][k]
            want = torch.cat([singles[i][f][k] for i in range(n)])
            worst = max(worst, float((got - want).abs().max()))
            unequal += int(not torch.equal(got, want))
    return dict(row=f"B = {n} against {n} single runs (cache + TSSAO pipeline, 3 frames)", value=worst,
                unequal_outputs=unequal, target="equal (torch.equal)", passed=unequal == 0)


def empty_inputs() -> list[dict]:
    """Empty tensors (B = 0, H = 0) given to each technique: a clear error or an empty result."""
    rows = []
    for label, shape in (("B = 0", (0, 4, 6)), ("H = W = 0", (1, 0, 0))):
        b, h, w = shape
        gb = GBuffer(hit=torch.ones(b, 1, h, w, dtype=torch.bool), depth=torch.full((b, 1, h, w), 5.0),
                     motion=torch.zeros(b, 2, h, w), prev_depth=torch.full((b, 1, h, w), 5.0),
                     normal=torch.zeros(b, 3, h, w), object_id=torch.zeros(b, 1, h, w, dtype=torch.int32))
        from tctorch import Camera
        cam = Camera.from_fov(60.0, max(w, 1), max(h, 1))
        for name in ("ReprojectionCache", "AmortizedSupersampler", "TemporalSSAO"):
            t, step = _technique(name)
            stream = FrameStream()
            try:
                for _ in range(2):
                    out = step(t, stream.next(gb, cam), torch.zeros(b, 3, h, w))
                outcome, ok = f"accepted: output {tuple(out.shape)}", out.numel() == 0
            except TctorchError as e:
                outcome, ok = f"refused ({type(e).__name__}: {e})", True
            except Exception as e:  # any other exception is the failure this row looks for
                outcome, ok = f"crashed ({type(e).__name__}: {e})", False
            rows.append(dict(row=f"{name}: empty input, {label}", outcome=outcome,
                             target="a clear error or an empty result", passed=ok))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_FRAMES} frames per long run (~1 min)")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    rows = long_runs(QUICK_FRAMES if args.quick else FRAMES) + half_bias() + containment()
    rows += far_from_origin() + degenerate() + [big_frame(1, 1), big_frame(3840, 2160)] + big_motion() + cuts()
    rows += [batch_equals_singles()] + empty_inputs()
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

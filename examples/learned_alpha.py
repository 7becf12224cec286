"""A learned per-pixel alpha for the reprojection cache, in six steps.

A tiny CNN looks at each frame's G-buffer, the history length, the residual between the new
1-sample shading and the reprojected history, and the motion, and predicts the weight of the
sample per pixel and channel. It runs inside `tctorch.nn.RecurrentCache` (differentiable
reprojection and accumulation over a window of frames, truncated backpropagation through time)
and is trained against the dataset's converged `reference` on sequences written by `tcgen
dataset`, read with `tctorch.utils.data.SequenceDataset` and a DataLoader with worker processes.
On held-out sequences it is compared with every fixed alpha of a grid (the best of them chosen
on those same sequences, the baseline's best case), with the dataset's `stable` layer (alpha 0.1)
and with the `noisy` samples: RMSE against `reference` and the motion-compensated flicker.

Run: .venv/bin/python examples/learned_alpha.py [--size 160x120] [--sequences 20] [--epochs 8]
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time

import torch
from torch import nn

from data_gen.dataset import DatasetSettings, generate_dataset
from tctorch.core.reproject import reproject
from tctorch.nn import CacheStep, RecurrentCache, gbuffer_window
from tctorch.utils.data import SequenceDataset, load_manifest
from tctorch.utils.metrics import rmse, warped_flicker

LAYERS = ("noisy", "reference", "stable", "hit", "depth", "prev_depth", "normal", "albedo", "object_id", "motion",
          "cut")  # what training and evaluation read of each frame
FIXED_ALPHAS = (0.03, 0.05, 0.07, 0.1, 0.15, 0.2, 0.3, 0.5)  # the grid the best fixed alpha is searched on
STABLE_ALPHA = 0.1  # the dataset's `stable` layer (DatasetSettings.alpha default)
INITIAL_RAISE = 0.05  # the untrained network's raise of alpha above 1/n (its last bias): near the running mean
MOTION_SCALE = 4.0  # px: motion enters the network as tanh(motion / scale)
LENGTH_SCALE = math.log(32.0)  # the history length enters as log(n) / log(32)


class AlphaNet(nn.Module):
    """``alpha(step) -> (B, C, H, W)`` in [1/n, 1]: three convolutions over per-pixel features of a
    :class:`~tctorch.nn.CacheStep` (19 channels: sample, reprojected history and their residual,
    normal, albedo, hit-history flag, log history length, squashed motion)."""

    FEATURES = 19

    def __init__(self, channels: int = 3, hidden: int = 24):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(self.FEATURES, hidden, 3, padding=1), nn.ReLU(),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(),
            nn.Conv2d(hidden, channels, 1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.constant_(self.net[-1].bias, math.log(INITIAL_RAISE / (1 - INITIAL_RAISE)))

    def forward(self, step: CacheStep) -> torch.Tensor:
        g = step.gbuffer
        valid = step.valid.to(step.sample.dtype)
        x = torch.cat((step.sample, step.history, (step.sample - step.history) * valid, g.normal, g.albedo, valid,
                       step.length.log() / LENGTH_SCALE, torch.tanh(g.motion / MOTION_SCALE)), 1)
        # alpha in [1/n, 1]: the running mean of the first frames is the floor (as max(alpha, 1/n)
        # is for a fixed alpha), but the gradient never vanishes at the floor
        floor = 1.0 / step.length
        return floor + (1.0 - floor) * torch.sigmoid(self.net(x))


def make_dataset(root: str, scenes: tuple[str, ...], sequences: int, frames: int, width: int, height: int,
                 reference_samples: int, workers: int = 2, progress: bool = True) -> dict:
    """Generate (or complete: the run is resumable) the dataset in ``root`` with ``workers``
    processes; returns the run summary."""
    settings = DatasetSettings(scenes=scenes, sequences=sequences, frames=frames, width=width, height=height,
                               reference_samples=reference_samples)
    return generate_dataset(root, settings, workers=workers, threads=1, progress=progress)


def split(root: str, train_per_scene: int) -> tuple[list[int], list[int]]:
    """Manifest indices of the training sequences (the first ``train_per_scene`` of every scene) and the rest."""
    entries = load_manifest(root)["sequences"]
    train = [i for i, e in enumerate(entries) if e["index"] < train_per_scene]
    return train, [i for i in range(len(entries)) if i not in train]


def crop(batch: dict, size: tuple[int, int] | None, gen: torch.Generator) -> dict:
    """The same random ``(h, w)`` window of every frame of every image layer ``(B, T, C, H, W)``.

    Pixel coordinates of the current and the previous frame shift alike, so the backward motion
    stays right; a point that was outside the window in the previous frame is a miss of the taps.
    """
    if size is None:
        return batch
    h, w = batch["noisy"].shape[-2:]
    ch, cw = min(size[0], h), min(size[1], w)
    y = int(torch.randint(0, h - ch + 1, (), generator=gen))
    x = int(torch.randint(0, w - cw + 1, (), generator=gen))
    return {k: v[..., y:y + ch, x:x + cw] if v.dim() == 5 else v for k, v in batch.items()}


def run_cache(cache: RecurrentCache, batch: dict, alpha=None, window: int | None = None) -> tuple[torch.Tensor, ...]:
    """The cache over a batch of whole sequences, in windows of ``window`` frames with the state
    carried (and detached) between them; returns ``(means, alphas)`` ``(B, T, C, H, W)``."""
    t_len = batch["noisy"].shape[1]
    window = window or t_len
    means, alphas, state = [], [], None
    gbs = gbuffer_window(batch)
    for a in range(0, t_len, window):
        b = min(a + window, t_len)
        a_win = alpha[:, a:b] if isinstance(alpha, torch.Tensor) else alpha
        m, state, al = cache(batch["noisy"][:, a:b], gbs[a:b], alpha=a_win, state=state, cut=batch["cut"][:, a:b])
        state = state.detach()
        means.append(m)
        alphas.append(al)
    return torch.cat(means, 1), torch.cat(alphas, 1)


def evaluate(frames: torch.Tensor, batch: dict) -> dict:
    """RMSE against ``reference`` (pooled over hit pixels, and per frame) and the warped flicker
    (``frames[t]`` against ``frames[t-1]`` reprojected through the G-buffers; hits only) of one
    sequence, ``frames`` ``(T, C, H, W)``."""
    ref, hit = batch["reference"][0], batch["hit"][0]
    gbs = gbuffer_window(batch)

    def warp(t, previous):
        r = reproject(previous, gbs[t], gbs[t - 1])
        return r.values, r.valid & gbs[t].hit

    per_frame = rmse(frames, ref, hit, reduction="none")
    return {"rmse": float(rmse(frames, ref, hit)), "per_frame": per_frame.tolist(),
            "flicker": float(warped_flicker(frames, warp)), "sq_err": float(((frames - ref) ** 2 * hit).sum()),
            "pixels": float(hit.sum()) * frames.shape[1]}


def pooled(rows: list[dict]) -> dict:
    """RMSE pooled over sequences (root of the total squared error), flicker and per-frame RMSE averaged."""
    n = len(rows)
    return {"rmse": math.sqrt(sum(r["sq_err"] for r in rows) / sum(r["pixels"] for r in rows)),
            "flicker": sum(r["flicker"] for r in rows) / n,
            "per_frame": [sum(r["per_frame"][t] for r in rows) / n for t in range(len(rows[0]["per_frame"]))]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="dataset directory (made or completed; default: a temporary one)")
    ap.add_argument("--scenes", default="orbit,cornell")
    ap.add_argument("--sequences", type=int, default=20, help="sequences per scene (train + test)")
    ap.add_argument("--test-per-scene", type=int, default=4, help="held-out sequences per scene")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--reference-samples", type=int, default=64)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--crop", default="80x60", help="WxH: train on one random crop per batch (same for all "
                    "its frames: motion into the cut-off part is a miss); empty: whole frames")
    ap.add_argument("--truncate", type=int, default=5, help="frames of truncated BPTT")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader worker processes")
    ap.add_argument("--no-generate", action="store_true", help="use the dataset in --data as it is")
    ap.add_argument("--gen-workers", type=int, default=min(2, os.cpu_count() or 1),
                    help="dataset generation processes (1: in this process)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plot", default=None, help="PNG of the loss and the RMSE per frame")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    scenes = tuple(args.scenes.split(","))
    torch.manual_seed(args.seed)
    tmp = None
    if args.data is None:
        tmp = tempfile.TemporaryDirectory(prefix="learned_alpha_")
        args.data = tmp.name

    # 1. Data: `tcgen dataset` output (generated here unless complete: generation is resumable),
    #    split per scene into training and held-out sequences.
    t0 = time.perf_counter()
    if args.no_generate:  # the dataset as it is (e.g. one another run is still completing)
        entries = load_manifest(args.data)["sequences"]
        summary = {"generated": 0, "skipped": len(entries), "seconds": 0.0, "frames": sum(e["frames"] for e in entries),
                   "bytes": sum(e["bytes"] for e in entries)}
    else:
        summary = make_dataset(args.data, scenes, args.sequences, args.frames, width, height,
                               args.reference_samples, args.gen_workers, progress=not args.quiet)
    data_seconds = time.perf_counter() - t0
    train_idx, test_idx = split(args.data, args.sequences - args.test_per_scene)

    # 2. A DataLoader over whole sequences (windows of T frames), with worker processes.
    train = SequenceDataset(args.data, window=args.frames, layers=LAYERS, sequences=train_idx)
    loader = torch.utils.data.DataLoader(train, batch_size=args.batch, shuffle=True, num_workers=args.workers,
                                         persistent_workers=args.workers > 0,
                                         generator=torch.Generator().manual_seed(args.seed))

    # 3. The model: the alpha network inside the recurrent cache (every miss test on, bilinear
    #    taps); the network keeps alpha >= 1/n itself (use_length=False: no max() kink that would
    #    stop its gradient), the fixed alphas get the cache's usual max(alpha, 1/n).
    net = AlphaNet()
    cache = RecurrentCache(net, truncate=args.truncate, use_length=False)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)

    # 4. Train: MSE against the reference at hit pixels, every frame after the first (frame 0 is
    #    the sample whatever alpha is), gradients through `truncate` frames of history.
    from tqdm import tqdm

    losses = []
    crop_hw = tuple(int(v) for v in args.crop.split("x"))[::-1] if args.crop else None
    gen = torch.Generator().manual_seed(args.seed)
    t0 = time.perf_counter()
    bar = tqdm(total=args.epochs * len(loader), desc="training alpha", unit="batch", disable=args.quiet)
    for _ in range(args.epochs):
        for full in loader:
            batch = crop(full, crop_hw, gen)
            means, _, _ = cache(batch["noisy"], batch, cut=batch["cut"])
            hit = batch["hit"][:, 1:]
            err = (means[:, 1:] - batch["reference"][:, 1:]) ** 2 * hit
            loss = err.sum() / (hit.sum() * means.shape[2]).clamp_min(1)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{losses[-1]:.2e}")
            bar.update(1)
    bar.close()
    train_seconds = time.perf_counter() - t0

    # 5. Held-out sequences: the learned alpha (run in windows with the state carried between
    #    them), every fixed alpha of the grid, the dataset's `stable` layer and the samples.
    test = SequenceDataset(args.data, window=args.frames, layers=LAYERS, sequences=test_idx)
    rows: dict[str, list[dict]] = {"learned": [], "stable": [], "noisy": [], **{f"fixed {a}": [] for a in FIXED_ALPHAS}}
    fixed = RecurrentCache()
    alpha_means = []
    with torch.no_grad():
        for i in range(len(test)):
            batch = {k: v[None] for k, v in test[i].items()}
            means, alphas = run_cache(cache, batch, window=max(1, args.frames // 2))
            alpha_means.append(float(alphas[batch["hit"].expand_as(alphas)].mean()))
            rows["learned"].append(evaluate(means[0], batch))
            for a in FIXED_ALPHAS:
                rows[f"fixed {a}"].append(evaluate(run_cache(fixed, batch, alpha=a)[0][0], batch))
            rows["stable"].append(evaluate(batch["stable"][0], batch))
            rows["noisy"].append(evaluate(batch["noisy"][0], batch))
    results = {k: pooled(v) for k, v in rows.items()}
    best = min(FIXED_ALPHAS, key=lambda a: results[f"fixed {a}"]["rmse"])
    learned, best_fixed = results["learned"], results[f"fixed {best}"]
    gain = 1.0 - learned["rmse"] / best_fixed["rmse"]

    # 6. Report, and plot the loss and the RMSE per frame.
    for k in ("learned", f"fixed {best}", "stable", "noisy"):
        print(f"{k:>12}: RMSE {results[k]['rmse']:.5f}  flicker {results[k]['flicker']:.5f}")
    print(f"learned vs best fixed alpha ({best}): RMSE {gain:+.1%} lower, flicker "
          f"{1.0 - learned['flicker'] / best_fixed['flicker']:+.1%} lower; training {train_seconds:.1f} s")
    if args.plot:
        plot(args.plot, losses, results, best)
    out = dict(results=results, best_fixed_alpha=best, rmse_gain=gain, losses=losses,
               train_seconds=train_seconds, data_seconds=data_seconds, dataset=summary,
               train_sequences=len(train_idx), test_sequences=len(test_idx),
               learned_alpha_mean=sum(alpha_means) / len(alpha_means), settings=vars(args))
    if tmp is not None:
        tmp.cleanup()
    return out


def plot(path: str, losses: list[float], results: dict, best: float) -> None:
    """Two panels: the training loss per batch, and the held-out RMSE per frame of each method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a0, a1) = plt.subplots(1, 2, figsize=(10, 3.8))
    a0.semilogy(losses)
    a0.set_xlabel("batch")
    a0.set_ylabel("training MSE")
    a0.set_title("loss")
    for k, style in (("learned", "-o"), (f"fixed {best}", "-s"), ("stable", "--"), ("noisy", ":")):
        a1.plot(results[k]["per_frame"], style, label=k if k != f"fixed {best}" else f"best fixed ({best})")
    a1.set_xlabel("frame")
    a1.set_ylabel("RMSE vs reference")
    a1.set_yscale("log")
    a1.set_title("held-out sequences")
    a1.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()

"""Alpha bounds of amortized sampling: blur vs aliasing, lag vs aliasing, simulated vs formula blur.

Run:  .venv/bin/python -m benchmarks.alpha_bounds [--quick]

1. Table: the blur variance of repeated bilinear resampling under an EMA, simulated with
   tctorch's own reprojection (``accumulate.simulate_blur_variance``: an impulse resampled k
   times, EMA-weighted) against Yang et al.'s formula
   ``sigma^2 = (1 - a)/a * (v_x(1-v_x) + v_y(1-v_y))/2``, over fractional velocities and alphas
   (max relative difference reported).
2. Blur vs aliasing: the residual noise/aliasing of an EMA of iid samples, measured (variance
   ratio to one sample, 128x128 pixels) and ``a / (2 - a)``, against the resampling blur at the
   worst fractional velocity (0.5, 0.5) and at (0.25, 0); the blur bound ``alpha_blur_bound`` for
   tau_b = 0.5 px^2 marked.
3. Lag vs aliasing: after a step change of the signal (1.0, noise sigma 0.1), the frames until the
   mean (bias) error falls below 0.05, for a constant alpha and with the signal-change bound
   (``signal_tolerance`` tau_eps = 0.1, residual box-blurred over 5x5), against the steady noise.

Writes benchmarks/results/alpha_bounds.json and alpha_bounds.png.
"""

from __future__ import annotations

import argparse
import time

import torch

from benchmarks.common import figure_path, machine_info, write_result
from tctorch.core.accumulate import (
    AccumulateSettings,
    accumulate,
    alpha_blur_bound,
    blur_variance,
    equivalent_samples,
    simulate_blur_variance,
)

TAU_B = 0.5  # px^2: the blur tolerance marked in the plots
STEP = 1.0  # the signal step of the lag experiment
SIGMA = 0.1  # noise of each sample in the lag experiment
LAG_TOL = 0.05  # "caught up": |mean error| (the lag bias) below this
TAU_EPS = 0.1  # the signal-change tolerance of the bounded runs


def blur_table(velocities, alphas):
    rows = []
    worst = 0.0
    for v in velocities:
        for tag, vel in (("x", (v, 0.0)), ("xy", (v, v))):
            sim = [simulate_blur_variance(vel, a) for a in alphas]
            form = [blur_variance(vel, a) for a in alphas]
            for s, f in zip(sim, form):
                if f > 1e-9:
                    worst = max(worst, abs(s - f) / f)
                else:
                    worst = max(worst, abs(s))
            rows.append({"velocity": list(vel), "kind": tag, "simulated": sim, "formula": form})
    return {"alphas": list(alphas), "rows": rows, "max_rel_diff": worst}


def ema_noise(alpha: float, px: int = 128, seed: int = 0) -> float:
    """Measured steady variance ratio of an EMA of unit iid noise (constant alpha)."""
    g = torch.Generator().manual_seed(seed)
    st = AccumulateSettings(alpha=alpha, use_length=False, moments=False)
    acc = None
    frames = int(12 / alpha) + 5
    valid = torch.ones(1, 1, px, px, dtype=torch.bool)
    for _ in range(frames):
        s = torch.randn(1, 1, px, px, generator=g, dtype=torch.float64)
        acc = accumulate(s, acc, None if acc is None else valid, st)
    return float(acc.mean.var())


def lag_run(alpha: float, tau_eps, px: int = 64, max_frames: int = 600, seed: int = 1):
    """Frames to catch up with a step (|mean error| < LAG_TOL) and the steady noise ratio."""
    g = torch.Generator().manual_seed(seed)
    st = AccumulateSettings(alpha=alpha, use_length=False, moments=False, signal_tolerance=tau_eps)
    valid = torch.ones(1, 1, px, px, dtype=torch.bool)
    z = torch.zeros(1, 1, px, px, dtype=torch.float64)
    acc = accumulate(z, None, None, st)  # converged on the old signal (0)
    lag = None
    errs = []
    for k in range(max_frames):
        s = STEP + SIGMA * torch.randn(1, 1, px, px, generator=g, dtype=torch.float64)
        acc = accumulate(s, acc, valid, st)
        e = abs(float((acc.mean - STEP).mean()))  # the bias (the noise averages out over the pixels)
        errs.append(e)
        if lag is None and e < LAG_TOL:
            lag = k + 1
        if lag is not None and k + 1 >= lag + int(12 / alpha):
            break
    noise = float((acc.mean - STEP).var()) / SIGMA ** 2
    return {"alpha": alpha, "tau_eps": tau_eps, "lag_frames": lag, "noise_ratio": noise,
            "error_curve": errs[:200]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="coarser grids (< 60 s)")
    args = ap.parse_args(argv)
    t0 = time.time()
    if args.quick:
        velocities, talphas = [0.1, 0.25, 0.5], [0.1, 0.5]
        alphas = [0.05, 0.1, 0.2, 0.5, 1.0]
    else:
        velocities, talphas = [0.0, 0.1, 0.2, 0.25, 0.3, 0.4, 0.5, 0.75], [0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0]
        alphas = [0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0]
    table = blur_table(velocities, talphas)
    noise = [{"alpha": a, "measured": ema_noise(a), "formula": 1.0 / equivalent_samples(a)} for a in alphas]
    blur = {str(v): [{"alpha": a, "formula": blur_variance(v, a), "simulated": simulate_blur_variance(v, a)}
                     for a in alphas] for v in ((0.5, 0.5), (0.25, 0.0))}
    bound = {str(v): float(alpha_blur_bound(torch.tensor(v, dtype=torch.float64).view(1, 2, 1, 1), TAU_B))
             for v in ((0.5, 0.5), (0.25, 0.0))}
    lags = [lag_run(a, None) for a in alphas if a < 1.0] + [lag_run(a, TAU_EPS) for a in alphas if a < 1.0]
    result = {
        "blur_table": table, "noise": noise, "blur_vs_alpha": blur, "blur_bound_alpha_tau_0.5": bound,
        "lag": [{k: v for k, v in r.items() if k != "error_curve"} for r in lags],
        "settings": {"tau_b": TAU_B, "step": STEP, "sigma": SIGMA, "lag_tol": LAG_TOL, "tau_eps": TAU_EPS},
        "wall_s": time.time() - t0, "machine": machine_info(),
        "command": "python -m benchmarks.alpha_bounds" + (" --quick" if args.quick else ""),
    }
    name = "alpha_bounds_quick" if args.quick else "alpha_bounds"
    path = write_result(name, result)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.3))
    a_ = [r["alpha"] for r in noise]
    ax[0].loglog(a_, [r["formula"] for r in noise], "k-", label="noise a/(2-a)")
    ax[0].loglog(a_, [r["measured"] for r in noise], "ko", ms=4, label="noise, measured")
    for c, (v, rows) in zip(("C0", "C1"), blur.items()):
        rows = [r for r in rows if r["alpha"] < 1.0]  # no history at alpha = 1: no blur (log axes)
        ab = [r["alpha"] for r in rows]
        ax[0].loglog(ab, [r["formula"] for r in rows], "-", color=c, label=f"blur v={v} (formula)")
        ax[0].loglog(ab, [r["simulated"] for r in rows], "s", color=c, ms=4, mfc="none",
                     label=f"blur v={v} (simulated)")
        ax[0].axvline(bound[v], color=c, ls=":", lw=1)
    ax[0].axhline(TAU_B, color="0.5", ls="--", lw=1, label=f"tau_b = {TAU_B} px^2")
    ax[0].set_xlabel("alpha")
    ax[0].set_ylabel("variance (noise: x one sample; blur: px^2)")
    ax[0].set_title("blur vs aliasing over alpha (dotted: blur bound)")
    ax[0].legend(fontsize=7)
    for c, (v, rows) in zip(("C0", "C1"), blur.items()):
        pairs = [(n["formula"], r["formula"]) for n, r in zip(noise, rows) if r["alpha"] < 1.0]
        ax[1].loglog([p[0] for p in pairs], [p[1] for p in pairs], "-o", color=c, ms=3, label=f"v={v}")
    ax[1].set_xlabel("residual noise / aliasing (x one sample)")
    ax[1].set_ylabel("blur variance, px^2")
    ax[1].set_title("trade-off (each point one alpha)")
    ax[1].legend(fontsize=8)
    for style, tau in (("o-", None), ("s--", TAU_EPS)):
        rs = [r for r in lags if r["tau_eps"] == tau and r["lag_frames"] is not None]
        ax[2].loglog([r["noise_ratio"] for r in rs], [r["lag_frames"] for r in rs], style, ms=4,
                     label="constant alpha" if tau is None else f"signal bound tau_eps={tau}")
        for r in rs:
            ax[2].annotate(f"{r['alpha']:g}", (r["noise_ratio"], r["lag_frames"]), fontsize=6)
    ax[2].set_xlabel("steady noise (x one sample's variance)")
    ax[2].set_ylabel(f"frames until |mean error| < {LAG_TOL} after a step of {STEP}")
    ax[2].set_title("lag vs aliasing (labels: alpha)")
    ax[2].legend(fontsize=8)
    fig.suptitle(f"alpha bounds; simulated vs formula blur: max rel. diff {table['max_rel_diff']:.2e}")
    fig.tight_layout()
    fig.savefig(figure_path(name), dpi=100)
    print(f"wrote {path} in {time.time() - t0:.1f} s")
    print(f"  blur table: max relative difference simulated vs formula {table['max_rel_diff']:.3e}")
    for r in noise:
        print(f"  alpha {r['alpha']:6.3f}  noise measured {r['measured']:.4f}  formula {r['formula']:.4f}")
    for r in result["lag"]:
        print(f"  alpha {r['alpha']:6.3f} tau_eps {r['tau_eps']}: lag {r['lag_frames']} frames, "
              f"noise {r['noise_ratio']:.4f}")
    print("  blur bound alpha (tau_b 0.5):", {k: round(v, 4) for k, v in bound.items()})


if __name__ == "__main__":
    main()

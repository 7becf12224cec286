"""A learned per-pixel alpha against the best fixed alpha, `stable` (alpha 0.1) and `noisy`.

    .venv/bin/python -m benchmarks.learned_alpha            # orbit + cornell, 160x120, 30 frames, 32 train / 8 test
    .venv/bin/python -m benchmarks.learned_alpha --quick    # 64x48, 6 train / 2 test, 6 frames (~1 min)

Writes ``benchmarks/results/learned_alpha[_quick].json`` and ``.png``. The dataset (``tcgen
dataset``: 1-sample ``noisy`` shading, its ``reference`` and the G-buffers) is generated once into
``benchmarks/results/cache/`` (gitignored; the generation is resumable, so a rerun only trains and
evaluates); its generation time is recorded when this run made it.

The run is ``examples/learned_alpha.py`` at the benchmark's settings: a tiny CNN predicts the
cache's alpha per pixel and channel inside ``tctorch.nn.RecurrentCache``, trained with truncated
BPTT on random crops of the training sequences; the held-out sequences are run whole by the
learned alpha, by every fixed alpha of a grid (the same ``RecurrentCache``, alpha = max(a, 1/n)),
and compared with the dataset's ``stable`` layer and the ``noisy`` samples. RMSE is against
``reference`` over hit pixels, pooled over the held-out sequences and frames; flicker is
``tctorch.utils.metrics.warped_flicker`` (mean |f_t - reproject(f_{t-1})| over the pixels the
reprojection finds). The best fixed alpha is chosen on the held-out sequences themselves (the
baseline's best case). Training time is wall time (the box is shared: other processes inflate it)
and this process's CPU time (the DataLoader workers' reading not included).
"""

from __future__ import annotations

import argparse
import runpy
import time
from pathlib import Path

import torch

from benchmarks.common import RESULTS, figure_path, machine_info, write_result

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "learned_alpha.py"
CACHE = RESULTS / "cache"
RMSE_GAIN_TARGET = 0.10  # the target: the learned alpha's RMSE >= 10 % below the best fixed alpha's

# 30-frame sequences: on 10 frames the 1/n start-up decides every alpha <= 0.1 and little is left to learn
FULL = dict(size="160x120", sequences=20, test_per_scene=4, frames=30, reference_samples=64, epochs=20, crop="48x40",
            batch=2, lr=5e-3)
QUICK = dict(size="64x48", sequences=4, test_per_scene=1, frames=6, reference_samples=16, epochs=3, crop="48x32",
             batch=2, lr=5e-3)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help=f"{QUICK}")
    for k in ("sequences", "test_per_scene", "epochs", "frames"):
        ap.add_argument(f"--{k.replace('_', '-')}", type=int, default=None, help=f"override (full: {FULL[k]})")
    args = ap.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    cfg.update({k: getattr(args, k) for k in ("sequences", "test_per_scene", "epochs", "frames")
                if getattr(args, k) is not None})
    # the files do not depend on the number of sequences: a dataset of fewer or more shares them
    data = CACHE / "learned_alpha_{size}_f{frames}_r{reference_samples}".format(**cfg)
    argv_ex = ["--data", str(data), "--scenes", "orbit,cornell", "--quiet", "--plot", str(figure_path(
        "learned_alpha_quick" if args.quick else "learned_alpha"))]
    for k, v in cfg.items():
        argv_ex += [f"--{k.replace('_', '-')}", str(v)]
    t0, c0 = time.perf_counter(), time.process_time()
    out = runpy.run_path(str(EXAMPLE), run_name="learned_alpha")["main"](argv_ex)
    total_wall, total_cpu = time.perf_counter() - t0, time.process_time() - c0
    res, best = out["results"], out["best_fixed_alpha"]
    learned, fixed, stable, noisy = res["learned"], res[f"fixed {best}"], res["stable"], res["noisy"]
    summary = out["dataset"]
    targets = {
        "rmse_gain_over_best_fixed": out["rmse_gain"],
        "rmse_gain_target": RMSE_GAIN_TARGET,
        "rmse_target_met": out["rmse_gain"] >= RMSE_GAIN_TARGET,
        "flicker_learned_over_best_fixed": learned["flicker"] / fixed["flicker"],
        "flicker_target_met": learned["flicker"] < fixed["flicker"],
    }
    result = dict(
        config=dict(cfg, scenes=["orbit", "cornell"], train_sequences=out["train_sequences"],
                    test_sequences=out["test_sequences"], batch=out["settings"]["batch"],
                    truncate=out["settings"]["truncate"], lr=out["settings"]["lr"],
                    workers=out["settings"]["workers"]),
        quick=args.quick, threads=torch.get_num_threads(),
        dataset=dict(directory=str(data), generated=summary["generated"], skipped=summary["skipped"],
                     generation_wall_s=summary["seconds"] if summary["generated"] else None,
                     frames=summary["frames"], bytes=summary["bytes"],
                     note="generation_wall_s is null when every sequence was already complete (a rerun)"),
        training=dict(wall_s=out["train_seconds"], batches=len(out["losses"]),
                      first_loss=out["losses"][0], last_loss=out["losses"][-1]),
        run=dict(wall_s=total_wall, main_process_cpu_s=total_cpu),
        methods={"learned": learned, f"best fixed ({best})": fixed, "stable (alpha 0.1)": stable, "noisy": noisy},
        fixed_grid={k.split(" ", 1)[1]: dict(rmse=v["rmse"], flicker=v["flicker"])
                    for k, v in res.items() if k.startswith("fixed ")},
        best_fixed_alpha=best, learned_alpha_mean=out["learned_alpha_mean"],
        targets=targets, machine=machine_info(),
    )
    name = "learned_alpha_quick" if args.quick else "learned_alpha"
    write_result(name, result)
    print(f"learned RMSE {learned['rmse']:.5f} flicker {learned['flicker']:.5f} | best fixed ({best}) RMSE "
          f"{fixed['rmse']:.5f} flicker {fixed['flicker']:.5f} | stable RMSE {stable['rmse']:.5f} | noisy RMSE "
          f"{noisy['rmse']:.5f} | gain {out['rmse_gain']:+.1%} (target {RMSE_GAIN_TARGET:.0%}) | training "
          f"{out['train_seconds']:.0f} s, run {total_wall:.0f} s")
    return result


if __name__ == "__main__":
    main()

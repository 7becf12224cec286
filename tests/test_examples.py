"""examples/reproject_cache.py end to end at a tiny size: the figures it prints must hold."""

import math
import runpy
from pathlib import Path

from tctorch.core.accumulate import equivalent_samples

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "reproject_cache.py"


def test_reproject_cache_example_reduces_noise():
    main = runpy.run_path(str(EXAMPLE), run_name="example")["main"]
    rows = main(["--size", "64x48", "--frames", "12", "--alpha", "0.1"])["rows"]
    first, last = rows[0], rows[-1]
    assert first["stable"] == first["noisy"]  # frame 0 has no history: the sample itself
    assert min(r["hit_rate"] for r in rows[1:]) > 0.9  # orbit's motion keeps most history
    # After 12 frames at alpha = 0.1 the noise is near 1/sqrt(N_alpha) of one sample's (the
    # bilinear fetch smooths it a little more); a broken cache stays near the 1-sample level.
    assert last["stable"] < last["noisy"] * 1.3 / equivalent_samples(0.1) ** 0.5


LEARNED_ALPHA = Path(__file__).resolve().parents[1] / "examples" / "learned_alpha.py"


def test_learned_alpha_example_trains_and_evaluates(tmp_path):
    """examples/learned_alpha.py at a tiny size: a real `tcgen dataset`, DataLoader workers, training
    through the recurrent cache, the held-out comparison and the plot (the >= 10 % target over the
    best fixed alpha is the benchmark's, at 160x120: benchmarks/learned_alpha.py)."""
    main = runpy.run_path(str(LEARNED_ALPHA), run_name="example")["main"]
    plot = tmp_path / "learned_alpha.png"
    out = main(["--data", str(tmp_path / "data"), "--size", "32x24", "--sequences", "2", "--test-per-scene", "1",
                "--frames", "4", "--reference-samples", "4", "--epochs", "2", "--batch", "1", "--crop", "",
                "--workers", "2", "--gen-workers", "1", "--truncate", "2", "--plot", str(plot), "--quiet"])
    res = out["results"]
    assert out["train_sequences"] == 2 and out["test_sequences"] == 2
    assert len(out["losses"]) == 2 * 2 and all(math.isfinite(x) for x in out["losses"])
    assert plot.stat().st_size > 0
    best = res[f"fixed {out['best_fixed_alpha']}"]
    assert best["rmse"] == min(v["rmse"] for k, v in res.items() if k.startswith("fixed "))
    # accumulation helps against the 1-sample noise, learned or fixed; frame 0 is the sample for all
    assert res["learned"]["rmse"] < res["noisy"]["rmse"] and best["rmse"] < res["noisy"]["rmse"]
    assert res["learned"]["flicker"] < res["noisy"]["flicker"]
    assert math.isclose(res["learned"]["per_frame"][0], res["noisy"]["per_frame"][0], rel_tol=1e-5)
    assert 0.0 < out["learned_alpha_mean"] < 1.0  # a weight, not the samples themselves

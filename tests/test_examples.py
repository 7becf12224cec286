"""examples/reproject_cache.py end to end at a tiny size: the figures it prints must hold."""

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

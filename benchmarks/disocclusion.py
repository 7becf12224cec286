"""The reprojection miss mask against ray-traced visibility with every disoccluded point scored.

Run:  .venv/bin/python -m benchmarks.disocclusion [--quick]

tests/data_gen/test_disocclusion.py scores the miss mask (``reprojection_taps(...).valid``, default
``ReprojectSettings``) against Embree visibility on the built-in animated scenes, but leaves out the
*boundary* points: disoccluded points whose own surface is seen by a ray displaced by 0.1 px in the
previous image (``embree_truth.BOUNDARY_PX``). Here they are scored as disocclusions too. Per scene:

* catch rate = (disoccluded caught + boundary caught) / (disoccluded + boundary); target >= 0.99
  (the test's ``CATCH_MIN``), also given without the boundary points (the test's figure);
* false-miss rate = visible pixels flagged as misses / visible pixels; target < 0.01 (``FLAG_MAX``).

The ground truth and the counting are the test's (``_truths``, ``_count``, imported from tests/data_gen,
one implementation). Per scene also a sweep of the occluder test's threshold
(``ReprojectSettings.occluder_weight``, the largest bilinear weight of taps in front of the point that a
hit may have; ``OCCLUDER_SWEEP``) on the same truth: catch rate and false misses at each, and the best
catch rate whose false misses stay under the target (the trade-off of scoring the boundary points).
Writes benchmarks/results/disocclusion.json (``--quick``: disocclusion_quick.json, orbit and sculpture
only).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from benchmarks.common import machine_info, write_result

TESTS = Path(__file__).resolve().parent.parent / "tests" / "data_gen"
SCENES = ("orbit", "sculpture", "cornell")
OCCLUDER_SWEEP = (0.15, 0.1, 0.05, 0.02, 0.0)  # occluder_weight values (0.15: the default)
QUICK_SCENES = ("orbit", "sculpture")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="orbit and sculpture only")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(TESTS))
    from test_disocclusion import CATCH_MIN, FLAG_MAX, FRAMES, H, W, _count, _truths

    from tctorch.core.reproject import ReprojectSettings

    result = {"command": "python -m benchmarks.disocclusion" + (" --quick" if args.quick else ""),
              "machine": machine_info(), "config": dict(width=W, height=H, frames=FRAMES), "scenes": {}}
    for name in QUICK_SCENES if args.quick else SCENES:
        t0 = time.perf_counter()
        truths = _truths(name)
        n = _count(truths, ReprojectSettings())
        total = n["dis"] + n["boundary"]
        catch = (n["caught"] + n["boundary_caught"]) / max(total, 1)
        catch_unscored = n["caught"] / max(n["dis"], 1)
        flag = n["flagged"] / max(n["vis"], 1)
        result["scenes"][name] = dict(counts=n, catch_rate=catch, catch_rate_without_boundary=catch_unscored,
                                      boundary_share=n["boundary"] / max(total, 1), false_miss_rate=flag,
                                      catch_target=CATCH_MIN, false_miss_target=FLAG_MAX,
                                      catch_passed=catch >= CATCH_MIN, false_miss_passed=flag < FLAG_MAX,
                                      seconds=time.perf_counter() - t0)
        sweep = []
        for w in OCCLUDER_SWEEP:
            m = _count(truths, ReprojectSettings(occluder_weight=w))
            sweep.append(dict(occluder_weight=w, counts=m,
                              catch_rate=(m["caught"] + m["boundary_caught"]) / max(m["dis"] + m["boundary"], 1),
                              false_miss_rate=m["flagged"] / max(m["vis"], 1)))
            print(f"{name:10s}   occluder_weight {w}: catch {sweep[-1]['catch_rate']:.4f}, false misses "
                  f"{sweep[-1]['false_miss_rate']:.4f}")
        feasible = [r for r in sweep if r["false_miss_rate"] < FLAG_MAX]
        result["scenes"][name]["occluder_sweep"] = sweep
        result["scenes"][name]["best_catch_within_false_miss_target"] = \
            max(feasible, key=lambda r: r["catch_rate"]) if feasible else None
        print(f"{name:10s} catch {catch:.4f} with the boundary points scored ({catch_unscored:.4f} without; "
              f"{n['boundary']} boundary of {total} disoccluded), {'PASS' if catch >= CATCH_MIN else 'FAIL'} "
              f">= {CATCH_MIN}; false misses {flag:.4f}, {'PASS' if flag < FLAG_MAX else 'FAIL'} < {FLAG_MAX}")
    print(f"wrote {write_result('disocclusion_quick' if args.quick else 'disocclusion', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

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
What a reuse reads (``reuse_reads``): a boundary point the mask keeps reuses the history through its
taps. Per class of scored point, the share of the fetch's weight on taps of the point's own object and
the distance from the point to what the taps read (their object coordinates, bilinear through the
taps, against the point's own: object space, so an object's rigid motion does not count), in pixels of
the current image (over ``depth / f_y``). Classes: visible points kept (the baseline of any reuse),
boundary points kept (the misses the catch rate counts), and disoccluded points read without the
validation (depth, normal and object-id tests off: the ghost the tests prevent).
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


def _quantiles(x, qs=(0.5, 0.95)) -> list:
    import torch

    if x.numel() == 0:
        return [None] * len(qs)
    return [float(v) for v in torch.quantile(x.double(), torch.tensor(qs, dtype=torch.float64))]


def reuse_reads(truths, settings) -> dict:
    """Per class of scored point (module notes): ``count``, ``own_object_weight`` (mean share of the fetch's
    weight on taps of the point's object), ``distance_px`` (median and 95th percentile of the distance to what
    the taps read, pixels) and ``beyond_1px`` (share farther than one pixel)."""
    import torch

    from tctorch.core.reproject import ReprojectSettings, fetch, reprojection_taps

    bare = ReprojectSettings(depth=False, normal=False, object_id=False)
    acc = {k: dict(w=[], d=[]) for k in ("visible_kept", "boundary_kept", "disoccluded_unvalidated")}
    for (vis, dis, bnd), g0, g1, c0, c1 in truths:
        fy = float(c1.intrinsics[0, 1, 1])
        for key, taps_settings in (("kept", settings), ("bare", bare)):
            taps = reprojection_taps(g1, g0, taps_settings, c1, c0)
            kept = taps.valid[0, 0]
            oid0 = g0.object_id.reshape(1, 1, -1).expand(1, taps.index.shape[1], -1)
            tap_ids = torch.gather(oid0, 2, taps.index.reshape(1, taps.index.shape[1], -1)).reshape(taps.index.shape)
            own = ((tap_ids == g1.object_id).to(taps.weight.dtype) * taps.weight).sum(1)[0]
            read = fetch(g0.object_coordinates.double(), taps)[0]
            dist = (read - g1.object_coordinates[0].double()).norm(dim=0) / (g1.depth[0, 0].double() / fy)
            classes = (("visible_kept", vis & kept), ("boundary_kept", bnd & kept)) if key == "kept" \
                else (("disoccluded_unvalidated", dis & kept),)
            for name, m in classes:
                acc[name]["w"].append(own[m])
                acc[name]["d"].append(dist[m])
    out = {}
    for name, a in acc.items():
        w, d = torch.cat(a["w"]), torch.cat(a["d"])
        out[name] = dict(count=int(w.numel()), own_object_weight=float(w.double().mean()) if w.numel() else None,
                         distance_px=_quantiles(d), beyond_1px=float((d > 1).double().mean()) if d.numel() else None)
    return out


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
        reads = reuse_reads(truths, ReprojectSettings())
        result["scenes"][name]["reuse_reads"] = reads
        for cls, r in reads.items():
            if r["count"]:
                print(f"{name:10s}   {cls:24s} {r['count']:6d} points: own-object weight {r['own_object_weight']:.3f}, "
                      f"distance to what is read median {r['distance_px'][0]:.3f} px, 95% {r['distance_px'][1]:.3f} "
                      f"px, beyond 1 px {r['beyond_1px']:.3f}")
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

"""tctorch.techniques.ssao against the Embree ray-traced AO of data_gen.reference, on the sculpture scene."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest
import torch

from data_gen.raycast import Renderer, render_sequence
from data_gen.reference import ambient_occlusion
from data_gen.scenes import get_scene
from tctorch.core.frame import FrameStream
from tctorch.techniques.ssao import ssao
from tctorch.techniques.tssao import TemporalSSAO

RADIUS = 0.5  # AO radius = the reference's max_distance (the sculpture is ~2 units wide)
RAYS = 64  # reference rays: per-pixel noise ~0.013 (stratified), well below the errors compared
SSAO32_RMSE_MAX = 0.06  # measured 0.041 at 96x54 (the screen-space bias: hidden and thin geometry)
SSAO_BIAS_MAX = 0.02  # |mean(SSAO - reference)|: the estimator is calibrated, not systematically off
W, H = 96, 54


@pytest.fixture(autouse=True)
def _one_thread():
    """Small-tensor ops: one torch thread is ~10x faster than two on the shared, loaded box."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def sculpture():
    scene = get_scene("sculpture", subdivisions=5)
    return scene, Renderer(scene, threads=2)


@pytest.fixture(scope="module")
def still(sculpture):
    """Frame 0 held still (prev = itself), its reference AO."""
    scene, r = sculpture
    cam = scene.camera(0, W, H)
    gb = r.render(cam, scene.time(0), prev=(cam, scene.time(0)))
    return cam, gb, ambient_occlusion(r, gb, scene.time(0), rays=RAYS, max_distance=RADIUS)


def _rmse(ao, ref, hit):
    return float(((ao - ref)[hit] ** 2).mean().sqrt())


def test_ssao_matches_ray_traced(still):
    cam, gb, ref = still
    ao = ssao(gb.depth, cam, gb.geometric_normal, samples=32, radius=RADIUS)
    e = _rmse(ao, ref, gb.hit)
    assert e < SSAO32_RMSE_MAX
    assert abs(float((ao - ref)[gb.hit].mean())) < SSAO_BIAS_MAX
    # Crytek's single point per sample misses every occluder it passes through (ridges, lips)
    one = ssao(gb.depth, cam, gb.geometric_normal, samples=32, steps=1, radius=RADIUS)
    assert _rmse(one, ref, gb.hit) > 2.0 * e
    assert float(ao[~gb.hit].abs().max()) == 0.0


def test_tssao_static_view_converges_below_ssao32(still):
    cam, gb, ref = still
    e32 = _rmse(ssao(gb.depth, cam, gb.geometric_normal, samples=32, radius=RADIUS), ref, gb.hit)
    t, stream = TemporalSSAO(samples=4, radius=RADIUS), FrameStream()
    errs = [_rmse(t.update(stream.next(gb, cam)), ref, gb.hit) for _ in range(16)]
    assert errs[-1] < 0.7 * errs[0]
    assert sum(errs[-4:]) < sum(errs[2:6])
    assert errs[-1] < e32


def test_tssao_invalidates_near_the_moving_occluder_only(sculpture):
    scene, r = sculpture
    t, stream = TemporalSSAO(samples=4, radius=RADIUS), FrameStream()
    for _, cam, gb in render_sequence(scene, 3, W, H, renderer=r):
        t.update(stream.next(gb, cam))
    assert t.confidence is not None  # the occluder moves: the invalidation pass ran
    occ = (gb.object_id == 2).float()
    assert occ.sum() > 0
    near = torch.nn.functional.max_pool2d(occ, 31, 1, 15)[0, 0] > 0  # within 15 px of the occluder
    conf = t.confidence[0, 0]
    assert float(conf[~near & gb.hit[0, 0]].min()) == 1.0
    assert float(conf[near & gb.hit[0, 0]].min()) < 1.0


def test_example_ssao_temporal_runs(tmp_path):
    """examples/ssao_temporal.py end to end at a tiny size."""
    ex = runpy.run_path(str(Path(__file__).resolve().parents[2] / "examples" / "ssao_temporal.py"),
                        run_name="example")
    res = ex["main"](["--width", "64", "--height", "36", "--frames", "4", "--subdivisions", "5",
                      "--rays", "16", "--out", str(tmp_path)])
    for name in ("reference", "ssao32", "tssao8", "samples"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0
    rows = res["frames"]
    assert [r["mean_samples"] for r in rows] == sorted(r["mean_samples"] for r in rows)
    assert rows[-1]["mean_samples"] > 2.5 * rows[0]["mean_samples"]
    assert rows[-1]["tssao8_rmse"] < rows[0]["tssao8_rmse"]

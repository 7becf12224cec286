"""The dataset's area-light shading (data_gen.reference.area_irradiance, data_gen.shading_model.shade_frame).

Against Lambert's closed form for the irradiance of a polygon on an unoccluded receiver, against a
per-pixel loop over the same light samples with one Embree ray each, and statistically: the mean of
1-sample estimates is the many-sample reference. Files of the old format (1: area lights as a point
at the centre times the visible fraction) are read with a warning naming the difference.
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
import trimesh

from data_gen.raycast import Renderer, offset_ray_origin
from data_gen.reference import LIGHT_TMAX_RELATIVE, area_irradiance, area_shadow, jittered_strata, pixel_shifts
from data_gen.scene import CameraPath, DirectionalLight, RectLight, Scene, SceneObject
from data_gen.shading_model import light_irradiance, shade_frame
from tctorch import GBuffer
from tctorch.core.errors import SettingsError
from tctorch.utils.data import (
    OLD_FORMAT_NOTES,
    SEQUENCE_FORMAT_VERSION,
    DatasetError,
    DatasetFormatWarning,
    SequenceDataset,
)


def quad(corner, eu, ev) -> trimesh.Trimesh:
    c, u, v = (np.asarray(x, float) for x in (corner, eu, ev))
    return trimesh.Trimesh(np.stack([c, c + u, c + u + v, c + v]), [[0, 1, 2], [0, 2, 3]], process=False)


def points_gbuffer(points, normals) -> GBuffer:
    """A (1, C, 1, P) G-buffer of P hit pixels at ``points`` with ``normals`` (shading = geometric)."""
    p = torch.as_tensor(np.asarray(points, float), dtype=torch.float32)
    n = torch.nn.functional.normalize(torch.as_tensor(np.asarray(normals, float), dtype=torch.float32), dim=-1)
    n = n.expand_as(p)

    def img(x):
        return x.T[None, :, None, :].contiguous()

    return GBuffer(hit=torch.ones(1, 1, 1, len(p), dtype=torch.bool), position=img(p), normal=img(n),
                   geometric_normal=img(n))


def lambert_polygon(x, n, vertices) -> float:
    """Lambert (1760): integral of cos over the solid angle of a polygon = 1/2 sum_i theta_i n . g_i.

    ``theta_i`` the angle the edge (v_i, v_i+1) subtends at ``x``, ``g_i`` the unit normal of the
    plane through ``x`` and that edge. Exact for a polygon wholly above the receiver's horizon.
    """
    r = [np.asarray(v, float) - np.asarray(x, float) for v in vertices]
    r = [v / np.linalg.norm(v) for v in r]
    total = 0.0
    for i in range(len(r)):
        a, b = r[i], r[(i + 1) % len(r)]
        c = np.cross(a, b)
        total += math.acos(np.clip(a @ b, -1.0, 1.0)) * float(np.asarray(n, float) @ (c / np.linalg.norm(c)))
    return abs(0.5 * total)


LIGHT = RectLight((-0.5, 1.0, -0.25), (1.0, 0.0, 0.0), (0.0, 0.0, 0.5), 2.0)  # 1 x 0.5 at y = 1, shining down
# receivers on the ground y = 0: under the light, beside it, far out (grazing); one tilted toward the light
POINTS = [(0.0, 0.0, 0.0), (0.3, 0.0, 0.1), (1.2, 0.0, -0.4), (-2.0, 0.0, 1.5), (0.0, 0.0, 3.0), (0.6, 0.0, 0.3)]
NORMALS = [(0, 1, 0)] * 5 + [(-0.3, 1.0, 0.0)]


@pytest.fixture(scope="module")
def plane():
    ground = SceneObject("ground", quad((-5, 0, 5), (10, 0, 0), (0, 0, -10)))
    return Renderer(Scene([ground], CameraPath(eye=(0.0, 3.0, 4.0)), [LIGHT]), threads=1)


def closed_form(light=LIGHT, points=POINTS, normals=NORMALS) -> np.ndarray:
    verts = [light.corner, light.corner + light.edge_u, light.corner + light.edge_u + light.edge_v,
             light.corner + light.edge_v]
    return np.array([lambert_polygon(p, np.asarray(n, float) / np.linalg.norm(n), verts)
                     for p, n in zip(points, normals)])


def test_reference_converges_to_lamberts_closed_form(plane):
    want = closed_form()
    gb = points_gbuffer(POINTS, NORMALS)
    errors = []
    for n in (16, 256, 4096):
        got = area_irradiance(plane, gb, LIGHT, 0.0, samples=n, seed=3)[0, 0, 0].double().numpy()
        errors.append(float(np.abs(got - want).max() / want.max()))
    # stratified samples of a smooth integrand: far below the 0.5 / sqrt(n) of independent ones
    assert errors[2] < 2e-3, errors
    assert errors[2] < errors[1] < errors[0], errors
    got = area_irradiance(plane, gb, LIGHT, 0.0, samples=4096, seed=3)[0, 0, 0].double().numpy()
    np.testing.assert_allclose(got, want, rtol=3e-3)


def test_one_sample_mean_is_the_integral(plane):
    """E[1-sample estimate] = the closed form: the mean over 256 seeds, within 5 standard errors."""
    want = closed_form()
    gb = points_gbuffer(POINTS, NORMALS)
    runs = torch.stack([area_irradiance(plane, gb, LIGHT, 0.0, samples=1, seed=s)[0, 0, 0].double()
                        for s in range(256)])
    mean, se = runs.mean(0).numpy(), (runs.std(0) / math.sqrt(len(runs))).numpy()
    assert np.all(np.abs(mean - want) < 5 * se + 1e-6), (mean, want, se)
    assert (runs.std(0) > 0).all()  # really one random point each


def test_per_pixel_loop_with_one_ray_each(plane):
    """Each light sample's own distance, cosines and Embree shadow ray, one pixel and one sample at a time."""
    blocker = SceneObject("blocker", trimesh.creation.box((0.4, 0.05, 0.4)).apply_translation((0.2, 0.5, 0.0)))
    ground = SceneObject("ground", quad((-5, 0, 5), (10, 0, 0), (0, 0, -10)))
    renderer = Renderer(Scene([ground, blocker], CameraPath(eye=(0.0, 3.0, 4.0)), [LIGHT]), threads=1)
    points = [(0.2, 0.0, 0.0), (0.5, 0.0, 0.3), (-0.6, 0.0, -0.2), (1.5, 0.0, 0.0)]
    normals = [(0, 1, 0), (0.2, 1.0, 0.1), (0, 1, 0), (-0.5, 1.0, 0.0)]
    gb = points_gbuffer(points, normals)
    samples, seed = 9, 11
    got = area_irradiance(renderer, gb, LIGHT, 0.0, samples=samples, seed=seed)[0, 0, 0]
    pattern = jittered_strata(3, torch.Generator().manual_seed(seed ^ 0x5EED))
    shifts = pixel_shifts(seed, len(points))
    for j, (p, nrm) in enumerate(zip(points, normals)):
        n = torch.nn.functional.normalize(torch.tensor(nrm, dtype=torch.float32), dim=0)
        o = offset_ray_origin(torch.tensor([p], dtype=torch.float64), n[None].double(), renderer.scale)[0]
        total = 0.0
        for s in range(samples):
            u, v = torch.frac(pattern[s] + shifts[j]).tolist()
            y = torch.as_tensor(LIGHT.points([u, v]))
            w = y - o
            r = float(w.norm())
            d = (w / r).float()
            if float(d @ n) <= 0:
                continue
            occ = renderer.occluded(o[None], d[None], 0.0, torch.tensor([r * (1 - LIGHT_TMAX_RELATIVE)]))
            if bool(occ[0]):
                continue
            total += float(d.double() @ n.double()) * float(-(d.double() @ torch.as_tensor(LIGHT.normal))) / r ** 2
        want = total * LIGHT.area / samples
        assert math.isclose(float(got[j]), want, rel_tol=1e-5, abs_tol=1e-7), (j, float(got[j]), want)
    assert float(got[0]) < 0.5 * closed_form(points=points[:1], normals=normals[:1])[0]  # under the blocker


def test_emission_side_and_bad_input(plane):
    gb = points_gbuffer(POINTS[:3], NORMALS[:3])
    up = RectLight((-0.5, 1.0, -0.25), (0.0, 0.0, 0.5), (1.0, 0.0, 0.0), 2.0)  # the same rectangle, shining up
    assert (area_irradiance(plane, gb, up, 0.0, samples=16) == 0).all()
    both = RectLight(up.corner, up.edge_u, up.edge_v, 2.0, two_sided=True)
    got = area_irradiance(plane, gb, both, 0.0, samples=1024, seed=1)[0, 0, 0].double().numpy()
    np.testing.assert_allclose(got, closed_form(points=POINTS[:3], normals=NORMALS[:3]), rtol=1e-2)
    with pytest.raises(SettingsError, match="perfect square"):
        area_irradiance(plane, gb, LIGHT, 0.0, samples=8)
    with pytest.raises(SettingsError, match="RectLight"):
        area_irradiance(plane, gb, DirectionalLight((0, -1, 0)), 0.0)


def test_shade_frame_integrates_area_lights():
    """shade_frame on a rendered frame: the reference is the integral, not centre-point x visible fraction."""
    ground = SceneObject("ground", quad((-3, 0, 3), (6, 0, 0), (0, 0, -6)), (0.5, 0.5, 0.5))
    light = RectLight((-1.0, 0.8, -1.0), (2.0, 0.0, 0.0), (0.0, 0.0, 2.0), 1.0)  # large and low: far from a point
    scene = Scene([ground], CameraPath(eye=(0.0, 2.5, 2.5), target=(0.0, 0.0, 0.0)), [light])
    renderer = Renderer(scene, threads=1)
    gb = renderer.render(scene.camera(0, 24, 16), 0.0)
    out = shade_frame(renderer, gb, 0.0, seed=5, frame=0, samples=256, ao_distance=0.5, ambient=0.0)
    hit = gb.hit[0, 0]
    pos = gb.position[0].permute(1, 2, 0)[hit].double().numpy()
    want = closed_form(light, pos, [(0, 1, 0)] * len(pos))
    got = out["direct_reference"][0, 0][hit].double().numpy()
    # 256 stratified samples of the peaked cos cos / r^2 of a low light: up to ~10% at single pixels
    # (measured sd 7% under its edge), far less on average
    np.testing.assert_allclose(got, want, rtol=0.12, atol=1e-4)
    assert abs(got.mean() / want.mean() - 1) < 5e-3
    old = (light_irradiance(light, gb.position, gb.normal, gb.hit)
           * area_shadow(renderer, gb, light, 0.0, samples=256))[0, 0][hit].double().numpy()
    assert np.abs(old - want).max() > 0.1 * want.max()  # the centre-point model is far off here
    torch.testing.assert_close(out["reference"][0, 0][hit], out["direct_reference"][0, 0][hit] * (0.5 / math.pi))


# ------------------------------------------------------------------------------- format version
def test_old_format_files_are_read_with_a_note_and_unknown_ones_refused(tmp_path):
    from data_gen.dataset import DatasetSettings, generate_dataset
    from tctorch.utils.data import MANIFEST_NAME
    generate_dataset(str(tmp_path), DatasetSettings(scenes=("cornell",), sequences=1, frames=1, width=8, height=6,
                                                    reference_samples=1), workers=1, progress=False)
    path = tmp_path / MANIFEST_NAME
    manifest = json.loads(path.read_text())
    assert manifest["sequences"][0]["format_version"] == SEQUENCE_FORMAT_VERSION == 2
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SequenceDataset(tmp_path, window=1)  # the current version: no warning
    del manifest["sequences"][0]["format_version"]  # as version 1 wrote it
    path.write_text(json.dumps(manifest))
    with pytest.warns(DatasetFormatWarning, match="version 1.*point at the light's centre"):
        ds = SequenceDataset(tmp_path, window=1, layers=["reference"])
    assert ds[0]["reference"].shape == (1, 3, 6, 8)  # still read
    assert 1 in OLD_FORMAT_NOTES
    manifest["sequences"][0]["format_version"] = 99
    path.write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="format version 99"):
        SequenceDataset(tmp_path, window=1)
    # a directory of old files is regenerated, not skipped (the version is part of each file's identity)
    del manifest["sequences"][0]["format_version"]
    path.write_text(json.dumps(manifest))
    from data_gen.dataset import plan
    spec = plan(DatasetSettings(scenes=("cornell",), sequences=1, frames=1, width=8, height=6,
                                reference_samples=1), str(tmp_path))[0]
    assert spec.identity()["format_version"] == 2

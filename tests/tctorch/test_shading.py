"""Tests of tctorch.utils.shading: references, properties, background handling, gradients, bad input."""

from __future__ import annotations

import math

import pytest
import torch

from tctorch import Camera, GBuffer, look_at
from tctorch.core.cache import shade_misses
from tctorch.core.errors import DTypeError, SettingsError, ShapeError
from tctorch.utils import shading as S
from tctorch.utils.shading import (
    ExpensiveShader,
    ExpensiveShaderSettings,
    blinn_phong_specular,
    checker,
    fbm,
    lambert,
    normalize,
    value_noise,
    view_directions,
)

from conftest import assert_close

DTYPES = [torch.float32, torch.float64]


def layers(b=2, h=6, w=7, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    n = normalize(torch.randn(b, 3, h, w, generator=g, dtype=torch.float64))
    albedo = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64)
    pos = torch.randn(b, 3, h, w, generator=g, dtype=torch.float64)
    hit = torch.rand(b, 1, h, w, generator=g) > 0.25
    return n.to(dtype), albedo.to(dtype), pos.to(dtype), hit


# ----------------------------------------------------------------------------------- checker
def test_checker_vs_python_reference():
    coords = torch.randn(2, 3, 5, 6, dtype=torch.float64) * 2
    f = 3.0
    out = checker(coords, f, dark=0.1, bright=0.7)
    assert out.shape == (2, 3, 5, 6)
    for b in range(2):
        for i in range(5):
            for j in range(6):
                s = sum(math.floor(float(coords[b, k, i, j]) * f + 0.5) for k in range(3))
                want = 0.7 if s % 2 else 0.1
                assert float(out[b, 0, i, j]) == pytest.approx(want)
                assert torch.equal(out[b, :, i, j], out[b, :1, i, j].expand(3))


def test_checker_properties():
    x = torch.linspace(-2, 2, 401, dtype=torch.float64)
    coords = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)])[None, :, None, :]  # (1,3,1,401)
    c = checker(coords, frequency=2.0)[0, 0, 0]
    changes = int((c[1:] != c[:-1]).sum())
    assert changes == 8  # 2 cells per unit over 4 units
    # ground plane at y = 0 with rounding noise: no colour flips from the sign of the noise
    noisy = coords.clone()
    noisy[:, 1] = 1e-12 * torch.randn(401, dtype=torch.float64)
    assert torch.equal(checker(noisy, 2.0), checker(coords, 2.0))
    # rows (N, 3) give the same values as images
    rows = coords[0, :, 0].T
    assert torch.equal(checker(rows, 2.0)[:, 0], c)


@pytest.mark.parametrize("dtype", DTYPES + [torch.float16])
def test_checker_background_and_dtype(dtype):
    coords = torch.randn(2, 3, 4, 5).to(dtype)
    hit = torch.rand(2, 1, 4, 5) > 0.5
    coords[~hit.expand_as(coords)] = float("nan")
    out = checker(coords, 4.0, hit=hit)
    assert out.dtype == dtype and torch.isfinite(out).all()
    assert (out[~hit.expand_as(out)] == 0).all()
    assert (out[hit.expand_as(out)] > 0).all()


# ------------------------------------------------------------------------------------- noise
def py_hash32(h):
    h ^= h >> 16
    h = (h * 0x7FEB352D) & 0xFFFFFFFF
    h ^= h >> 15
    h = (h * 0x846CA68B) & 0xFFFFFFFF
    return h ^ (h >> 16)


def py_lattice(ix, iy, iz, seed):
    h = py_hash32((seed * 0x27D4EB2F) & 0xFFFFFFFF)
    for i, salt in zip((ix, iy, iz), (0x9E3779B9, 0x85EBCA6B, 0xC2B2AE35)):
        h = py_hash32(h ^ ((i + salt) & 0xFFFFFFFF))
    return h / 2**32


def py_value_noise(p, seed):
    """Plain-Python value noise at one point: the obviously right loop over 8 corners."""
    cell = [math.floor(c) for c in p]
    t = [c - f for c, f in zip(p, cell)]
    fade = [u * u * u * (u * (u * 6 - 15) + 10) for u in t]
    total = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = ((fade[0] if dx else 1 - fade[0]) * (fade[1] if dy else 1 - fade[1])
                     * (fade[2] if dz else 1 - fade[2]))
                total += w * py_lattice(cell[0] + dx, cell[1] + dy, cell[2] + dz, seed)
    return total


def test_hash_matches_python():
    i = torch.tensor([-(2**40), -7, -1, 0, 1, 12345, 2**31, 2**35 + 3], dtype=torch.int64)
    got = S._lattice_value(i, i.flip(0), i * 3, 5, torch.float64)
    want = [py_lattice(int(a), int(b), int(c), 5) for a, b, c in zip(i, i.flip(0), i * 3)]
    assert_close(got, want)


@pytest.mark.parametrize("seed", [0, 3])
def test_value_noise_vs_python_reference(seed):
    g = torch.Generator().manual_seed(seed)
    pts = (torch.rand(12, 3, generator=g, dtype=torch.float64) - 0.5) * 40
    got = value_noise(pts, frequency=1.5, seed=seed)
    assert got.shape == (12, 1)
    want = [py_value_noise([float(c) * 1.5 for c in p], seed) for p in pts]
    assert_close(got[:, 0], want)
    # image layout gives the same values
    img = pts.T.reshape(1, 3, 3, 4)
    assert_close(value_noise(img, 1.5, seed).reshape(-1), got[:, 0])


def test_value_noise_properties():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 3, 64, 64, generator=g, dtype=torch.float64) * 20
    n = value_noise(x)
    assert (n >= 0).all() and (n <= 1).all()
    assert torch.equal(n, value_noise(x))  # deterministic
    assert not torch.allclose(n, value_noise(x, seed=1))  # seeds differ
    assert 0.35 < float(n.mean()) < 0.65 and float(n.std()) > 0.08
    # at lattice points the noise is the lattice hash
    pts = torch.tensor([[2.0, -3.0, 5.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    assert_close(value_noise(pts)[:, 0], [py_lattice(2, -3, 5, 0), py_lattice(0, 0, 0, 0)])
    # continuity: |dn| <= 8 * max slope of the quintic fade (15/8) * |dp| across cells
    p = torch.rand(500, 3, generator=g, dtype=torch.float64) * 10
    d = torch.randn(500, 3, generator=g, dtype=torch.float64) * 1e-6
    assert float((value_noise(p + d) - value_noise(p)).abs().max()) < 3 * 15 / 8 * 1e-6 * 3


def test_value_noise_gradcheck():
    p = (torch.rand(6, 3, dtype=torch.float64) * 5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q: value_noise(q, 1.3), (p,))
    assert torch.autograd.gradcheck(lambda q: fbm(q, octaves=3), (p,))


@pytest.mark.parametrize("dtype", DTYPES + [torch.float16, torch.bfloat16])
def test_noise_dtypes(dtype):
    x = (torch.rand(1, 3, 8, 8, dtype=torch.float64) * 4)
    ref = fbm(x, octaves=3)
    out = fbm(x.to(dtype), octaves=3)
    assert out.dtype == dtype and torch.isfinite(out).all()
    if dtype in DTYPES:
        assert_close(out, ref, scale=10)


def test_fbm_definition():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 5, 5, generator=g, dtype=torch.float64) * 3
    assert_close(fbm(x, octaves=1, frequency=2.0, seed=4), value_noise(x, 2.0, 4))
    # three octaves: the weighted mean of shifted, seeded octaves
    lac, gain, f = 2.5, 0.6, 1.5
    shift = torch.tensor(S.OCTAVE_SHIFT, dtype=torch.float64).view(1, 3, 1, 1)
    want = sum(gain ** k * value_noise(x + shift * k / (f * lac ** k), f * lac ** k, 7 + k) for k in range(3))
    want = want / sum(gain ** k for k in range(3))
    assert_close(fbm(x, octaves=3, lacunarity=lac, gain=gain, frequency=f, seed=7), want)
    many = fbm(x, octaves=12)
    assert (many >= 0).all() and (many <= 1).all()


def test_noise_bad_input():
    x = torch.rand(1, 3, 4, 4)
    with pytest.raises(ShapeError, match="coords: expected a channel-first"):
        value_noise(torch.rand(1, 2, 4, 4))
    with pytest.raises(ShapeError, match="coords"):
        fbm(torch.rand(3))
    with pytest.raises(DTypeError, match="coords: expected a floating"):
        value_noise(torch.ones(1, 3, dtype=torch.int64))
    for kw in (dict(octaves=0), dict(octaves=33), dict(octaves=2.0), dict(lacunarity=0.0), dict(gain=-1.0),
               dict(frequency=float("nan"))):
        with pytest.raises(SettingsError, match=list(kw)[0]):
            fbm(x, **kw)
    with pytest.raises(SettingsError, match="seed"):
        value_noise(x, seed=1.5)
    with pytest.raises(SettingsError, match="frequency"):
        checker(x, 0.0)


# ---------------------------------------------------------------------------------- lighting
def test_lambert_directional_vs_loop():
    n, a, _, hit = layers()
    ld = torch.tensor([[0.3, 1.0, -0.2], [-1.0, 0.2, 0.5]], dtype=torch.float64)
    out = lambert(n, a, light_dir=ld, intensity=2.0, hit=hit)
    for b in range(2):
        light = ld[b] / ld[b].norm()
        for i in range(6):
            for j in range(7):
                lit = a[b, :, i, j] * 2.0 * max(float(n[b, :, i, j] @ light), 0.0)
                want = lit if hit[b, 0, i, j] else torch.zeros(3)
                assert_close(out[b, :, i, j], want)


def test_lambert_point_light_inverse_square():
    n = torch.tensor([[0.0, 1.0, 0.0]] * 3, dtype=torch.float64)
    a = torch.ones(3, 3, dtype=torch.float64)
    pos = torch.tensor([[0.0, 0.0, 0.0], [0.0, -1.0, 0.0], [3.0, 0.0, 0.0]], dtype=torch.float64)
    out = lambert(n, a, light_position=(0.0, 2.0, 0.0), position=pos, intensity=4.0)
    assert_close(out[:, 0], [4.0 / 4.0, 4.0 / 9.0, 4.0 * (2 / math.sqrt(13)) / 13])
    # a light below the surface gives 0, never negative
    assert (lambert(n, a, light_position=(0.0, -5.0, 0.0), position=pos) == 0).all()
    # a light exactly on the surface stays finite
    assert torch.isfinite(lambert(n, a, light_position=(0.0, 0.0, 0.0), position=pos)).all()


@pytest.mark.parametrize("dtype", DTYPES + [torch.float16])
def test_lambert_background_stays_zero_and_finite(dtype):
    n, a, pos, hit = layers(dtype=dtype)
    bg = ~hit.expand_as(n)
    n, a, pos = n.clone(), a.clone(), pos.clone()
    n[bg], a[bg], pos[bg] = float("nan"), float("inf"), float("nan")
    for out in (lambert(n, a, light_dir=(0.0, 1.0, 0.0), hit=hit),
                lambert(n, a, light_position=(1.0, 2.0, 3.0), position=pos, hit=hit),
                blinn_phong_specular(n, view_directions(pos, (0.0, 0.0, 5.0)), (0.0, 1.0, 0.0), hit=hit)):
        assert out.dtype == dtype and out.shape == (2, 3, 6, 7)
        assert torch.isfinite(out).all() and (out[bg] == 0).all()
    # background with zero normals (the G-buffer convention) and no hit mask is 0 too, not NaN
    z = torch.zeros(1, 3, 2, 2, dtype=dtype)
    assert (lambert(z, z + 1, light_dir=(0.0, 1.0, 0.0)) == 0).all()
    assert (blinn_phong_specular(z, normalize(z), (0.0, 1.0, 0.0)) == 0).all()


def test_lambert_gradcheck():
    n, a, pos, hit = (t[:1, :, :2, :3] for t in layers())
    n, a, pos = (t.clone().requires_grad_(True) for t in (n, a, pos))
    ld = torch.tensor([0.2, 1.0, 0.4], dtype=torch.float64, requires_grad=True)
    lp = torch.tensor([1.0, 3.0, 0.5], dtype=torch.float64, requires_grad=True)
    # keep clear of the n . l = 0 kink, where the one-sided derivative jumps
    mask = hit & (lambert(n, torch.ones_like(a), light_dir=ld).detach()[:, :1] > 1e-3)
    assert torch.autograd.gradcheck(lambda n_, a_, l_: lambert(n_, a_, light_dir=l_, hit=mask), (n, a, ld))
    mask = hit & (lambert(n, torch.ones_like(a), light_position=lp, position=pos).detach()[:, :1] > 1e-3)
    assert torch.autograd.gradcheck(
        lambda n_, a_, p_, l_: lambert(n_, a_, light_position=l_, position=p_, hit=mask), (n, a, pos, lp))


def test_blinn_phong_values_and_view_dependence():
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    light = (0.0, 1.0, 1.0)
    mirror = torch.tensor([[0.0, -1.0, 1.0]], dtype=torch.float64) / math.sqrt(2)
    top = blinn_phong_specular(n, mirror, light, shininess=20.0, intensity=2.0, specular=0.5)
    assert_close(top, [[1.0, 1.0, 1.0]])  # h = n at the mirror direction
    off = normalize(torch.tensor([[0.5, -1.0, 1.0]], dtype=torch.float64))
    h = normalize(normalize(torch.tensor([light], dtype=torch.float64)) + off)
    want = 0.5 * 2.0 * float((n * h).sum()) ** 20
    assert_close(blinn_phong_specular(n, off, light, 20.0, 2.0, 0.5)[0, 0], want)
    assert float(want) < 0.99  # the highlight moves with the eye
    # light behind the surface: no highlight even if n . h > 0
    assert (blinn_phong_specular(n, n, (0.0, 1.0, -0.2)) == 0).all()


def test_blinn_phong_gradcheck():
    n, _, pos, _ = (t[:1, :, :2, :2] for t in layers(seed=2))
    n = n.clone().requires_grad_(True)
    v = view_directions(pos, (0.0, 0.0, 4.0)).requires_grad_(True)
    toward = normalize(torch.tensor([0.0, 1.0, 0.5], dtype=torch.float64).view(1, 3, 1, 1))
    keep = (n * toward).sum(1, keepdim=True) > 1e-3
    assert torch.autograd.gradcheck(lambda a, b: blinn_phong_specular(a, b, (0.0, 1.0, 0.5), 8.0, hit=keep), (n, v))


def test_view_directions():
    pos = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 5.0]], dtype=torch.float64)
    assert_close(view_directions(pos, (0.0, 0.0, 5.0)), [[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
    img = torch.zeros(2, 3, 2, 2, dtype=torch.float64)
    eyes = torch.tensor([[0.0, 0.0, 2.0], [0.0, 3.0, 0.0]], dtype=torch.float64)
    v = view_directions(img, eyes)
    assert_close(v[0, :, 1, 1], [0.0, 0.0, 1.0])
    assert_close(v[1, :, 0, 0], [0.0, 1.0, 0.0])


def test_lighting_bad_input():
    n, a, pos, hit = layers()
    with pytest.raises(SettingsError, match="exactly one"):
        lambert(n, a)
    with pytest.raises(SettingsError, match="exactly one"):
        lambert(n, a, light_dir=(0, 1, 0), light_position=(0, 1, 0), position=pos)
    with pytest.raises(SettingsError, match="needs the surface position"):
        lambert(n, a, light_position=(0, 1, 0))
    with pytest.raises(SettingsError, match="only used with light_position"):
        lambert(n, a, light_dir=(0, 1, 0), position=pos)
    with pytest.raises(ShapeError, match="light_dir"):
        lambert(n, a, light_dir=(0, 1))
    with pytest.raises(ShapeError, match="light_dir"):
        lambert(n, a, light_dir=torch.ones(3, 3))
    with pytest.raises(ShapeError, match="albedo"):
        lambert(n, a[:, :2], light_dir=(0, 1, 0))
    with pytest.raises(ShapeError, match="broadcastable"):
        lambert(n, a[:, :, :3], light_dir=(0, 1, 0))
    with pytest.raises(ShapeError, match="hit"):
        lambert(n, a, light_dir=(0, 1, 0), hit=hit[:, 0])
    with pytest.raises(DTypeError, match="hit"):
        lambert(n, a, light_dir=(0, 1, 0), hit=hit.float())
    with pytest.raises(SettingsError, match="intensity"):
        lambert(n, a, light_dir=(0, 1, 0), intensity=-1.0)
    with pytest.raises(SettingsError, match="shininess"):
        blinn_phong_specular(n, n, (0, 1, 0), shininess=0.5)
    with pytest.raises(DTypeError, match="normal"):
        lambert(n.int(), a, light_dir=(0, 1, 0))


def test_non_contiguous_layers():
    n, a, pos, hit = layers()
    nt = n.transpose(2, 3).contiguous().transpose(2, 3)
    assert_close(lambert(nt, a, light_dir=(0, 1, 0), hit=hit), lambert(n, a, light_dir=(0, 1, 0), hit=hit))
    ct = pos.transpose(2, 3).contiguous().transpose(2, 3)
    assert_close(fbm(ct, 3), fbm(pos, 3))


# ------------------------------------------------------------------------------ ExpensiveShader
def gbuffer_and_camera(b=2, h=6, w=7, dtype=torch.float64):
    n, a, pos, hit = layers(b, h, w, dtype)
    f = hit.to(dtype)
    gb = GBuffer(hit=hit, normal=n * f, albedo=a * f, position=pos * f, object_coordinates=pos * f * 0.5,
                 depth=torch.where(hit, torch.ones_like(f), torch.full_like(f, float("inf"))))
    cams = Camera.stack([Camera.from_fov(60.0, w, h, look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0))),
                         Camera.from_fov(60.0, w, h, look_at((3.0, 1.0, 4.0), (0.0, 0.0, 0.0)))][:b])
    return gb, cams


def test_expensive_shader_parts_and_image():
    gb, cam = gbuffer_and_camera()
    sh = ExpensiveShader(octaves=5)
    s = sh.settings
    full = sh.image(gb, cam)
    vi = sh.image(gb, part="view_independent")
    vd = sh.image(gb, cam, part="view_dependent")
    assert full.shape == (2, 3, 6, 7) and torch.isfinite(full).all()
    assert_close(full, vi + vd)
    bg = ~gb.hit.expand_as(full)
    assert (full[bg] == 0).all() and (full[~bg] > 0).all()
    # the parts are what their docstrings say
    tex = fbm(gb.object_coordinates, 5, s.lacunarity, s.gain, s.frequency, s.seed)
    mod = (1 - s.texture_strength) + 2 * s.texture_strength * tex
    want_vi = (lambert(gb.normal, gb.albedo * mod, light_dir=s.light_dir, intensity=s.light_intensity)
               + gb.albedo * mod * s.ambient) * gb.hit
    assert_close(vi, want_vi)
    eye = cam.position[:, :, None, None]
    want_vd = blinn_phong_specular(gb.normal, view_directions(gb.position, eye), s.light_dir, s.shininess,
                                   s.light_intensity, s.specular, hit=gb.hit)
    assert_close(vd, want_vd)
    # only the view-dependent part changes with the eye
    other = cam.with_pose(look_at((-4.0, 2.0, 1.0), (0.0, 0.0, 0.0)))
    assert_close(sh.image(gb, other, "view_independent"), vi)
    assert not torch.allclose(sh.image(gb, other, "view_dependent"), vd)


def test_expensive_shader_rows_contract():
    gb, cam = gbuffer_and_camera()
    sh = ExpensiveShader(octaves=4, coordinates="position")
    assert set(sh.layers) == {"normal", "albedo", "position"}
    eye = cam.position[:, :, None, None].expand(2, 3, 6, 7)
    src = {**gb.layers(), "eye": eye}
    out = torch.zeros(2, 3, 6, 7, dtype=torch.float64)
    shade_misses(sh, ~gb.hit, src, out, list(sh.layers) + ["eye"])
    assert_close(out, sh.image(gb, cam))


def test_expensive_shader_cost_grows_with_octaves():
    gb, cam = gbuffer_and_camera()
    calls = []
    orig = S.value_noise

    def counting(*a, **k):
        calls.append(1)
        return orig(*a, **k)

    S.value_noise = counting
    try:
        ExpensiveShader(octaves=3).image(gb, cam)
        n3 = len(calls)
        ExpensiveShader(octaves=9).image(gb, cam)
        n9 = len(calls) - n3
    finally:
        S.value_noise = orig
    assert (n3, n9) == (3, 9)


def test_expensive_shader_dtypes():
    for dt in DTYPES:
        gb, cam = gbuffer_and_camera(dtype=dt)
        out = ExpensiveShader(octaves=3).image(gb, cam)
        assert out.dtype == dt and torch.isfinite(out).all()
    gb32, cam = gbuffer_and_camera(dtype=torch.float32)
    gb64, _ = gbuffer_and_camera(dtype=torch.float64)
    assert_close(ExpensiveShader(octaves=3).image(gb32, cam), ExpensiveShader(octaves=3).image(gb64, cam).float(),
                 scale=30)


def test_expensive_shader_bad_input():
    gb, cam = gbuffer_and_camera()
    with pytest.raises(SettingsError, match="unknown field"):
        ExpensiveShader(octave=3)
    with pytest.raises(SettingsError, match="not both"):
        ExpensiveShader(ExpensiveShaderSettings(), octaves=2)
    for kw, match in ((dict(octaves=0), "octaves"), (dict(shininess=0.5), "shininess"),
                      (dict(coordinates="uv"), "coordinates"), (dict(light_dir=(0, 0, 0)), "light_dir"),
                      (dict(texture_strength=2.0), "texture_strength"), (dict(ambient=-0.1), "ambient")):
        with pytest.raises(SettingsError, match=match):
            ExpensiveShaderSettings(**kw)
    sh = ExpensiveShader()
    with pytest.raises(SettingsError, match="camera"):
        sh.image(gb)
    with pytest.raises(SettingsError, match="part"):
        sh.image(gb, cam, part="specular")
    with pytest.raises(ShapeError, match="cameras"):
        sh.image(gb, Camera.stack([cam[0]] * 3))
    with pytest.raises(SettingsError, match="'object_coordinates' layer is required"):
        sh.image(GBuffer(hit=gb.hit, normal=gb.normal, albedo=gb.albedo), part="view_independent")
    with pytest.raises(SettingsError, match="'eye' layer"):
        sh.view_dependent({"normal": gb.normal, "position": gb.position})

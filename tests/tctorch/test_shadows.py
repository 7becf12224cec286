"""tctorch.techniques.shadows on hand-built maps: projection, bias, PCF, confidence, the EMA, bad input.

The maps here are synthetic (an orthographic light looking straight down at a floor, a square
occluder in the map), so every texel, offset and test result is known; the tests against the
ray-traced truth are in tests/data_gen/test_shadows.py.
"""

from __future__ import annotations

import math

import pytest
import torch

from tctorch import Camera, GBuffer
from tctorch.core.camera import look_at
from tctorch.core.errors import DTypeError, NonFiniteError, SettingsError, ShapeError
from tctorch.core.frame import Frame, FrameStream
from tctorch.core.reproject import ReprojectSettings
from tctorch.techniques.shadows import (
    PixelCorrectSettings,
    PixelCorrectShadows,
    ShadowBias,
    ShadowMap,
    changed_texels,
    confidence,
    map_changed,
    map_jitter,
    shadow_test,
)

HS = WS = 16  # texels
EXTENT = 8.0  # world units the map spans (x and z in [-4, 4])
LIGHT_Y = 10.0  # the orthographic light's image plane (looking down -y)
FLOOR_DEPTH = LIGHT_Y  # light-view depth of the floor y = 0


def down_camera(jitter=(0.0, 0.0), size=(HS, WS)) -> Camera:
    """An orthographic light camera at y = 10 looking down -y (image x = world x, image y = world z)."""
    pose = look_at((0.0, LIGHT_Y, 0.0), (0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0))
    return Camera.orthographic_from_extent(EXTENT, size[1], size[0], pose).with_jitter(jitter)


def occluder_map(jitter=(0.0, 0.0), square=(6, 10, 6, 10), height=2.0, dtype=torch.float32) -> ShadowMap:
    """The floor (depth 10) with an occluder of height ``height`` over texels rows/cols [r0, r1) x [c0, c1)."""
    d = torch.full((1, 1, HS, WS), FLOOR_DEPTH, dtype=dtype)
    r0, r1, c0, c1 = square
    d[..., r0:r1, c0:c1] = FLOOR_DEPTH - height
    return ShadowMap(d, down_camera(jitter))


def floor_points(h=12, w=20, seed=0, dtype=torch.float32):
    """``(1, 3, h, w)`` random floor points (y = 0) in the map's extent, and their up normals."""
    g = torch.Generator().manual_seed(seed)
    xz = (torch.rand(1, 2, h, w, generator=g, dtype=torch.float64) - 0.5) * (EXTENT * 0.9)
    p = torch.stack((xz[:, 0], torch.zeros_like(xz[:, 0]), xz[:, 1]), 1).to(dtype)
    n = torch.zeros_like(p)
    n[:, 1] = 1.0
    return p, n


def texel_of(p: torch.Tensor, jitter=(0.0, 0.0)):
    """The reference: continuous texel coordinates of floor points, by hand (x -> column, z -> row)."""
    scale = WS / EXTENT
    u = p[:, 0].double() * scale + WS / 2 - jitter[0]
    v = p[:, 2].double() * scale + HS / 2 - jitter[1]
    return u, v


def test_projection_of_known_points_is_exact():
    jit = (0.25, -0.375)  # exact binary fractions
    sm = occluder_map(jit)
    p, n = floor_points()
    t = shadow_test(p, sm, normals=n)
    u, v = texel_of(p, jit)
    assert bool(t.inside.all())
    torch.testing.assert_close(t.offset[:, 0].double(), u - torch.floor(u) - 0.5, atol=1e-5, rtol=0)
    torch.testing.assert_close(t.offset[:, 1].double(), v - torch.floor(v) - 0.5, atol=1e-5, rtol=0)
    assert torch.equal(t.texel[:, 0], (torch.floor(v) * WS + torch.floor(u)).long())
    # a texel's own sample point has offset 0; the sample of texel (i, k) is at its centre + jitter
    scale = WS / EXTENT
    centre = torch.tensor([[(5 + 0.5 + jit[0] - WS / 2) / scale, 0.0, (3 + 0.5 + jit[1] - HS / 2) / scale]])
    ts = shadow_test(centre.T.reshape(1, 3, 1, 1), sm)
    assert ts.texel.item() == 3 * WS + 5 and ts.offset.abs().max().item() < 1e-6


def test_shadow_test_against_a_per_point_loop():
    sm = occluder_map((0.125, 0.3))
    p, n = floor_points()
    t = shadow_test(p, sm, normals=n, bias=ShadowBias(constant=0.5, slope=0.0))
    u, v = texel_of(p, (0.125, 0.3))
    for i in range(p.shape[2]):
        for j in range(p.shape[3]):
            d = float(sm.depth[0, 0, int(math.floor(v[0, i, j])), int(math.floor(u[0, i, j]))])
            lit = FLOOR_DEPTH - 0.5 * EXTENT / WS <= d
            assert t.visibility[0, 0, i, j].item() == float(lit)
    assert 0 < float(t.visibility.mean()) < 1
    torch.testing.assert_close(t.bias, torch.full_like(t.bias, 0.5 * EXTENT / WS))


def test_pcf_is_bilinear_and_in_range():
    sm = occluder_map()
    p, n = floor_points(30, 30, seed=3)
    hard = shadow_test(p, sm, normals=n).visibility
    for k in (1, 2, 3):
        soft = shadow_test(p, sm, normals=n, pcf=k).visibility
        assert float(soft.min()) >= 0.0 and float(soft.max()) <= 1.0
        assert bool(((soft > 0) & (soft < 1)).any())
        far = (soft == hard)  # away from the occluder's edge, PCF agrees with the hard test
        assert float(far.float().mean()) > 0.5
    # k = 1 is hardware 2x2 PCF: the bilinear weights of the four nearest comparisons
    u, v = texel_of(p)
    one = shadow_test(p, sm, normals=n, pcf=1).visibility
    lit = (sm.depth[0, 0] >= FLOOR_DEPTH - 1e-3).double()
    x, y = u - 0.5, v - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    ref = torch.zeros_like(u)
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            ref += wx * wy * lit[(y0 + dy).clamp(0, HS - 1).long(), (x0 + dx).clamp(0, WS - 1).long()]
    torch.testing.assert_close(one[:, 0].double(), ref, atol=1e-5, rtol=0)


def test_batches_lights_dtypes_and_gbuffer():
    p, n = floor_points()
    a, b = occluder_map(), occluder_map(square=(0, 4, 0, 4))
    t = shadow_test(p, [a, b], normals=n)
    assert t.visibility.shape == (1, 2, 12, 20) and t.offset.shape == (1, 4, 12, 20)
    torch.testing.assert_close(t.visibility[:, :1], shadow_test(p, a, normals=n).visibility)
    torch.testing.assert_close(t.visibility[:, 1:], shadow_test(p, b, normals=n).visibility)
    # batch: one map for every frame, or one per frame
    p2 = torch.cat([p, floor_points(seed=5)[0]])
    n2 = torch.cat([n, n])
    one = shadow_test(p2, a, normals=n2).visibility
    both = ShadowMap(torch.cat([a.depth, b.depth]), Camera.stack([a.camera, b.camera]))
    per = shadow_test(p2, both, normals=n2).visibility
    torch.testing.assert_close(per[:1], one[:1])
    torch.testing.assert_close(per[1:], shadow_test(p2[1:], b, normals=n).visibility)
    for dt in (torch.float64, torch.float16, torch.bfloat16):
        td = shadow_test(p.to(dt), a, normals=n.to(dt))
        assert td.visibility.dtype == dt
        assert float((td.visibility.float() != t.visibility[:, :1]).float().mean()) < 0.05
    # a G-buffer: position, geometric normal and hit; background pixels are 0
    hit = torch.ones(1, 1, 12, 20, dtype=torch.bool)
    hit[..., :3] = False
    gb = GBuffer(hit=hit, position=p, geometric_normal=n)
    tg = shadow_test(gb, a)
    assert float(tg.visibility[..., :3].abs().max()) == 0.0 and not bool(tg.inside[..., :3].any())
    torch.testing.assert_close(tg.visibility[..., 3:], t.visibility[:, :1, :, 3:])
    # non-contiguous points
    pt = p.transpose(2, 3).contiguous().transpose(2, 3)
    torch.testing.assert_close(shadow_test(pt, a, normals=n).visibility, t.visibility[:, :1])


def test_bias_kinds():
    p, n = floor_points()
    sm = occluder_map(height=0.02)  # a thin occluder: the constant bias hides it
    fp = EXTENT / WS
    thin = shadow_test(p, sm, normals=n, bias=ShadowBias(constant=0.5 * 0.02 / fp, slope=0.0)).visibility
    none = shadow_test(p, sm, normals=n, bias=ShadowBias(constant=2 * 0.02 / fp, slope=0.0)).visibility
    assert float(thin.min()) == 0.0 and float(none.min()) == 1.0
    # slope: a receiver tilted by 45 degrees gets reach * tan(45) = sqrt(2)/2 footprints more
    tilt = torch.zeros_like(n)
    tilt[:, 0], tilt[:, 1] = math.sqrt(0.5), math.sqrt(0.5)
    tb = shadow_test(p, sm, normals=tilt, bias=ShadowBias(constant=1.0, slope=1.0)).bias
    torch.testing.assert_close(tb, torch.full_like(tb, (1.0 + math.sqrt(0.5)) * fp), rtol=1e-5, atol=1e-6)
    # facing away from the light: shadowed by itself
    assert float(shadow_test(p, sm, normals=-n).visibility.max()) == 0.0
    # normal offset: the point moves up by normal * footprint, toward the light: a deeper map lights it
    lifted = shadow_test(p, occluder_map(height=0.3 * fp), normals=n, bias=ShadowBias(constant=0.0, slope=0.0,
                                                                                          normal=0.5)).visibility
    assert float(lifted.min()) == 1.0
    with pytest.raises(ShapeError, match="normals"):
        shadow_test(p, sm, bias=ShadowBias(normal=1.0))
    for bad in (dict(constant=-1.0), dict(slope=math.inf), dict(normal=math.nan)):
        with pytest.raises(SettingsError):
            ShadowBias(**bad)


def spot_map(depth=20.0, cone=30.0) -> ShadowMap:
    pose = look_at((0.0, LIGHT_Y, 0.0), (0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0))
    cam = Camera.from_fov(2 * cone, WS, HS, pose)
    return ShadowMap(torch.full((1, 1, HS, WS), depth), cam, "spot", cone)


def test_outside_the_map_and_behind_the_light():
    pts = torch.tensor([[0.0, 0.0, 0.0],  # under the light: inside
                        [0.0, 20.0, 0.0],  # behind the spot light (above it)
                        [100.0, 0.0, 0.0],  # far outside both maps
                        [0.0, LIGHT_Y, 0.0],  # at the light's eye
                        [5.0, 0.0, 5.0]]).T.reshape(1, 3, 1, 5)  # in the spot's frustum corner, outside its cone
    spot = shadow_test(pts, spot_map())
    assert spot.inside[0, 0, 0].tolist() == [True, False, False, False, False]
    assert spot.visibility[0, 0, 0].tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]
    assert bool(torch.isfinite(spot.offset).all()) and bool(torch.isfinite(spot.bias).all())
    sun = shadow_test(pts, occluder_map())
    assert sun.inside[0, 0, 0].tolist()[2] is False and sun.visibility[0, 0, 0, 2].item() == 1.0  # unoccluded


def test_bad_input():
    p, n = floor_points()
    cam = down_camera()
    with pytest.raises(NonFiniteError):
        ShadowMap(torch.full((1, 1, HS, WS), math.nan), cam)
    with pytest.raises(NonFiniteError):
        ShadowMap(torch.full((1, 1, HS, WS), -math.inf), cam)
    inf_map = ShadowMap(torch.full((1, 1, HS, WS), math.inf), cam)  # no geometry: everything lit
    assert float(shadow_test(p, inf_map, normals=n).visibility.min()) == 1.0
    with pytest.raises(ShapeError):
        ShadowMap(torch.zeros(1, 1, 0, WS), cam)
    with pytest.raises(ShapeError):
        ShadowMap(torch.zeros(1, 1, HS, WS + 1), cam)  # camera size mismatch
    with pytest.raises(SettingsError):
        ShadowMap(torch.zeros(1, 1, HS, WS), cam, "spot")  # a spot map needs a perspective camera
    with pytest.raises(SettingsError):
        ShadowMap(torch.zeros(1, 1, HS, WS), cam, "point")
    with pytest.raises(DTypeError):
        ShadowMap(torch.zeros(1, 1, HS, WS, dtype=torch.int32), cam)
    sm = occluder_map()
    two = ShadowMap(torch.cat([sm.depth] * 2), Camera.stack([cam, cam]))
    with pytest.raises(ShapeError, match="batch"):
        shadow_test(torch.cat([p] * 3), two)  # 2 maps for 3 frames
    with pytest.raises(ShapeError):
        shadow_test(p, sm, normals=n[..., :5])
    with pytest.raises(DTypeError):
        shadow_test(p, "map")
    with pytest.raises(DTypeError):
        shadow_test(p, [])
    with pytest.raises(SettingsError):
        shadow_test(p, sm, pcf=-1)
    empty = shadow_test(torch.zeros(1, 3, 0, 4), sm)  # a zero-size image: empty results
    assert empty.visibility.shape == (1, 1, 0, 4) and empty.offset.shape == (1, 2, 0, 4)
    nan_pts = p.clone()
    nan_pts[..., 0, 0] = math.nan  # a NaN receiver is outside the map: documented, finite
    tn = shadow_test(nan_pts, sm, normals=n)
    assert not bool(tn.inside[..., 0, 0]) and bool(torch.isfinite(tn.visibility).all())


def test_confidence():
    d = torch.linspace(0.0, 0.5, 11, dtype=torch.float64)
    off = torch.stack((d, torch.zeros_like(d)))[None, :, None, :]
    for m in (0.5, 1.0, 4.0, 16.0):
        c = confidence(off, m)[0, 0, 0]
        assert c[0].item() == 1.0 and c[-1].item() == 0.0
        assert bool((c[1:] <= c[:-1]).all())
        torch.testing.assert_close(c, (1 - 2 * d) ** m)
    # the max-norm: the larger of |dx|, |dy| decides, either sign
    o = torch.tensor([[0.1, -0.3], [-0.3, 0.1]], dtype=torch.float64).T.reshape(1, 2, 1, 2)
    torch.testing.assert_close(confidence(o, 2.0).flatten(), torch.full((2,), 0.4 ** 2, dtype=torch.float64))
    assert confidence(torch.zeros(1, 2, 1, 1), 0.0).item() == 1.0
    with pytest.raises(SettingsError):
        confidence(off, -1.0)
    with pytest.raises(ShapeError):
        confidence(off[:, :1], 1.0)


def test_map_jitter_is_halton_and_covers_the_texel():
    j = torch.tensor([map_jitter(k) for k in range(64)])
    assert float(j.min()) >= -0.5 and float(j.max()) < 0.5
    cells = set(((j[:, 0] + 0.5) * 8).floor().long().mul(8).add(((j[:, 1] + 0.5) * 8).floor().long()).tolist())
    assert len(cells) >= 48  # Halton(2, 3) over 64 frames: most of the 8 x 8 strata
    assert map_jitter(64) == map_jitter(0)
    with pytest.raises(SettingsError):
        map_jitter(-1)


def test_map_jitter_starts_at_the_texel_centre_and_is_a_toroidal_shift_of_halton():
    """Frame 0 is the unjittered map; the set is Halton(2, 3) (indices 1..64) moved on the unit torus, so
    every wrapped difference between two of its points (what its periodic discrepancy depends on) is kept."""
    assert map_jitter(0) == (0.0, 0.0)
    assert map_jitter(128) == (0.0, 0.0)

    def halton_ref(i, b):  # the van der Corput digits by hand
        f, r = 1.0, 0.0
        while i:
            f /= b
            r += f * (i % b)
            i //= b
        return r

    def wrap(a):
        return a - math.floor(a + 0.5)

    for k in range(64):
        for axis, b in enumerate((2, 3)):
            want = wrap(halton_ref(k + 1, b) - halton_ref(1, b))
            assert abs(map_jitter(k)[axis] - want) < 1e-12
    old = torch.tensor([[halton_ref(k + 1, 2), halton_ref(k + 1, 3)] for k in range(64)], dtype=torch.float64)
    new = torch.tensor([map_jitter(k) for k in range(64)], dtype=torch.float64)

    def wrapped_differences(x):
        d = x[:, None, :] - x[None, :, :]
        return d - torch.floor(d + 0.5)

    torch.testing.assert_close(wrapped_differences(new), wrapped_differences(old), atol=1e-12, rtol=0)
    # a run of 16 frames anywhere in the cycle covers most of the 4 x 4 strata
    for start in (0, 5, 48):
        run = torch.tensor([map_jitter(start + k) for k in range(16)])
        strata = set((((run + 0.5) * 4).floor().long() @ torch.tensor([4, 1])).tolist())
        assert len(strata) >= 12


@pytest.mark.parametrize("update", ["ema", "weighted", "nearest"])
def test_pixel_correct_frame_zero_is_the_plain_test(update):
    """The first frame has no history and its map is unjittered: the output is the plain shadow test."""
    p, n = floor_points(9, 11, seed=4)
    gb = floor_gbuffer(p, n)
    sm = occluder_map(map_jitter(0))
    out = PixelCorrectShadows(update=update).update(FrameStream().next(gb), sm)
    plain = shadow_test(gb, occluder_map()).visibility
    assert torch.equal(out, plain)
    assert 0.0 < float(plain.mean()) < 1.0


def floor_gbuffer(p, n, motion=None) -> GBuffer:
    b, _, h, w = p.shape
    return GBuffer(hit=torch.ones(b, 1, h, w, dtype=torch.bool), position=p, geometric_normal=n, normal=n,
                   depth=torch.full((b, 1, h, w), 5.0), prev_depth=torch.full((b, 1, h, w), 5.0),
                   object_id=torch.zeros(b, 1, h, w, dtype=torch.int32),
                   motion=torch.zeros(b, 2, h, w) if motion is None else motion)


@pytest.mark.parametrize("update", ["ema", "weighted"])
def test_pixel_correct_is_the_confidence_ema(update):
    """A still camera: f = conf s + (1 - conf) f_prev ("ema"), or the confidence-weighted mean of the
    tests ("weighted"), checked pixel by pixel."""
    p, n = floor_points(6, 7, seed=2, dtype=torch.float64)
    gb = floor_gbuffer(p, n)
    stream, pcs = FrameStream(), PixelCorrectShadows(exponent_still=3.0, update=update)
    ref, num, den = None, {}, {}
    for k in range(6):
        sm = occluder_map(map_jitter(k), dtype=torch.float64)
        out = pcs.update(stream.next(gb), sm)
        assert out.dtype == torch.float64 and pcs.exponent.tolist() == [3.0]
        u, v = texel_of(p, map_jitter(k))
        new = torch.zeros_like(out)
        for i in range(6):
            for j in range(7):
                du = u[0, i, j] - math.floor(u[0, i, j]) - 0.5
                dv = v[0, i, j] - math.floor(v[0, i, j]) - 0.5
                conf = (1 - 2 * max(abs(du), abs(dv))) ** 3.0
                s = pcs.test.visibility[0, 0, i, j].item()
                if update == "ema":
                    new[0, 0, i, j] = s if ref is None else conf * s + (1 - conf) * ref[0, 0, i, j]
                else:
                    num[i, j] = num.get((i, j), 0.0) + conf * s
                    den[i, j] = den.get((i, j), 0.0) + conf
                    new[0, 0, i, j] = num[i, j] / den[i, j] if den[i, j] > 0 else s
        torch.testing.assert_close(out, new)
        ref = new
    assert 0.0 < float(out.mean()) < 1.0


def test_pixel_correct_nearest_is_the_nearest_sample_seen():
    """A still camera, update="nearest": each pixel tests its receiver against the map sample nearest to
    it (max-norm, texels) over every frame so far, with the slope bias of that sample's distance;
    checked pixel by pixel."""
    p, n = floor_points(6, 7, seed=3, dtype=torch.float64)
    p[:, 1] = 0.3 * p[:, 0]  # a tilted floor: a slope bias that depends on the distance
    n = torch.zeros_like(p)
    n[:, 0], n[:, 1] = -0.3, 1.0
    n = n / torch.linalg.vector_norm(n, dim=1, keepdim=True)
    gb = floor_gbuffer(p, n)
    stream, pcs = FrameStream(), PixelCorrectShadows(update="nearest")
    bias = pcs.settings.bias
    foot = EXTENT / WS  # world units per texel of the orthographic map
    tan = 0.3  # of the tilted floor's normal against the light's direction (straight down)
    best = {}
    for k in range(8):
        jit = map_jitter(k)
        sm = occluder_map(jit, dtype=torch.float64)
        out = pcs.update(stream.next(gb), sm)
        u, v = texel_of(p, jit)
        ref = torch.zeros_like(out)
        for i in range(6):
            for j in range(7):
                cu, cv = math.floor(u[0, i, j]), math.floor(v[0, i, j])
                qx, qy = float(u[0, i, j]) + jit[0], float(v[0, i, j]) + jit[1]  # unjittered map coordinates
                sample = (cu + 0.5 + jit[0], cv + 0.5 + jit[1], float(sm.depth[0, 0, cv, cu]))
                d = max(abs(qx - sample[0]), abs(qy - sample[1]))
                if (i, j) not in best or d <= best[i, j][0]:
                    best[i, j] = (d, sample)
                _, (sx, sy, sd) = best[i, j]
                # the reach: sqrt(2) times the max-norm distance, at most the nearest texel's sqrt(2) / 2
                reach = min(math.sqrt(2.0) * max(abs(qx - sx), abs(qy - sy)), math.sqrt(0.5))
                if (sx, sy) == sample[:2]:  # the current sample: the plain test
                    reach = math.sqrt(0.5)
                z = LIGHT_Y - float(p[0, 1, i, j])
                ref[0, 0, i, j] = float(z - (bias.constant + bias.slope * reach * tan) * foot <= sd)
        torch.testing.assert_close(out, ref)
        assert torch.equal(pcs.sample[0, :2].isfinite(), torch.ones(2, 6, 7, dtype=torch.bool))
    assert 0.0 < float(out.mean()) < 1.0
    assert bool((out != pcs.test.visibility).any())  # the history decided some pixels


def test_pixel_correct_nearest_under_motion_and_changes():
    """A moving camera: the sample of the nearest previous pixel (the bilinear tap of largest weight) or
    the current one, whichever is nearer; a new light view and a moving occluder take the current test."""
    p, n = floor_points(8, 10, dtype=torch.float64)
    motion = torch.zeros(1, 2, 8, 10)
    motion[:, 0] = -0.5
    gb = floor_gbuffer(p, n, motion)
    stream, pcs = FrameStream(), PixelCorrectShadows(update="nearest")
    pcs.update(stream.next(gb), occluder_map(map_jitter(0), dtype=torch.float64))
    prev = pcs.sample.clone()
    frame = stream.next(gb)
    out = pcs.update(frame, occluder_map(map_jitter(1), dtype=torch.float64))
    taps = frame.taps(pcs.settings.reproject)
    assert not taps.identity and bool(pcs.valid.any())
    # every stored sample is the current one or one a valid tap read
    cur = torch.stack(texel_of(p, map_jitter(1)), 1)
    q = cur + torch.tensor(map_jitter(1), dtype=torch.float64).view(1, 2, 1, 1)
    top = taps.weight.argmax(1, keepdim=True)  # the reference: argmax (the code chains wheres)
    kept = prev.reshape(1, 3, -1)[:, :, taps.index.gather(1, top).reshape(-1)].reshape(1, 3, 8, 10)
    cur_sample = torch.floor(cur) + 0.5 + torch.tensor(map_jitter(1), dtype=torch.float64).view(1, 2, 1, 1)
    d_cur = (q - cur_sample).abs().amax(1)
    d_new = (q - pcs.sample[:, :2]).abs().amax(1)
    assert bool((d_new <= d_cur + 1e-12).all())
    d_kept = (q - kept[:, :2]).abs().amax(1)
    assert bool(((d_kept < d_cur) & taps.valid[:, 0]).any())  # the history decides some pixels
    for i in range(8):
        for j in range(10):
            s = pcs.sample[0, :, i, j]
            if bool(taps.valid[0, 0, i, j]) and d_kept[0, i, j] < d_cur[0, i, j]:
                assert torch.equal(s, kept[0, :, i, j])
            else:
                assert torch.equal(s[:2], cur_sample[0, :, i, j])
    assert out.shape == (1, 1, 8, 10) and bool(torch.isfinite(out).all())
    # a new light view: no stored sample is of it
    other = ShadowMap(occluder_map(dtype=torch.float64).depth, down_camera().with_pose(
        look_at((0.5, LIGHT_Y, 0.0), (0.5, 0.0, 0.0), up=(0.0, 0.0, -1.0))))
    torch.testing.assert_close(pcs.update(stream.next(gb), other), shadow_test(gb, other).visibility)
    # a moving occluder: the pixels whose texels changed take their test
    still = floor_gbuffer(p, n)
    stream, pcs = FrameStream(), PixelCorrectShadows(update="nearest")
    for k in range(4):
        pcs.update(stream.next(still), occluder_map(map_jitter(k), dtype=torch.float64))
    out = pcs.update(stream.next(still), occluder_map(map_jitter(4), square=(2, 5, 2, 5), dtype=torch.float64))
    assert bool(pcs.changed.any())
    torch.testing.assert_close(out[pcs.changed], pcs.test.visibility[pcs.changed])
    with pytest.raises(SettingsError, match="pcf"):
        PixelCorrectShadows(update="nearest", pcf=1)


def test_pixel_correct_history_rules():
    p, n = floor_points(8, 8)
    gb = floor_gbuffer(p, n)
    sm = occluder_map()
    pcs = PixelCorrectShadows()
    stream = FrameStream()
    pcs.update(stream.next(gb), occluder_map(map_jitter(0)))
    pcs.update(stream.next(gb), occluder_map(map_jitter(1)))
    assert bool(pcs.valid.all()) and not bool(pcs.changed.any())
    # the occluder moves: the pixels under its old and new footprint drop their history
    moved = occluder_map(map_jitter(2), square=(2, 5, 2, 5))
    out = pcs.update(stream.next(gb), moved)
    assert bool(pcs.changed.any())
    torch.testing.assert_close(out[pcs.changed[:, :1]], pcs.test.visibility[pcs.changed])
    # a cut (or a frame of another stream) starts afresh: the output is the test
    cut = stream.next(gb, cut=True)
    torch.testing.assert_close(pcs.update(cut, sm), shadow_test(gb, sm).visibility)
    assert pcs.frames == 1 and not bool(pcs.valid.any())
    # a new light view drops every history
    pcs.update(stream.next(gb), sm)
    other = ShadowMap(sm.depth, down_camera().with_pose(look_at((0.5, LIGHT_Y, 0.0), (0.5, 0.0, 0.0),
                                                                up=(0.0, 0.0, -1.0))))
    pcs.update(stream.next(gb), other)
    assert torch.equal(pcs.changed, pcs.test.inside)
    with pytest.raises(DTypeError):
        pcs.update(stream.next(gb), sm.depth)
    with pytest.raises(DTypeError):
        pcs.update(gb, sm)


def test_moving_receiver_drops_its_history():
    """A surface that slid under its pixels (same pixel, new world position) keeps no stale shadow."""
    p, n = floor_points(8, 8)
    stream, pcs = FrameStream(), PixelCorrectShadows(exponent_still=3.0)
    sm = occluder_map()
    pcs.update(stream.next(floor_gbuffer(p, n)), sm)
    pcs.update(stream.next(floor_gbuffer(p, n)), occluder_map(map_jitter(1)))
    assert not bool(pcs.changed.any())
    slid = p.clone()
    slid[:, 0] += 0.6 * EXTENT / WS  # 0.6 texel footprints along x
    out = pcs.update(stream.next(floor_gbuffer(slid, n)), occluder_map(map_jitter(2)))
    assert bool(pcs.changed.all())
    torch.testing.assert_close(out, pcs.test.visibility)
    # the same slide in a frame declared static is not looked for
    pcs.update(stream.next(floor_gbuffer(p, n), scene_static=True), sm)
    assert not bool(pcs.changed.any())
    relaxed = PixelCorrectShadows(receiver_motion=1.0)
    stream = FrameStream()
    relaxed.update(stream.next(floor_gbuffer(p, n)), sm)
    relaxed.update(stream.next(floor_gbuffer(slid, n)), sm)
    assert not bool(relaxed.changed.any())


def test_exponent_rule_and_settings():
    p, n = floor_points(4, 4)
    pcs = PixelCorrectShadows(exponent_still=16.0, exponent_moving=4.0, fast_motion=4.0)
    for speed, m in ((0.0, 16.0), (1.0, 13.0), (2.0, 10.0), (4.0, 4.0), (40.0, 4.0)):
        motion = torch.zeros(1, 2, 4, 4)
        motion[:, 0] = speed
        assert pcs.exponent_for(floor_gbuffer(p, n, motion)).tolist() == [pytest.approx(m)]
    hit_only = floor_gbuffer(p, n, torch.full((1, 2, 4, 4), math.nan))  # non-finite motion counts as still
    assert pcs.exponent_for(hit_only).tolist() == [16.0]
    for bad in (dict(exponent_still=-1.0), dict(fast_motion=0.0), dict(pcf=1.5), dict(invalidate_moving=1),
                dict(bias=1.0), dict(reproject=None), dict(nope=1), dict(update="max"),
                dict(receiver_motion=-1.0)):
        with pytest.raises(SettingsError):
            PixelCorrectShadows(**bad)
    s = PixelCorrectSettings(pcf=1, update="ema", reproject=ReprojectSettings(filter="nearest"))
    assert PixelCorrectShadows(s).settings is s
    with pytest.raises(SettingsError):
        PixelCorrectShadows(s, pcf=2)
    out = PixelCorrectShadows(dtype=torch.float64).update(Frame(floor_gbuffer(p, n)), occluder_map())
    assert out.dtype == torch.float64


def test_changed_texels():
    a = occluder_map(map_jitter(0))
    assert not bool(changed_texels(occluder_map(map_jitter(1)), a).any())  # jitter alone changes nothing
    moved = changed_texels(occluder_map(map_jitter(1), square=(6, 10, 8, 12)), a, dilate=0)
    cols = moved[0, 0].any(0).nonzero().flatten().tolist()
    assert moved.any() and min(cols) >= 5 and max(cols) <= 12  # around the old and the new footprint
    grown = changed_texels(occluder_map(map_jitter(1), square=(6, 10, 8, 12)), a, dilate=1)
    assert int(grown.sum()) > int(moved.sum())
    with pytest.raises(SettingsError):
        changed_texels(a, occluder_map().__class__(a.depth[..., :8, :8], down_camera(size=(8, 8))))
    t = shadow_test(floor_points()[0], a)
    assert map_changed(t, a, a).shape == (1, 1, 12, 20)
    # texels marked dynamic (they see a moving object) count as changed, whatever their depth
    dyn = torch.zeros(1, 1, HS, WS, dtype=torch.bool)
    dyn[..., 3, 4] = True
    b = ShadowMap(a.depth, a.camera, dynamic=dyn)
    marked = changed_texels(b, a, dilate=0)
    assert marked[0, 0].nonzero().tolist() == [[3, 4]]
    assert int(changed_texels(a, b, dilate=1).sum()) == 9
    with pytest.raises(ShapeError):
        ShadowMap(a.depth, a.camera, dynamic=dyn[..., :4])


def test_blur_bound_under_fractional_motion():
    """A camera moving by fractional pixels: the current test weighs at least alpha_blur_bound."""
    from tctorch.core.accumulate import alpha_blur_bound, ema
    from tctorch.core.reproject import fetch

    p, n = floor_points(8, 10, dtype=torch.float64)
    motion = torch.zeros(1, 2, 8, 10, dtype=torch.float64)
    motion[:, 0] = -0.5  # content moves right by half a pixel per frame
    pcs = PixelCorrectShadows(exponent_still=16.0, fast_motion=1e6, invalidate_moving=False, update="ema")
    stream = FrameStream()
    gb = floor_gbuffer(p, n, motion.float())
    pcs.update(stream.next(gb), occluder_map(map_jitter(0), dtype=torch.float64))
    prev = pcs.shadow
    frame = stream.next(gb)
    out = pcs.update(frame, occluder_map(map_jitter(1), dtype=torch.float64))
    taps = frame.taps(pcs.settings.reproject)
    assert not taps.identity and bool(taps.valid.any())
    bound = alpha_blur_bound(gb.motion, pcs.settings.blur_tolerance).double()
    conf = torch.maximum(confidence(pcs.test.offset, 16.0), bound)
    torch.testing.assert_close(out, ema(fetch(prev, taps), pcs.test.visibility, conf, taps.valid))
    assert float(bound.min()) > 0.5  # 0.5 px shifts: the blur keeps little history at 0.05 px^2


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_nearest_kernel_is_the_torch_code(isa, dtype):
    """update="nearest" by the compiled kernel gives the bits of the torch code (its reference): a batch of
    two over a batch-1 map, fractional motion (four taps) then a still frame (identity taps), receivers
    outside the map and facing away, a frame marked static and one not."""
    from tctorch.core import kernels

    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    p, n = floor_points(10, 13, seed=5, dtype=dtype)
    p = torch.cat([p, p.flip(-1)])
    n = torch.cat([n, n]).clone()
    p[:, 0, 0, :3] = 9.0  # beyond the map's extent: the map decides nothing there
    n[:, 1, 1, :4] = -1.0  # facing away from the light
    motion = torch.zeros(2, 2, 10, 13, dtype=dtype)
    motion[:, 0], motion[:, 1] = -0.37, 0.21
    moving, still = floor_gbuffer(p, n, motion), floor_gbuffer(p, n)
    runs = []
    for native_on in (False, True):
        old = kernels.set_enabled(native_on)
        try:
            stream, pcs, got = FrameStream(), PixelCorrectShadows(update="nearest"), []
            for k, (gb, static) in enumerate([(still, True), (moving, True), (moving, False), (still, True),
                                              (still, True)]):
                out = pcs.update(stream.next(gb, scene_static=static), occluder_map(map_jitter(k), dtype=dtype))
                got.append((out.clone(), pcs.sample.clone(), bool(pcs.valid.any())))
            runs.append(got)
        finally:
            kernels.set_enabled(old)
    for (a, sa, va), (b, sb, vb) in zip(*runs):
        assert a.dtype == dtype and sa.dtype == dtype
        assert torch.equal(a, b) and torch.equal(sa, sb) and va == vb
    assert all(v for _, _, v in runs[0][1:])  # every later frame used some history


# ------------------------------------------------------------------------------ settled pixels (settle)
def settled_floor(jit, h=6, w=8, seed=7, dtype=torch.float64):
    """A tilted floor (slope 0.3: a slope bias that depends on the sample's distance) whose first ``h // 2``
    rows of points lie exactly on samples of a map jittered by ``jit`` (texels: those pixels settle by
    their distance once they keep it) and the rest at random; the occluder's edge runs through both."""
    p, _ = floor_points(h, w, seed=seed, dtype=dtype)
    scale = WS / EXTENT
    rows = h // 2
    k = torch.arange(w, dtype=dtype) % 8 + 4  # columns 4 .. 11, across the occluder's edge at 6 and 10
    i = torch.arange(rows, dtype=dtype)[:, None] * 2 + 5  # rows 5, 7, 9
    p[0, 0, :rows] = (k + 0.5 + jit[0] - WS / 2) / scale
    p[0, 2, :rows] = ((i + 0.5 + jit[1] - HS / 2) / scale).expand(rows, w)
    p[:, 1] = 0.3 * p[:, 0]
    n = torch.zeros_like(p)
    n[:, 0], n[:, 1] = -0.3, 1.0
    return floor_gbuffer(p, n / torch.linalg.vector_norm(n, dim=1, keepdim=True)), rows


def run_static(gb, jitters, dtype=torch.float64, **settings):
    """Static frames (``scene_static=True``, still motion) of the occluder map at ``jitters``: the outputs
    and the technique."""
    stream, pcs, outs = FrameStream(), PixelCorrectShadows(**settings), []
    for jit in jitters:
        outs.append(pcs.update(stream.next(gb, scene_static=True), occluder_map(jit, dtype=dtype)))
    return outs, pcs


def test_settled_skip_equals_the_full_test_where_the_kept_samples_are_settled():
    """Pixels that lie on a sample of frame 1's map keep it from frame 2 on (no later jitter comes as near):
    settled by their distance, they are not re-tested and their output is the no-skip run's, frame by
    frame; the other pixels are tested (rule b off) and agree too."""
    jitters = [map_jitter(k) for k in range(12)]
    gb, rows = settled_floor(jitters[1])
    on, pcs = run_static(gb, jitters, settle_frames=0, settle_distance=0.0625, refresh_fraction=0.25)
    off, ref = run_static(gb, jitters, settle=False)
    for a, b in zip(on, off, strict=True):
        assert torch.equal(a, b)
    assert 0.0 < float(on[-1].mean()) < 1.0 and ref.settled is None
    # the exact rows: kept, at distance ~0, settled; each later frame re-tests only the refreshed ones
    assert bool(pcs.kept[0, 0, :rows].all()) and float(pcs.distance[0, 0, :rows].max()) < 1e-9
    assert bool(pcs.settled[0, 0, :rows].all())
    assert pcs.reused >= rows * 8 * 3 // 4 - 2 and int(pcs.tested.sum()) + pcs.reused == 6 * 8
    torch.testing.assert_close(pcs.sample, ref.sample, rtol=0, atol=0)


def test_settled_refresh_reaches_every_pixel_within_its_period():
    """Every pixel settled (by its distance): each frame tests exactly the refresh pattern, and any
    ``ceil(1 / refresh_fraction)`` consecutive frames test every pixel."""
    from tctorch.core.accumulate import refresh_mask

    jitters = [map_jitter(k) for k in range(11)]
    gb, rows = settled_floor(jitters[1], h=8, w=8)
    gb = GBuffer(**{k: v[:, :, :rows] for k, v in gb.items()})  # the exact rows only
    stream, pcs = FrameStream(), PixelCorrectShadows(settle_frames=0, settle_distance=0.0625, refresh_fraction=0.3)
    seen = torch.zeros(1, 1, rows, 8, dtype=torch.bool)
    for k, jit in enumerate(jitters):
        frame = stream.next(gb, scene_static=True)
        pcs.update(frame, occluder_map(jit))
        if k >= 3:  # from the frame after the pixels took frame 1's samples as kept ones
            assert bool(pcs.settled.all())
            assert torch.equal(pcs.tested, refresh_mask((1, rows, 8), frame.index, 0.3))
            if k >= len(jitters) - 4:
                seen |= pcs.tested
    assert bool(seen.all())


def test_settled_compaction_is_the_full_test_at_the_tested_pixels():
    """A batch of two with different tested sets: the gathered rows' test (``test``) is the full
    frame's test at those pixels, bit for bit, and the output there is the selection of the full path."""
    p, n = floor_points(10, 12, seed=9)
    p = torch.cat([p, p.flip(-1)])
    n = torch.cat([n, n])
    gb = floor_gbuffer(p, n)
    gb = GBuffer(**{**dict(gb.items()), "hit": gb.hit.clone()})
    gb.hit[1, 0, :4] = False  # background in the second element: never tested
    stream, pcs = FrameStream(), PixelCorrectShadows(settle_frames=2, refresh_fraction=0.2)
    for k in range(6):
        jit = map_jitter(k)
        frame = stream.next(gb, scene_static=True)
        prev_sample = None if pcs.sample is None else pcs.sample.clone()
        out = pcs.update(frame, occluder_map(jit))
        if k < 3:
            continue
        tested = pcs.tested
        assert tested is not None and not bool((tested & ~gb.hit).any())
        counts = tested.reshape(2, -1).sum(1)
        assert counts[0] != counts[1] and pcs.reused == int(gb.hit.sum() - counts.sum())
        full = shadow_test(gb, occluder_map(jit))
        for bi in range(2):
            idx = tested[bi, 0].reshape(-1).nonzero()[:, 0]
            m = idx.numel()
            for name in ("visibility", "offset", "inside", "texel", "bias", "footprint", "depth", "facing"):
                got = getattr(pcs.test, name)[bi, :, 0, :m]
                want = getattr(full, name)[bi].reshape(getattr(full, name).shape[1], -1)[:, idx]
                assert torch.equal(got, want), name
            # the full path's selection, with the same history, at the tested pixels
            ref = PixelCorrectShadows(settle=False)
            o, _, _, _ = ref._nearest(full, ref._samples((occluder_map(jit),)), full.visibility, frame.taps(
                ref.settings.reproject), frame.taps(ref.settings.reproject).valid, prev_sample)
            assert torch.equal(out[bi, 0].reshape(-1)[idx], o[bi, 0].reshape(-1)[idx])


def test_settle_settings_are_checked():
    s = PixelCorrectSettings()
    assert s.settle and s.settle_frames == 8 and s.settle_distance == 0.0 and s.refresh_fraction == 1 / 16
    for bad in (dict(settle=1), dict(settle_distance=-0.1), dict(settle_distance=0.6),
                dict(settle_distance=float("nan")), dict(settle_frames=-1), dict(settle_frames=255),
                dict(settle_frames=2.0), dict(refresh_fraction=0.0), dict(refresh_fraction=1.5)):
        with pytest.raises((SettingsError, DTypeError)):
            PixelCorrectSettings(**bad)


def test_settled_skip_only_on_frames_where_nothing_moves():
    """Moving motion (camera-only: scene_static True, taps not the identity), a frame not marked static,
    one marked moving, a new light view, receivers moved without motion (a jittered still camera) and
    settle=False test every pixel; a moving frame restarts the agreement streaks."""
    gb, _ = settled_floor(map_jitter(1), h=6, w=8, dtype=torch.float32)
    motion = torch.zeros(1, 2, 6, 8)
    motion[:, 0] = 0.4
    moving = floor_gbuffer(gb.position, gb.geometric_normal, motion)
    wide = ShadowMap(torch.full((1, 1, HS, WS), FLOOR_DEPTH), Camera.orthographic_from_extent(
        EXTENT * 1.5, WS, HS, look_at((0.0, LIGHT_Y, 0.0), (0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0))))
    stream, pcs = FrameStream(), PixelCorrectShadows(settle_frames=2)
    shifted = floor_gbuffer(gb.position + torch.tensor([0.01, 0.0, 0.0]).view(1, 3, 1, 1), gb.geometric_normal)
    plan = [(gb, True, None)] * 4 + [(shifted, True, None), (moving, True, None), (gb, None, None), (gb, False, None),
                                     (gb, True, wide), (gb, True, None)]
    reused = []
    for k, (g, static, sm) in enumerate(plan):
        pcs.update(stream.next(g, scene_static=static), occluder_map(map_jitter(k)) if sm is None else sm)
        reused.append(pcs.reused)
        if k >= 4:
            assert pcs.tested is None and not bool(pcs.agree.any())
    assert reused[3] > 0 and reused[4:] == [0] * 6
    stream, off = FrameStream(), PixelCorrectShadows(settle=False)
    for k in range(4):
        off.update(stream.next(gb, scene_static=True), occluder_map(map_jitter(k)))
        assert off.reused == 0 and off.settled is None


def test_settled_pixels_in_the_pipeline_record():
    """FramePipeline's record shows the shadows' reused pixels on static frames, with the reason."""
    from tctorch.pipeline import FramePipeline

    gb, _ = settled_floor(map_jitter(1), h=6, w=8, dtype=torch.float32)
    cam = down_camera(size=(6, 8))
    pipe = FramePipeline({"shadows": PixelCorrectShadows(settle_frames=2)})
    for k in range(5):
        pipe.begin(gb, cam)
        pipe.finish(None, {"shadows": (occluder_map(map_jitter(k)),)})
    rec = pipe.record
    assert rec.static and rec.reused["shadows"] == pipe.techniques["shadows"].reused > 0
    assert "settled pixels not re-tested" in rec.skipped["shadows samples"]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_settled_state_of_the_kernel_is_the_torch_code(isa, dtype):
    """The kernel's distance and kept flags (the settled state) are the torch code's, on full frames and on
    compacted static ones."""
    from tctorch.core import kernels

    if not kernels.available():
        pytest.skip("the compiled kernels are not built")
    gb, _ = settled_floor(map_jitter(1), h=8, w=10, dtype=dtype)
    runs = []
    for native_on in (False, True):
        old = kernels.set_enabled(native_on)
        try:
            outs, pcs = run_static(gb, [map_jitter(k) for k in range(7)], dtype=dtype, settle_frames=2,
                                   settle_distance=0.0625)
            runs.append((outs, pcs.distance, pcs.kept, pcs.agree, pcs.settled, pcs.reused))
        finally:
            kernels.set_enabled(old)
    (oa, *sa), (ob, *sb) = runs
    assert all(torch.equal(a, b) for a, b in zip(oa, ob, strict=True))
    assert all(torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b for a, b in zip(sa, sb, strict=True))
    assert sa[-1] > 0


def test_settled_by_agreement_only_away_from_an_edge_of_the_output():
    """Rule b (settle_distance 0): a settled pixel has agreed ``settle_frames`` times and no 3x3 hit
    neighbour of another output value, checked pixel by pixel after every frame (the settled frames
    update the state only around the pixels they changed); background pixels count as settled."""
    p, n = floor_points(9, 11, seed=11)
    gb = floor_gbuffer(p, n)
    gb = GBuffer(**{**dict(gb.items()), "hit": gb.hit.clone()})
    gb.hit[0, 0, 4, 2:5] = False
    hit = gb.hit[0, 0]
    stream, pcs = FrameStream(), PixelCorrectShadows(settle_distance=0.0, settle_frames=3, refresh_fraction=0.5)
    prev, flips, n_settled = None, 0, 0
    for k in range(9):
        out = pcs.update(stream.next(gb, scene_static=True), occluder_map(map_jitter(k)))[0, 0]
        if prev is not None and pcs.tested is not None:
            flips += int(((out != prev) & pcs.tested[0, 0]).sum())
        prev = out
        assert bool(pcs.settled[0, 0][~hit].all())
        n_settled = 0
        for i in range(9):
            for j in range(11):
                if not hit[i, j]:
                    continue
                near = {float(out[a, b]) for a in range(max(i - 1, 0), min(i + 2, 9))
                        for b in range(max(j - 1, 0), min(j + 2, 11)) if hit[a, b]}
                want = len(near) == 1 and int(pcs.agree[0, 0, i, j]) >= 3
                assert bool(pcs.settled[0, 0, i, j]) == want, (k, i, j)
                n_settled += want
    assert 0 < n_settled < int(hit.sum()) and flips > 0

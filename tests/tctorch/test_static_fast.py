"""The static frame's fast paths (FramePipeline's compiled decision with its counts, the record's counts
in place of whole-image reductions, the compiled background zeroing, the cache's sparse in-place blend,
TemporalSSAO's compiled equality proof) give the slow paths' bits: every output, the shade mask, the
FrameRecord fields and the cache's state, on Embree-rendered static sequences (B = 1, and B = 2 with one
element static and one moving), across a cut, and with inputs changed in place."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tctorch import GBuffer
from tctorch.core import kernels
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.cache import ReprojectionCache
from tctorch.core.camera import Camera
from tctorch.core.errors import StaleInputError
from tctorch.pipeline import FramePipeline
from tctorch.techniques.shadows import PixelCorrectShadows
from tctorch.techniques.tssao import TemporalSSAO

W, H, FRAMES, MAP = 64, 48, 12, 128
CAP = 3.0  # the cache's history cap: pixels converge within the sequence


def _needs_kernels():
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")


_RENDERED: dict = {}


def _render(scene_name: str, n: int = FRAMES):
    """``[(G-buffer, camera, shadow map)]`` of ``scene_name`` by Embree (cached per test session)."""
    pytest.importorskip("embreex")
    if scene_name in _RENDERED:
        return _RENDERED[scene_name]
    from data_gen.raycast import Renderer
    from data_gen.scenes import get_scene
    from tctorch.techniques.shadows import map_jitter

    scene = get_scene(scene_name)
    renderer = Renderer(scene, threads=1)
    sun = scene.lights[0]
    out = []
    for f in range(n):
        cam, prev = scene.camera(f, W, H), scene.camera(max(f - 1, 0), W, H)
        t, t_prev = scene.time(f), scene.time(max(f - 1, 0))
        smap = renderer.shadow_map(sun, t, MAP, jitter=map_jitter(f), moved_since=t_prev)
        out.append((renderer.render(cam, t, prev=(prev, t_prev)), cam, smap))
    _RENDERED[scene_name] = out
    return out


def _sample(gb: GBuffer, f: int) -> torch.Tensor:
    """``(B, 3, H, W)`` a shaded signal with a little per-frame noise (a real standard error)."""
    g = torch.Generator().manual_seed(f)
    p = gb.position.float()
    base = torch.cat((p[:, :1].sin(), p[:, 1:2].cos(), (p[:, 2:3] * 0.5).sin()), 1) * 0.25 + 0.5
    return base + 0.002 * torch.randn(base.shape, generator=g)


def _pipe() -> FramePipeline:
    return FramePipeline({"ao": TemporalSSAO(samples=4, max_samples=16, filter_samples=16),
                          "shadows": PixelCorrectShadows()},
                         cache=ReprojectionCache(accumulate=AccumulateSettings(alpha=0.2, max_length=CAP)),
                         converged_error=2e-3, refresh_fraction=0.25)


def _slow(monkeypatch) -> None:
    """The slow paths: the torch decision (no packed buffer offered), the in-place blend of every chunk that
    holds a shaded pixel (``kernels.blend_step``, as before the sparse blend; the torch blend differs from both
    in the last bit at some pixels), ``torch.where`` for the background, whole-image reductions in ``finish``
    (no record of the mask as made), ``torch.equal``."""
    monkeypatch.setattr(ReprojectionCache, "fetched_buffer", lambda self: None)
    step = kernels.blend_step

    def blend_in_place(buf, sample, valid, shaded, channels, moments, alpha, use_length, max_length, alpha_out):
        step(buf, sample, valid, shaded, channels, moments, alpha, use_length, max_length, buf, alpha_out)

    monkeypatch.setattr(kernels, "blend_sparse", blend_in_place)  # the in-place blend of every chunk
    monkeypatch.setattr(FramePipeline, "_zero_background", lambda self, sample, hit: torch.where(hit, sample, 0.0))
    begin = FramePipeline.begin

    def begin_unrecorded(self, *a, **k):
        mask = begin(self, *a, **k)
        self._mask_made = None
        return mask

    monkeypatch.setattr(FramePipeline, "begin", begin_unrecorded)
    monkeypatch.setattr(kernels, "equal", torch.equal)


def _run(frames, cut_at: int | None = None, edit=None) -> list:
    """Per frame ``(mask, outputs, record fields, cache state)`` of one pipeline over ``frames``; ``edit(f, pipe,
    mask)`` may change the mask between begin and finish."""
    pipe = _pipe()
    got = []
    for f, (gb, cam, smap) in enumerate(frames):
        mask = pipe.begin(gb, cam, cut=f == cut_at)
        if edit is not None:
            edit(f, pipe, mask)
        sample = _sample(gb, f)
        out = pipe.finish(sample, {"shadows": (smap,)})
        rec = dataclasses.asdict(pipe.record)
        rec.pop("seconds")
        state = (pipe.cache._state.clone(), pipe.cache._alpha.clone(), pipe.cache.valid.clone())
        got.append((mask.clone(), {k: v.clone() for k, v in out.items()}, rec, state))
    return got


def _assert_same(fast, slow):
    assert len(fast) == len(slow)
    for f, ((m1, o1, r1, s1), (m0, o0, r0, s0)) in enumerate(zip(fast, slow)):
        assert r1 == r0, f"frame {f}: record"
        assert torch.equal(m1, m0), f"frame {f}: shade mask"
        assert o1.keys() == o0.keys()
        for k in o1:  # bit for bit (NaN nowhere: equal bits)
            assert torch.equal(o1[k], o0[k]), f"frame {f}: output {k}"
        for a, b in zip(s1, s0):
            assert torch.equal(a, b), f"frame {f}: cache state"


def _assert_same_as_slow(monkeypatch, fast, frames, **run):
    """``fast`` (a :func:`_run` of ``frames``) has the bits of the same run on the slow paths (:func:`_slow`)."""
    with monkeypatch.context() as m:
        _slow(m)
        slow = _run(frames, **run)
    _assert_same(fast, slow)


def _two(static, moving):
    """The frames of ``static`` and ``moving`` as one batch of two (B = 2)."""
    out = []
    for (ga, ca, sa), (gb, cb, _) in zip(static, moving):
        layers = {k: torch.cat((getattr(ga, k), getattr(gb, k))) for k, _ in ga.items()}
        out.append((GBuffer(**layers), Camera.stack([ca, cb]), sa))
    return out


def test_static_sequence_fast_equals_slow(monkeypatch):
    """A rendered static sequence: the fast paths ran (converged pixels kept, the sparse blend, the
    still TSSAO frame) and gave the slow paths' bits."""
    _needs_kernels()
    frames = _render("static")
    calls = {"sparse": 0, "counts": 0}
    sparse, counts = kernels.blend_sparse, kernels.converged_decide_counts

    def count(name, fn):
        def wrapped(*a, **k):
            calls[name] += 1
            return fn(*a, **k)
        return wrapped

    monkeypatch.setattr(kernels, "blend_sparse", count("sparse", sparse))
    monkeypatch.setattr(kernels, "converged_decide_counts", count("counts", counts))
    fast = _run(frames)
    assert calls["sparse"] > 0 and calls["counts"] > 0
    assert fast[-1][2]["converged"] > 0 and fast[-1][2]["background"] > 0  # both kinds of pixels occur
    assert fast[-1][2]["reused"].get("ao", 0) > 0
    _assert_same_as_slow(monkeypatch, fast, frames)


def test_batch_of_a_static_and_a_moving_element_fast_equals_slow(monkeypatch):
    """B = 2: one element static, one moving (the batch's taps are not the identity)."""
    _needs_kernels()
    frames = _two(_render("static"), _render("orbit"))
    fast = _run(frames)
    assert fast[-1][2]["converged"] > 0
    _assert_same_as_slow(monkeypatch, fast, frames)


def test_cut_fast_equals_slow(monkeypatch):
    """A cut in the middle of a static sequence: every history restarts alike on both paths."""
    _needs_kernels()
    frames = _render("static")
    fast = _run(frames, cut_at=6)
    assert fast[6][2]["shaded"] == fast[6][2]["pixels"] - fast[6][2]["background"]
    _assert_same_as_slow(monkeypatch, fast, frames, cut_at=6)


@pytest.mark.parametrize("change", ["more", "fewer"])
def test_a_mask_changed_in_place_is_not_taken_as_made(monkeypatch, change):
    """The caller changes the shade mask between begin and finish (in place): more pixels on converged frames,
    or fewer (hits with a history left out) on frames where begin asked for every pixel; the record's counts no
    longer describe the mask, and finish reads the mask itself, as the slow path does."""
    _needs_kernels()
    frames = _render("static")

    def edit(f, pipe, mask):
        if change == "more" and f >= 8:
            mask[..., ::5, :] |= pipe.frame.gbuffer.hit[..., ::5, :]
        if change == "fewer" and f in (1, 2):
            assert pipe.record.converged == 0  # the counts say: every surface pixel shaded
            mask[..., ::3, :] &= ~pipe.cache.valid[..., ::3, :]

    fast = _run(frames, edit=edit)
    _assert_same_as_slow(monkeypatch, fast, frames, edit=edit)
    untouched = _run(frames)
    assert not torch.equal(fast[-1][3][0], untouched[-1][3][0])  # the extra shading reached the history


def test_inputs_changed_in_place_are_noticed():
    """A G-buffer layer changed in place after begin, or the previous frame's after it was used, raises
    StaleInputError (not taken as unchanged by the counts of begin or the still frame's proofs)."""
    _needs_kernels()
    frames = _render("static")
    pipe = _pipe()
    for f, (gb, cam, smap) in enumerate(frames[:6]):
        pipe.begin(gb, cam)
        pipe.finish(_sample(gb, f), {"shadows": (smap,)})
    gb, cam, smap = frames[6]
    layers = {k: t.clone() for k, t in gb.items()}
    mine = GBuffer(**layers)
    pipe.begin(mine, cam)
    mine.hit[0, 0, 0, :5] = ~mine.hit[0, 0, 0, :5]
    with pytest.raises(StaleInputError):
        pipe.finish(_sample(gb, 6), {"shadows": (smap,)})
    pipe2 = _pipe()
    for f, (gb, cam, smap) in enumerate(frames[:6]):
        gb = GBuffer(**{k: t.clone() for k, t in gb.items()})
        pipe2.begin(gb, cam)
        pipe2.finish(_sample(gb, f), {"shadows": (smap,)})
    gb.depth.mul_(1.0)  # the previous frame's depth, changed in place (the same values, a new version)
    with pytest.raises(StaleInputError):
        pipe2.begin(frames[6][0], frames[6][1])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sparse_blend_is_the_in_place_blend(isa, dtype):
    """kernels.blend_sparse against kernels.blend_step in place and against a per-pixel loop of the blend's
    formulas, B = 2, on runs all kept, sparsely shaded (a refresh pattern), densely shaded and missing."""
    _needs_kernels()
    g = torch.Generator().manual_seed(4)
    b, c, h, w = 2, 3, 9, 70
    hw = h * w
    mean = torch.rand(b, c, h, w, generator=g, dtype=dtype)
    state = torch.cat((mean, mean * mean + 0.01, torch.randint(0, 5, (b, 1, h, w), generator=g).to(dtype),
                       torch.rand(b, 1, h, w, generator=g, dtype=dtype)), 1).contiguous()
    sample = torch.rand(b, c, h, w, generator=g, dtype=dtype)
    valid = torch.ones(b, 1, h, w, dtype=torch.bool)
    shaded = torch.zeros(b, 1, h, w, dtype=torch.bool)
    flat_v, flat_s = valid.view(b, -1), shaded.view(b, -1)
    flat_s[:, 64:192] = torch.rand(b, 128, generator=g) < 0.06  # sparse
    flat_s[:, 192:320] = torch.rand(b, 128, generator=g) < 0.8  # dense
    flat_v[:, 320:448] = False  # misses (background)
    flat_v[:, 448:] = torch.rand(b, hw - 448, generator=g) < 0.7
    flat_s[:, 448:] = ~flat_v[:, 448:] | (torch.rand(b, hw - 448, generator=g) < 0.3)
    for alpha, use_length in ((0.2, True), (0.3, False)):
        want, a_want = state.clone(), torch.full((b, 1, h, w), 9.0, dtype=dtype)
        kernels.blend_step(want, sample, valid, shaded, c, True, alpha, use_length, CAP, want, a_want)
        got, a_got = state.clone(), torch.full((b, 1, h, w), 9.0, dtype=dtype)
        kernels.blend_sparse(got, sample, valid, shaded, c, True, alpha, use_length, CAP, a_got)
        assert torch.equal(got, want) and torch.equal(a_got, a_want)
        # the loop: kept pixels untouched (alpha 0), the others blended as accumulate's formulas say
        ref, a_ref = state.clone(), torch.zeros(b, 1, h, w, dtype=dtype)
        for bi in range(b):
            for p in range(hw):
                i, j = divmod(p, w)
                v, s = bool(valid[bi, 0, i, j]), bool(shaded[bi, 0, i, j])
                if v and not s:
                    continue
                one = torch.ones((), dtype=dtype)
                length = torch.minimum((ref[bi, 2 * c, i, j] if v else 0) + one, torch.tensor(CAP, dtype=dtype))
                a = torch.maximum(one / length, torch.tensor(alpha, dtype=dtype)) if use_length else \
                    torch.tensor(alpha, dtype=dtype)
                a = a if v else one
                ref[bi, 2 * c + 1, i, j] = ((one - a) * (one - a)) * (ref[bi, 2 * c + 1, i, j] if v else 0) + a * a
                ref[bi, 2 * c, i, j] = length
                a_ref[bi, 0, i, j] = a
                for k in range(2 * c):
                    x = sample[bi, k % c, i, j]
                    x = x * x if k >= c else x
                    hist = ref[bi, k, i, j] if v else torch.zeros((), dtype=dtype)
                    # torch.lerp's formula, written out (its 0-d path may round differently)
                    ref[bi, k, i, j] = hist + a * (x - hist) if bool(a.abs() < 0.5) else x - (x - hist) * (one - a)
        assert torch.equal(got, ref) and torch.equal(a_got, a_ref)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_decision_counts_are_the_codes_counted(isa, dtype):
    """kernels.converged_decide_counts: the mask of converged_decide and bincount of its codes (B = 2, NaN
    entries, a blur test), with a moving frame's motion and without."""
    _needs_kernels()
    from tctorch.core.accumulate import refresh_phase
    g = torch.Generator().manual_seed(5)
    b, c, h, w = 2, 3, 21, 200  # more than one block of 4096 pixels per element
    mean = 0.5 + 0.01 * torch.rand(b, c, h, w, generator=g, dtype=dtype)
    m2 = mean * mean + torch.rand(b, c, h, w, generator=g, dtype=dtype) * 1e-4
    length = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.7, 8.0, 3.0).to(dtype)
    wsq = torch.rand(b, 1, h, w, generator=g, dtype=dtype) * 0.3
    m2.view(-1)[7] = float("nan")
    state = torch.cat((mean, m2, length, wsq), 1).contiguous()
    valid = torch.rand(b, 1, h, w, generator=g) < 0.9
    hit = torch.rand(b, 1, h, w, generator=g) < 0.9
    motion = (torch.rand(b, 2, h, w, generator=g, dtype=dtype) - 0.5) * 3.0
    phase, period = refresh_phase(h, w, 0.25)
    for kind in (0, 1):
        for mo in (None, motion):
            args = (state, c, kind, valid, hit, phase, 1, 7.9, 1e-5 if kind == 0 else 1e-3, 1e-6, mo, 3.0, 2e-3)
            mask, code = kernels.converged_decide(*args)
            mask2, counts = kernels.converged_decide_counts(*args)
            assert torch.equal(mask, mask2)
            assert counts == torch.bincount(code.view(-1).long(), minlength=5).tolist()
            assert all(n > 0 for n in counts)


def test_equal_is_torch_equal():
    """kernels.equal (the still frames' proof) is torch.equal: NaN differs, -0 equals +0, any shape / dtype /
    stride, on the compiled path and off it."""
    _needs_kernels()
    a = torch.rand(3, 5000, dtype=torch.float32)
    cases = [(a, a.clone()), (a, a + 0.0)]
    b = a.clone()
    b[2, 4999] = float("nan")
    cases += [(b, b.clone()), (a, b)]
    z = torch.zeros(7, dtype=torch.float64)
    cases += [(z, -z), (a.t(), a.t().clone()), (a, a[:, :10]), (a.double(), a.double()), (a, a.double())]
    m = torch.rand(4, 4) > 0.5
    cases += [(m, m.clone()), (m, ~m), (torch.empty(0), torch.empty(0))]
    for dt in (torch.float16, torch.bfloat16):  # by value too: -0 == +0, NaN unequal to itself
        h = torch.tensor([0.0, 1.0, float("nan")], dtype=dt)
        cases += [(h[:2], -h[:2]), (h, h.clone())]
    i = torch.arange(9, dtype=torch.int32)
    cases += [(i, i.clone()), (i, i.flip(0))]
    for x, y in cases:
        assert kernels.equal(x, y) == torch.equal(x, y)

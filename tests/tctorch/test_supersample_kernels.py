"""The amortized supersampler's compiled passes (tctorch/core/csrc/supersample_body.h: the tent
reconstruction, the chain step after the taps, the repair of broken chains) give the torch path's
bits: whole moving sequences (several object ids, silhouettes, the image edge, broken chains, the
first frame) for every ISA variant, both float dtypes, B = 1 / 2, C = 1 / 3; single reconstructions
on random buffer states (tents and cells exactly on their edges, displacements beyond the image,
D = 1..3 allowed codes, ``free`` given or None, K = 2..4 buffers); and the fallbacks."""

from __future__ import annotations

import pytest
import torch
from test_ssao import _one_thread  # noqa: F401 (an autouse fixture: one thread, the band split is tested below)
from test_supersample import allocated, random_state, shade

from tctorch import Camera
from tctorch.core import kernels
from tctorch.core.frame import FrameStream
from tctorch.techniques import supersample
from tctorch.techniques.supersample import NO_ID, AmortizedSupersampler

from analytic import AnalyticScene, Plane, camera_at, default_scene

W, H = 48, 40
FRAMES = 7


@pytest.fixture(autouse=True)
def _built():
    if not kernels.available():
        pytest.skip("the compiled kernels are not built")


def _spy(monkeypatch, name="ss_reconstruct"):
    """Count the calls of ``kernels.<name>``."""
    calls, real = [], getattr(kernels, name)

    def spy(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(kernels, name, spy)
    return calls


_FRAMES: dict = {}


def _sequence(b: int, c: int, dtype):
    """``FRAMES`` frames ``[(gbuffer, camera, sample (B, C, H, W))]`` of the default scene (floor, wall,
    a moving and a still sphere: four ids) seen by B cameras that move, so that the view slides over
    the image edge; rendered with the supersampler's jitter schedule."""
    key = (b, c, dtype)
    if key not in _FRAMES:
        full = default_scene(moving=True)  # without its back wall: background above the horizon
        scene = AnalyticScene([o for o in full.objects if not (isinstance(o, Plane) and o.object_id == 1)])
        cams = [lambda t: camera_at((0.05 * t, -0.5, 0.03 * t), (0.0, 0.5, 6.0), W, H),
                lambda t: camera_at((-0.4, -0.6 - 0.03 * t, 0.04 * t), (0.3, 0.5, 6.0), W, H)][:b]

        def cam_at(t):
            return cams[0](t) if b == 1 else Camera.stack([f(t) for f in cams])

        jit = AmortizedSupersampler()
        out = []
        for t in range(FRAMES):
            cam = cam_at(t).with_jitter(jit.next_jitter())
            jit._jitter_index += 1
            gb = scene.render(cam, 0.15 * t, prev=(cam_at(t - 1), 0.15 * (t - 1)), dtype=dtype)
            s = shade(gb).to(dtype)  # (B, 3, H, W)
            if c == 1:
                s = s[:, :1] + 0.25 * torch.sin(gb.position[:, :1].to(dtype) * 3.0)
            out.append((gb, cam, s))
        _FRAMES[key] = out
    return _FRAMES[key]


def _run(seq, on: bool, dtype, probe=None):
    """Outputs, valid masks and final buffers of a supersampler over ``seq`` with the kernels on / off;
    ``probe(ss)`` is called after each update."""
    old = kernels.set_enabled(on)
    try:
        ss, stream, outs = AmortizedSupersampler(dtype=dtype), FrameStream(), []
        for gb, cam, s in seq:
            outs.append((ss.update(stream.next(gb, cam), s), ss.last_valid.clone()))
            if probe is not None:
                probe(ss)
        return outs, ss.buffers.clone()
    finally:
        kernels.set_enabled(old)


CASES = [(1, 1), (2, 3)]  # (B, C)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", CASES)
def test_sequence_compiled_is_the_torch_path(isa, dtype, case, monkeypatch):
    """Frame for frame the supersampler with the compiled reconstruction outputs the torch path's bits,
    with the same valid masks and buffers, on moving frames with silhouettes of four objects, the
    image edge, broken (repaired) chains, the first frame, several allowed codes per pixel."""
    if isa == "avx512":
        pytest.skip("AVX-512 is exercised where the CPU has it; this suite's machine has not")
    b, c = case
    seq = _sequence(b, c, dtype)
    seen = {"d": 0, "broken": 0, "edge": 0}

    def probe(ss):
        seen["broken"] += int((~ss._reach).sum()) if ss.frames > 1 else 0
        seen["edge"] += int((ss._disp.abs() > 0.3).any(2).sum())

    real_allowed = AmortizedSupersampler._allowed_codes

    def allowed(self, ids, motion):
        a = real_allowed(self, ids, motion)
        seen["d"] = max(seen["d"], a.shape[1])
        return a

    monkeypatch.setattr(AmortizedSupersampler, "_allowed_codes", allowed)
    real_chain = AmortizedSupersampler._chain_fused  # the chain step with its taps (kernels.ss_chain_taps)

    def chain(self, sets, *a):
        seen["two sets"] = seen.get("two sets", 0) + (len(sets) == 2)
        return real_chain(self, sets, *a)

    monkeypatch.setattr(AmortizedSupersampler, "_chain_fused", chain)
    ref, ref_buf = _run(seq, False, dtype)
    calls, chain, repair = _spy(monkeypatch), _spy(monkeypatch, "ss_chain_taps"), _spy(monkeypatch, "ss_repair")
    got, got_buf = _run(seq, True, dtype, probe)
    assert len(calls) == 2 * FRAMES and len(chain) == FRAMES - 1  # both reconstructions, every chain step
    assert len(repair) > 0
    for (r, rv), (g, gv) in zip(ref, got):
        assert g.dtype == dtype and g.shape == (b, c, H, W)
        assert torch.isfinite(g).all()
        assert torch.equal(r, g) and torch.equal(rv, gv)
    assert torch.equal(ref_buf, got_buf)
    assert seen["d"] > 1 and seen["broken"] > 0 and seen["edge"] > 0  # the sequence exercises them
    assert seen["two sets"] == FRAMES - 1  # hits and background chain over their own taps
    assert not bool(got[-1][1].all()) and bool(got[-1][1].any())  # disocclusions and history both


def _state(dtype, seed, b=2, c=3, h=13, w=11, d=3):
    """A supersampler with a random buffer state (random_state: codes -2..2, a quarter of the
    displacements on the quarter-pixel grid) and a fifth of the displacements far beyond the image,
    ``d`` allowed codes per pixel (NO_ID padding) and a random ``free`` mask."""
    ss = allocated(AmortizedSupersampler(dtype=dtype), (b, c, h, w))
    g = random_state(ss, seed)
    far = torch.rand(ss._disp.shape, generator=g) < 0.2
    ss._disp[far] *= 7.0
    allowed = torch.randint(-1, 3, (b, d, h, w), generator=g).to(dtype)
    allowed[:, 1:][torch.rand(b, d - 1, h, w, generator=g) < 0.6] = NO_ID
    free = torch.rand(b, 4, 1, h, w, generator=g) < 0.5
    return ss, allowed, free


def _torch_and_compiled(ss, targets, buffers, ch, allowed, free):
    """``ss._reconstruct`` by the torch path, then compiled: ``((fields, valid), (fields, valid))``, copies."""
    res = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            out, valid = ss._reconstruct(targets, buffers, ch, allowed, free)
        finally:
            kernels.set_enabled(old)
        res.append((out.clone(), valid.clone()))
    return res


RECONSTRUCTIONS = [([2], [0, 1, 2, 3], True, False),  # the update's: all fields, all buffers
                   ([0, 1, 3], [0, 1, 3], False, True),  # the output's: values, the other buffers, free
                   ([1, 3], [3, 1], False, False),  # K = 2, buffers out of order
                   ([3], [0, 2, 1], True, True)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_reconstruct_compiled_is_the_torch_path(isa, dtype, monkeypatch):
    """One reconstruction on random buffer states: the kernel's fields and valid masks are the torch
    path's bits (fields bit for bit: the same operations in the same order), for D = 1..3 allowed
    codes, free given and None, 2..4 buffers, tents exactly on their edges and displacements beyond
    the image edge."""
    if isa == "avx512":
        pytest.skip("AVX-512 is exercised where the CPU has it")
    calls = _spy(monkeypatch)
    n = 0
    for seed, d in ((0, 1), (1, 2), (2, 3)):
        ss, allowed, free = _state(dtype, seed, d=d)
        c = ss.shape[1]
        for targets, buffers, all_fields, with_free in RECONSTRUCTIONS:
            ch = 2 * c + 1 if all_fields else c
            fr = free if with_free else None
            (ro, rv), (go, gv) = _torch_and_compiled(ss, targets, buffers, ch, allowed, fr)
            assert go.shape == (ch, ss.shape[0], len(targets)) + ss.shape[2:]
            assert torch.equal(rv, gv) and torch.equal(ro, go)
            assert 0 < int(gv.sum()) < gv.numel()  # some hit, some miss
            n += 1
    assert len(calls) == n


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("bc", [(1, 1), (2, 2), (1, 5)])
def test_reconstruct_field_groups_are_the_torch_path(isa, dtype, bc, monkeypatch):
    """The kernel reads the fields in groups of up to four per pass (csrc ss_fields): every group size
    (1 to 4, and several groups: 1, 2, 3, 5 and 11 fields) gives the torch path's bits, for D = 1 and 2
    allowed codes, with and without ``free``, over a row longer than one vector."""
    if isa == "avx512":
        pytest.skip("AVX-512 is exercised where the CPU has it")
    b, c = bc
    calls = _spy(monkeypatch)
    n = 0
    for seed, d in ((3, 1), (4, 2)):
        ss, allowed, free = _state(dtype, seed, b=b, c=c, h=7, w=37, d=d)
        for targets, buffers, all_fields, with_free in RECONSTRUCTIONS:
            ch = 2 * c + 1 if all_fields else c
            (ro, rv), (go, gv) = _torch_and_compiled(ss, targets, buffers, ch, allowed, free if with_free else None)
            assert torch.equal(rv, gv) and torch.equal(ro, go)
            assert 0 < int(gv.sum()) < gv.numel()
            n += 1
    assert len(calls) == n


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_still_chunks_are_the_torch_path(isa, dtype, monkeypatch):
    """Chunks of a row where a buffer's displacements are all 0 (a still view) read its entries as a run with one
    tent weight (csrc ss_chunk): the torch path's bits where every buffer is still, where only some are, in rows
    of several chunks where some chunks are still (a row wider than SS_CHUNK), with -0.0 displacements, negative
    and zero entries, and at the image edge (the first and last columns read the planes' border)."""
    if isa == "avx512":
        pytest.skip("AVX-512 is exercised where the CPU has it")
    calls = _spy(monkeypatch)
    n = hits = total = 0
    for seed, (h, w), d in ((6, (9, 23), 1), (7, (5, 1100), 2), (8, (4, 513), 3)):
        ss, allowed, free = _state(dtype, seed, b=2, c=2, h=h, w=w, d=d)
        g = torch.Generator().manual_seed(seed)
        ss._buf[:2][torch.rand(ss._buf[:2].shape, generator=g) < 0.2] = 0.0
        ss._buf[:2][torch.rand(ss._buf[:2].shape, generator=g) < 0.1] = -0.0
        disp = ss._disp.clone()
        for case in ("all still", "some buffers", "some rows and chunks"):
            ss._disp.copy_(disp)
            if case == "all still":
                ss._disp.zero_()
                ss._disp[:, :, :, ::2] = -0.0
            elif case == "some buffers":
                ss._disp[:, [0, 2]] = 0.0
            else:
                ss._disp[:, :, :, ::2] = 0.0  # every other row still
                if w > 512:
                    ss._disp[:, :, :, 1, :512] = 0.0  # row 1: its first chunk still, the rest moving
            for targets, buffers, all_fields, with_free in RECONSTRUCTIONS:
                ch = 2 * ss.shape[1] + 1 if all_fields else ss.shape[1]
                (ro, rv), (go, gv) = _torch_and_compiled(ss, targets, buffers, ch, allowed, free if with_free else None)
                assert torch.equal(rv, gv) and torch.equal(ro, go), (seed, case, targets, buffers)
                hits += int(gv.sum())
                total += gv.numel()
                n += 1
    assert 0.2 * total < hits < 0.8 * total  # some hit, some miss
    assert len(calls) == n


def test_bands_and_threads_change_no_bit(monkeypatch):
    """The rows split over two threads give the one-thread bits (each row is computed alone)."""
    ss, allowed, free = _state(torch.float32, 5, b=1, h=97, w=61, d=2)
    one, _ = ss._reconstruct([0, 1, 3], [0, 1, 3], 3, allowed, free)
    one = one.clone()
    monkeypatch.setattr(kernels, "ROWS_PER_TASK_MIN", 1)
    monkeypatch.setattr(kernels, "BAND_ROWS_MIN", 1)
    torch.set_num_threads(2)
    two, _ = ss._reconstruct([0, 1, 3], [0, 1, 3], 3, allowed, free)
    assert torch.equal(one, two)


def test_fallbacks_to_torch(monkeypatch):
    """Kernels switched off: the torch path computes every reconstruction and chain step (no kernel runs);
    a tensor recording a gradient sends the reconstruction to the torch path too."""
    seq = _sequence(1, 1, torch.float64)
    calls, chain, repair = _spy(monkeypatch), _spy(monkeypatch, "ss_chain"), _spy(monkeypatch, "ss_repair")
    fused = _spy(monkeypatch, "ss_chain_taps")
    _run(seq[:3], False, torch.float64)
    assert not calls and not chain and not repair and not fused
    ss, allowed, free = _state(torch.float64, 7, d=2)
    assert ss._compiled(allowed, free)
    with torch.enable_grad():
        assert not ss._compiled(allowed.clone().requires_grad_(True), free)
    with torch.no_grad():
        assert ss._compiled(allowed.clone().requires_grad_(True), free)  # no gradient recorded: the kernel


def test_kernel_is_selected_per_module_switch(monkeypatch):
    """The compiled path is what a default supersampler runs on CPU tensors."""
    seq = _sequence(1, 1, torch.float32)
    calls = _spy(monkeypatch)
    ss, stream = AmortizedSupersampler(), FrameStream()
    for gb, cam, s in seq[:2]:
        ss.update(stream.next(gb, cam), s)
    assert len(calls) == 4 and supersample.kernels is kernels


def test_grid_jitter_sequence_with_exact_half_weights(monkeypatch):
    """The 2x2 grid (no in-quadrant jitter) with a still camera: every jitter change shifts the taps by
    exactly half a pixel, so the chain's fetched reach sums hit CHAIN_MIN_WEIGHT exactly beside the
    broken chains of a moving object, and the tents their zeros; still the torch path's bits."""
    scene = default_scene(moving=True)
    cam0 = camera_at((0.0, -0.5, 0.0), (0.0, 0.5, 6.0), W, H)
    outs = []
    for on in (False, True):
        old = kernels.set_enabled(on)
        try:
            ss, stream, got = AmortizedSupersampler(dtype=torch.float32, quadrant_jitter=0.0), FrameStream(), []
            for t in range(8):
                cam = cam0.with_jitter(ss.next_jitter())
                gb = scene.render(cam, 0.2 * t, prev=(cam0, 0.2 * (t - 1)), dtype=torch.float32)
                got.append(ss.update(stream.next(gb, cam), shade(gb)[:, :1]))
            outs.append(got)
        finally:
            kernels.set_enabled(old)
    for r, g in zip(*outs):
        assert torch.equal(r, g)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_chain_kernel_on_half_weights(isa, dtype):
    """kernels.ss_chain against _chain's torch lines (_select_taps, the outside test, the reference fetch,
    the normalisation) on two tap sets of weights 1/2 and 1/4, random reach and coordinates around the
    image edge: the fetched reach sums hit CHAIN_MIN_WEIGHT exactly, the edge test cuts some taps."""
    if isa == "avx512":
        pytest.skip("AVX-512 is exercised where the CPU has it")
    from tctorch.core.reproject import ReprojectionTaps, fetch
    from tctorch.techniques.supersample import CHAIN_MIN_WEIGHT, EDGE_SLACK, _select_taps

    g = torch.Generator().manual_seed(11)
    b, h, w = 2, 9, 13
    hw = h * w

    def tap_set():
        index = torch.randint(0, hw, (b, 4, h, w), generator=g)
        weight = torch.tensor([0.5, 0.5, 0.0, 0.0], dtype=dtype).view(1, 4, 1, 1).repeat(b, 1, h, w)
        weight[:, :, ::2] = 0.25
        tvalid = torch.rand(b, 1, h, w, generator=g) < 0.9
        return index, weight * tvalid, tvalid

    a, bg = tap_set(), tap_set()
    coords = torch.rand(b, 2, h, w, generator=g).to(dtype) * torch.tensor([w + 1.0, h + 1.0], dtype=dtype).view(
        1, 2, 1, 1) - 0.5
    coords[0, 0, 0, :3] = torch.tensor([-0.1 - EDGE_SLACK, w + 0.1 + EDGE_SLACK, w + 0.1 + EDGE_SLACK / 2], dtype=dtype)
    jitter = torch.tensor([-0.1, 0.1], dtype=dtype)
    disp = (torch.randn(b, 4, 2, h, w, generator=g) * 3).to(dtype)
    reach = torch.rand(b, 4, 1, h, w, generator=g) < 0.6
    motion = torch.randn(b, 2, h, w, generator=g).to(dtype)
    hit = torch.rand(b, 1, h, w, generator=g) < 0.7
    old = kernels.set_enabled(False)
    try:
        zero = torch.zeros(b, 2, h, w, dtype=dtype)
        taps = _select_taps(hit, ReprojectionTaps(*(t.clone() for t in a), coords, False, (h, w)),
                            ReprojectionTaps(*bg, zero, False, (h, w)))
        q = coords + jitter.view(1, 2, 1, 1)
        lim = torch.tensor([w, h], dtype=dtype).view(1, 2, 1, 1)
        valid = taps.valid & ((q >= -EDGE_SLACK) & (q <= lim + EDGE_SLACK)).all(1, keepdim=True)
        packed = torch.cat([(disp * reach).view(b, 8, h, w), reach.view(b, 4, h, w).to(dtype)], 1)
        got = fetch(packed, taps)
    finally:
        kernels.set_enabled(old)
    wsum = got[:, 8:].view(b, 4, 1, h, w)
    ok = (wsum >= CHAIN_MIN_WEIGHT) & valid[:, None]
    want = (got[:, :8].view(b, 4, 2, h, w) / torch.where(ok, wsum, 1.0) + motion[:, None]).masked_fill(~ok, 0.0)
    assert int((wsum == CHAIN_MIN_WEIGHT).sum()) > 10 and not bool((valid == taps.valid).all())
    out, out_ok, intact = torch.empty_like(disp), torch.empty_like(reach), torch.empty_like(reach)
    got_valid = torch.empty_like(valid)
    kernels.ss_chain(a, bg, coords, jitter.tolist(), (w, h), EDGE_SLACK, disp, reach, motion, hit, CHAIN_MIN_WEIGHT,
                     out, out_ok, intact, got_valid)
    assert torch.equal(got_valid, valid) and torch.equal(out_ok, ok) and torch.equal(intact, ok & hit[:, None])
    assert torch.equal(out, want)

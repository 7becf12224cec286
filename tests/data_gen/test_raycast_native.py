"""The renderer's compiled G-buffer kernel: built at install, and every ISA variant gives the same
bits (the comparison with the numpy reference is in test_raycast.py, once per variant)."""

from __future__ import annotations

import shutil
import sysconfig

import numpy as np
import pytest
import torch

from data_gen import raycast_native
from data_gen.raycast import Renderer
from data_gen.scene import DirectionalLight
from data_gen.scenes import get_scene
from tctorch.core import native


def test_raycast_kernel_is_built_where_a_compiler_exists():
    cc = (sysconfig.get_config_var("CC") or "cc").split()[0]
    if not native.enabled() or shutil.which(cc) is None:
        pytest.skip("no C compiler or TCTORCH_NATIVE=0: the numpy path is used")
    assert raycast_native.available(), (f"{raycast_native.LIBRARY.module} is not built: install the package "
                                         f"(pip install -e .): {raycast_native.LIBRARY.error()}")
    assert raycast_native.LIBRARY.isas() == native.cpu_isas()


def _renders() -> list:
    """G-buffers of moving objects (several per chunk), both layer dtypes, jittered; an orthographic
    view; and the camera-direction kernel over a range that is not a multiple of any vector width."""
    scene = get_scene("orbit")
    r = Renderer(scene, native=True)
    out = []
    for f in (3, 9):
        for dtype, jit in ((torch.float32, (0.0, 0.0)), (torch.float64, (0.31, -0.27))):
            cam = scene.camera(f, 80, 56, jit)
            gb = r.render(cam, scene.time(f), prev=(scene.camera(f - 1, 80, 56), scene.time(f - 1)),
                          next=(scene.camera(f + 1, 80, 56), scene.time(f + 1)), dtype=dtype)
            out += [t for _, t in gb.items()]
    oc = r.light_camera(DirectionalLight((0.3, -1.0, 0.2)), scene.time(2), (40, 48))
    out += [t for _, t in r.render(oc, scene.time(2), prev=(oc, scene.time(1))).items()]
    rng = np.random.default_rng(4)
    d0 = rng.standard_normal((3, 1001)).astype(np.float32)
    rot = rng.standard_normal((3, 3)).astype(np.float32)
    shift = rng.standard_normal(3).astype(np.float32)
    out.append(torch.from_numpy(raycast_native.camera_directions(d0, slice(3, 1000), rot, shift)))
    return out


def test_every_variant_gives_the_baseline_bits(isa):
    if not raycast_native.available():
        pytest.skip(f"native G-buffer kernel unavailable: {raycast_native.LIBRARY.error()}")
    got = _renders()
    native.set_isa("baseline")
    ref = _renders()
    assert len(got) == len(ref)
    for k, (a, b) in enumerate(zip(got, ref)):
        bits = (lambda t: t.contiguous().view(torch.uint8)) if a.is_floating_point() else (lambda t: t)
        assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(bits(a), bits(b)), (isa, k)

"""data_gen.dataset and the modules it stands on: generation (local, killed + resumed, Dask), the files it
writes, the code version."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest
import torch
from safetensors import safe_open

from data_gen.dataset import DatasetSettings, generate_dataset, plan
from data_gen.dataset_file import FLOAT16_LAYERS, FORMAT, LOWRES_KEYS, lowres_jitter, sequence_layout
from data_gen.raycast import Renderer, render_sequence
from data_gen.scenes import get_scene
from data_gen.seeding import derive_seed
from data_gen.shading_model import compose_shading
from tctorch import FrameStream, ReprojectionCache
from tctorch.core.accumulate import AccumulateSettings
from tctorch.core.checks import settings_from
from tctorch.core.errors import SettingsError
from tctorch.core.gbuffer import GBuffer
from tctorch.utils.data import MANIFEST_NAME, DatasetError, SequenceDataset, verify_dataset

# Other work may edit the sources while these tests run; the workers they start import the code
# later than this process, so the source hash could differ. Name the code for all of them.
os.environ["TCGEN_CODE_VERSION"] = "tests/data_gen/test_dataset.py"
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# tiny but complete: 2 scenes x 2 sequences, a cut, decimated copies; few reference samples
SMALL = dict(scenes=("orbit", "cornell"), sequences=2, frames=5, width=32, height=24, cut_at=(3,),
             lowres=2, reference_samples=4)
# the kill test needs a run that lasts a few seconds, one file at a time
KILL = dict(scenes=("orbit",), sequences=4, frames=4, width=32, height=24, reference_samples=16)


def _checksums(root) -> dict[str, str]:
    with open(os.path.join(root, MANIFEST_NAME)) as f:
        return {e["file"]: e["sha256"] for e in json.load(f)["sequences"]}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("small"))
    summary = generate_dataset(root, DatasetSettings(**SMALL), workers=1, threads=2, progress=False)
    return root, summary


# ------------------------------------------------------------------------------------ content
def test_files_match_layout_and_metadata(small):
    root, summary = small
    settings = DatasetSettings(**SMALL)
    layout = sequence_layout(settings)
    assert summary["generated"] == 4 and summary["files"] == 4
    manifest = verify_dataset(root, checksum=True)
    for entry in manifest["sequences"]:
        with safe_open(os.path.join(root, entry["file"]), framework="pt") as f:
            assert set(f.keys()) == set(layout)
            for k, spec in layout.items():
                t = f.get_tensor(k)
                assert t.dtype == spec["dtype"] and tuple(t.shape) == spec["shape"], k
                assert t.shape[0] == settings.frames
                if t.is_floating_point():
                    assert not torch.isnan(t).any(), k
            meta = f.metadata()
        assert meta["format"] == FORMAT and meta["scene"] == entry["scene"]
        assert int(meta["seed"]) == entry["seed"] == derive_seed("tcgen-sequence", entry["scene"], entry["index"], 0)
        per_sequence = json.loads(meta["settings"])
        assert "scenes" not in per_sequence and "sequences" not in per_sequence
        assert settings_from(DatasetSettings, {**per_sequence, "scenes": settings.scenes,
                                               "sequences": settings.sequences}) == settings
        for k in ("conventions", "code_version", "shading_model", "lights", "layers"):
            assert meta[k]
        assert "BACKWARD" in meta["conventions"]
        assert set(json.loads(meta["layers"])) == set(layout)
        assert entry["cuts"] == [3]


def test_layers_are_what_they_claim(small):
    """G-buffer = a fresh render; noisy/reference = the shading model; stable = ReprojectionCache."""
    root, _ = small
    settings = DatasetSettings(**SMALL)
    spec = plan(settings, root)[2]  # cornell, sequence 0
    with safe_open(os.path.join(root, spec.file), framework="pt") as f:
        x = {k: f.get_tensor(k) for k in f.keys()}
        ambient = float(f.metadata()["ambient"])
    scene_frames = spec.scene_frames()
    assert scene_frames[3] - scene_frames[2] == 1 + settings.cut_jump
    assert x["scene_frame"].tolist() == scene_frames
    assert x["cut"].tolist() == [True, False, False, True, False]
    scene = get_scene(spec.scene)
    renderer = Renderer(scene, threads=1)
    ((k, cam, gb),) = list(render_sequence(scene, 1, settings.width, settings.height, jitter=True,
                                           start=scene_frames[3], renderer=renderer))
    for key in ("depth", "normal", "position", "albedo", "object_id", "object_coordinates", "hit",
                "motion", "motion_forward", "prev_depth"):
        assert torch.equal(x[key][3], getattr(gb, key)[0]), key
    assert torch.equal(x["view_from_world"][3], cam.view_from_world[0])
    assert torch.equal(x["clip_from_world_jittered"][3], cam.clip_from_world(True)[0])
    assert torch.allclose(x["world_from_view"][3] @ x["view_from_world"][3], torch.eye(4, dtype=torch.float64))
    prev = scene.camera(k - 1, settings.width, settings.height)
    assert torch.equal(x["prev_view_from_world"][3], prev.view_from_world[0])
    assert x["time"][3].item() == scene.time(k)
    # shading model, exactly
    for which in ("noisy", "reference"):
        want = compose_shading(x["albedo"], x[f"direct_{which}"], x[f"ao_{which}"], ambient, x["hit"])
        assert torch.equal(x[which], want), which
    hit = x["hit"]
    assert (x["noisy"][~hit.expand_as(x["noisy"])] == 0).all()
    assert ((x["ao_noisy"] == 0) | (x["ao_noisy"] == 1)).all()  # one ray: 0 or 1
    # stable: the cache run over the stored noisy frames and G-buffers, reset at the cut
    cache = ReprojectionCache(accumulate=AccumulateSettings(alpha=settings.alpha))
    stream = FrameStream()
    for t in range(settings.frames):
        g = GBuffer(**{key: x[key][t:t + 1] for key in ("hit", "depth", "normal", "object_id", "motion",
                                                         "prev_depth", "position")})
        from tctorch import Camera
        c = Camera(x["intrinsics"][t:t + 1], x["view_from_world"][t:t + 1], settings.width,
                   settings.height, x["jitter"][t:t + 1])
        stable = cache.update(stream.next(g, c, cut=bool(x["cut"][t])), x["noisy"][t:t + 1])
        assert torch.equal(stable[0], x["stable"][t]), t
        assert torch.equal(cache.length[0], x["history_length"][t]), t
    assert (x["history_length"][3] == 1).all()  # reset at the cut: every pixel starts over
    # at most the frames since the segment began (the length is reprojected bilinearly: fractional)
    assert 2.9 < x["history_length"][2].max() <= 3 + 1e-5
    # decimated copies
    f = settings.lowres
    for key in LOWRES_KEYS:
        want = x[key][:, :, f // 2::f, f // 2::f]
        if key in ("motion", "motion_forward"):
            want = want / f
        assert torch.equal(x[f"lowres{f}_{key}"], want), key
    assert torch.equal(x[f"lowres{f}_jitter"], lowres_jitter(x["jitter"], f))
    assert torch.allclose(x[f"lowres{f}_intrinsics"][:, 0, 0] * f, x["intrinsics"][:, 0, 0])


def test_noisy_is_unbiased_and_stable_converges(tmp_path):
    """Static scene, no jitter: mean over frames of noisy -> reference; stable beats noisy."""
    s = DatasetSettings(scenes=("static",), sequences=1, frames=24, width=16, height=12,
                        jitter=False, reference_samples=64)
    generate_dataset(str(tmp_path), s, workers=1, threads=2, progress=False)
    ds = SequenceDataset(tmp_path, window=24, layers=["noisy", "reference", "stable", "hit"])
    x = ds[0]
    hit = x["hit"][0].expand(3, -1, -1)
    ref = x["reference"][-1][hit]
    assert not torch.equal(x["noisy"][0], x["noisy"][1])  # fresh seeds every frame
    mean = x["noisy"].mean(0)[hit]
    sd = x["noisy"].std(0)[hit]
    # per pixel error of a 24-sample mean ~ sd / sqrt(24); the image-average error is far smaller
    z = (mean - ref).mean() / (sd.mean() / math.sqrt(24 * hit.sum().item() / 3))
    assert abs(float(z)) < 5.0
    rmse_noisy = ((x["noisy"][-1][hit] - ref) ** 2).mean().sqrt()
    rmse_stable = ((x["stable"][-1][hit] - ref) ** 2).mean().sqrt()
    assert rmse_stable < 0.5 * rmse_noisy


# ----------------------------------------------------------------------------- determinism
def test_idempotent_and_deterministic(small, tmp_path):
    root, _ = small
    stat = {f: os.stat(os.path.join(root, f)).st_mtime_ns for f in _checksums(root)}
    again = generate_dataset(root, DatasetSettings(**SMALL), workers=1, progress=False)
    assert again["generated"] == 0 and again["skipped"] == 4
    assert {f: os.stat(os.path.join(root, f)).st_mtime_ns for f in stat} == stat
    # a pool of 2 with 1 thread each writes the same bytes as 1 process with 2 threads
    other = str(tmp_path / "pool")
    generate_dataset(other, DatasetSettings(**SMALL), workers=2, threads=1, progress=False)
    assert _checksums(other) == _checksums(root)
    with open(os.path.join(other, MANIFEST_NAME), "rb") as a, open(os.path.join(root, MANIFEST_NAME), "rb") as b:
        assert a.read() == b.read()
    # growing the dataset keeps the finished files
    grown = str(tmp_path / "grown")
    generate_dataset(grown, DatasetSettings(**{**SMALL, "scenes": ("orbit",), "sequences": 1}), workers=1,
                     progress=False)
    g = generate_dataset(grown, DatasetSettings(**SMALL), workers=1, progress=False)
    assert g["skipped"] == 1 and g["generated"] == 3
    assert _checksums(grown) == _checksums(root)
    # another seed gives other files
    diff = str(tmp_path / "seed1")
    generate_dataset(diff, DatasetSettings(**{**SMALL, "scenes": ("cornell",), "sequences": 1, "seed": 1}),
                     workers=1, progress=False)
    assert set(_checksums(diff).values()).isdisjoint(_checksums(root).values())


def test_corrupt_file_is_reported_then_regenerated(small, tmp_path):
    root, _ = small
    work = str(tmp_path / "copy")
    os.makedirs(work)
    for name in os.listdir(root):
        if not name.startswith("."):
            with open(os.path.join(root, name), "rb") as a, open(os.path.join(work, name), "wb") as b:
                b.write(a.read())
    victim = os.path.join(work, "orbit_0001.safetensors")
    raw = bytearray(open(victim, "rb").read())
    raw[-7] ^= 0x55
    open(victim, "wb").write(bytes(raw))
    with pytest.raises(DatasetError, match="orbit_0001.safetensors: corrupt: sha256"):
        SequenceDataset(work, window=2, verify=True)
    open(victim, "wb").write(bytes(raw[: len(raw) // 2]))
    with pytest.raises(DatasetError, match="orbit_0001.safetensors: truncated"):
        SequenceDataset(work, window=2)
    s = generate_dataset(work, DatasetSettings(**SMALL), workers=1, progress=False)
    assert s["generated"] == 1 and s["skipped"] == 3
    assert _checksums(work) == _checksums(root)
    verify_dataset(work)


def test_killed_run_resumes_to_identical_files(tmp_path):
    settings = DatasetSettings(**KILL)
    ref_dir, kill_dir = str(tmp_path / "ref"), str(tmp_path / "killed")
    generate_dataset(ref_dir, settings, workers=1, progress=False)
    cmd = [sys.executable, "-m", "data_gen.cli", "dataset", "--scenes", "orbit", "--sequences", "4",
           "--frames", "4", "--size", "32x24", "--reference-samples", "16", "--workers", "1",
           "--out", kill_dir, "--quiet"]
    log = open(tmp_path / "stderr.txt", "w+")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=log)
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline:
            done = [n for n in (os.listdir(kill_dir) if os.path.isdir(kill_dir) else [])
                    if n.endswith(".safetensors")]
            if done or proc.poll() is not None:
                break
            time.sleep(0.02)
        if proc.poll() is not None:
            log.seek(0)
            err = "\n".join(x for x in log.read().splitlines() if not x.startswith("Extension modules"))
            pytest.fail(f"the generator exited ({proc.returncode}) before it could be killed: {err[:3000]}")
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    before = set(os.listdir(kill_dir))
    finished = [n for n in before if n.endswith(".safetensors")]
    assert 1 <= len(finished) < 4
    summary = generate_dataset(kill_dir, settings, workers=1, progress=False)
    assert summary["generated"] + summary["skipped"] == 4 and summary["generated"] >= 1
    assert _checksums(kill_dir) == _checksums(ref_dir)
    verify_dataset(kill_dir)
    assert not [n for n in os.listdir(kill_dir) if ".tmp-" in n]


# ------------------------------------------------------------------------------------- reading
def test_dataloader_two_workers_every_window_once(small):
    root, _ = small
    ds = SequenceDataset(root, window=2, layers=["noisy", "stable", "cut", "jitter", "lowres2_noisy"])
    # per sequence: segments [0, 3) and [3, 5) -> 2 + 1 windows of 2
    assert len(ds) == 4 * 3
    seen = []
    loader = torch.utils.data.DataLoader(ds, batch_size=3, shuffle=True, num_workers=2,
                                         generator=torch.Generator().manual_seed(1))
    for batch in loader:
        assert batch["noisy"].shape[1:] == (2, 3, 24, 32)
        assert batch["lowres2_noisy"].shape[1:] == (2, 3, 12, 16)
        assert batch["jitter"].shape[1:] == (2, 2)
        assert not batch["cut"][:, 1:].any()
        seen += list(zip(batch["sequence"].tolist(), batch["start"].tolist()))
    assert sorted(seen) == sorted((w.sequence, w.start) for w in ds.windows)
    assert len(set(seen)) == len(seen)


def test_compress_halves_shading_layers(small, tmp_path):
    root, plain = small
    comp = str(tmp_path / "f16")
    s = generate_dataset(comp, DatasetSettings(**{**SMALL, "compress": True}), workers=1, progress=False)
    assert s["bytes_per_frame"] < 0.8 * plain["bytes_per_frame"]
    a = SequenceDataset(root, window=5, layers=list(FLOAT16_LAYERS) + ["depth"], stride=5)
    b = SequenceDataset(comp, window=5, layers=list(FLOAT16_LAYERS) + ["depth"], stride=5)
    raw = SequenceDataset(comp, window=2, layers=["noisy", "depth"], dtype=None)
    assert raw[0]["noisy"].dtype == torch.float16 and raw[0]["depth"].dtype == torch.float32
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert torch.equal(x["depth"], y["depth"])
        for k in FLOAT16_LAYERS:
            assert y[k].dtype == torch.float32
            torch.testing.assert_close(y[k], x[k].half().float(), rtol=0, atol=0)


# ------------------------------------------------------------------------------------- dask
def suicidal_sequence(spec):
    """Runs on a Dask worker: the first attempt at sequence 0 SIGKILLs its own worker process."""
    from data_gen.dataset import generate_sequence
    marker = os.path.join(spec.out, "killed-once.marker")
    if spec.index == 0 and not os.path.exists(marker):
        with open(marker, "w") as f:
            f.write(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return generate_sequence(spec)


def test_dask_local_cluster_same_files_and_survives_worker_loss(small, tmp_path):
    distributed = pytest.importorskip("distributed")
    root, _ = small
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, silence_logs=50) as cluster, \
            distributed.Client(cluster) as client:
        out = str(tmp_path / "dask")  # through the command line and the scheduler's address
        from data_gen.cli import main
        assert main(["dataset", "--scenes", "orbit,cornell", "--sequences", "2", "--frames", "5",
                     "--size", "32x24", "--cut-at", "3", "--lowres", "2", "--reference-samples", "4",
                     "--scheduler", cluster.scheduler_address, "--threads", "1", "--quiet",
                     "--out", out]) == 0
        assert _checksums(out) == _checksums(root)
        out2 = str(tmp_path / "dask-kill")
        s2 = generate_dataset(out2, DatasetSettings(**SMALL), scheduler=client, threads=1, retries=1,
                              progress=False, task=suicidal_sequence)
        assert os.path.exists(os.path.join(out2, "killed-once.marker"))
        assert s2["generated"] == 4
        assert _checksums(out2) == _checksums(root)
        verify_dataset(out2)


# ------------------------------------------------------------------------------------ settings
def test_bad_settings():
    for kw in (dict(cut_at=(0,)), dict(cut_at=(5,), frames=5), dict(lowres=1), dict(lowres=3, width=32),
               dict(reference_samples=10), dict(scenes=()), dict(scenes=("orbit", "orbit")),
               dict(frames=0), dict(alpha=0.0), dict(ao_distance=0.0), dict(compress=1), dict(seed=-1)):
        with pytest.raises(SettingsError):
            DatasetSettings(**kw)
    with pytest.raises(SettingsError, match="unknown field"):
        settings_from(DatasetSettings, {"frame": 3})
    with pytest.raises(SettingsError):
        generate_dataset("/tmp/never", DatasetSettings(), workers=0)


def test_cli_bad_scene_exits_2(tmp_path, capsys):
    from data_gen.cli import main
    assert main(["dataset", "--scenes", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "unknown scene" in capsys.readouterr().err


def test_code_version_covers_the_import_closure():
    from data_gen import code_version as cv
    names = {os.path.relpath(p, REPO) for p in cv.source_files()}
    for must in ("data_gen/__init__.py", "data_gen/dataset.py", "data_gen/seeding.py", "data_gen/code_version.py",
                 "data_gen/manifest.py", "data_gen/scheduling.py", "data_gen/shading_model.py",
                 "data_gen/dataset_file.py", "data_gen/malloc_tuning.py", "data_gen/export.py",
                 "data_gen/raycast.py", "data_gen/reference.py", "data_gen/scenes.py", "data_gen/scene.py",
                 "tctorch/__init__.py", "tctorch/core/__init__.py", "tctorch/utils/__init__.py",
                 "tctorch/core/accumulate.py", "tctorch/core/reproject.py", "tctorch/core/camera.py",
                 "tctorch/utils/data.py", "tctorch/utils/shading.py", "data_gen/csrc/raycast_body.h",
                 "tctorch/core/csrc/reproject_body.h"):
        assert must in names, must
    for never in ("data_gen/cli.py", "data_gen/report.py", "data_gen/report_sections.py", "tctorch/utils/metrics.py"):
        assert never not in names, never
    # every tctorch / data_gen source a fresh interpreter runs for `import data_gen.dataset` is hashed
    code = ("import sys, data_gen.dataset; "
            "print('\\n'.join(m.__file__ for m in list(sys.modules.values()) if getattr(m, '__file__', None)))")
    loaded = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                            check=True).stdout.splitlines()
    local = {os.path.relpath(p, REPO) for p in loaded if p.endswith(".py")}
    local = {p for p in local if p.split(os.sep)[0] in ("tctorch", "data_gen")}
    assert local and local <= names, sorted(local - names)
    assert cv._CODE_VERSION.startswith("tctorch ") and "+src." in cv._CODE_VERSION
    assert cv.code_version() == os.environ["TCGEN_CODE_VERSION"]


def test_import_closure_resolves_nested_packages(tmp_path):
    """Relative imports in sub-packages and their __init__ files, enclosing packages, lazy imports."""
    from data_gen.code_version import import_closure
    files = {
        "pkg/__init__.py": "from .core import api\n",
        "pkg/core/__init__.py": "from .init_only import thing\n",  # relative import in a sub-package __init__
        "pkg/core/init_only.py": "thing = 1\n",
        "pkg/core/base.py": "import os\n",
        "pkg/core/api.py": "from . import base\n",
        "pkg/core/unused.py": "",
        "pkg/techniques/__init__.py": "",
        "pkg/techniques/tech.py": "from ..core.api import base\nfrom ..utils import helpers\n",
        "pkg/utils/__init__.py": "",
        "pkg/utils/helpers.py": "import pkg.core.base as b\nfrom math import pi\n",
        "pkg/utils/other.py": "",
        "app/__init__.py": "",
        "app/main.py": "import numpy\nfrom pkg.techniques.tech import base\nfrom . import local\n",
        "app/local.py": "def f():\n    from .lazy import x\n    return x\n",
        "app/lazy.py": "x = 2\n",
        "app/never.py": "",
    }
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    roots = {"pkg": str(tmp_path / "pkg"), "app": str(tmp_path / "app")}
    got = {os.path.relpath(p, tmp_path) for p in import_closure(str(tmp_path / "app" / "main.py"), roots)}
    assert got == {"app/__init__.py", "app/main.py", "app/local.py", "app/lazy.py", "pkg/__init__.py",
                   "pkg/core/__init__.py", "pkg/core/init_only.py", "pkg/core/api.py", "pkg/core/base.py",
                   "pkg/techniques/__init__.py", "pkg/techniques/tech.py", "pkg/utils/__init__.py",
                   "pkg/utils/helpers.py"}


def test_light_irradiance_matches_per_pixel_loop():
    from data_gen.scene import DirectionalLight, PointLight, RectLight, SpotLight
    from data_gen.shading_model import light_irradiance
    g = torch.Generator().manual_seed(3)
    p = torch.randn(1, 3, 5, 6, generator=g)
    n = torch.nn.functional.normalize(torch.randn(1, 3, 5, 6, generator=g), dim=1)
    hit = torch.rand(1, 1, 5, 6, generator=g) > 0.2
    lights = [DirectionalLight((-0.4, -1.0, -0.3), 3.0), PointLight((1.0, 2.0, 3.0), (1.0, 2.0, 3.0)),
              SpotLight((0.0, 3.0, 0.0), (0.0, -1.0, 0.0), 40.0, 2.0),
              RectLight((-1.0, 6.0, -1.0), (2.0, 0.0, 0.0), (0.0, 0.0, 2.0), 5.0),
              RectLight((-1.0, 0.5, -1.0), (2.0, 0.0, 0.0), (0.0, 0.0, 2.0), 1.0, two_sided=True)]
    for light in lights:
        e = light_irradiance(light, p, n, hit)
        want = torch.zeros_like(e)
        for i in range(5):
            for j in range(6):
                if not hit[0, 0, i, j]:
                    continue
                x, nn = p[0, :, i, j].double(), n[0, :, i, j].double()
                rgb = torch.as_tensor(light.intensity, dtype=torch.float64)
                if isinstance(light, DirectionalLight):
                    v = max(0.0, float(nn @ -torch.as_tensor(light.direction))) * rgb
                else:
                    c = torch.as_tensor(light.centre if isinstance(light, RectLight) else light.position)
                    r = (c - x).norm()
                    w = (c - x) / r
                    v = max(0.0, float(nn @ w)) / r ** 2 * rgb
                    if isinstance(light, RectLight):
                        cl = float(-(w @ torch.as_tensor(light.normal)))
                        v = v * light.area * (abs(cl) if light.two_sided else max(0.0, cl))
                    elif isinstance(light, SpotLight):
                        cos = float(-(w @ torch.as_tensor(light.direction)))
                        v = v * (cos >= math.cos(math.radians(light.cone_angle)))
                want[0, :, i, j] = v.float()
        torch.testing.assert_close(e, want, atol=1e-6, rtol=1e-5)
        assert (e[~hit.expand_as(e)] == 0).all() and (e >= 0).all()


def test_seeded_random_cuts(tmp_path):
    always = DatasetSettings(scenes=("orbit", "cornell"), sequences=5, frames=6, cut_probability=1.0)
    specs = plan(always, str(tmp_path))
    assert all(len(sp.cuts) == 1 and 1 <= sp.cuts[0] < 6 for sp in specs)
    assert len({sp.cuts for sp in specs}) > 1  # not the same frame everywhere
    assert [sp.cuts for sp in plan(always, str(tmp_path))] == [sp.cuts for sp in specs]
    never = DatasetSettings(scenes=("orbit",), sequences=5, frames=6, cut_at=(2,))
    assert all(sp.cuts == (2,) for sp in plan(never, str(tmp_path)))
    s = DatasetSettings(scenes=("cornell",), sequences=1, frames=4, width=16, height=12,
                        reference_samples=1, cut_probability=1.0)
    generate_dataset(str(tmp_path / "d"), s, workers=1, progress=False)
    (cut,) = plan(s, str(tmp_path / "d"))[0].cuts
    ds = SequenceDataset(tmp_path / "d", window=1, layers=["cut", "scene_frame"])
    assert [bool(x["cut"][0]) for x in ds] == [t in (0, cut) for t in range(4)]
    assert ds.entries[0]["cuts"] == [cut]
    frames = [int(x["scene_frame"][0]) for x in ds]
    assert frames[cut] - frames[cut - 1] == 1 + s.cut_jump


def test_readme_documents_every_key():
    text = open(os.path.join(REPO, "README.md"), encoding="utf-8").read()
    assert "## Datasets" in text
    section = text.split("## Datasets", 1)[1].split("\n## ", 1)[0]
    rows = {line.split("|")[1].strip().strip("`"): line for line in section.splitlines()
            if line.startswith("| `")}
    for key, spec in sequence_layout(DatasetSettings(frames=3, lowres=2)).items():
        if key.startswith("lowres2_") and f"lowres{{F}}_{key[8:]}" not in rows:
            assert f"`{key[8:]}`" in rows["lowres{F}_<key>"], key  # listed in the generic row
        else:
            row = key.replace("lowres2_", "lowres{F}_")
            assert row in rows, key
            dims = spec["shape"][1:]
            if len(dims) == 3:
                shape = f"(T, {dims[0]}, H, W)"
            elif not dims:
                shape = "(T,)"
            else:
                shape = "(T, " + ", ".join(str(d) for d in dims) + ")"
            assert f"`{shape}`" in rows[row], (key, shape)


def test_restore_malloc_thresholds_only_under_the_dask_setting(monkeypatch):
    from data_gen import malloc_tuning
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    assert malloc_tuning.restore_malloc_thresholds() is False  # nothing to undo: malloc left alone
    code = ("from data_gen import malloc_tuning as d; "
            "print(d.restore_malloc_thresholds(), d.restore_malloc_thresholds())")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, "MALLOC_TRIM_THRESHOLD_": "65536"},
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == (["True", "False"] if sys.platform.startswith("linux") else ["False", "False"])

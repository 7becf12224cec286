"""The sequence file (data_gen.export): round trip, metadata, crash safety, corrupt files."""

from __future__ import annotations

import json
import os

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load, save_file

import data_gen.export as export
from data_gen.export import (
    CAMERA_KEYS,
    IMAGE_KEYS,
    KEYS,
    SequenceFileError,
    StreamingSafetensorsWriter,
    atomic_write_bytes,
    gbuffer_of,
    read_sequence,
    save_atomic,
    sequence_file_name,
    write_sequence,
)
from data_gen.raycast import render_sequence
from data_gen.scenes import get_scene
from tctorch import GBuffer, halton_jitter
from tctorch.core.errors import SettingsError
from tctorch.utils.data import file_sha256

W, H, T = 32, 24, 3


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    path = tmp_path_factory.mktemp("seq") / sequence_file_name("orbit", 1)
    info = write_sequence(path, "orbit", T, W, H, seed=1, progress=False)
    return path, info


def test_round_trip_matches_direct_render(written):
    path, info = written
    tensors, meta = read_sequence(path)
    assert set(tensors) == set(KEYS)
    for k, (c, dtype, _, _) in IMAGE_KEYS.items():
        assert tensors[k].shape == (T, c, H, W) and tensors[k].dtype == dtype, k
    for k, (shape, dtype, _) in CAMERA_KEYS.items():
        assert tensors[k].shape == (T,) + shape and tensors[k].dtype == dtype, k
    # seed 1 with 3 frames is the clip starting at frame 3
    assert info.metadata["start"] == "3" and meta["start"] == "3"
    scene = get_scene("orbit")
    for t, (k, cam, gb) in enumerate(render_sequence(scene, T, W, H, jitter=True, start=3)):
        assert k == 3 + t
        for key in IMAGE_KEYS:
            assert torch.equal(tensors[key][t], getattr(gb, key)[0].to(IMAGE_KEYS[key][1])), key
        assert torch.equal(tensors["view_from_world"][t], cam.view_from_world[0])
        assert torch.equal(tensors["clip_from_world"][t], cam.clip_from_world()[0])
        assert torch.equal(tensors["intrinsics"][t], cam.intrinsics[0])
        assert tensors["jitter"][t].tolist() == list(halton_jitter(k))
        assert tensors["time"][t].item() == scene.time(k)
    # background conventions hold in the file, and nothing is NaN
    bg = ~tensors["hit"]
    assert bool(bg.any()) and bool(tensors["hit"].any())
    assert bool(torch.isinf(tensors["depth"][bg]).all()) and bool((tensors["object_id"][bg] == -1).all())
    for k in ("normal", "position", "albedo", "motion", "motion_forward"):
        assert not bool(torch.isnan(tensors[k]).any()), k
        assert float(tensors[k][bg.expand_as(tensors[k])].abs().max()) == 0.0, k
    assert float(tensors["motion"].abs().max()) > 0  # the orbit camera moves, also at frame 0
    gb = gbuffer_of(tensors, 1)
    assert isinstance(gb, GBuffer) and gb.shape == (1, H, W)


def test_metadata(written):
    path, info = written
    _, meta = read_sequence(path)
    assert meta == info.metadata
    assert meta["format"] == export.FORMAT and meta["format_version"] == str(export.FORMAT_VERSION)
    assert (meta["scene"], meta["seed"], meta["frames"], meta["size"]) == ("orbit", "1", str(T), f"{W}x{H}")
    assert (meta["width"], meta["height"]) == (str(W), str(H))
    scene = get_scene("orbit")
    assert float(meta["fps"]) == scene.fps
    assert json.loads(meta["times"]) == [scene.time(k) for k in range(3, 3 + T)]
    assert meta["jitter"] == "true" and meta["tctorch_version"]
    assert "BACKWARD" in meta["conventions"] and "OpenCV" in meta["conventions"]
    layers = json.loads(meta["layers"])
    assert set(layers) == set(KEYS) and layers["depth"]["background"] == "+inf"
    assert layers["hit"]["dtype"] == "bool" and layers["depth"]["shape"] == [T, 1, H, W]
    assert info.bytes == os.path.getsize(path) and len(info.render_seconds) == T
    assert all(s > 0 for s in info.render_seconds) and info.total_seconds >= sum(info.render_seconds)


def test_no_jitter_and_progress_bar(tmp_path, capsys):
    p = tmp_path / "s.safetensors"
    write_sequence(p, "static", 2, 16, 12, jitter=False, progress=True)
    err = capsys.readouterr().err
    assert "frame" in err and "/2" in err and "render static" in err
    tensors, meta = read_sequence(p)
    assert meta["jitter"] == "false" and float(tensors["jitter"].abs().max()) == 0.0
    # static scene and camera: every frame identical, motion exactly zero
    assert torch.equal(tensors["depth"][0], tensors["depth"][1])
    assert float(tensors["motion"].abs().max()) == 0.0


def test_scene_kwargs_recorded(tmp_path):
    p = tmp_path / "s.safetensors"
    write_sequence(p, "sculpture", 1, 16, 12, progress=False, subdivisions=2)
    _, meta = read_sequence(p)
    assert json.loads(meta["scene_kwargs"]) == {"subdivisions": 2}


def _failing_render(n_ok):
    def fake(scene, frames, width, height, **kw):
        it = render_sequence(scene, frames, width, height, **kw)
        for i, item in enumerate(it):
            if i == n_ok:
                raise RuntimeError("renderer crashed")
            yield item
    return fake


def test_crash_leaves_no_partial_file(tmp_path, monkeypatch):
    p = tmp_path / "s.safetensors"
    monkeypatch.setattr(export, "render_sequence", _failing_render(1))
    with pytest.raises(RuntimeError, match="crashed"):
        write_sequence(p, "orbit", 3, 16, 12, progress=False)
    assert os.listdir(tmp_path) == []
    # an existing file survives a failed rewrite untouched
    monkeypatch.undo()
    write_sequence(p, "orbit", 2, 16, 12, progress=False)
    before = p.read_bytes()
    monkeypatch.setattr(export, "render_sequence", _failing_render(1))
    with pytest.raises(RuntimeError):
        write_sequence(p, "orbit", 3, 16, 12, progress=False)
    assert p.read_bytes() == before and os.listdir(tmp_path) == [p.name]


def test_failure_while_saving_removes_temp_file(tmp_path, monkeypatch):
    p = tmp_path / "s.safetensors"
    real_write_all = StreamingSafetensorsWriter.write_all
    calls = []

    def one_key_then_fail(self, key, tensor):
        if calls:
            raise OSError("disk full")
        calls.append(key)
        real_write_all(self, key, tensor)

    monkeypatch.setattr(StreamingSafetensorsWriter, "write_all", one_key_then_fail)
    with pytest.raises(OSError, match="disk full"):
        write_sequence(p, "static", 1, 16, 12, progress=False)
    assert calls and os.listdir(tmp_path) == []


# ------------------------------------------------------------------------------- the writer
# every dtype the sequence and dataset files use, stacked keys of 3 frames and one unstacked key
MIXED_LAYOUT = {"a": (torch.float32, (3, 2, 4, 5)), "m": (torch.float64, (3, 4, 4)),
                "h": (torch.bool, (3, 1, 4, 5)), "x": (torch.float16, (3, 2, 4, 5)),
                "i": (torch.int32, (3, 1, 4, 5)), "c": (torch.bool, (3,)), "s": (torch.float64, ())}


def _mixed_data(seed=0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: (torch.rand(s, generator=g) > 0.5 if d == torch.bool else
                (torch.randint(-5, 5, s, generator=g) if d == torch.int32 else torch.randn(s, generator=g)).to(d))
            for k, (d, s) in MIXED_LAYOUT.items()}


def test_streaming_writer_round_trip(tmp_path):
    layout, data = MIXED_LAYOUT, _mixed_data()
    path = str(tmp_path / "x.safetensors")
    w = StreamingSafetensorsWriter(path, layout, {"k": "v"})
    for t in (2, 0, 1):  # any frame order
        for k in ("a", "m", "h", "x", "i"):
            w.write(k, t, data[k][t])
    w.write_all("c", data["c"])
    w.write_all("s", data["s"])
    assert not os.path.exists(path)  # only the temporary exists before commit
    digest, size = w.commit()
    assert os.path.getsize(path) == size and not os.path.exists(w.tmp)
    with safe_open(path, framework="pt") as f:
        assert f.metadata() == {"k": "v"}
        for k in layout:
            assert torch.equal(f.get_tensor(k), data[k]), k
    # incomplete file: commit refuses and removes the temporary
    w = StreamingSafetensorsWriter(str(tmp_path / "y.safetensors"), layout)
    w.write("a", 0, data["a"][0])
    with pytest.raises(RuntimeError, match="never written"):
        w.commit()
    assert not os.path.exists(w.tmp) and not os.path.exists(tmp_path / "y.safetensors")
    w = StreamingSafetensorsWriter(str(tmp_path / "z.safetensors"), layout)
    with pytest.raises(ValueError, match="frame shape"):
        w.write("a", 0, data["a"])
    with pytest.raises(TypeError, match="expected torch.float32"):
        w.write("a", 0, data["a"][0].double())
    w.abort()


def test_save_atomic_and_streaming_writer_write_the_same_bytes(tmp_path):
    """The two public entry points are one writer: equal tensors + metadata give equal files."""
    data = _mixed_data(1)
    meta = {"format": "test", "b": "2", "a": "1"}
    whole = tmp_path / "whole.safetensors"
    save_atomic(data, whole, meta)
    # frame by frame, keys and metadata in another order, a non-contiguous source
    streamed = tmp_path / "streamed.safetensors"
    w = StreamingSafetensorsWriter(str(streamed), {k: MIXED_LAYOUT[k] for k in reversed(MIXED_LAYOUT)},
                                   dict(reversed(list(meta.items()))))
    for t in (1, 2, 0):
        for k in ("x", "i", "h", "m"):
            w.write(k, t, data[k][t])
        w.write("a", t, data["a"][t].transpose(-1, -2).contiguous().transpose(-1, -2))
    w.write_all("c", data["c"])
    w.write_all("s", data["s"])
    digest, size = w.commit()
    raw = whole.read_bytes()
    assert raw == streamed.read_bytes() and size == len(raw)
    assert digest == file_sha256(whole)
    # and it is what safetensors itself reads: the same tensors and metadata
    back = load(raw)
    assert set(back) == set(data) and all(torch.equal(back[k], data[k]) for k in data)
    with safe_open(str(whole), framework="pt") as f:
        assert f.metadata() == meta
    assert sorted(os.listdir(tmp_path)) == ["streamed.safetensors", "whole.safetensors"]  # no temporaries


def test_sequence_file_is_save_atomic_of_its_content(written, tmp_path):
    """write_sequence writes through save_atomic: its file re-saved from what it holds is identical."""
    path, _ = written
    tensors, meta = read_sequence(path)
    again = tmp_path / "again.safetensors"
    save_atomic(tensors, again, meta)
    assert again.read_bytes() == open(path, "rb").read()


def test_save_atomic_keeps_the_old_file_on_failure(tmp_path):
    p = tmp_path / "f.safetensors"
    save_atomic({"x": torch.arange(4.0)}, p, {"v": "1"})
    before = p.read_bytes()
    with pytest.raises(TypeError, match="str"):
        save_atomic({"x": torch.zeros(2)}, p, {"v": 2})
    with pytest.raises(TypeError, match="cannot be written"):
        save_atomic({"x": torch.zeros(2, dtype=torch.complex64)}, p, {"v": "2"})
    assert p.read_bytes() == before and os.listdir(tmp_path) == [p.name]


def test_atomic_write_bytes(tmp_path):
    p = tmp_path / "m.json"
    atomic_write_bytes(str(p), b"one")
    atomic_write_bytes(str(p), b"two")
    assert p.read_bytes() == b"two" and os.listdir(tmp_path) == [p.name]
    with pytest.raises(TypeError):
        atomic_write_bytes(str(p), "not bytes")
    assert p.read_bytes() == b"two" and os.listdir(tmp_path) == [p.name]


def test_truncated_and_corrupt_files(written, tmp_path):
    path, _ = written
    data = open(path, "rb").read()
    for name, blob in (("truncated", data[: len(data) // 2]), ("header_cut", data[:40]),
                       ("garbage", b"\x00" * 64), ("empty", b""), ("text", b"hello world, not a tensor file")):
        bad = tmp_path / f"{name}.safetensors"
        bad.write_bytes(blob)
        with pytest.raises(SequenceFileError, match="truncated or corrupt"):
            read_sequence(bad)
    with pytest.raises(SequenceFileError, match="no such"):
        read_sequence(tmp_path / "missing.safetensors")


def test_foreign_and_inconsistent_files(written, tmp_path):
    path, _ = written
    tensors, meta = read_sequence(path)
    other = tmp_path / "other.safetensors"
    save_file({"x": torch.zeros(2)}, other)
    with pytest.raises(SequenceFileError, match="not a tctorch sequence"):
        read_sequence(other)
    save_file(tensors, other, metadata=dict(meta, format_version="99"))
    with pytest.raises(SequenceFileError, match="version"):
        read_sequence(other)
    save_file({k: v for k, v in tensors.items() if k != "motion"}, other, metadata=meta)
    with pytest.raises(SequenceFileError, match="missing keys"):
        read_sequence(other)
    save_file(dict(tensors, depth=tensors["depth"].double()), other, metadata=meta)
    with pytest.raises(SequenceFileError, match="'depth'"):
        read_sequence(other)
    save_file(tensors, other, metadata=dict(meta, frames="7"))
    with pytest.raises(SequenceFileError, match="expected"):
        read_sequence(other)


@pytest.mark.parametrize("kw, err", [
    (dict(frames=0), "frames"), (dict(width=-4), "width"), (dict(height=2.5), "height"),
    (dict(seed=-1), "seed"), (dict(scene_name="nope"), "unknown scene"),
    (dict(subdivisions=3), "unknown option"),
])
def test_bad_arguments(tmp_path, kw, err):
    args = dict(path=tmp_path / "s.safetensors", scene_name="orbit", frames=1, width=8, height=8, progress=False)
    args.update(kw)
    with pytest.raises(SettingsError, match=err):
        write_sequence(**args)
    assert os.listdir(tmp_path) == []


def test_missing_folder(tmp_path):
    with pytest.raises(SettingsError, match="does not exist"):
        write_sequence(tmp_path / "no" / "s.safetensors", "orbit", 1, 8, 8, progress=False)
    assert not (tmp_path / "no").exists()

"""tctorch.utils.data: SequenceDataset over a hand-made dataset (safetensors + manifest, no data_gen)."""

from __future__ import annotations

import hashlib
import json
import os
import pickle

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from tctorch.core.errors import SettingsError
from tctorch.utils.data import (
    MANIFEST_FORMAT,
    MANIFEST_NAME,
    MANIFEST_VERSION,
    SEQUENCE_FORMAT_VERSION,
    DatasetError,
    SequenceDataset,
    load_manifest,
    segments,
    verify_dataset,
    window_starts,
)

H, W = 6, 8


def _sequence(t: int, cuts: list[int], seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    cut = torch.zeros(t, dtype=torch.bool)
    cut[0] = True
    cut[cuts] = True
    frame = torch.arange(t, dtype=torch.float32)[:, None, None, None]
    return {
        "noisy": torch.rand(t, 3, H, W, generator=g).to(torch.float16),
        "depth": frame + torch.rand(t, 1, H, W, generator=g),  # frame index in the integer part
        "hit": torch.rand(t, 1, H, W, generator=g) > 0.3,
        "object_id": torch.randint(-1, 4, (t, 1, H, W), generator=g, dtype=torch.int32),
        "jitter": torch.rand(t, 2, generator=g, dtype=torch.float64) - 0.5,
        "view_from_world": torch.eye(4, dtype=torch.float64).repeat(t, 1, 1),
        "cut": cut,
        "light": torch.ones(3, dtype=torch.float64),  # not per-frame: never returned
    }


def _write_dataset(root, specs) -> dict[str, dict[str, torch.Tensor]]:
    """specs: list of (frames, cuts); returns {file: tensors}."""
    os.makedirs(root, exist_ok=True)
    entries, data = [], {}
    for i, (t, cuts) in enumerate(specs):
        name = f"seq_{i:04d}.safetensors"
        tensors = _sequence(t, cuts, seed=i)
        path = os.path.join(root, name)
        save_file(tensors, path, metadata={"scene": "test"})
        with safe_open(path, framework="pt") as f:
            keys = {k: {"dtype": f.get_slice(k).get_dtype(), "shape": list(f.get_slice(k).get_shape())}
                    for k in f.keys()}
        raw = open(path, "rb").read()
        entries.append({"file": name, "frames": t, "cuts": cuts, "bytes": len(raw),
                        "sha256": hashlib.sha256(raw).hexdigest(), "keys": keys,
                        "format_version": SEQUENCE_FORMAT_VERSION})
        data[name] = tensors
    manifest = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "sequences": entries}
    with open(os.path.join(root, MANIFEST_NAME), "w") as f:
        json.dump(manifest, f)
    return data


@pytest.fixture()
def dataset(tmp_path):
    root = tmp_path / "ds"
    data = _write_dataset(root, [(6, []), (7, [3])])
    return root, data


def test_segments_and_window_starts_match_brute_force():
    for frames in range(1, 9):
        for cuts in ([], [1], [3], [2, 5], [4, 4, 7]):
            for k in range(1, 5):
                for stride in (1, 2, 3):
                    got = window_starts(frames, cuts, k, stride)
                    want = []
                    for a, b in segments(frames, cuts):
                        t = a
                        while t + k <= b:
                            want.append(t)
                            t += stride
                    assert got == want
                    # brute-force property: a window contains a cut frame only at its start
                    for t in got:
                        assert all(c <= t or c >= t + k for c in cuts)
    assert segments(5, [0, 5, 9]) == [(0, 5)]


def test_windows_shapes_and_values(dataset):
    root, data = dataset
    ds = SequenceDataset(root, window=3, layers=["noisy", "depth", "hit", "object_id", "jitter",
                                                 "view_from_world", "cut"])
    # seq 0: 6 frames -> starts 0..3 (4); seq 1: segments [0,3) [3,7) -> 1 + 2 = 3
    assert len(ds) == 7
    for i in range(len(ds)):
        item = ds[i]
        s, t0 = int(item["sequence"]), int(item["start"])
        ref = data[f"seq_{s:04d}.safetensors"]
        assert item["noisy"].shape == (3, 3, H, W) and item["noisy"].dtype == torch.float32
        assert item["depth"].shape == (3, 1, H, W)
        assert item["hit"].dtype == torch.bool and item["object_id"].dtype == torch.int32
        assert item["jitter"].shape == (3, 2) and item["jitter"].dtype == torch.float64
        assert item["view_from_world"].shape == (3, 4, 4)
        assert torch.equal(item["noisy"], ref["noisy"][t0:t0 + 3].float())
        for k in ("depth", "hit", "object_id", "jitter", "cut"):
            assert torch.equal(item[k], ref[k][t0:t0 + 3])
        assert not item["cut"][1:].any()
    assert ds[-1]["start"] == ds[len(ds) - 1]["start"]
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_dtype_none_keeps_storage_and_default_layers(dataset):
    root, _ = dataset
    ds = SequenceDataset(root, window=2, dtype=None)
    assert set(ds.layers) == {"noisy", "depth", "hit", "object_id", "jitter", "view_from_world", "cut"}
    assert ds[0]["noisy"].dtype == torch.float16
    assert ds.metadata(0)["scene"] == "test"


def test_stride_and_subset(dataset):
    root, _ = dataset
    ds = SequenceDataset(root, window=2, layers=["depth"], stride=2, sequences=[1])
    # seq 1: segments [0,3) -> start 0; [3,7) -> 3, 5
    assert [(int(x["sequence"]), int(x["start"])) for x in ds] == [(1, 0), (1, 3), (1, 5)]
    for x in ds:  # the integer part of depth is the frame index
        assert x["depth"][:, 0, 0, 0].floor().tolist() == [int(x["start"]), int(x["start"]) + 1]


def test_dataloader_two_workers_every_window_once(dataset):
    root, _ = dataset
    ds = SequenceDataset(root, window=2, layers=["noisy", "cut"])
    ds[0]  # open a handle in the parent: workers must not reuse it
    seen = []
    loader = torch.utils.data.DataLoader(ds, batch_size=2, shuffle=True, num_workers=2,
                                         generator=torch.Generator().manual_seed(0))
    for batch in loader:
        assert batch["noisy"].shape[1:] == (2, 3, H, W)
        assert not batch["cut"][:, 1:].any()
        seen += list(zip(batch["sequence"].tolist(), batch["start"].tolist()))
    want = [(w.sequence, w.start) for w in ds.windows]
    assert sorted(seen) == sorted(want) and len(set(seen)) == len(want)


def test_pickle_drops_handles(dataset):
    root, _ = dataset
    ds = SequenceDataset(root, window=2, layers=["depth"])
    a = ds[1]["depth"]
    assert ds._handles
    ds2 = pickle.loads(pickle.dumps(ds))
    assert ds2._handles == {}
    assert torch.equal(ds2[1]["depth"], a)


def test_bad_settings(dataset):
    root, _ = dataset
    for kw in (dict(window=0), dict(window=2.0), dict(window=2, stride=0),
               dict(window=2, layers=["nope"]), dict(window=2, layers=["light"]),
               dict(window=2, layers=[]), dict(window=2, dtype=torch.int32),
               dict(window=2, sequences=[5])):
        with pytest.raises(SettingsError):
            SequenceDataset(root, **kw)


def test_missing_and_invalid_manifest(tmp_path, dataset):
    with pytest.raises(DatasetError, match="no manifest.json"):
        SequenceDataset(tmp_path / "nothing", window=2)
    root, _ = dataset
    (root / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_manifest(root)
    (root / MANIFEST_NAME).write_text(json.dumps({"format": "other"}))
    with pytest.raises(DatasetError, match="format"):
        load_manifest(root)


def test_truncated_file(dataset):
    root, _ = dataset
    p = root / "seq_0001.safetensors"
    raw = p.read_bytes()
    p.write_bytes(raw[:-100])
    with pytest.raises(DatasetError, match="seq_0001.safetensors: truncated"):
        SequenceDataset(root, window=2)
    os.remove(p)
    with pytest.raises(DatasetError, match="missing"):
        SequenceDataset(root, window=2)


def test_corrupt_file_detected_by_checksum(dataset):
    root, _ = dataset
    p = root / "seq_0000.safetensors"
    raw = bytearray(p.read_bytes())
    raw[-10] ^= 0xFF  # same size, one flipped byte in the data
    p.write_bytes(bytes(raw))
    SequenceDataset(root, window=2)  # sizes match: only the checksum can tell
    with pytest.raises(DatasetError, match="seq_0000.safetensors: corrupt: sha256"):
        SequenceDataset(root, window=2, verify=True)
    with pytest.raises(DatasetError, match="corrupt"):
        verify_dataset(root)


def test_corrupt_header_clear_error(dataset):
    root, _ = dataset
    p = root / "seq_0000.safetensors"
    raw = bytearray(p.read_bytes())
    raw[8:20] = b"X" * 12  # garbage in the JSON header, same size
    p.write_bytes(bytes(raw))
    ds = SequenceDataset(root, window=2, layers=["depth"])
    with pytest.raises(DatasetError, match="seq_0000.safetensors: not a readable safetensors file"):
        ds[0]


def test_header_disagrees_with_manifest(dataset):
    root, _ = dataset
    m = json.loads((root / MANIFEST_NAME).read_text())
    m["sequences"][0]["keys"]["depth"]["dtype"] = "F64"
    (root / MANIFEST_NAME).write_text(json.dumps(m))
    ds = SequenceDataset(root, window=2, layers=["depth"])
    with pytest.raises(DatasetError, match="manifest says F64"):
        ds[0]

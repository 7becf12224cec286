"""The command line (data_gen.cli) and the demo report (data_gen.report), at tiny sizes."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from data_gen import report
from data_gen.cli import main, parse_size
from data_gen.export import read_sequence

TINY = ["--size", "32x24", "--frames", "3", "--quiet"]


def test_render_writes_named_file_and_summary(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["render", "--scene", "cornell", "--out", str(out), "--seed", "2", "--no-jitter", *TINY]) == 0
    path = out / "cornell_seed2.safetensors"
    assert os.listdir(out) == [path.name]
    tensors, meta = read_sequence(path)
    assert tensors["depth"].shape == (3, 1, 24, 32)
    assert (meta["scene"], meta["seed"], meta["start"], meta["jitter"]) == ("cornell", "2", "6", "false")
    text = capsys.readouterr().out
    assert str(path) in text and "3 frames of 32x24" in text and "hit fraction" in text


def test_render_scene_args(tmp_path):
    assert main(["render", "--scene", "sculpture", "--scene-arg", "subdivisions=2", "--out", str(tmp_path),
                 "--size", "16x12", "--frames", "1", "--quiet"]) == 0
    _, meta = read_sequence(tmp_path / "sculpture_seed0.safetensors")
    assert meta["scene_kwargs"] == '{"subdivisions": 2}'


def test_demo_writes_sheet_report_and_sequence(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), *TINY, "--ao-rays", "4", "--area-samples", "4"])
    assert rc == 0
    assert {"contact_sheet.png", "orbit_seed0.safetensors", "report.md"} <= set(os.listdir(out))  # + sections' images
    sheet = np.asarray(Image.open(out / "contact_sheet.png"))
    assert sheet.ndim == 3 and sheet.shape[0] > 100 and sheet.shape[1] > 300
    assert sheet[..., :3].std() > 10  # not a blank image
    md = (out / "report.md").read_text()
    for title in ("## Sequence", "## Contact sheet", "## Ground truth"):
        assert title in md
    assert md.index("## Sequence") < md.index("## Contact sheet") < md.index("## Ground truth")
    assert "32x24" in md and "hit fraction" in md and "|motion|" in md and "MB" in md
    assert "ambient occlusion" in md and "area-light shadow" in md and "failed" not in md
    assert "demo finished" in capsys.readouterr().out


def test_report_registry_extension_and_failure(tmp_path):
    def extra(ctx):
        gt = ctx.ground_truth()["ao"]
        assert gt.shape == (1, 1, ctx.height, ctx.width)
        return report.SectionOutput(f"custom section, frame {ctx.frame}",
                                    images={"extra.png": np.zeros((4, 5, 3))})

    def broken(ctx):
        raise RuntimeError("technique exploded")

    before = list(report.SECTIONS)
    report.SECTIONS[:] = [s for s in before if s.order <= 30]  # the registry is under test, not the techniques
    try:
        report.register_section("Extra", order=40)(extra)
        report.register_section("Broken", order=50)(broken)
        out = tmp_path / "d"
        rc = main(["demo", "--out", str(out), *TINY, "--ao-rays", "4", "--area-samples", "4"])
        assert rc == 1
        md = (out / "report.md").read_text()
        assert "## Extra" in md and "custom section, frame 1" in md and "![extra.png](extra.png)" in md
        assert "## Broken" in md and "technique exploded" in md
        assert np.asarray(Image.open(out / "extra.png")).shape == (4, 5, 3)
    finally:
        report.SECTIONS[:] = before


def test_info(tmp_path, capsys):
    main(["render", "--scene", "static", "--out", str(tmp_path), "--size", "8x6", "--frames", "1", "--quiet"])
    capsys.readouterr()
    assert main(["info", str(tmp_path / "static_seed0.safetensors")]) == 0
    text = capsys.readouterr().out
    assert "motion_forward" in text and "(1, 2, 6, 8)" in text and "format: tctorch-sequence" in text
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x01\x02")
    assert main(["info", str(bad)]) == 2
    assert "truncated or corrupt" in capsys.readouterr().err


@pytest.mark.parametrize("argv, needle", [
    (["render", "--size", "0x5"], "positive"),
    (["render", "--size", "abc"], "WIDTHxHEIGHT"),
    (["render", "--size", "3x4x5"], "WIDTHxHEIGHT"),
    (["render", "--scene", "nope"], "invalid choice"),
    (["render", "--frames", "0"], ">= 1"),
    (["demo", "--area-samples", "x"], "integer"),
    (["demo", "--area-samples", "5"], "perfect square"),
    (["demo", "--ao-distance", "-1"], "> 0"),
    (["render", "--scene-arg", "novalue"], "KEY=VALUE"),
    (["bogus"], "invalid choice"),
])
def test_bad_input_exits_2(tmp_path, capsys, argv, needle):
    with pytest.raises(SystemExit) as e:
        main(argv + ["--out", str(tmp_path / "x")] if argv[0] != "bogus" else argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_library_settings_errors_exit_2(tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(["render", "--scene", "orbit", "--scene-arg", "bogus=1", "--out", str(out), *TINY])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown option" in err and "Traceback" not in err
    assert not out.exists()


def test_unwritable_out_exits_2_with_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    rc = main(["render", "--scene", "orbit", "--out", str(blocker / "sub"), *TINY])
    err = capsys.readouterr().err
    assert rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert err.startswith("tcgen render: error: cannot write or read") and "sub" in err


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "render" in capsys.readouterr().err


def test_parse_size():
    assert parse_size("320x240") == (320, 240) and parse_size("8X6") == (8, 6)


def test_console_script_help():
    exe = os.path.join(os.path.dirname(sys.executable), "tcgen")
    cmd = [exe, "--help"] if os.path.exists(exe) else [sys.executable, "-m", "data_gen.cli", "--help"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    for sub in ("render", "demo", "info"):
        assert sub in r.stdout

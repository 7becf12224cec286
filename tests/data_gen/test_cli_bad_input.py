"""Every ``tcgen`` command's bad input ends with one clear error line and exit code 2, no traceback:
sizes, counts, scene names and scene arguments, paths that cannot be written or read, a full disk
(``/dev/full`` behind the export's temporary file), a size too large for the memory."""

from __future__ import annotations

import builtins

import pytest

import data_gen.export as export
from data_gen.cli import main

TINY = ["--size", "16x8", "--frames", "2", "--quiet"]
DATASET_TINY = ["--size", "16x8", "--frames", "2", "--sequences", "1", "--scenes", "orbit", "--workers", "1",
                "--reference-samples", "4", "--retries", "0", "--quiet"]


def _run(argv, capsys):
    """``(exit code, stderr lines)`` of ``tcgen argv`` (argparse's SystemExit included)."""
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, [line for line in err.splitlines() if line.strip()]


def _check(rc, lines, needle, one_line=True):
    assert rc == 2, lines
    assert lines and lines[-1].startswith("tcgen") and "error:" in lines[-1], lines
    assert needle in lines[-1], lines
    if one_line:  # library and OS errors: nothing but the error line (argparse adds its usage above)
        assert len(lines) == 1, lines


@pytest.mark.parametrize("command", ["render", "demo", "dataset"])
@pytest.mark.parametrize("args, needle", [
    (["--size", "0x5"], "positive"),
    (["--size", "12"], "WIDTHxHEIGHT"),
    (["--size=-3x4"], "positive"),
    (["--frames=-1"], ">= 1"),
    (["--frames", "two"], "integer"),
    (["--seed=-2"], ">= 0"),
    (["--threads", "0"], ">= 1"),
])
def test_argument_errors_exit_2(tmp_path, capsys, command, args, needle):
    rc, lines = _run([command, "--out", str(tmp_path / "o"), *args], capsys)
    _check(rc, lines, needle, one_line=False)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv, needle", [
    (["render", "--scene", "nope"], "invalid choice"),
    (["demo", "--scene", "nope"], "invalid choice"),
    (["demo", "--ao-rays", "0"], ">= 1"),
    (["demo", "--area-samples", "15"], "perfect square"),
    (["dataset", "--reference-samples", "0"], ">= 1"),
    (["dataset", "--ao-distance", "0"], "> 0"),
    (["dataset", "--cut-at", "a,b"], "frame numbers"),
    (["render", "--scene-arg", "=3"], "KEY=VALUE"),
])
def test_option_errors_exit_2(tmp_path, capsys, argv, needle):
    rc, lines = _run([*argv, "--out", str(tmp_path / "o")], capsys)
    _check(rc, lines, needle, one_line=False)


@pytest.mark.parametrize("argv, needle", [
    (["render", "--scene-arg", "nosuch=3", *TINY], "unknown option"),
    (["render", "--scene", "sculpture", "--scene-arg", "subdivisions=abc", *TINY], "subdivisions"),
    (["demo", "--scene", "sculpture", "--scene-arg", "subdivisions=-3", *TINY], "subdivisions"),
    (["dataset", *DATASET_TINY, "--scenes", "nope"], "unknown scene"),
    (["dataset", *DATASET_TINY, "--scenes", ","], "scenes"),
    (["dataset", *DATASET_TINY, "--cut-probability", "2"], "cut_probability"),
    (["dataset", *DATASET_TINY, "--alpha", "2"], "alpha"),
    (["dataset", *DATASET_TINY, "--ambient", "nan"], "ambient"),
    (["dataset", *DATASET_TINY, "--cut-at=-3"], "cut_at"),
    (["render", "--scene-arg", "radius=abc", *TINY], "orbit radius"),
    (["render", "--scene-arg", "radius=-1", *TINY], "orbit radius"),
    (["render", "--scene-arg", "speed=inf", *TINY], "orbit speed"),
    (["render", "--scene-arg", "speed=[1]", *TINY], "orbit speed"),
    (["render", "--scene", "sculpture", "--scene-arg", "speed=abc", "--scene-arg", "subdivisions=1", *TINY],
     "sculpture speed"),
    (["render", "--scene", "lod_field", "--scene-arg", "near=abc", *TINY], "lod_field near"),
    (["render", "--scene", "lod_field", "--scene-arg", "near=5", "--scene-arg", "far=3", *TINY], "lod_field far"),
    (["dataset", *DATASET_TINY, "--scheduler", "nonsense"], "scheduler"),
])
def test_settings_errors_exit_2_with_one_line(tmp_path, capsys, argv, needle):
    rc, lines = _run([*argv, "--out", str(tmp_path / "o")], capsys)
    _check(rc, lines, needle)


@pytest.mark.parametrize("command", ["render", "demo", "dataset"])
def test_out_under_a_file_exits_2_with_one_line(tmp_path, capsys, command):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    extra = DATASET_TINY if command == "dataset" else TINY
    rc, lines = _run([command, "--out", str(blocker / "sub"), *extra], capsys)
    _check(rc, lines, "cannot write or read")


@pytest.mark.parametrize("name, content", [("missing.safetensors", None), ("bad.safetensors", b"not a file"),
                                           ("folder", "dir")])
def test_info_bad_paths_exit_2_with_one_line(tmp_path, capsys, name, content):
    path = tmp_path / name
    if content == "dir":
        path.mkdir()
    elif content is not None:
        path.write_bytes(content)
    rc, lines = _run(["info", str(path)], capsys)
    _check(rc, lines, str(path))


@pytest.mark.parametrize("command", ["render", "dataset"])
def test_full_disk_exits_2_with_one_line_and_leaves_no_file(tmp_path, capsys, monkeypatch, command):
    """The export's temporary file opened on /dev/full: every write fails with ENOSPC, as on a full disk."""
    real = builtins.open

    def full(path, mode="r", *a, **k):
        if export.TEMP_INFIX in str(path) and "w" in mode:
            return real("/dev/full", mode, *a, **k)
        return real(path, mode, *a, **k)

    monkeypatch.setattr(export, "open", full, raising=False)
    out = tmp_path / "o"
    rc, lines = _run([command, "--out", str(out), *(DATASET_TINY if command == "dataset" else TINY)], capsys)
    _check(rc, lines, "No space left on device")
    assert not any(p.is_file() and p.suffix == ".safetensors" for p in out.rglob("*"))
    assert not any(export.TEMP_INFIX in p.name for p in out.rglob("*"))


def test_size_too_large_for_the_memory_exits_2_with_one_line(tmp_path, capsys):
    rc, lines = _run(["render", "--out", str(tmp_path / "o"), "--size", "1000000x1000000", "--frames", "1",
                      "--quiet"], capsys)
    _check(rc, lines, "out of memory")


def test_no_or_unknown_command_exits_2(capsys):
    rc, lines = _run([], capsys)
    _check(rc, lines, "a command is required", one_line=False)
    rc, lines = _run(["bogus"], capsys)
    _check(rc, lines, "invalid choice", one_line=False)

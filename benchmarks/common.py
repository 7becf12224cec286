"""Shared benchmark helpers: timing with warm-up and repeats, machine facts, result files.

Every benchmark writes ``benchmarks/results/<name>.json`` (and a PNG beside it); timings are
medians over repeats, and ratios are only quoted between numbers measured in the same run. A
benchmark that cannot run here (a missing tool or git revision) calls :func:`skip`, which
``benchmarks.run_all`` reports as skipped with its reason.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import torch

RESULTS = Path(__file__).resolve().parent / "results"
SKIPPED = "SKIPPED:"  # first word of the one line a benchmark prints when it cannot run here


def skip(reason: str) -> NoReturn:
    """Print ``SKIPPED: <reason>`` (one line, on stdout) and exit with status 0, writing no result.

    For a benchmark that cannot run in this checkout or on this machine by no fault of the code
    (e.g. the git revision it compares against is absent); ``benchmarks.run_all`` shows the reason.
    """
    print(f"{SKIPPED} {' '.join(reason.split())}", flush=True)
    raise SystemExit(0)


def time_fn(fn: Callable[[], object], warmup: int = 1, repeats: int = 5) -> dict:
    """Run ``fn`` ``warmup`` times untimed, then ``repeats`` times timed.

    Returns ``dict(median_s=..., min_s=..., all_s=[...], cpu_median_s=..., all_cpu_s=[...])``:
    wall-clock seconds, and the process CPU seconds (all threads) of each call, which is the
    fairer measure of work on a machine shared with other jobs.

    >>> r = time_fn(lambda: sum(range(100)), warmup=0, repeats=3)
    >>> sorted(r)
    ['all_cpu_s', 'all_s', 'cpu_median_s', 'median_s', 'min_s']
    """
    if repeats < 1:
        raise ValueError(f"time_fn: repeats must be >= 1, got {repeats}")
    for _ in range(max(0, warmup)):
        fn()
    times, cpu = [], []
    for _ in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"median_s": statistics.median(times), "min_s": min(times), "all_s": times,
            "cpu_median_s": statistics.median(cpu), "all_cpu_s": cpu}


def time_interleaved(fns: dict, rounds: int = 5, warmup: int = 1) -> dict:
    """Time several callables round by round (each round runs every one once, in order), so
    that changing machine load hits all of them alike; ``fns`` maps names to callables.

    Returns ``{name: dict(median_s, all_s, cpu_median_s, all_cpu_s)}`` like :func:`time_fn`.
    Ratios between two names are best taken per round (:func:`median_ratio`).

    >>> r = time_interleaved({"a": lambda: None, "b": lambda: None}, rounds=2, warmup=0)
    >>> sorted(r["a"])
    ['all_cpu_s', 'all_s', 'cpu_median_s', 'median_s']
    """
    if rounds < 1:
        raise ValueError(f"time_interleaved: rounds must be >= 1, got {rounds}")
    for _ in range(max(0, warmup)):
        for f in fns.values():
            f()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(rounds):
        for k, f in fns.items():
            c0 = time.process_time()
            t0 = time.perf_counter()
            f()
            wall[k].append(time.perf_counter() - t0)
            cpu[k].append(time.process_time() - c0)
    return {k: {"median_s": statistics.median(wall[k]), "all_s": wall[k],
                "cpu_median_s": statistics.median(cpu[k]), "all_cpu_s": cpu[k]} for k in fns}


def median_ratio(times: dict, num: str, den: str, key: str = "all_cpu_s") -> float:
    """Median over rounds of ``times[num] / times[den]`` (from :func:`time_interleaved`)."""
    return statistics.median(a / b for a, b in zip(times[num][key], times[den][key]) if b > 0)


ISA_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl")  # the flags the kernels' variants need


def cpu_facts() -> dict:
    """CPU model and the SIMD flags that matter for the kernels (from /proc/cpuinfo where it exists)."""
    model, flags = None, []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and model is None:
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                have = set(line.split(":", 1)[1].split())
                flags = [f for f in ISA_FLAGS if f in have]
    except OSError:
        pass
    return {"model": model, "isa_flags": flags}


def machine_info() -> dict:
    """Facts that make timings comparable: CPU model, ISA flags and the kernels' variant, torch threads
    and version, CPU count, load, platform."""
    from tctorch.core import native

    try:
        load = os.getloadavg()
    except OSError:
        load = None
    cpu = cpu_facts()
    return {
        "cpu_model": cpu["model"],
        "isa_flags": cpu["isa_flags"],
        "kernel_isa": native.isa(),
        "torch_threads": torch.get_num_threads(),
        "torch_version": torch.__version__,
        "cpu_count": os.cpu_count(),
        "load_average": load,
        "platform": platform.platform(),
        "python": platform.python_version(),
    }


def write_result(name: str, result: dict) -> Path:
    """Write ``result`` (plus ``machine_info()`` under ``"machine"``) to ``results/<name>.json``."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    payload = dict(result)
    payload.setdefault("machine", machine_info())
    path.write_text(json.dumps(payload, indent=2, default=float))
    return path


def figure_path(name: str) -> Path:
    """``results/<name>.png`` (the directory is created)."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    return RESULTS / f"{name}.png"

"""Every benchmark's ``--quick`` mode, one after another, and one table of the outcomes.

Run:  .venv/bin/python -m benchmarks.run_all [--only NAME,...] [--timeout SECONDS] [--list]
(``make bench``).

The benchmarks are the modules ``benchmarks/*.py`` that run as a script (they have an
``if __name__ == "__main__":`` block); helpers such as ``common.py`` have none and are left out,
so a new benchmark is picked up without a change here. Each runs as
``python -m benchmarks.<name> --quick`` in its own process (its own process group, killed
whole at the timeout, so no worker outlives it), one at a time: the timings of two benchmarks
running side by side would mean nothing. Its output goes to ``benchmarks/results/logs/<name>.log``
(gitignored).

The table has one row per benchmark: its status (``ok``, ``failed (exit N)``, ``timeout``,
``skipped: <reason>`` when the benchmark printed a ``SKIPPED:`` line, see
:func:`benchmarks.common.skip`, or when it has no ``--quick`` mode), its wall-clock seconds,
and the JSON result files it wrote (``benchmarks/results/<name>_quick.json`` and the like:
every result file whose modification time changed during the run). The exit status is 1 when
any benchmark failed or timed out, else 0.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from benchmarks.common import RESULTS, SKIPPED

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
LOGS = RESULTS / "logs"
DEFAULT_TIMEOUT_S = 600  # per benchmark: a quick mode takes about a minute, several on a loaded machine


@dataclass
class Outcome:
    """One benchmark's row of the table."""

    name: str
    status: str
    seconds: float = 0.0
    results: list[str] = field(default_factory=list)
    log: str = ""


def discover() -> list[str]:
    """Names of the benchmark modules in ``benchmarks/`` (sorted), i.e. those that run as a script."""
    names = []
    for path in sorted(HERE.glob("*.py")):
        if path.stem in ("__init__", Path(__file__).stem):
            continue
        text = path.read_text()
        if 'if __name__ == "__main__":' in text or "if __name__ == '__main__':" in text:
            names.append(path.stem)
    return names


def has_quick_mode(name: str) -> bool:
    """Whether ``benchmarks/<name>.py`` defines a ``--quick`` option."""
    return '"--quick"' in (HERE / f"{name}.py").read_text()


def _result_stamps() -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in RESULTS.glob("*.json")} if RESULTS.is_dir() else {}


def _skip_reason(output: str) -> str | None:
    lines = [ln for ln in output.splitlines() if ln.startswith(SKIPPED)]
    return lines[-1][len(SKIPPED):].strip() if lines else None


def run_one(name: str, timeout_s: float) -> Outcome:
    """Run ``python -m benchmarks.<name> --quick`` with a timeout; its row of the table."""
    if not has_quick_mode(name):
        return Outcome(name, "skipped: no --quick mode")
    LOGS.mkdir(parents=True, exist_ok=True)
    log = LOGS / f"{name}.log"
    before = _result_stamps()
    cmd = [sys.executable, "-m", f"benchmarks.{name}", "--quick"]
    t0 = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            rc = None
        finally:
            try:  # the whole group: pools and clusters the benchmark started go with it
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
    seconds = time.perf_counter() - t0
    output = log.read_text(errors="replace")
    after = _result_stamps()
    written = sorted(str(p.relative_to(REPO)) for p, t in after.items() if before.get(p) != t)
    if rc is None:
        status = f"timeout ({timeout_s:.0f} s)"
    elif rc != 0:
        status = f"failed (exit {rc})"
    else:
        reason = _skip_reason(output)
        status = f"skipped: {reason}" if reason is not None else "ok"
    return Outcome(name, status, seconds, written, str(log.relative_to(REPO)))


def table(rows: list[Outcome]) -> str:
    """The outcomes as a fixed-width text table (benchmark, status, seconds, result files)."""
    head = ("benchmark", "status", "seconds", "result files")
    cells = [(r.name, r.status, f"{r.seconds:.1f}", ", ".join(r.results) or "-") for r in rows]
    widths = [max(len(c[i]) for c in [head, *cells]) for i in range(3)]
    def line(a, b, c, d):
        return f"{a:<{widths[0]}}  {b:<{widths[1]}}  {c:>{widths[2]}}  {d}"

    lines = [line(*head), line(*("-" * w for w in widths), "-" * len(head[3]))]
    lines += [line(*c) for c in cells]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="", help="comma-separated benchmark names (default: all)")
    ap.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds per benchmark")
    ap.add_argument("--list", action="store_true", help="print the benchmark names and exit")
    args = ap.parse_args(argv)
    names = discover()
    if args.list:
        print("\n".join(names))
        return 0
    if args.only:
        wanted = [n.strip() for n in args.only.split(",") if n.strip()]
        unknown = sorted(set(wanted) - set(names))
        if unknown:
            ap.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(names)}")
        names = [n for n in names if n in wanted]
    if args.timeout <= 0:
        ap.error(f"--timeout must be > 0, got {args.timeout}")
    rows = []
    for i, name in enumerate(names, 1):
        print(f"[{i}/{len(names)}] benchmarks.{name} --quick ...", end=" ", flush=True)
        row = run_one(name, args.timeout)
        print(f"{row.status}, {row.seconds:.1f} s" + (f" (log: {row.log})" if row.log else ""), flush=True)
        rows.append(row)
    print()
    print(table(rows))
    bad = [r for r in rows if r.status.startswith(("failed", "timeout"))]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

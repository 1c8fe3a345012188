"""Shared helpers of the benchmark scripts: timing, machine description, RESULTS.md sections.

Imports nothing heavy (no numba, no DOLFINx), so a script can set its thread environment
before those are loaded.
"""

from __future__ import annotations

import datetime
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"


@dataclass
class Timing:
    """Wall-clock (and process CPU) seconds of repeated runs of one operation."""

    wall: list[float]
    cpu: list[float]

    @property
    def best(self) -> float:
        return min(self.wall)

    @property
    def median(self) -> float:
        w = sorted(self.wall)
        k = len(w) // 2
        return w[k] if len(w) % 2 else 0.5 * (w[k - 1] + w[k])

    @property
    def best_cpu(self) -> float:
        return min(self.cpu)


def timeit(fn, repeats: int, setup=None, warmup: int = 1) -> Timing:
    """Time ``fn()`` ``repeats`` times after ``warmup`` untimed calls (numba compile, caches).

    ``setup()`` (untimed) runs before every call, e.g. to restore a state that ``fn`` changes.
    """
    for _ in range(warmup):
        if setup is not None:
            setup()
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        if setup is not None:
            setup()
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        t1, c1 = time.perf_counter(), time.process_time()
        wall.append(t1 - t0)
        cpu.append(c1 - c0)
    return Timing(wall, cpu)


def _lscpu() -> dict[str, str]:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return {}
    return dict((k.strip(), v.strip()) for k, _, v in
                (line.partition(":") for line in out.splitlines()) if v)


def machine() -> dict[str, str]:
    """Model name, cores, memory, load average."""
    info = _lscpu()
    mem = "?"
    try:
        text = Path("/proc/meminfo").read_text()
        kb = int(re.search(r"MemTotal:\s+(\d+)", text).group(1))
        mem = f"{kb / 2**20:.1f} GiB"
    except (OSError, AttributeError):
        pass
    cores = info.get("CPU(s)", str(os.cpu_count()))
    per = info.get("Thread(s) per core")
    l2, l3 = info.get("L2 cache", "?"), info.get("L3 cache", "?")
    return {"cpu": info.get("Model name", platform.processor() or "?"),
            "cores": f"{cores} logical CPU(s)" + (f", {per} thread(s) per core" if per else ""),
            "caches": f"L2 {l2}, L3 {l3}", "memory": mem}


def status_kb() -> dict[str, float]:
    """This process's resident set size now and at its peak (VmRSS, VmHWM, KB: Linux)."""
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, val = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = float(val.split()[0])
    return out


def load_average() -> str:
    try:
        return ", ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def versions() -> dict[str, str]:
    import numba
    import numpy
    import petsc4py

    out = {"python": platform.python_version(), "numpy": numpy.__version__,
           "numba": numba.__version__, "petsc4py": petsc4py.__version__}
    try:
        import dolfinx

        out["dolfinx"] = dolfinx.__version__
    except ImportError:
        pass
    return out


def command() -> str:
    return " ".join(shlex.quote(a) for a in [Path(sys.executable).name, *sys.argv])


def header(title: str) -> list[str]:
    """The lines that open a results section: what ran where, when."""
    m = machine()
    v = versions()
    now = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    return [f"## {title}", "",
            f"- date: {now}",
            f"- machine: {m['cpu']}, {m['cores']}, {m['caches']}, memory {m['memory']}",
            "- versions: " + ", ".join(f"{k} {x}" for k, x in v.items()),
            f"- command: `{command()}`",
            f"- environment: NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS', '(unset)')}"
            f", OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '(unset)')}",
            f"- load average (1, 5, 15 min) at start: {load_average()}"]


def write_section(name: str, lines: list[str], path: Path = RESULTS) -> None:
    """Replace (or append) the section between ``<!-- BEGIN name -->`` / ``<!-- END name -->``.

    Text outside the markers (the hand-written analysis) is kept.
    """
    begin, end = f"<!-- BEGIN {name} (generated) -->", f"<!-- END {name} -->"
    block = "\n".join([begin, *lines, end])
    text = path.read_text() if path.exists() else "# Benchmark results\n"
    if begin in text and end in text:
        head, _, rest = text.partition(begin)
        _, _, tail = rest.partition(end)
        text = head + block + tail
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(text)


def table(head: list[str], rows: list[list[str]], align: str | None = None) -> list[str]:
    """A markdown table; ``align`` per column: 'l' or 'r' (default: first l, rest r)."""
    align = align or "l" + "r" * (len(head) - 1)
    sep = ["---:" if a == "r" else "---" for a in align]
    return ["| " + " | ".join(head) + " |", "|" + "|".join(sep) + "|",
            *("| " + " | ".join(r) + " |" for r in rows)]

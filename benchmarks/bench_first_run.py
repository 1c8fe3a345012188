"""A new user's first run: the wall and CPU time of `flipfem run default` with nothing
compiled (a fresh clone, empty numba and FFCx caches), after it (warm), and after the
warm-up that `make setup` does (`flipfem warmup`).

The clone is `git clone` of this repository's HEAD into a temporary folder; HOME points at an
empty temporary folder so that FFCx's form cache (~/.cache/fenics) starts empty too; numba's
cache lives in the clone's flipfem/__pycache__. `make run` is `python -m flipfem run default`
after `make setup` (whose apt/venv/pip part is not timed here: it takes about a second once
done). CPU is the children's user + system time (getrusage), reported beside wall time and
the load average before and after, since on a shared machine the wall time of the compile
depends on the other processes.

Run: `python benchmarks/bench_first_run.py` (about 5 minutes on one idle core); writes a
section of benchmarks/RESULTS.md.
"""

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _report import header, load_average, table, write_section

REPO = Path(__file__).resolve().parent.parent


def timed(cmd, cwd, env):
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    load0 = load_average()
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode:
        sys.exit(f"{' '.join(cmd)} failed:\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}")
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    note = next((ln for ln in p.stderr.splitlines() if "compil" in ln), "")
    return wall, cpu, f"{load0} / {load_average()}", note.strip()


def main():
    rows = []
    with tempfile.TemporaryDirectory(prefix="flipfem-first-") as tmp:
        tmp = Path(tmp)
        for name, steps in (("a", ("run", "run")), ("b", ("warmup", "run"))):
            clone, home = tmp / f"clone_{name}", tmp / f"home_{name}"
            home.mkdir()
            subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True)
            env = dict(os.environ, HOME=str(home), PYTHONPATH=str(clone), NUMBA_NUM_THREADS="1")
            for i, what in enumerate(steps):
                cmd = [sys.executable, "-m", "flipfem", what]
                if what == "run":
                    cmd += ["default", "--out", str(tmp / f"run_{name}{i}")]
                wall, cpu, load, note = timed(cmd, clone, env)
                label = {("a", 0): "`flipfem run default`, nothing compiled (fresh clone)",
                         ("a", 1): "`flipfem run default` again (warm caches)",
                         ("b", 0): "`flipfem warmup` (what `make setup` runs), fresh clone",
                         ("b", 1): "`flipfem run default` after the warm-up"}[(name, i)]
                rows.append([label, f"{wall:.1f}", f"{cpu:.1f}", load, note or "(none)"])
                print(rows[-1], flush=True)
    head = ["what", "wall s", "CPU s", "load average before / after", "compile line printed"]
    lines = [*header("First run: cold and warm `make run`"), "", *table(head, rows), ""]
    write_section("first_run", lines)


if __name__ == "__main__":
    main()

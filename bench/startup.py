"""Start-up cost of the command line (issue 15).

    python bench/startup.py [-n 15] [--baseline SRC_DIR] [--run]

Median (and min) wall time of N fresh interpreters for each of

* ``python -c pass``               the interpreter itself (the floor on this machine, now)
* ``python -c "import tracelab"``
* ``python -m tracelab --help``    target <= 0.2 s
* ``python -m tracelab run --help``

and, with ``--run``, one cold ``tracelab run`` on the bundled sample into an empty session
(target <= 3 s on a quiet machine). The code measured is the one ``PYTHONPATH`` (or the
installed package) points at; ``--baseline SRC_DIR`` measures another source tree (e.g. an
export of main before the change) in the same run, interleaved, so both see the same load.
The runs are interleaved round by round, so a load spike hits every variant alike.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGETS = {"--help": 0.2, "run (cold)": 3.0}

CASES = [
    ("python -c pass", ["-c", "pass"]),
    ("import tracelab", ["-c", "import tracelab"]),
    ("--help", ["-m", "tracelab", "--help"]),
    ("run --help", ["-m", "tracelab", "run", "--help"]),
]


def _env(src: str | None) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    if src is not None:
        env["PYTHONPATH"] = src
    return env


def once(args: list[str], env: dict, cwd: str | None = None) -> float:
    """Wall seconds of one fresh interpreter (its CPU seconds, user + sys, appended to ``CPU``)."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, *args], env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    dt = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"{' '.join(args)} failed (exit {code}):\n{err.decode()[-2000:]}")
    CPU.append(ru.ru_utime + ru.ru_stime)
    return dt


CPU: list[float] = []  # the CPU seconds of the interpreters, in order (a busy machine stretches wall times, not these)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=15, help="runs per case (default 15)")
    ap.add_argument("--baseline", default=None, metavar="SRC_DIR", help="also measure this source tree (PYTHONPATH)")
    ap.add_argument("--run", action="store_true", help="also time one cold `tracelab run` on the bundled sample")
    a = ap.parse_args(argv)

    here = os.environ.get("PYTHONPATH")
    variants = [("this", os.pathsep.join(str(Path(p).resolve()) for p in here.split(os.pathsep)) if here else None)]
    if a.baseline:
        variants.insert(0, ("baseline", str(Path(a.baseline).resolve())))
    times = {(v, c): [] for v, _ in variants for c, _ in CASES}
    cpu = {(v, c): [] for v, _ in variants for c, _ in CASES}
    # every interpreter starts in an empty directory: ``-m``/``-c`` put the working directory
    # first on sys.path, so a checkout there would shadow PYTHONPATH
    with tempfile.TemporaryDirectory() as empty:
        for _ in range(a.n):
            for c, args in CASES:
                for v, src in variants:
                    times[v, c].append(once(args, _env(src), cwd=empty))
                    cpu[v, c].append(CPU[-1])
    if a.run:
        for v, src in variants:
            with tempfile.TemporaryDirectory() as d:
                times[v, "run (cold)"] = [once(["-m", "tracelab", "run", "-q", "--session", d + "/s"], _env(src), cwd=d)]

    print(f"{'case':<18}" + "".join(f"{v + ' median':>17}{'min':>8}" for v, _ in variants) + f"{'target':>9}")
    for c in [c for c, _ in CASES] + (["run (cold)"] if a.run else []):
        row = f"{c:<18}"
        for v, _ in variants:
            ts = times[v, c]
            row += f"{statistics.median(ts):>16.3f}s{min(ts):>7.3f}s"
        t = TARGETS.get(c)
        row += f"{'<= %.1fs' % t if t else '':>9}"
        print(row)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"({a.n} runs per case, load average {load:.1f} on {os.cpu_count()} cores; "
          "`python -c pass` is the floor under the same load)")
    print("CPU seconds (user + sys) of the same interpreters, median / min:")
    for c, _ in CASES:
        print(f"{c:<18}" + "".join(f"{v:>10} {statistics.median(cpu[v, c]):.3f}s / {min(cpu[v, c]):.3f}s" for v, _ in variants)
              + (f"   target <= {TARGETS[c]:.1f}s" if c in TARGETS else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

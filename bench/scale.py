"""Scale-out (issue 12): ``tracelab run`` single-process against ``--workers 2`` on the same
simulated fleet, in the same run.

    python bench/scale.py [--sizes 10000,100000,1000000] [--per-file 1000] [--out DIR] [--json OUT]

For each size, ``size / per_file`` MCAP files of ``per_file`` simulated vehicles each (4
approaches, seeds 0..; with their label sidecars) are written once, then run (each in a
fresh ``python -m tracelab run`` process, new session): single-process, then ``--workers
2``; then, on the ``--workers 2`` session: one file touched (same content) and rerun, and one
file's content replaced and rerun. Measured: wall time of each run; peak RSS (VmHWM) of the
client process and of every other process of its tree (the LocalCluster's worker processes,
their nannies), sampled from /proc every 0.2 s while it runs. Printed: the times, the
speed-up ``single / workers`` and the rerun time as a share of the cold ``--workers 2`` time
(the baseline measured in the same run), the peak RSS of the client and of the largest worker.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tracelab.ingest.tableio import labels_path_for, write_labels  # noqa: E402
from tracelab.synth.logwriters import write_mcap  # noqa: E402
from tracelab.synth.simulate import simulate  # noqa: E402


def write_fleet(folder: Path, n_files: int, per_file: int, seed0: int = 0) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n_files):
        p = folder / f"log{i:04d}.mcap"
        if not p.exists():
            sim = simulate(n_tracks=per_file, seed=seed0 + i, approaches=4)
            write_mcap(p, sim)
            write_labels(labels_path_for(p), sim.labels)
        out.append(p)
    return out


def _hwm(pid: int) -> int | None:
    """VmHWM [bytes] of a live process, None when it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _children(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = [int(c) for t in Path(f"/proc/{p}/task").iterdir()
                    for c in (t / "children").read_text().split()]
        except OSError:
            kids = []
        out.extend(kids)
        todo.extend(kids)
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def measured_run(args: list[str]) -> dict:
    """``python -m tracelab run ARGS`` timed, with the peak RSS of the client and of every
    descendant process."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "tracelab", "run", *map(str, args), "--json", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    peaks: dict[int, int] = {}
    names: dict[int, str] = {}
    done = threading.Event()

    def sample():
        while not done.is_set():
            for pid in [proc.pid] + _children(proc.pid):
                h = _hwm(pid)
                if h is not None:
                    peaks[pid] = max(peaks.get(pid, 0), h)
                    names.setdefault(pid, _cmdline(pid))
            done.wait(0.2)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    done.set()
    th.join()
    if proc.returncode != 0:
        raise SystemExit(f"tracelab run {' '.join(map(str, args))} failed ({proc.returncode}): {err.strip()[-2000:]}")
    summary = json.loads(out)
    others = {pid: h for pid, h in peaks.items() if pid != proc.pid}
    # the worker processes are the descendants running the worker (spawned by the nannies)
    workers = {pid: h for pid, h in others.items() if "spawn" in names.get(pid, "") or "multiprocessing" in names.get(pid, "")}
    return {"wall_s": wall, "client_rss_mb": peaks.get(proc.pid, 0) / 2**20,
            "worker_rss_mb": sorted((h / 2**20 for h in workers.values()), reverse=True),
            "other_rss_mb": sorted((h / 2**20 for pid, h in others.items() if pid not in workers), reverse=True),
            "tracks": summary["tracks_in"], "accuracy": summary["accuracy"],
            "cached": [k for k, v in summary["stages"].items() if v["cached"]]}


def bench_size(n: int, per_file: int, root: Path, workers: int) -> dict:
    n_files = max(1, n // per_file)
    t0 = time.perf_counter()
    logs = write_fleet(root / f"fleet-{n}", n_files, per_file)
    gen = time.perf_counter() - t0
    sess = root / f"sessions-{n}"
    single = measured_run([*logs, "--session", sess / "single"])
    dist = measured_run([*logs, "--session", sess / "dist", "--workers", workers])
    os.utime(logs[n_files // 2])
    touched = measured_run([*logs, "--session", sess / "dist", "--workers", workers])
    other = write_fleet(root / f"other-{n}", 1, per_file, seed0=10**6)[0]
    changed_path = logs[n_files // 2]
    backup = changed_path.read_bytes()
    changed_path.write_bytes(other.read_bytes())
    try:
        changed = measured_run([*logs, "--session", sess / "dist", "--workers", workers])
    finally:
        changed_path.write_bytes(backup)
    return {"tracks": n, "files": n_files, "generate_s": gen, "single": single, "workers": dist, "touched_rerun": touched,
            "changed_rerun": changed}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="10000,100000,1000000", help="comma-separated track counts")
    ap.add_argument("--per-file", type=int, default=1000, help="tracks per MCAP file (default 1000: 10, 100, 1000 files)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="keep the logs and sessions here (default: a temporary directory)")
    ap.add_argument("--json", default=None, metavar="OUT", help="also write the figures as JSON")
    a = ap.parse_args(argv)
    sizes = [int(s) for s in a.sizes.split(",") if s.strip()]
    with tempfile.TemporaryDirectory(prefix="tracelab-scale-") as tmp:
        root = Path(a.out) if a.out else Path(tmp)
        rows = []
        for n in sizes:
            r = bench_size(n, a.per_file, root, a.workers)
            rows.append(r)
            s, d, t, c = r["single"], r["workers"], r["touched_rerun"], r["changed_rerun"]
            print(f"{n} tracks in {r['files']} files (generated in {r['generate_s']:.0f} s)")
            print(f"  single-process   {s['wall_s']:8.1f} s  client peak RSS {s['client_rss_mb']:7.0f} MB")
            print(f"  --workers {a.workers}     {d['wall_s']:8.1f} s  client peak RSS {d['client_rss_mb']:7.0f} MB  "
                  f"workers {', '.join(f'{w:.0f}' for w in d['worker_rss_mb'])} MB")
            print(f"  speed-up single / workers: {s['wall_s'] / d['wall_s']:.2f}x (target >= 1.7 at 100k)")
            print(f"  rerun after touching 1 file: {t['wall_s']:.1f} s = {100 * t['wall_s'] / d['wall_s']:.1f}% of cold "
                  f"(target <= 5%); stages cached: {', '.join(t['cached']) or 'none'}")
            print(f"  rerun after changing 1 file: {c['wall_s']:.1f} s = {100 * c['wall_s'] / d['wall_s']:.1f}% of cold")
            print(f"  accuracy single {s['accuracy']}, workers {d['accuracy']}")
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

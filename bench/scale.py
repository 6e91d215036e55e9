"""Scale-out (issue 12): ``tracelab run`` single-process against ``--workers 2`` on the same
simulated fleet, in the same run.

    python bench/scale.py [--sizes 10000,100000,1000000] [--per-file 1000] [--out DIR] [--json OUT]
                          [--single-max 100000] [--no-changed] [--fleet DIR] [--no-predictions]
                          [--baseline-code DIR] [--warm-from PATTERN] [--only-client]

For each size, ``size / per_file`` MCAP files of ``per_file`` simulated vehicles each (4
approaches, seeds 0..; with their label sidecars) are written once (or taken from ``--fleet``),
then run (each in a fresh ``python -m tracelab run`` process, new session): single-process as
it is (its GP kernels use one thread per CPU, so it already uses both cores in the
reconstruction) and single-process on one thread (``TRACELAB_THREADS=1``, what one worker
does), both only up to ``--single-max`` tracks (a single process holds every track); then
``--workers 2``; then, on the ``--workers 2`` session: one file touched (same content) and
rerun, and (unless ``--no-changed``) one file's content replaced and rerun. Measured: wall
time of each run and of its stages, CPU seconds of its process tree (client, nannies, workers:
the cost of the run whatever else loads the machine) and the mean 1-minute load average while it
ran; peak RSS (VmHWM) of the client process and of every
other process of its tree (the LocalCluster's worker processes, their nannies), sampled from
/proc every 0.2 s while it runs. Printed: the times, the speed-ups ``single / workers`` and
``single on 1 thread / workers``, the rerun time as a share of the cold ``--workers 2`` time
(the baselines measured in the same run), the peak RSS of the client and of each worker, and
the largest worker RSS (VmRSS samples) while each stage ran (which stage holds the peak).

The client's memory per track (what bounds the size of a run: issue 12 asks for a million
tracks in less than 1 GB): ``--baseline-code DIR`` also runs ``--workers N`` with the code of
another tree (e.g. a checkout of the previous commit) on the same logs, before this tree's, and
prints both client peaks and, over two or more sizes, the growth per track of each.
``--warm-from PATTERN`` (``{n}`` replaced by the size, e.g. ``/tmp/x/sessions-{n}/dist``):
those ``--workers`` runs start from copies of that finished session with its whole-run
stages invalidated, so that the partitions of ingest, preprocessing and reconstruction are
reused (the client still gathers every partition's summary, as in a cold run) and
clustering, the model, classification and evaluation are recomputed: the client's work
without the workers' hours. ``--only-client``: only those runs (no single-process, no
reruns). ``--no-predictions``: every run without the ``predict`` stage (in a distributed run
a Dask stage too, one task per batch of test tracks).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import resource
import shutil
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


def _memory(pid: int) -> tuple[int, int] | None:
    """``(VmHWM, VmRSS)`` [bytes] of a live process (one read of its status), None when it
    is gone."""
    got = {}
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(("VmHWM:", "VmRSS:")):
                got[line[:5]] = int(line.split()[1]) * 1024
    except OSError:
        return None
    return (got["VmHWM"], got["VmRSS"]) if len(got) == 2 else None


def by_stage(samples: list, session: Path, pids) -> dict:
    """The largest resident memory [MB] any of ``pids`` had while each stage of the run ran
    (``samples`` [(unix time, {pid: VmRSS})]; a stage's interval from the manifest: its
    ``finished`` time less its ``seconds``): which stage holds the workers' peak."""
    try:
        stages = json.loads((Path(session) / "manifest.json").read_text())["stages"]
    except (OSError, ValueError, KeyError):
        return {}
    out = {}
    for name, st in stages.items():
        try:
            end = datetime.datetime.fromisoformat(st["finished"].replace("Z", "+00:00")).timestamp() + 1.0  # (whole seconds)
        except (KeyError, ValueError, AttributeError):
            continue
        start = end - 1.0 - float(st.get("seconds") or 0.0)
        vals = [r for t, d in samples if start <= t <= end for p, r in d.items() if p in pids]
        if vals:
            out[name] = round(max(vals) / 2**20)
    return out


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


#: extra arguments of every run (``--no-predictions``)
RUN_ARGS: list[str] = []


def measured_run(args: list[str], threads: int | None = None, code: Path = ROOT) -> dict:
    """``python -m tracelab run ARGS`` timed, with the peak RSS of the client and of every
    descendant process; ``threads``: ``TRACELAB_THREADS`` of the run (default: the GP
    kernels' own choice, one thread per CPU); ``code``: the tree whose tracelab runs."""
    env = dict(os.environ, PYTHONPATH=str(code), OMP_NUM_THREADS="1")
    args = [*args, *RUN_ARGS]
    if threads is not None:
        env["TRACELAB_THREADS"] = str(threads)
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    # cwd: ``python -m`` puts the working directory first on sys.path, so run from ``code``
    # (from another tree's directory, that tree's tracelab would run instead of ``code``'s)
    proc = subprocess.Popen([sys.executable, "-m", "tracelab", "run", *map(str, args), "--json", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=str(code))
    peaks: dict[int, int] = {}
    names: dict[int, str] = {}
    loads: list[float] = []  # the 1-minute load average while it runs (other users of the machine)
    rss: list = []  # (unix time, {pid: VmRSS}) of every descendant: the workers' memory by stage
    done = threading.Event()

    def sample():
        while not done.is_set():
            loads.append(os.getloadavg()[0])
            now = {}
            for pid in [proc.pid] + _children(proc.pid):
                m = _memory(pid)
                if m is not None:
                    peaks[pid] = max(peaks.get(pid, 0), m[0])
                    now[pid] = m[1]
                    # read again each time: a process just forked shows its parent's command line
                    # until it execs (a worker then counted as "other")
                    names[pid] = _cmdline(pid) or names.get(pid, "")
            rss.append((time.time(), now))
            done.wait(0.2)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # CPU seconds of the whole process tree (the client waits for its nannies, they for their
    # workers): what the run costs whatever else loads the machine
    cpu = (ru1.ru_utime + ru1.ru_stime) - (ru0.ru_utime + ru0.ru_stime)
    done.set()
    th.join()
    if proc.returncode != 0:
        raise SystemExit(f"tracelab run {' '.join(map(str, args))} failed ({proc.returncode}): {err.strip()[-2000:]}")
    summary = json.loads(out)
    others = {pid: h for pid, h in peaks.items() if pid != proc.pid}
    # the worker processes are the descendants running the worker (spawned by the nannies)
    workers = {pid: h for pid, h in others.items() if "spawn" in names.get(pid, "") or "multiprocessing" in names.get(pid, "")}
    return {"wall_s": wall, "cpu_s": cpu, "load_avg": sum(loads) / max(len(loads), 1), "client_rss_mb": peaks.get(proc.pid, 0) / 2**20,
            "worker_rss_mb": sorted((h / 2**20 for h in workers.values()), reverse=True),
            "worker_rss_by_stage_mb": by_stage(rss, Path(args[args.index("--session") + 1]), set(workers)) if "--session" in args else {},
            "other_rss_mb": sorted((h / 2**20 for pid, h in others.items() if pid not in workers), reverse=True),
            "tracks": summary["tracks_in"], "accuracy": summary["accuracy"],
            "stage_s": {k: round(v["seconds"], 2) for k, v in summary["stages"].items()},
            "cached": [k for k, v in summary["stages"].items() if v["cached"]]}


def warm_copy(src: Path, dst: Path) -> Path:
    """A copy of the finished session ``src`` whose whole-run stages will run again (its
    per-partition records and files kept: reused by a run with the same inputs)."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    m["stages"].pop("evaluate", None)  # a distributed run is cached only when every stage is
    (dst / "manifest.json").write_text(json.dumps(m, indent=1))
    return dst


def client_runs(logs: list[Path], sess: Path, workers: int, baseline: Path | None, warm: Path | None,
                mine: bool = True) -> dict:
    """The ``--workers`` run with ``baseline``'s code then (``mine``) with this tree's, cold
    (fresh sessions) or from copies of the finished session ``warm``."""
    out = {}
    for name, code in (("baseline", baseline), ("workers", ROOT if mine else None)):
        if code is None:
            continue
        s = warm_copy(warm, sess / f"warm-{name}") if warm is not None else sess / f"cold-{name}"
        out[name] = measured_run([*logs, "--session", s, "--workers", workers, *(() if warm else ("--force",))], code=code)
        out[name]["code"] = str(code)
    return out


def bench_size(n: int, per_file: int, root: Path, workers: int, single: bool = True, changed: bool = True,
               fleet: Path | None = None, baseline: Path | None = None, warm: Path | None = None,
               only_client: bool = False) -> dict:
    n_files = max(1, n // per_file)
    t0 = time.perf_counter()
    if fleet is not None:
        logs = [fleet / f"log{i:04d}.mcap" for i in range(n_files)]
        missing = [p for p in logs if not p.exists()]
        if missing:
            raise SystemExit(f"--fleet {fleet}: {len(missing)} of the {n_files} logs missing (first {missing[0].name})")
    else:
        logs = write_fleet(root / f"fleet-{n}", n_files, per_file)
    gen = time.perf_counter() - t0
    sess = root / f"sessions-{n}"
    out = {"tracks": n, "files": n_files, "generate_s": gen}
    only_client = only_client or warm is not None
    if baseline is not None or only_client:
        # the baseline's run first; this tree's here too when only the client runs are wanted
        # (else it is the --workers run below)
        out.update(client_runs(logs, sess, workers, baseline, warm, mine=only_client))
        out["warm"] = warm is not None
        if only_client:
            return out
    if single:
        # the single-process run as it is (its GP kernels use a thread per CPU), and on one
        # thread (what one worker process does): the two baselines of the speed-up
        out["single"] = measured_run([*logs, "--session", sess / "single"])
        out["single_1thread"] = measured_run([*logs, "--session", sess / "single1", "--force"], threads=1)
    out["workers"] = dist = measured_run([*logs, "--session", sess / "dist", "--workers", workers, "--force"])
    os.utime(logs[n_files // 2])
    out["touched_rerun"] = measured_run([*logs, "--session", sess / "dist", "--workers", workers])
    if not changed:
        return out
    other = write_fleet(root / f"other-{n}", 1, per_file, seed0=10**6)[0]
    changed_path = logs[n_files // 2]
    backup = changed_path.read_bytes()
    changed_path.write_bytes(other.read_bytes())
    try:
        out["changed_rerun"] = measured_run([*logs, "--session", sess / "dist", "--workers", workers])
    finally:
        changed_path.write_bytes(backup)
    del dist
    return out


def _stages(r: dict) -> str:
    return ", ".join(f"{k} {v:.0f}" for k, v in r["stage_s"].items())


def report(r: dict, workers: int) -> None:
    d, t = r["workers"], r.get("touched_rerun")
    print(f"{r['tracks']} tracks in {r['files']} files (generated in {r['generate_s']:.0f} s)")
    if "baseline" in r:
        b = r["baseline"]
        print(f"  baseline code, --workers {workers}{' (warm partitions)' if r.get('warm') else ''}: {b['wall_s']:.1f} s  "
              f"client peak RSS {b['client_rss_mb']:.0f} MB  workers {', '.join(f'{w:.0f}' for w in b['worker_rss_mb'])} MB  "
              f"({b['code']})")
    for name, label in (("single", "single-process"), ("single_1thread", "single, 1 thread")):
        if name in r:
            s = r[name]
            print(f"  {label:17s}{s['wall_s']:8.1f} s  cpu {s['cpu_s']:7.1f} s  load {s['load_avg']:4.1f}  "
                  f"client peak RSS {s['client_rss_mb']:7.0f} MB  [s: {_stages(s)}]")
    print(f"  --workers {workers}       {d['wall_s']:8.1f} s  cpu {d['cpu_s']:7.1f} s  load {d['load_avg']:4.1f}  "
          f"client peak RSS {d['client_rss_mb']:7.0f} MB  "
          f"workers {', '.join(f'{w:.0f}' for w in d['worker_rss_mb'])} MB  [s: {_stages(d)}]")
    if d.get("worker_rss_by_stage_mb"):
        print("    largest worker RSS while each stage ran [MB]: " + ", ".join(f"{k} {v}" for k, v in d["worker_rss_by_stage_mb"].items()))
    if t is None:
        print(f"  (client runs only{', warm partitions' if r.get('warm') else ''}) accuracy {d['accuracy']}", flush=True)
        return
    if "single" in r:
        print(f"  speed-up single / workers: {r['single']['wall_s'] / d['wall_s']:.2f}x (target >= 1.7 at 100k); "
              f"single on 1 thread / workers: {r['single_1thread']['wall_s'] / d['wall_s']:.2f}x; "
              f"CPU seconds workers / single: {d['cpu_s'] / max(r['single']['cpu_s'], 1e-9):.2f}")
    print(f"  rerun after touching 1 file: {t['wall_s']:.1f} s = {100 * t['wall_s'] / d['wall_s']:.1f}% of cold "
          f"(target <= 5%); stages cached: {', '.join(t['cached']) or 'none'}")
    if "changed_rerun" in r:
        c = r["changed_rerun"]
        print(f"  rerun after changing 1 file: {c['wall_s']:.1f} s = {100 * c['wall_s'] / d['wall_s']:.1f}% of cold")
    acc = [f"{k} {r[k]['accuracy']}" for k in ("single", "single_1thread", "workers") if k in r]
    print(f"  accuracy {', '.join(acc)}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="10000,100000,1000000", help="comma-separated track counts")
    ap.add_argument("--per-file", type=int, default=1000, help="tracks per MCAP file (default 1000: 10, 100, 1000 files)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="keep the logs and sessions here (default: a temporary directory)")
    ap.add_argument("--json", default=None, metavar="OUT", help="also write the figures as JSON")
    ap.add_argument("--single-max", type=int, default=100000,
                    help="run the single-process baselines only up to this size (default 100000: a single process "
                         "holds every track, about 35 GB at 1 M)")
    ap.add_argument("--no-changed", action="store_true", help="skip the rerun after changing one file's content")
    ap.add_argument("--fleet", default=None, help="take the first N/per-file logs of this folder of logNNNN.mcap "
                                                  "(written by an earlier run) instead of writing them")
    ap.add_argument("--no-predictions", action="store_true", help="run every tracelab run with --no-predictions")
    ap.add_argument("--baseline-code", default=None, metavar="DIR",
                    help="also run --workers N with the tracelab of this tree (same logs), before this tree's")
    ap.add_argument("--warm-from", default=None, metavar="PATTERN",
                    help="the --workers runs start from copies of this finished session ({n}: the size), its "
                         "partitions reused, clustering, model, classification and evaluation recomputed")
    ap.add_argument("--only-client", action="store_true", help="only the --workers runs (and the baseline's)")
    a = ap.parse_args(argv)
    if a.no_predictions:
        RUN_ARGS.append("--no-predictions")
    sizes = [int(s) for s in a.sizes.split(",") if s.strip()]
    with tempfile.TemporaryDirectory(prefix="tracelab-scale-") as tmp:
        root = Path(a.out) if a.out else Path(tmp)
        rows = []
        for n in sizes:
            r = bench_size(n, a.per_file, root, a.workers, single=n <= a.single_max, changed=not a.no_changed,
                           fleet=Path(a.fleet) if a.fleet else None,
                           baseline=Path(a.baseline_code) if a.baseline_code else None,
                           warm=Path(a.warm_from.format(n=n)) if a.warm_from else None, only_client=a.only_client)
            rows.append(r)
            report(r, a.workers)
            if a.json:  # after each size: a long run leaves the figures of the sizes it finished
                Path(a.json).write_text(json.dumps(rows, indent=1))
        if a.json:
            Path(a.json).write_text(json.dumps(rows, indent=1))
        growth(rows)
    return 0


def growth(rows: list[dict]) -> None:
    """The client's peak RSS growth per track between the smallest and the largest size, of
    each code measured, and what it extrapolates to at a million tracks."""
    if len(rows) < 2:
        return
    a, z = rows[0], rows[-1]
    for name in ("baseline", "workers"):
        if name in a and name in z:
            per = (z[name]["client_rss_mb"] - a[name]["client_rss_mb"]) * 2**20 / (z["tracks"] - a["tracks"])
            at_1m = a[name]["client_rss_mb"] + per * (10**6 - a["tracks"]) / 2**20
            print(f"client growth ({name}): {per:.0f} B per track from {a['tracks']} to {z['tracks']} tracks; "
                  f"extrapolated to 1 M tracks: {at_1m:.0f} MB (target < 1024)", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())

"""A whole ``tracelab run`` of simulated traffic (four approaches) against issue 15's targets,
stage by stage, beside a baseline tree measured in the same run.

    python bench/wholerun.py [--sizes 1000,20000,40000] [--along arc,time] [--baseline /work/main]
                             [--no-predictions-too] [--check-equal] [--work DIR] [--json OUT]

For each size a Parquet log of that many simulated vehicles (``simulate(n, seed=0,
approaches=4)``, with its labels) is written once into ``--work``; then, per ``--along``,
``python -m tracelab run LOG --along A --session NEW`` runs in a fresh process with this tree
(and with ``--baseline``'s tree when given, alternately), with predictions (the default) and,
with ``--no-predictions-too``, once more with ``--no-predictions``. Measured: the wall time and
the CPU time (user + sys, ``wait4``) of the process, peak RSS, and per stage the manifest's
wall seconds and (trees that record them) CPU seconds. Targets (issue 15): the reconstruct
stage of 1000 tracks <= 0.1 s; a whole run of 20 k tracks <= 10 s, of 40 k <= 20 s. The
machine is shared: CPU seconds say more than wall seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TARGET_RUN = {20000: 10.0, 40000: 20.0}
TARGET_RECONSTRUCT_1K = 0.1


def write_log(work: Path, n: int) -> Path:
    log = work / f"sim{n}.parquet"
    if not log.exists():
        code = ("import sys; from pathlib import Path; from tracelab.synth.simulate import simulate; "
                "from tracelab.ingest.tableio import write_detections, write_labels; "
                "s = simulate(n_tracks=int(sys.argv[1]), seed=0, approaches=4); p = Path(sys.argv[2]); "
                "write_detections(p, s.detections); write_labels(p.with_name(p.stem + '.labels.csv'), s.labels)")
        subprocess.run([sys.executable, "-c", code, str(n), str(log)], check=True, env=env_for(ROOT))
    return log


def env_for(tree: Path) -> dict:
    e = {k: v for k, v in os.environ.items() if k != "TRACELAB_DEBUG_HOOK"}
    e["PYTHONPATH"] = str(tree)
    return e


def one_run(tree: Path, log: Path, along: str, session: Path, predictions: bool) -> dict:
    """Wall, CPU, peak RSS of one fresh ``tracelab run``, and its stages from the manifest."""
    if session.exists():
        shutil.rmtree(session)
    args = [sys.executable, "-m", "tracelab", "run", str(log), "--along", along, "--session", str(session), "-q", "--json"]
    if not predictions:
        args.append("--no-predictions")
    t0 = time.perf_counter()
    p = subprocess.Popen(args, cwd=session.parent, env=env_for(tree), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = p.stderr.read()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(args)} failed:\n{err.decode()[-2000:]}")
    last = json.loads((session / "manifest.json").read_text())["last_run"]
    stages = {k: {"wall": v["seconds"], "cpu": v.get("cpu_seconds")} for k, v in last["stages"].items()}
    return {"wall": wall, "cpu": ru.ru_utime + ru.ru_stime, "rss_mb": ru.ru_maxrss / 1024, "stages": stages}


def differences(a: Path, b: Path) -> tuple[int, list[str]]:
    """Compare two sessions' results: every column of every Parquet table (numbers as raw
    bytes, the rest by value, with the schema and its metadata) and every ``model.npz``
    array (raw bytes). ``(items compared, what differs)``."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    n, bad = 0, []
    names = sorted({f.name for f in a.glob("*.parquet")} | {f.name for f in b.glob("*.parquet")})
    for name in names:
        if not (a / name).exists() or not (b / name).exists():
            bad.append(f"{name}: in one session only")
            continue
        ta, tb = pq.read_table(a / name), pq.read_table(b / name)
        if ta.schema != tb.schema or ta.schema.metadata != tb.schema.metadata:
            bad.append(f"{name}: schema or metadata")
        for c in ta.column_names:
            n += 1
            ca, cb = ta[c].combine_chunks(), tb[c].combine_chunks() if c in tb.column_names else None
            if cb is None:
                bad.append(f"{name}:{c} missing")
            elif pa.types.is_floating(ca.type) or pa.types.is_integer(ca.type):
                xa, xb = ca.to_numpy(zero_copy_only=False), cb.to_numpy(zero_copy_only=False)
                if ca.type != cb.type or xa.tobytes() != xb.tobytes() or ca.null_count != cb.null_count:
                    bad.append(f"{name}:{c}")
            elif not ca.equals(cb):
                bad.append(f"{name}:{c}")
    if (a / "model.npz").exists() or (b / "model.npz").exists():
        za, zb = np.load(a / "model.npz"), np.load(b / "model.npz")
        if sorted(za.files) != sorted(zb.files):
            bad.append("model.npz: arrays")
        for k in za.files:
            n += 1
            x, y = za[k], zb[k] if k in zb.files else None
            if y is None or x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                bad.append(f"model.npz:{k}")
    return n, bad


def fmt_stages(st: dict) -> str:
    return ", ".join(f"{k} {v['wall']:.2f}" + (f"/{v['cpu']:.2f}" if v.get("cpu") is not None else "") for k, v in st.items())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1000,20000,40000")
    ap.add_argument("--along", default="arc,time")
    ap.add_argument("--baseline", default=None, help="another checkout (e.g. /work/main), run the same way")
    ap.add_argument("--no-predictions-too", action="store_true")
    ap.add_argument("--check-equal", action="store_true",
                    help="compare the sessions of this tree and the baseline: every table column and model array")
    ap.add_argument("--work", default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    work = Path(a.work or (Path(os.environ.get("TMPDIR", "/tmp")) / "tracelab-wholerun"))
    work.mkdir(parents=True, exist_ok=True)
    trees = {"this": ROOT} | ({"baseline": Path(a.baseline)} if a.baseline else {})
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; trees {', '.join(f'{k}={v}' for k, v in trees.items())}")
    print("stage figures: wall s / CPU s (CPU where the tree records it)")
    out = []
    for n in [int(x) for x in a.sizes.split(",") if x]:
        log = write_log(work, n)
        for along in a.along.split(","):
            for pred in (True, False) if a.no_predictions_too else (True,):
                res = {}
                for name, tree in trees.items():
                    r = one_run(tree, log, along, work / f"S-{name}-{n}-{along}-{int(pred)}", pred)
                    res[name] = r
                    tgt = TARGET_RUN.get(n)
                    verdict = "" if tgt is None else f"  target <= {tgt:g} s: {'ok' if r['wall'] <= tgt else 'MISS'} (wall)"
                    print(f"{n:6d} {along:4s} {'predictions' if pred else 'no predictions':14s} [{name}] wall {r['wall']:.1f} s, "
                          f"CPU {r['cpu']:.1f} s, peak {r['rss_mb']:.0f} MB{verdict}")
                    print(f"        stages: {fmt_stages(r['stages'])}")
                    rec = r["stages"].get("reconstruct", {})
                    if n == 1000 and rec:
                        v = rec["cpu"] if rec.get("cpu") is not None else rec["wall"]
                        print(f"        reconstruct stage {v:.3f} s ({'CPU' if rec.get('cpu') is not None else 'wall'}), "
                              f"target <= {TARGET_RECONSTRUCT_1K} s: {'ok' if v <= TARGET_RECONSTRUCT_1K else 'MISS'}")
                if "baseline" in res:
                    b, t = res["baseline"], res["this"]
                    print(f"        baseline / this: wall {b['wall'] / t['wall']:.2f}x, CPU {b['cpu'] / t['cpu']:.2f}x")
                    if a.check_equal:
                        k, bad = differences(*(work / f"S-{name}-{n}-{along}-{int(pred)}" for name in ("this", "baseline")))
                        res["equal"] = not bad
                        print(f"        results: {k} columns and model arrays compared, "
                              + (f"{len(bad)} differ: {', '.join(bad[:8])}" if bad else "all equal (raw bytes)"))
                out.append({"tracks": n, "along": along, "predictions": pred, **res})
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark of ``tracelab run`` against the issue's targets, in fresh processes.

    python bench/run.py [--tracks-large 10000] [--keep DIR]

1. cold: ``tracelab run`` on the 1000-track bundled sample (``sample_logs/intersection.*``;
   simulated in memory if absent), new session, fresh interpreter, wall time including
   imports. Target < 10 s.
2. cached: the same command again (every stage reused). Target < 2 s, and >= 5x faster
   than cold.
3. memory: ``tracelab run`` on a 10,000-track simulated log (Parquet + labels), peak
   resident memory of the process (``wait4`` rusage). Target < 2 GB.

Also lists the heavy modules a cached run imports (it should import none of sklearn,
rerun, mcap, cv2). Prints each figure with its target and the ratio target / measured
(> 1 meets the target).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("sklearn", "rerun", "mcap", "cv2", "scipy", "pandas", "polars", "duckdb")


def _env():
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    e.pop("TRACELAB_DEBUG_HOOK", None)
    return e


def timed(args, cwd) -> tuple[float, int, str, str]:
    """(wall s, peak RSS bytes, stdout, stderr) of ``python ARGS`` (wall includes start-up)."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, *args], cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = p.communicate()
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, args))} failed ({p.returncode}):\n{err.decode()[-3000:]}")
    return wall, 0, out.decode(), err.decode()


def peak_rss(args, cwd) -> tuple[float, int, str]:
    """(wall s, peak RSS bytes, stdout) via wait4 on the child."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, *args], cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    out = p.stdout.read()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, args))} failed ({p.returncode})")
    return wall, ru.ru_maxrss * 1024, out.decode()


def row(name, measured, target, unit, better="lower"):
    ratio = target / measured if better == "lower" else measured / target
    ok = "ok " if ratio >= 1 else "MISS"
    print(f"  {ok} {name:<38} {measured:10.2f} {unit:<3} target {'<' if better == 'lower' else '>='} {target:g} {unit:<3} "
          f"ratio {ratio:5.2f}")
    return ratio >= 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tracks-large", type=int, default=10_000)
    ap.add_argument("--keep", default=None, help="work in this directory and keep it")
    a = ap.parse_args(argv)
    work = Path(a.keep or tempfile.mkdtemp(prefix="tracelab-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT))
    from tracelab.pipeline.core import sample_logs

    sample = sample_logs()
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; python {sys.version.split()[0]}")
    print(f"sample: {sample or 'none (simulated in memory)'}; work dir {work}")
    S = work / "session-sample"
    if S.exists():
        import shutil

        shutil.rmtree(S)
    run = ["-m", "tracelab", "run", "--session", str(S), "--json"]
    cold, _, out, _ = timed(run, work)
    s = json.loads(out)
    warm, _, out2, _ = timed(run, work)
    s2 = json.loads(out2)
    assert all(v["cached"] for v in s2["stages"].values()), "second run was not fully cached"
    imp = subprocess.run([sys.executable, "-X", "importtime", *run], cwd=work, env=_env(), capture_output=True, text=True)
    mods = {ln.split("|")[-1].strip().split(".")[0] for ln in imp.stderr.splitlines() if ln.startswith("import time:")}
    heavy = sorted(m for m in HEAVY if m in mods)

    print(f"\n1000-track sample: {s['tracks_in']} tracks in, {s['kept']} kept, {s['clusters']} clusters, "
          f"accuracy {s['accuracy']}")
    print("  stage times (cold): " + ", ".join(f"{k} {v['seconds']:.2f}s" for k, v in s["stages"].items()))
    ok = [row("cold run, fresh process (wall)", cold, 10.0, "s"),
          row("cached rerun, fresh process (wall)", warm, 2.0, "s"),
          row("cached speed-up (cold / cached)", cold / warm, 5.0, "x", better="higher")]
    print(f"  heavy modules imported by the cached run: {', '.join(heavy) or 'none'}")

    # 10k tracks: peak memory
    from tracelab.synth.simulate import simulate
    from tracelab.ingest.tableio import write_detections, write_labels

    big = work / f"sim{a.tracks_large}.parquet"
    if not big.exists():
        sim = simulate(n_tracks=a.tracks_large, seed=0)
        write_detections(big, sim.detections)
        write_labels(work / f"sim{a.tracks_large}.labels.csv", sim.labels)
        del sim
    SB = work / "session-large"
    if SB.exists():
        import shutil

        shutil.rmtree(SB)
    wall, rss, out = peak_rss(["-m", "tracelab", "run", str(big), "--session", str(SB), "--json"], work)
    sb = json.loads(out)
    print(f"\n{a.tracks_large}-track run: {sb['kept']} kept, {sb['clusters']} clusters, accuracy {sb['accuracy']}, "
          f"wall {wall:.1f} s")
    print("  stage times: " + ", ".join(f"{k} {v['seconds']:.2f}s" for k, v in sb["stages"].items()))
    ok.append(row(f"peak memory, {a.tracks_large}-track run", rss / 2**30, 2.0, "GB"))
    print(f"\n{sum(ok)} of {len(ok)} targets met")
    return 0 if all(ok) else 1


if __name__ == "__main__":
    raise SystemExit(main())

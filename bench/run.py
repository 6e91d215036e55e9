"""Benchmark of ``tracelab run`` against the issues' targets, in fresh processes.

    python bench/run.py [--tracks-large 10000] [--keep DIR] [--repeat 3]
                        [--fresh-install shared|empty] [--skip-large]

1. cold: ``tracelab run`` on the 1000-track bundled sample (``sample_logs/intersection.*``;
   simulated in memory if absent), new session, fresh interpreter, wall time including
   imports. Target <= 3 s on a quiet machine (issue 15).
2. cached: the same command again (every stage reused). Target < 2 s, and >= 5x faster
   than cold.
3. clustering with automatic K of 1000 reconstructed tracks, cold (a fresh interpreter:
   imports + ``cluster``). Target <= 0.3 s (issue 15); baseline in the same run: the same
   choice of K made with scikit-learn (``KMeans`` over K = 2..16, ``n_init=4``, and
   ``silhouette_score``), which is what tracelab ran before.
4. memory: ``tracelab run`` on a 10,000-track simulated log (Parquet + labels), peak
   resident memory of the process (``wait4`` rusage). Target < 2 GB.
5. with ``--fresh-install``: the first ``tracelab run`` after ``pip install`` of this
   repository into a new virtual environment (``python -m venv``; ``shared``: with
   ``--system-site-packages`` and ``--no-deps``, a minute; ``empty``: an empty environment,
   every dependency downloaded, several minutes). The first run compiles the numba
   kernels into the new package's cache; the second run of the same environment is
   printed beside it. Target <= 3 s (issue 15).

Fresh-process figures are medians over ``--repeat`` runs, each beside its baseline
measured in the same run. Also lists the heavy modules a cached run imports (it should
import none of sklearn, rerun, mcap, cv2). Prints each figure with its target and the
ratio target / measured (> 1 meets the target).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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


CPU: list = []  #: CPU time (user + sys, s) of every child :func:`timed` ran, in order


def timed(args, cwd) -> tuple[float, int, str, str]:
    """(wall s, peak RSS bytes, stdout, stderr) of ``python ARGS`` (wall includes start-up);
    the child's CPU time (user + sys, s) is appended to ``CPU``."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, *args], cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = p.communicate()
    wall = time.perf_counter() - t0
    CPU.append(_child_cpu())
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(map(str, args))} failed ({p.returncode}):\n{err.decode()[-3000:]}")
    return wall, 0, out.decode(), err.decode()


_last_children = [0.0]


def _child_cpu() -> float:
    """CPU time (user + sys) of the children reaped since the previous call."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    total = ru.ru_utime + ru.ru_stime
    d, _last_children[0] = total - _last_children[0], total
    return d


def cpu_timed(args, cwd) -> tuple[float, float, str]:
    """(wall s, CPU s = user + sys of the child, stdout) of ``python ARGS``: on a shared
    machine the CPU time says more than the wall time."""
    t0 = time.perf_counter()
    p = subprocess.Popen([sys.executable, *args], cwd=cwd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    out = p.stdout.read()
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(map(str, args))} failed")
    return wall, ru.ru_utime + ru.ru_stime, out.decode()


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


def row(name, measured, target, unit, better="lower", baseline=""):
    ratio = target / measured if better == "lower" else measured / target
    ok = "ok " if ratio >= 1 else "MISS"
    print(f"  {ok} {name:<38} {measured:10.2f} {unit:<3} target {'<' if better == 'lower' else '>='} {target:g} {unit:<3} "
          f"ratio {ratio:5.2f}" + (f"   baseline (same run): {baseline}" if baseline else ""))
    return ratio >= 1


_COLD_CLUSTER = """
import sys, time
t0 = time.perf_counter()
import numpy as np
if sys.argv[2] == "tracelab":
    from tracelab.method.cluster import cluster
    X = np.load(sys.argv[1])
    k = cluster(X).k
else:  # the scikit-learn baseline: the same rule, sklearn's KMeans and silhouette_score
    from sklearn.cluster import KMeans
    from sklearn.metrics import silhouette_score
    from threadpoolctl import threadpool_limits
    X = np.load(sys.argv[1])
    with threadpool_limits(1):
        sc = {}
        for kk in range(2, 17):
            lab = KMeans(n_clusters=kk, init="k-means++", n_init=4, random_state=0).fit(X).labels_
            if np.bincount(lab, minlength=kk).min() >= 2:
                sc[kk] = silhouette_score(X, lab)
    k = min(kk for kk, v in sc.items() if v >= max(sc.values()) - 0.01)
print(time.perf_counter() - t0, k)
"""


def cold_cluster(work, repeat):
    """Median wall time (s) of clustering 1000 tracks with automatic K in fresh processes,
    tracelab and the scikit-learn baseline alternately; and the K each chose."""
    import numpy as np

    from tracelab.data.detections import prepare
    from tracelab.method.cluster import endpoint_features
    from tracelab.method.gp.fit import reconstruct
    from tracelab.synth.simulate import simulate

    f = work / "features1000.npy"
    if not f.exists():
        tracks, _ = prepare(simulate(n_tracks=1000, seed=0).detections)
        np.save(f, endpoint_features(reconstruct(tracks, np.linspace(0.0, 3.0, 60)).mean))
    res = {"tracelab": [], "sklearn": []}
    cpu = {"tracelab": [], "sklearn": []}
    ks = {}
    for _ in range(repeat):
        for who in res:
            _, c, out = cpu_timed(["-c", _COLD_CLUSTER, str(f), who], work)
            sec, k = out.split()
            res[who].append(float(sec))
            cpu[who].append(c)
            ks[who] = int(k)
    med = {w: float(np.median(v)) for w, v in res.items()}
    return med, {w: float(np.median(v)) for w, v in cpu.items()}, ks


def fresh_install(work, mode, sample, root=ROOT, tag=""):
    """(first run s, second run s, install s, [CPU s of each run]) of ``tracelab run`` after ``pip install`` of
    the repository ``root`` into a new virtual environment (``tag`` names its directory)."""
    import shutil

    venv = work / f"venv-{mode}{tag}"
    if venv.exists():
        shutil.rmtree(venv)
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "venv", *(["--system-site-packages"] if mode == "shared" else []), str(venv)],
                   check=True)
    py = venv / "bin" / "python"
    pip = [str(py), "-m", "pip", "install", "-q", *(["--no-deps"] if mode == "shared" else []), str(root)]
    subprocess.run(pip, check=True, cwd=work)
    install = time.perf_counter() - t0
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NUMBA_CACHE_DIR", "TRACELAB_DEBUG_HOOK")}
    walls, cpus = [], []
    for i in (1, 2):
        S = work / f"session-venv-{mode}{tag}-{i}"
        if S.exists():
            shutil.rmtree(S)
        args = [str(py), "-m", "tracelab", "run", *([str(sample)] if sample else []), "--session", str(S), "--json"]
        t0 = time.perf_counter()
        p = subprocess.Popen(args, cwd=work, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        err = p.stderr.read()
        _, status, ru = os.wait4(p.pid, 0)
        walls.append(time.perf_counter() - t0)
        cpus.append(ru.ru_utime + ru.ru_stime)
        if os.waitstatus_to_exitcode(status) != 0:
            raise SystemExit(f"fresh-install run failed:\n{err.decode()[-3000:]}")
    return walls[0], walls[1], install, cpus


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tracks-large", type=int, default=10_000)
    ap.add_argument("--keep", default=None, help="work in this directory and keep it")
    ap.add_argument("--repeat", type=int, default=3, help="fresh-process repeats (medians)")
    ap.add_argument("--fresh-install", choices=("shared", "empty"), default=None,
                    help="also time the first run after pip install into a new virtual environment")
    ap.add_argument("--fresh-baseline", default=None, metavar="REPO",
                    help="with --fresh-install: also install this other checkout (e.g. the main branch) the same way, "
                         "as the baseline of the same run")
    ap.add_argument("--skip-large", action="store_true", help="skip the 10,000-track memory run")
    a = ap.parse_args(argv)
    work = Path(a.keep or tempfile.mkdtemp(prefix="tracelab-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(ROOT))
    from tracelab.pipeline.inputs import sample_logs

    sample = sample_logs()
    print(f"machine: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; python {sys.version.split()[0]}")
    print(f"sample: {sample or 'none (simulated in memory)'}; work dir {work}")
    S = work / "session-sample"
    if S.exists():
        import shutil

        shutil.rmtree(S)
    run = ["-m", "tracelab", "run", "--session", str(S), "--json"]
    colds, warms, cold_cpu, warm_cpu = [], [], [], []
    _child_cpu()
    for _ in range(max(1, a.repeat)):
        if S.exists():
            import shutil

            shutil.rmtree(S)
        cold, _, out, _ = timed(run, work)
        s = json.loads(out)
        warm, _, out2, _ = timed(run, work)
        s2 = json.loads(out2)
        assert all(v["cached"] for v in s2["stages"].values()), "second run was not fully cached"
        colds.append(cold)
        warms.append(warm)
        cold_cpu.append(CPU[-2])
        warm_cpu.append(CPU[-1])
    cold, warm = sorted(colds)[len(colds) // 2], sorted(warms)[len(warms) // 2]
    ccpu, wcpu = sorted(cold_cpu)[len(cold_cpu) // 2], sorted(warm_cpu)[len(warm_cpu) // 2]
    imp = subprocess.run([sys.executable, "-X", "importtime", *run], cwd=work, env=_env(), capture_output=True, text=True)
    mods = {ln.split("|")[-1].strip().split(".")[0] for ln in imp.stderr.splitlines() if ln.startswith("import time:")}
    heavy = sorted(m for m in HEAVY if m in mods)

    print(f"\n1000-track sample: {s['tracks_in']} tracks in, {s['kept']} kept, {s['clusters']} clusters, "
          f"accuracy {s['accuracy']}")
    print("  stage times (last cold run): " + ", ".join(f"{k} {v['seconds']:.2f}s" for k, v in s["stages"].items()))
    ok = [row(f"cold run, fresh process (wall, median of {len(colds)})", cold, 3.0, "s",
              baseline=f"cached rerun {warm:.2f} s; CPU (user + sys) cold {ccpu:.2f} s, cached {wcpu:.2f} s"),
          row("cached rerun, fresh process (wall)", warm, 2.0, "s"),
          row("cached speed-up (cold / cached)", cold / warm, 5.0, "x", better="higher")]
    print(f"  heavy modules imported by the cached run: {', '.join(heavy) or 'none'}")

    med, cpu, ks = cold_cluster(work, max(1, a.repeat))
    print(f"\nclustering with automatic K, 1000 tracks, fresh process (median of {max(1, a.repeat)}): "
          f"K = {ks['tracelab']} (scikit-learn baseline: K = {ks['sklearn']})")
    ok.append(row("cold clustering, automatic K (wall)", med["tracelab"], 0.3, "s",
                  baseline=f"scikit-learn {med['sklearn']:.2f} s ({med['sklearn'] / med['tracelab']:.0f}x slower)"))
    print(f"       CPU time of the whole process (user + sys): tracelab {cpu['tracelab']:.2f} s, "
          f"scikit-learn {cpu['sklearn']:.2f} s")

    if a.fresh_install:
        first, second, install, cpus = fresh_install(work, a.fresh_install, sample)
        base = f" (CPU {cpus[0]:.2f} s / {cpus[1]:.2f} s)"
        if a.fresh_baseline:
            b1, b2, bi, bc = fresh_install(work, a.fresh_install, sample, root=Path(a.fresh_baseline), tag="-baseline")
            base += (f"; {a.fresh_baseline} installed the same way: first run {b1:.2f} s (CPU {bc[0]:.2f} s), "
                     f"second {b2:.2f} s (CPU {bc[1]:.2f} s)")
        print(f"\nfresh install ({a.fresh_install} virtual environment, pip install took {install:.0f} s):")
        ok.append(row("first run after a fresh install (wall)", first, 3.0, "s",
                      baseline=f"second run of that install {second:.2f} s, dev tree cold {cold:.2f} s" + base))

    if a.skip_large:
        print(f"\n{sum(ok)} of {len(ok)} targets met")
        return 0 if all(ok) else 1
    # 10k tracks: peak memory
    from tracelab.ingest.tableio import write_detections, write_labels
    from tracelab.synth.simulate import simulate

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

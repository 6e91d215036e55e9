"""Benchmark: the Rerun recording of a 1000 + 1000 track evaluation.

Simulates a training and a test set (paper mode, one approach), reconstructs, clusters
(K = 3), fits the model and classifies the test set with the ordinary stages, then times only
:func:`tracelab.sinks.rerun.write_recording`. Targets (issue 5): written in under 3 s, file under
50 MB; and (issue 13) ``rerun rrd stats`` of the replay-all file without its "unoptimized"
warning. Prints the figures and their ratio to the targets, for the default replay cap
(``DEFAULT_MAX_REPLAY`` test tracks) and for every test track replayed.

    python bench/record.py [--tracks 1000] [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

TARGET_S = 3.0
TARGET_MB = 50.0


def build(n: int, seed: int = 0):
    from tracelab import stages
    from tracelab.method.classify import online_values
    from tracelab.synth.simulate import simulate

    p = stages.Params(along="time", k=3)
    t0 = time.perf_counter()
    train_sim = simulate(n_tracks=n, seed=seed)
    test_sim = simulate(n_tracks=n, seed=seed + 1)
    tr = stages.train(train_sim.detections, p)
    te = stages.test(tr.model, test_sim.detections, p)
    from tracelab.method.classify import OnlineClassifier

    values = online_values(OnlineClassifier(tr.model, capacity=len(te.tracks)).recon, te.tracks,
                           horizon=float(tr.model.grid.values[-1]))
    print(f"inputs built in {time.perf_counter() - t0:.1f} s: {len(tr.tracks)} train, {len(te.tracks)} test tracks, "
          f"{len(te.replay.t)} replay rows, K={tr.model.k}, T={tr.model.thr_pairs.shape[0]}")
    return train_sim, tr, te, values


def chunk_check(path: Path) -> bool:
    """``rerun rrd stats``: one temporal chunk per entity, no "unoptimized" warning (issue 13)."""
    import shutil
    import subprocess

    if shutil.which("rerun") is None:
        print("rerun CLI not on PATH: chunk check skipped")
        return True
    r = subprocess.run(["rerun", "rrd", "stats", str(path)], capture_output=True, text=True, check=False)
    out = r.stdout + r.stderr
    lines = [ln.strip() for ln in out.splitlines() if ln.strip().startswith(("- effective", "- excess", "num_chunks ="))]
    warned = "unoptimized" in out
    print(f"{'rrd stats of ' + path.name:45s} {'; '.join(lines)}   {'unoptimized warning: MISSED' if warned else 'no unoptimized warning: ok'}")
    return r.returncode == 0 and not warned


def main(argv=None) -> int:
    from tracelab.sinks.rerun import (
        DEFAULT_MAX_REPLAY,
        TestInput,
        TrainInput,
        write_recording,
    )

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    out = a.out or Path(tempfile.mkdtemp(prefix="tracelab-bench-record-"))
    out.mkdir(parents=True, exist_ok=True)
    train_sim, tr, te, values = build(a.tracks)
    train = TrainInput(tr.tracks, tr.clusters.labels, tr.trajectories)
    ok = True
    # warm-up: the first write in a process also pays for importing rerun's modules
    t0 = time.perf_counter()
    write_recording(out / "warmup.rrd", model=tr.model, train=train, test=TestInput(te.tracks, te.replay, values),
                    detections=train_sim.detections, recording_id="bench")
    print(f"{'first write in the process (imports rerun)':45s} write {time.perf_counter() - t0:6.2f} s")
    for label, cap, vals in (
        (f"replay {DEFAULT_MAX_REPLAY} (default), values given", DEFAULT_MAX_REPLAY, values),
        ("replay all, values given", None, values),
        (f"replay {DEFAULT_MAX_REPLAY} (default), values recomputed", DEFAULT_MAX_REPLAY, None),
    ):
        path = out / f"bench-{'all' if cap is None else cap}{'' if vals is not None else '-recomputed'}.rrd"
        t0, c0 = time.perf_counter(), time.process_time()
        write_recording(path, model=tr.model, train=train, test=TestInput(te.tracks, te.replay, vals),
                        detections=train_sim.detections, recording_id="bench", max_replay=cap)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        mb = path.stat().st_size / 1e6
        good = dt < TARGET_S and mb < TARGET_MB
        ok &= good
        print(f"{label:45s} write {dt:6.2f} s ({dt / TARGET_S:4.2f} x target {TARGET_S:.0f} s; cpu {cpu:5.2f} s)   "
              f"file {mb:6.1f} MB ({mb / TARGET_MB:4.2f} x target {TARGET_MB:.0f} MB)   {'ok' if good else 'MISSED'}")
    ok &= chunk_check(out / "bench-all.rrd")
    try:
        import os

        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cpus; files in {out}")
    except OSError:
        print(f"files in {out}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

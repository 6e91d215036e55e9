"""Per-step cost of online reconstruction + classification, against issue 15's targets.

    python bench/online.py [--tracks 1000] [--approaches 1] [--rule exclusion]
                           [--classify-tracks 2000] [--skip-stages]

Trains a model (``along="time"``) on simulated tracks, then feeds test tracks one
observation at a time: a single track (median over the steps of 100 tracks), and batches
of 1000 and 5000 tracks stepping together (median per batch step). Each figure is measured
with the compiled kernels (``backend="numba"``, the default) and, as the baseline in the
same run, with the numpy reference (``backend="numpy"``, what tracelab ran before).

Then (unless ``--skip-stages``), with four approaches, ``along="arc"`` (the default of
``tracelab run``) and ``"time"``:

* the arc online-error replay of model building (``arc.offline.online_error``, the replay
  of a sample of at most 300 of 1000 training tracks), CPU time, numba against
  ``TRACELAB_ONLINE_BACKEND=numpy``;
* the classify stage (``stages.classify``) of ``--classify-tracks`` test tracks, CPU time,
  numba against numpy, with the figure scaled to 20 k tracks (issue 15: classify took 11 s
  of a 20 k-track run).

Timing: CPU time of this process (``time.process_time``: the machine is shared, wall time
counts other processes), kernels loaded before anything is timed (the first-run compile is
``bench/run.py``'s).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from tracelab import stages
from tracelab.data.detections import Tracks
from tracelab.method.align.arc import offline as arc_offline
from tracelab.method.align.online import compiled
from tracelab.method.classify import OnlineClassifier
from tracelab.synth.simulate import simulate

PAPER_STEP_S = 0.04 + 0.0003
SINGLE_TARGET_S = 30e-6  # issue 15: one online step, single track
BATCH_TARGET_S = 1e-3  # issue 15: one online step, batch of 1000 (>= 1 M track-updates/s)
ARC_ERROR_TARGET_S = 0.1  # issue 15: arc modelling, 1000 tracks
CLOCK = time.process_time


def _stack(tracks: Tracks, n: int) -> Tracks:
    """n tracks made by cycling the test tracks (a batch larger than the test set)."""
    idx = np.arange(n) % len(tracks)
    return tracks.subset(idx)


def batch_steps(model, tracks: Tracks, n: int, rule: str, backend: str) -> np.ndarray:
    tr = _stack(tracks, n)
    clf = OnlineClassifier(model, rule=rule, capacity=n, backend=backend)
    t, x, y, mask = tr.padded()
    mask &= t <= model.grid.values[-1] + 1e-9
    times = []
    for i in range(t.shape[1]):
        idx = np.flatnonzero(mask[:, i])
        if idx.size < n // 2:  # only steps where most of the batch reports
            continue
        ti, xi, yi = t[idx, i], x[idx, i], y[idx, i]
        t0 = CLOCK()
        clf.step(idx, ti, xi, yi)
        times.append(CLOCK() - t0)
    return np.array(times)


def single_steps(model, tracks: Tracks, n_tracks: int, rule: str, backend: str) -> np.ndarray:
    times = []
    a = np.array([0])
    for i in range(min(n_tracks, len(tracks))):
        clf = OnlineClassifier(model, rule=rule, capacity=1, backend=backend)
        t, x, y = tracks.track(i)
        for tt, xx, yy in zip(t, x, y):
            if tt > model.grid.values[-1]:
                break
            ta, xa, ya = np.array([tt]), np.array([xx]), np.array([yy])
            t0 = CLOCK()
            clf.step(a, ta, xa, ya)
            times.append(CLOCK() - t0)
    return np.array(times)


def _line(what: str, new: float, base: float, target: float | None, unit: str = "ms", scale: float = 1e3) -> str:
    tgt = f"target <= {target * scale:g} {unit}: {'MET' if new <= target else 'missed'} (target/measured {target / new:.2f}); " \
        if target else ""
    return f"{what}: {new * scale:.3f} {unit} [{tgt}numpy baseline {base * scale:.3f} {unit}, {base / new:.1f}x]"


def _with_numpy_default(fn):
    """``fn()`` with the classifiers' default backend set to numpy (the baseline)."""
    old = os.environ.get("TRACELAB_ONLINE_BACKEND")
    os.environ["TRACELAB_ONLINE_BACKEND"] = "numpy"
    try:
        return fn()
    finally:
        if old is None:
            os.environ.pop("TRACELAB_ONLINE_BACKEND")
        else:
            os.environ["TRACELAB_ONLINE_BACKEND"] = old


def _cpu(fn, repeat: int = 3) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = CLOCK()
        fn()
        best = min(best, CLOCK() - t0)
    return best


def online_step_figures(args) -> None:
    p = stages.Params(along="time", k=3 if args.approaches == 1 else None, rule=args.rule)
    train = simulate(n_tracks=args.tracks, seed=0, approaches=args.approaches)
    test = simulate(n_tracks=1000, seed=1, approaches=args.approaches)
    model = stages.train(train.detections, p).model
    tracks, _ = stages.preprocess(test.detections, p)
    print(f"model (time): K={model.k}, grid {model.grid.n} points; test tracks {len(tracks)}")
    single_steps(model, tracks, 2, args.rule, "numba")  # load the kernels
    s = {b: single_steps(model, tracks, 100, args.rule, b) for b in ("numba", "numpy")}
    med = {b: float(np.median(v)) for b, v in s.items()}
    print(_line("single track, median per step", med["numba"], med["numpy"], SINGLE_TARGET_S, "us", 1e6)
          + f"; p90 {np.percentile(s['numba'], 90) * 1e6:.1f} us ({s['numba'].size} steps); "
          f"paper 40 ms: {PAPER_STEP_S / med['numba']:,.0f}x faster")
    for n, target in [(1000, BATCH_TARGET_S), (5000, None)]:
        b = {be: float(np.median(batch_steps(model, tracks, n, args.rule, be))) for be in ("numba", "numpy")}
        print(_line(f"batch of {n}, median per step", b["numba"], b["numpy"], target)
              + f"; {n / b['numba'] / 1e6:.2f} M track-updates/s")


def stage_figures(args) -> None:
    train = simulate(n_tracks=1000, seed=0, approaches=4)
    test = simulate(n_tracks=args.classify_tracks, seed=1, approaches=4)
    for along in ("arc", "time"):
        p = stages.Params(along=along)
        if along == "arc":  # the online-error replay of the arc model (called by the reconstruction)
            tracks, _ = stages.preprocess(train.detections, p)
            cap = {}
            orig = arc_offline.online_error

            def spy(*a, **k):
                cap["args"] = (a, k)
                return orig(*a, **k)

            arc_offline.online_error = spy
            try:
                stages.reconstruct(tracks, p)
            finally:
                arc_offline.online_error = orig
            a, k = cap["args"]
            new = _cpu(lambda: orig(*a, **k))
            base = _with_numpy_default(lambda: _cpu(lambda: orig(*a, **k)))
            print(_line(f"arc online-error replay, {len(tracks)} training tracks (model building)", new, base,
                        ARC_ERROR_TARGET_S, "s", 1.0))
        model = stages.train(train.detections, p).model
        te, _ = stages.preprocess(test.detections, p)
        new = _cpu(lambda: stages.classify(model, te, p), 1)
        base = _with_numpy_default(lambda: _cpu(lambda: stages.classify(model, te, p), 1))
        f = 20000 / len(te)
        print(_line(f"classify stage along {along}, {len(te)} tracks (K={model.k})", new, base, None, "s", 1.0)
              + f"; scaled to 20 k tracks: {new * f:.1f} s (numpy {base * f:.1f} s)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=1000, help="training tracks")
    ap.add_argument("--approaches", type=int, default=1, choices=[1, 4])
    ap.add_argument("--rule", default="exclusion")
    ap.add_argument("--classify-tracks", type=int, default=2000, help="test tracks of the classify-stage figures")
    ap.add_argument("--skip-stages", action="store_true", help="only the per-step figures")
    args = ap.parse_args(argv)
    if compiled() is None:
        print("numba unavailable (or TRACELAB_GP_BACKEND=numpy): both columns are the numpy reference")
    online_step_figures(args)
    if not args.skip_stages:
        stage_figures(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

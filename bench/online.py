"""Per-step cost of online reconstruction + classification.

    python bench/online.py [--tracks 1000] [--approaches 1]

Trains a model on simulated tracks, then feeds test tracks one observation at a time:
a single track (median over steps of many tracks), and batches of 1000 and 5000 tracks
stepping together (median per batch step). Prints the figures against the targets
(single track < 1 ms, batch of 1000 < 5 ms per step) and the ratio to the paper's 40 ms.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tracelab import stages
from tracelab.data.detections import Tracks
from tracelab.method.classify import OnlineClassifier
from tracelab.synth.simulate import simulate

PAPER_STEP_S = 0.04 + 0.0003


def _stack(tracks: Tracks, n: int) -> Tracks:
    """n tracks made by cycling the test tracks (a batch larger than the test set)."""
    idx = np.arange(n) % len(tracks)
    return tracks.subset(idx)


def batch_steps(model, tracks: Tracks, n: int, rule: str) -> np.ndarray:
    tr = _stack(tracks, n)
    clf = OnlineClassifier(model, rule=rule, capacity=n)
    t, x, y, mask = tr.padded()
    mask &= t <= model.grid.values[-1] + 1e-9
    times = []
    for i in range(t.shape[1]):
        idx = np.flatnonzero(mask[:, i])
        if idx.size < n // 2:  # only steps where most of the batch reports
            continue
        t0 = time.perf_counter()
        clf.step(idx, t[idx, i], x[idx, i], y[idx, i])
        times.append(time.perf_counter() - t0)
    return np.array(times)


def single_steps(model, tracks: Tracks, n_tracks: int, rule: str) -> np.ndarray:
    times = []
    for i in range(min(n_tracks, len(tracks))):
        clf = OnlineClassifier(model, rule=rule, capacity=1)
        t, x, y = tracks.track(i)
        for tt, xx, yy in zip(t, x, y):
            if tt > model.grid.values[-1]:
                break
            a = np.array([0])
            t0 = time.perf_counter()
            clf.step(a, np.array([tt]), np.array([xx]), np.array([yy]))
            times.append(time.perf_counter() - t0)
    return np.array(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=1000, help="training tracks")
    ap.add_argument("--approaches", type=int, default=1, choices=[1, 4])
    ap.add_argument("--rule", default="exclusion")
    args = ap.parse_args(argv)
    p = stages.Params(along="time", k=3 if args.approaches == 1 else None, rule=args.rule)
    train = simulate(n_tracks=args.tracks, seed=0, approaches=args.approaches)
    test = simulate(n_tracks=1000, seed=1, approaches=args.approaches)
    model = stages.train(train.detections, p).model
    tracks, _ = stages.preprocess(test.detections, p)
    print(f"model: K={model.k}, grid {model.grid.n} points; test tracks {len(tracks)}")
    s = single_steps(model, tracks, 100, args.rule)
    med1 = float(np.median(s))
    print(f"single track: median {med1 * 1e3:.3f} ms/step, p90 {np.percentile(s, 90) * 1e3:.3f} ms "
          f"({s.size} steps); target < 1 ms: ratio {med1 / 1e-3:.2f}; paper 40 ms: {PAPER_STEP_S / med1:,.0f}x faster")
    for n, target in [(1000, 5e-3), (5000, None)]:
        b = batch_steps(model, tracks, n, args.rule)
        med = float(np.median(b))
        extra = f"; target < 5 ms: ratio {med / target:.2f}" if target else ""
        print(f"batch of {n}: median {med * 1e3:.2f} ms/step ({med / n * 1e6:.2f} us per track){extra}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

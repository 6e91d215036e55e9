"""Shared pieces of the predictor's tests: the small realistic arc case (trained once per test
session, shared read-only by the modules that use it) and the frame-by-frame replay."""

from __future__ import annotations

import functools

import numpy as np

from tracelab import stages
from tracelab.synth.simulate import simulate


@functools.lru_cache(maxsize=None)
def small_arc():
    """``(training result, test tracks)``: 160 realistic one-approach tracks (seed 5) trained
    along arc with K = 3, and 30 test tracks (seed 6) preprocessed the same way."""
    p = stages.Params(along="arc", k=3)
    tr = stages.train(simulate(n_tracks=160, seed=5, approaches=1, realistic=True).detections, p)
    tracks, _ = stages.preprocess(simulate(n_tracks=30, seed=6, approaches=1, realistic=True).detections, p)
    return tr, tracks


def replay(P, tracks) -> list:
    """Every track's observations fed into the predictor ``P`` frame by frame (the padded
    columns): the list of its step results."""
    t, x, y, mask = tracks.padded()
    out = []
    for i in range(t.shape[1]):
        idx = np.flatnonzero(mask[:, i])
        if idx.size:
            out.append(P.step(idx, t[idx, i], x[idx, i], y[idx, i]))
    return out

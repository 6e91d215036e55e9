"""The VTP crossroad's 5-fold cross-validation by track, shared by the benchmarks that score on it
(``bench/accuracy.py``, ``bench/predict.py``, ``bench/predplaces.py``): the recording read at
30 frames/s, the movement labels of ``scripts/vtp_labels.py`` and its fold draw."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from tracelab import ingest, stages


def folds(path, n_folds: int = 5, seed: int = 0):
    """``(detections, labels {track id: movement}, [test mask per fold])``: the labelled track
    ids drawn into ``n_folds`` folds (seeded, as scripts/vtp_labels.py), each fold's mask over
    the detections."""
    spec = importlib.util.spec_from_file_location("vtp_labels", Path(__file__).resolve().parents[1] / "scripts" / "vtp_labels.py")
    vl = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(vl)
    det = ingest.open(path, frame_rate=30.0).detections
    labels = vl.movement_labels(det)
    ids = np.array(sorted(labels))
    fold = np.random.default_rng(seed).permutation(np.arange(ids.size) % n_folds)
    masks = []
    for f in range(n_folds):
        test_ids = set(ids[fold == f])
        masks.append(np.array([str(t) in test_ids for t in det.track_id]))
    return det, labels, masks


def train_fewer_clusters(det, p: stages.Params):
    """``stages.train`` of ``det``; when a cluster is left with too few tracks for its model
    (a fold of a small recording), again with fewer clusters (as scripts/vtp_labels.py)."""
    pp = p
    while True:
        try:
            return stages.train(det, pp)
        except Exception as e:
            if "fewer than" not in str(e):
                raise
            tracks, _ = stages.preprocess(det, pp)
            k = stages.cluster_tracks(stages.reconstruct(tracks, pp), pp).k
            pp = pp.replace(k_max=k - 1)

"""Movement labels for the VTP drone crossroad recording, and the arc model scored on them.

    python scripts/vtp_labels.py [PATH] [--frame-rate 30] [--folds 5] [--json OUT]

Labels (derived here, independent of the method under test): the recording is a top-down
drone view in which every arm of the crossroad leaves the picture, so a track's *entry arm*
is the picture border nearest its first detection and its *exit arm* the border nearest its
last one (W: smallest x, E: largest x, N: smallest y — image y points down —, S: largest y;
borders from the 0.5 / 99.5 percentiles of all positions). An end farther than 10 % of the
picture size from every border is "inside" (the track starts or ends mid-scene: a tracker
fragment); such tracks get no movement label and are left out of the scores, but they are
still reconstructed, clustered and classified. A track that enters and leaves by the same
border (here: three short fragments of vehicles on the W and E arms that never reach the
junction) has no movement either. The movement is ``"<entry>_to_<exit>"``.

Automatic K can leave a single track in a cluster on this small recording (79 tracks); the
traffic model needs two members per cluster, so K is then searched again below the chosen
one (``k_max = K - 1``) until every cluster has two members; the K used is reported.

Frame rate: the D2-TPred / VTP-TL README gives frame ids but no frame rate; 30 fps (the
usual DJI drone video rate) is assumed. The arc-length model does not depend on it (only
t(s), the time since the gate, is scaled by it).

Scores: (1) all tracks: clusters (K by silhouette), adjusted Rand index against the labels,
the cluster -> movement map (majority) and the final accuracy of the online replay of the
same tracks; (2) ``--folds``-fold cross-validation by track: train (gate, K, model) on the
other folds, map clusters to movements by the training majority, replay the held-out tracks.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tracelab import (
    ingest,
    stages,  # noqa: E402
)
from tracelab.method.cluster import majority_map  # noqa: E402

DEFAULT = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "vtp-crossroad-DJI_0592.txt"


def arm_of(x: np.ndarray, y: np.ndarray, box, margin: float) -> np.ndarray:
    """Nearest picture border of each point (W, E, N, S), or "inside" beyond ``margin``."""
    x0, x1, y0, y1 = box
    d = np.stack([x - x0, x1 - x, y - y0, y1 - y])
    arms = np.array(["W", "E", "N", "S"], dtype=object)
    out = arms[np.argmin(d, axis=0)]
    return np.where(np.min(d, axis=0) <= margin, out, "inside")


def movement_labels(det) -> dict[str, str | None]:
    """track id -> ``"<entry>_to_<exit>"`` (None when an end is mid-scene)."""
    x0, x1 = np.percentile(det.x, [0.5, 99.5])
    y0, y1 = np.percentile(det.y, [0.5, 99.5])
    margin = 0.1 * max(x1 - x0, y1 - y0)
    out = {}
    for tid in np.unique(det.track_id):
        m = np.flatnonzero(det.track_id == tid)
        m = m[np.argsort(det.t[m])]
        a = arm_of(det.x[m[[0, -1]]], det.y[m[[0, -1]]], (x0, x1, y0, y1), margin)
        out[str(tid)] = None if "inside" in a or a[0] == a[1] else f"{a[0]}_to_{a[1]}"
    return out


def score(p: stages.Params, det_train, det_test, labels) -> dict:
    from sklearn.metrics import adjusted_rand_score

    from tracelab.errors import ModelError

    while True:
        try:
            tr = stages.train(det_train, p)
            break
        except ModelError as e:
            if "fewer than" not in str(e) or p.k is not None:
                raise
            tracks, _ = stages.preprocess(det_train, p)
            k = stages.cluster_tracks(stages.reconstruct(tracks, p), p).k
            if k - 1 < p.k_min:
                raise
            p = p.replace(k_max=k - 1)
    ids = tr.trajectories.track_id
    lab = np.array([labels.get(str(i)) for i in ids], dtype=object)
    known = np.array([v is not None for v in lab])
    c2m = majority_map(tr.clusters.labels[known], lab[known].astype(str))
    te = stages.test(tr.model, det_test, p)
    lt = np.array([labels.get(str(i)) for i in te.tracks.track_id], dtype=object)
    kt = np.array([v is not None for v in lt])
    pred = np.array([c2m.get(int(c), "undecided" if c < 0 else f"c{int(c)} (no labelled member)") for c in te.final], dtype=object)
    out = {
        "k": int(tr.clusters.k),
        "k_max_used": p.k_max,
        "cluster_sizes": np.bincount(tr.clusters.labels).tolist(),
        "ari": float(adjusted_rand_score(lab[known].astype(str), tr.clusters.labels[known])),
        "cluster_to_movement": {int(c): m for c, m in sorted(c2m.items())},
        "test_labelled": int(kt.sum()),
        "correct": int(np.sum(pred[kt] == lt[kt])),
        "final_accuracy": float(np.mean(pred[kt] == lt[kt])) if kt.any() else float("nan"),
        "errors": Counter(f"{a}->{b}" for a, b in zip(lt[kt], pred[kt]) if a != b).most_common(),
    }
    if p.along == "arc":
        ex = tr.trajectories.extra
        out["gate"] = ex["model_arc"]["gate"]
        out["spacing_px"] = ex["model_arc"]["spacing"]
        out["counts"] = ex["arc_counts"]
        out["dropped"] = [tid for _, tid, _ in ex["arc_dropped"]]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("path", nargs="?", default=str(DEFAULT))
    ap.add_argument("--frame-rate", type=float, default=30.0)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--along", default="arc,time")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    det = ingest.open(a.path, frame_rate=a.frame_rate).detections
    labels = movement_labels(det)
    known = {k: v for k, v in labels.items() if v is not None}
    print(f"{len(labels)} tracks, {len(known)} with entry and exit arms at the picture border; "
          f"movements: {dict(sorted(Counter(known.values()).items()))}")
    res = {"labels": labels, "frame_rate_assumed": a.frame_rate}
    ids = np.array(sorted(labels))
    rng = np.random.default_rng(a.seed)
    fold = rng.permutation(np.arange(ids.size) % max(a.folds, 1))
    for along in a.along.split(","):
        p = stages.Params(along=along)
        full = score(p, det, det, labels)
        print(f"[{along}] all tracks: K={full['k']} sizes {full['cluster_sizes']} ARI={full['ari']:.3f} "
              f"final accuracy (replay of the same tracks) {full['correct']}/{full['test_labelled']} = {full['final_accuracy']:.3f}")
        print(f"    clusters -> movements {full['cluster_to_movement']}")
        if along == "arc":
            print(f"    gate {full['gate']} spacing {full['spacing_px']:.1f} px; counts {full['counts']}; dropped {full['dropped']}")
        print(f"    errors {full['errors']}")
        cv_correct = cv_n = 0
        per = []
        for f in range(a.folds if a.folds > 1 else 0):
            test_ids = set(ids[fold == f])
            m = np.array([str(t) in test_ids for t in det.track_id])
            r = score(p, det.take(~m), det.take(m), labels)
            cv_correct += r["correct"]
            cv_n += r["test_labelled"]
            per.append({"k": r["k"], "correct": r["correct"], "n": r["test_labelled"], "errors": r["errors"]})
        print(f"[{along}] {a.folds}-fold cross-validation by track: {cv_correct}/{cv_n} = {cv_correct / max(cv_n, 1):.3f}; "
              f"K per fold {[q['k'] for q in per]}")
        print(f"    errors {[e for q in per for e in q['errors']]}")
        res[along] = {"all": full, "cv": {"correct": cv_correct, "n": cv_n, "accuracy": cv_correct / max(cv_n, 1), "folds": per}}
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

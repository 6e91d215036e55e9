"""Realistic simulator: time-aligned (the paper) vs arc length, side by side.

    python bench/arc.py [--tracks 1000] [--seed 0] [--along time,arc] [--json PATH]

Trains on one simulated recording (``--seed``) and tests on another (``--seed + 1``), K
chosen automatically (silhouette), and prints per parameterisation: K, clustering ARI and
purity against the true movements, how clusters map to movements (majority), final accuracy
of the online classifier (decisions mapped to movements by that majority map), the
inside-gate starts, and where the decision settles for ambiguous tracks (entry arm with more
than one movement): the path distance still to go to the point of the path closest to the
scene centre when the decision becomes and stays correct (positive = before the centre).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tracelab import stages  # noqa: E402
from tracelab.method.cluster import majority_map  # noqa: E402
from tracelab.synth.simulate import simulate  # noqa: E402


def settle_distances(replay, tracks, truth_mov, c2m, sim, centre=(0.0, 0.0)):
    """Per test track: path distance [m] before the closest approach to ``centre`` at
    which the mapped decision becomes and stays correct (nan if the final decision is
    wrong; -inf-like negative values mean after the centre)."""
    det = sim.detections
    arc_true = sim.truth.arc
    key = {}
    for i in range(len(det)):
        key[(det.track_id[i], round(float(det.t[i]), 6))] = i
    n = len(tracks)
    out = np.full(n, np.nan)
    dec_m = np.array([c2m.get(int(d), "") for d in replay.decision], dtype=object)
    for b in range(n):
        rows = np.flatnonzero((replay.track == b) & ~replay.final)
        fin = np.flatnonzero((replay.track == b) & replay.final)
        if rows.size == 0 or dec_m[fin[0]] != truth_mov[b]:
            continue
        ok = dec_m[rows] == truth_mov[b]
        bad = np.flatnonzero(~ok)
        first_ok = 0 if bad.size == 0 else bad[-1] + 1
        if first_ok >= rows.size:
            continue
        tb, xb, yb = tracks.track(b)
        tid = tracks.track_id[b]
        t_abs = tb + tracks.t0[b]
        idx = [key.get((tid, round(float(tt), 6))) for tt in t_abs]
        if any(i is None for i in idx):
            continue
        idx = np.array(idx)
        xt, yt = sim.truth.x_true[idx], sim.truth.y_true[idx]
        c = int(np.argmin(np.hypot(xt - centre[0], yt - centre[1])))
        # the replay rows are the track's observations in order
        out[b] = arc_true[idx[c]] - arc_true[idx[first_ok]]
    return out


def run(along: str, train_sim, test_sim, p0: stages.Params) -> dict:
    p = p0.replace(along=along)
    t0 = time.perf_counter()
    tr = stages.train(train_sim.detections, p)
    t_train = time.perf_counter() - t0
    truth = np.array([train_sim.labels[i] for i in tr.trajectories.track_id])
    labels = tr.clusters.labels
    from sklearn.metrics import adjusted_rand_score

    c2m = majority_map(labels, truth)
    ari = float(adjusted_rand_score(truth, labels))
    purity = float(np.mean(np.array([c2m[int(c)] for c in labels]) == truth))
    t0 = time.perf_counter()
    te = stages.test(tr.model, test_sim.detections, p)
    t_test = time.perf_counter() - t0
    truth_t = np.array([test_sim.labels[i] for i in te.tracks.track_id])
    pred = np.array([c2m.get(int(c), "undecided") for c in te.final], dtype=object)
    acc = float(np.mean(pred == truth_t))
    out = {
        "along": along, "k": int(tr.clusters.k), "ari": ari, "purity": purity, "final_accuracy": acc,
        "train_tracks": int(len(tr.trajectories)), "test_tracks": int(len(te.tracks)),
        "undecided": int(np.sum(te.final < 0)),
        "cluster_to_movement": {int(c): m for c, m in sorted(c2m.items())},
        "movements_split": {m: n for m, n in Counter(c2m.values()).items() if n > 1},
        "errors": Counter(f"{a}->{b}" for a, b in zip(truth_t, pred) if a != b).most_common(8),
        "train_s": t_train, "test_s": t_test,
    }
    if along == "arc":
        ex = tr.trajectories.extra
        out["gate"] = ex["model_arc"]["gate"]
        out["spacing"] = ex["model_arc"]["spacing"]
        out["train_counts"] = ex["arc_counts"]
    mid = test_sim.tracks["mid_scene"][np.searchsorted(test_sim.tracks["track_id"], te.tracks.track_id)]
    out["accuracy_mid_scene"] = float(np.mean((pred == truth_t)[mid])) if mid.any() else None
    stopped = test_sim.tracks["stopped"][np.searchsorted(test_sim.tracks["track_id"], te.tracks.track_id)]
    out["accuracy_stopped"] = float(np.mean((pred == truth_t)[stopped]))
    # ambiguous: the entry arm has more than one movement
    entry = np.array([m.split("_")[0] for m in truth_t])
    per_arm = {a: len({m for m in truth_t[entry == a]}) for a in np.unique(entry)}
    amb = np.array([per_arm[a] > 1 for a in entry])
    sd = settle_distances(te.replay, te.tracks, truth_t, c2m, test_sim)
    ok = amb & np.isfinite(sd)
    out["settle_before_centre_m"] = {
        "ambiguous_tracks": int(amb.sum()), "settled": int(ok.sum()),
        "median": float(np.median(sd[ok])) if ok.any() else None,
        "p10": float(np.percentile(sd[ok], 10)) if ok.any() else None,
        "share_before_centre": float(np.mean(sd[ok] > 0)) if ok.any() else None,
    }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--along", default="time,arc")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    train_sim = simulate(a.tracks, seed=a.seed, approaches=4, realistic=True)
    test_sim = simulate(a.tracks, seed=a.seed + 1, approaches=4, realistic=True)
    res = {}
    for along in a.along.split(","):
        r = run(along, train_sim, test_sim, stages.Params())
        res[along] = r
        sd = r["settle_before_centre_m"]
        print(f"[{along}] K={r['k']} ARI={r['ari']:.3f} purity={r['purity']:.3f} final accuracy={r['final_accuracy']:.3f} "
              f"(mid-scene {r['accuracy_mid_scene']}, stopped {r['accuracy_stopped']:.3f}) undecided={r['undecided']} "
              f"train {r['train_s']:.1f}s test {r['test_s']:.1f}s")
        print(f"    settle (ambiguous, {sd['settled']}/{sd['ambiguous_tracks']} settled): median {sd['median']} m before the centre, "
              f"p10 {sd['p10']}, share before centre {sd['share_before_centre']}")
        print(f"    split movements {r['movements_split']}; errors {r['errors']}")
        if along == "arc":
            print(f"    gate {r['gate']} spacing {r['spacing']:.3f}; train counts {r['train_counts']}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

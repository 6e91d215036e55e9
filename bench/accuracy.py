"""Accuracy on the harder realistic scene (rare movements, U-turns, a second lane, fragments,
outliers; :mod:`tracelab.synth.rare`) and optionally the VTP crossroad (issue 11).

    python bench/accuracy.py [--tracks 1500] [--seed 0] [--vtp PATH [--folds 5]] [--json OUT] [--cache DIR]

Simulator: trains (``along="arc"``, K automatic) on one recording (``--seed``) and tests on
another (``--seed + 1``); clusters are mapped to movements by their training majority.
Reports, on the test tracks: accuracy on all tracks (an ``unknown`` or undecided final
decision counts as wrong), accuracy on the decided tracks and the fraction unknown; the
accuracy per movement-frequency band (by the movement's number of *training* tracks:
< 10, 10-40, 40-150, > 150); accuracy of fragments, second-lane vehicles, U-turns and outliers;
and **wrong-approach decisions on tracks seen entering** (first detection outside the
model's gate, on the track's own entry arm, and a later one inside it): decisions whose movement starts on another
arm than the track's own.

**Ceiling** (docs/method.md §24): a test track whose observed part lies entirely where its
movement still overlaps another movement cannot be told apart by anyone. Reference paths: the
mean arc-grid path of each (movement, lane) over the training tracks seen entering and
reaching the grid's end (not outliers). A test track is *indistinguishable* if none of its
detections projects inside its own reference path (never observed on the modelled span), or
if every detection that does lies within ``--overlap-m`` (1 m, four times the simulator's
detection noise) of another movement's reference path. Reported: how many tracks (and
fragments) are, how many errors are of that kind, and the ceiling ``1 - (indistinguishable
errors) / tracks`` (every other error fixed, those left). ``--oracle``: the same test with a
model built on the *true* movement labels (one cluster per movement: what a perfect clustering
gives).

**Error classes** (``[classes]``, docs/method.md §26): every test track falls in one of, in
this order, indistinguishable, outlier, whole track first seen inside the gate, fragment,
whole track seen entering, other; errors and tracks are counted per class.

``--cache DIR``: the trained simulator models are kept there and reused (a change to the
online classification needs no retraining; empty the directory after any change to
reconstruction, clustering or modelling). VTP is always retrained.

VTP (``--vtp``): 5-fold cross-validation by track as in ``scripts/vtp_labels.py`` (its labels
and fold draw), reporting the same decided / unknown figures.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pickle
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # bench/vtpfolds.py

import vtpfolds

from tracelab import stages  # the README path: train/test wherever they live
from tracelab.method.align.online import UNKNOWN
from tracelab.method.cluster import majority_map
from tracelab.pipeline import chain
from tracelab.synth.rare import arm_of_movement, simulate_rare

ARM_ANGLE = {"S": -90.0, "E": 0.0, "N": 90.0, "W": 180.0}  #: direction of each arm from the centre [deg]
BANDS = ((0, 10), (10, 40), (40, 150), (150, 10**9))


def _pred(final, c2m):
    return np.array([c2m.get(int(c), "unknown" if c == UNKNOWN else "undecided" if c < 0 else f"c{int(c)}")
                     for c in final], dtype=object)


def _acc(ok):
    return float(np.mean(ok)) if np.size(ok) else float("nan")


def _reference_paths(tr, train) -> tuple[list[np.ndarray], list[tuple[str, bool]]]:
    """Mean (N, 2) path of each (movement, lane) over the training tracks seen entering that
    reach the grid's end (not outliers, not cut), at least 2 of them."""
    traj = tr.trajectories
    pos = {str(t): i for i, t in enumerate(train.tracks["track_id"])}
    j = np.array([pos[str(t)] for t in traj.track_id])
    inside = np.asarray(traj.extra.get("arc_inside", np.zeros(len(traj), bool)), dtype=bool)
    ok = traj.valid[:, 0] & traj.valid[:, -1] & ~inside & ~train.tracks["outlier"][j] & ~train.tracks["fragment"][j]
    mov, lane = train.tracks["movement"][j].astype(str), train.tracks["lane2"][j]
    ix, iy = traj.dims.index("x"), traj.dims.index("y")
    refs, keys = [], []
    for m in sorted(set(mov.tolist())):
        for ln in (False, True):
            s = ok & (mov == m) & (lane == ln)
            if s.sum() >= 2:
                refs.append(traj.values[s][:, [ix, iy], :].mean(axis=0).T)
                keys.append((m, bool(ln)))
    return refs, keys


def _polyline_distance(P: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of points ``P`` (m, 2) to the polyline ``R`` (N, 2) and whether the nearest
    point is inside it (not beyond either end)."""
    a, ab = R[:-1], np.diff(R, axis=0)
    t = np.einsum("mnk,nk->mn", P[:, None, :] - a[None], ab) / np.maximum(np.einsum("nk,nk->n", ab, ab), 1e-12)
    tc = np.clip(t, 0.0, 1.0)
    d = np.linalg.norm(P[:, None, :] - (a[None] + tc[..., None] * ab[None]), axis=-1)
    j = np.argmin(d, axis=1)
    tj = t[np.arange(len(P)), j]
    inside = ~(((j == 0) & (tj < 0)) | ((j == len(R) - 2) & (tj > 1)))
    return d[np.arange(len(P)), j], inside


def indistinguishable(tracks, truth, lane2, refs, keys, tol: float) -> np.ndarray:
    """(n,) bool: test tracks whose observed part on the modelled span lies within ``tol``
    of another movement's reference path everywhere, or off the span (module docstring)."""
    out = np.zeros(len(tracks), dtype=bool)
    for i in range(len(tracks)):
        a, b = tracks.offsets[i], tracks.offsets[i + 1]
        P = np.c_[tracks.x[a:b], tracks.y[a:b]]
        own = [q for q, k in enumerate(keys) if k == (truth[i], bool(lane2[i]))] or \
              [q for q, k in enumerate(keys) if k[0] == truth[i]]
        if not own:
            continue
        _, inside = _polyline_distance(P, refs[own[0]])
        if not inside.any():
            out[i] = True
            continue
        Pi = P[inside]
        out[i] = any(np.max(_polyline_distance(Pi, R)[0]) < tol for R, k in zip(refs, keys) if k[0] != truth[i])
    return out


def train_sim(n: int, seed: int, p: stages.Params, cache: str | None = None):
    """(train recording, test recording, TrainResult, training seconds); ``cache``: a
    directory where the trained result is kept (pickled) and reused by later runs of the same
    ``n``, ``seed`` and parameters (a classification change needs no retraining; delete the
    directory after a change to reconstruction, clustering or modelling)."""
    key = None
    if cache:
        key = Path(cache) / f"sim_n{n}_s{seed}_{hashlib.sha1(repr(p).encode()).hexdigest()[:10]}.pkl"
        if key.exists():
            with key.open("rb") as f:
                train, tr, t_train = pickle.load(f)
            return train, simulate_rare(n, seed=seed + 1), tr, t_train
    t0 = time.perf_counter()
    train = simulate_rare(n, seed=seed)
    tr = stages.train(train.detections, p)
    t_train = time.perf_counter() - t0
    if key is not None:
        key.parent.mkdir(parents=True, exist_ok=True)
        with key.open("wb") as f:
            pickle.dump((train, tr, t_train), f)
    return train, simulate_rare(n, seed=seed + 1), tr, t_train


def run_sim(n: int, seed: int, p: stages.Params, overlap_m: float = 1.0, oracle: bool = False,
            cache: str | None = None) -> dict:
    train, test, tr, t_train = train_sim(n, seed, p, cache)
    ids = tr.trajectories.track_id
    lab = np.array([train.labels[str(i)] for i in ids], dtype=object)
    c2m = majority_map(tr.clusters.labels, lab.astype(str))
    te = stages.test(tr.model, test.detections, p)
    tt = test.tracks
    pos = {str(t): i for i, t in enumerate(tt["track_id"])}
    j = np.array([pos[str(t)] for t in te.tracks.track_id])
    truth = tt["movement"][j]
    pred = _pred(te.final, c2m)
    ok = pred == truth
    unknown = te.final == UNKNOWN
    decided = te.final >= 0
    n_train = Counter(lab.tolist())
    bands = {}
    for lo, hi in BANDS:
        s = np.array([lo <= n_train.get(m, 0) < hi for m in truth])
        if s.any():
            bands[f"{lo}-{hi if hi < 10**9 else 'inf'}"] = {"n": int(s.sum()), "accuracy": _acc(ok[s]),
                                                          "movements": sorted({m for m in truth[s]})}
    gate = tr.model.arc.gate
    first = tt["first_xy"][j]
    arm_t = np.array([arm_of_movement(m) for m in truth], dtype=object)
    # seen entering: first detected outside the gate, on its own entry arm (a fragment first
    # seen on its exit leg, beyond the junction, has not been seen entering)
    ang = np.degrees(np.arctan2(first[:, 1], first[:, 0]))
    arm_ang = np.array([ARM_ANGLE[a] for a in arm_t])
    on_arm = np.abs((ang - arm_ang + 180.0) % 360.0 - 180.0) < 45.0
    # ... and then crossed into the gate (a U-turn's fragment on its exit leg starts outside
    # the gate on its own arm, leaving: it never entered)
    te_in = gate.inside(np.c_[te.tracks.x, te.tracks.y]).astype(np.int64)
    reaches = np.add.reduceat(te_in, te.tracks.offsets[:-1]) > 0 if len(te.tracks) else np.zeros(0, dtype=bool)
    entering = ~gate.inside(first) & on_arm & reaches
    arm_p = np.array([arm_of_movement(m) if "_to_" in m else "" for m in pred], dtype=object)
    wrong_app = entering & decided & (arm_p != arm_t)
    flags = {k: tt[k][j] for k in ("fragment", "lane2", "uturn", "outlier")}
    refs, keys = _reference_paths(tr, train)
    amb = indistinguishable(te.tracks, truth, flags["lane2"], refs, keys, overlap_m)
    err = ~ok
    band_of = {}
    for lo, hi in BANDS:
        s = np.array([lo <= n_train.get(m, 0) < hi for m in truth])
        if s.any() and (s & ~amb).any():
            band_of[f"{lo}-{hi if hi < 10**9 else 'inf'}"] = _acc(ok[s & ~amb])
    ceiling = {
        "overlap_m": overlap_m, "indistinguishable": int(amb.sum()),
        "fragments": int(flags["fragment"].sum()), "indistinguishable_fragments": int((amb & flags["fragment"]).sum()),
        "errors": int(err.sum()), "indistinguishable_errors": int((amb & err).sum()),
        "fragment_errors": int((err & flags["fragment"]).sum()),
        "indistinguishable_fragment_errors": int((err & amb & flags["fragment"]).sum()),
        "ceiling": 1.0 - float((amb & err).sum()) / max(len(truth), 1),
        "accuracy_distinguishable": _acc(ok[~amb]), "bands_distinguishable": band_of,
    }
    seen_whole = entering & ~flags["fragment"] & ~flags["outlier"]
    # error classes (exclusive, in this order; docs/method.md §24, §26)
    first_in = gate.inside(first)
    classes = {"indistinguishable": amb, "outlier": ~amb & flags["outlier"],
               "whole_first_inside": ~amb & ~flags["outlier"] & ~flags["fragment"] & first_in}
    rest = ~np.logical_or.reduce(list(classes.values()))
    classes["fragment"] = rest & flags["fragment"]
    classes["whole_seen_entering"] = rest & ~flags["fragment"] & entering
    classes["other"] = rest & ~flags["fragment"] & ~entering
    breakdown = {k: {"tracks": int(v.sum()), "errors": int((v & err).sum()),
                     "examples": Counter(f"{a}->{b}" for a, b in zip(truth[v & err], pred[v & err])).most_common(6)}
                 for k, v in classes.items()}
    if oracle:  # one cluster per true movement: what a perfect clustering gives
        names = sorted(set(lab.astype(str).tolist()))
        om = chain.build_model(tr.trajectories, np.array([names.index(m) for m in lab.astype(str)]), p, tracks=tr.tracks)
        ok_o = _pred(stages.test(om, test.detections, p).final, dict(enumerate(names))) == truth
        ceiling["oracle_accuracy"] = _acc(ok_o)
        ceiling["oracle_whole_accuracy"] = _acc(ok_o[~flags["fragment"] & ~flags["outlier"]])
    sizes = np.bincount(tr.clusters.labels, minlength=tr.clusters.k)
    return {
        "train_s": round(t_train, 1), "k": int(tr.clusters.k), "cluster_sizes": sizes.tolist(),
        "cluster_to_movement": {int(c): m for c, m in sorted(c2m.items())},
        "movements_without_cluster": sorted(set(n_train) - set(c2m.values())),
        "test_tracks": len(truth), "accuracy": _acc(ok), "decided_accuracy": _acc(ok[decided]),
        "unknown_fraction": float(np.mean(unknown)), "undecided": int(np.sum(te.final == -1)),
        "bands": bands,
        "subsets": {k: {"n": int(v.sum()), "accuracy": _acc(ok[v])} for k, v in flags.items()},
        "whole_accuracy": _acc(ok[~flags["fragment"] & ~flags["outlier"]]),
        "seen_entering_whole_accuracy": _acc(ok[seen_whole]), "seen_entering_whole": int(seen_whole.sum()),
        "ceiling": ceiling, "error_classes": breakdown,
        "entering": int(entering.sum()), "wrong_approach_entering": int(wrong_app.sum()),
        "wrong_approach_examples": Counter(f"{a}->{b}" for a, b in zip(truth[wrong_app], pred[wrong_app])).most_common(8),
        "errors": Counter(f"{a}->{b}" for a, b in zip(truth[~ok], pred[~ok])).most_common(12),
    }


def run_vtp(path: str, folds: int, seed: int, p: stages.Params) -> dict:
    det, labels, masks = vtpfolds.folds(path, folds, seed)
    n = correct = unknown = decided_ok = decided = 0
    errors, ks = Counter(), []
    for m in masks:
        tr = stages.train(det.take(~m), p)
        tl = np.array([labels.get(str(i)) for i in tr.trajectories.track_id], dtype=object)
        kn = np.array([v is not None for v in tl])
        c2m = majority_map(tr.clusters.labels[kn], tl[kn].astype(str))
        te = stages.test(tr.model, det.take(m), p)
        lt = np.array([labels.get(str(i)) for i in te.tracks.track_id], dtype=object)
        kt = np.array([v is not None for v in lt])
        pred = _pred(te.final, c2m)
        ok = pred[kt] == lt[kt]
        n += int(kt.sum())
        correct += int(ok.sum())
        unknown += int(np.sum(te.final[kt] == UNKNOWN))
        dec = te.final[kt] >= 0
        decided += int(dec.sum())
        decided_ok += int(ok[dec].sum())
        errors.update(f"{a}->{b}" for a, b in zip(lt[kt][~ok], pred[kt][~ok]))
        ks.append(int(tr.clusters.k))
    return {"n": n, "accuracy": correct / max(n, 1), "decided_accuracy": decided_ok / max(decided, 1),
            "unknown_fraction": unknown / max(n, 1), "k_per_fold": ks, "errors": errors.most_common()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--k-max", type=int, default=24)
    ap.add_argument("--vtp", default=None)
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--no-sim", action="store_true")
    ap.add_argument("--overlap-m", type=float, default=1.0, help="paths closer than this cannot be told apart [m]")
    ap.add_argument("--oracle", action="store_true", help="also test a model built on the true movement labels")
    ap.add_argument("--json", default=None)
    ap.add_argument("--cache", default=None, help="keep the trained simulator models here and reuse them (classification changes)")
    a = ap.parse_args(argv)
    p = stages.Params(along="arc", k_max=a.k_max, seed=a.seed)
    res = {}
    if not a.no_sim:
        r = res["sim"] = run_sim(a.tracks, a.seed, p, a.overlap_m, a.oracle, a.cache)
        print(f"[sim] K={r['k']} sizes {r['cluster_sizes']}; movements without a cluster {r['movements_without_cluster']}")
        print(f"[sim] accuracy {r['accuracy']:.4f}, on decided {r['decided_accuracy']:.4f}, unknown {r['unknown_fraction']:.4f} "
              f"(undecided {r['undecided']}), whole tracks {r['whole_accuracy']:.4f}")
        for b, v in r["bands"].items():
            print(f"    band {b:>9} training tracks: {v['n']:4d} test tracks, accuracy {v['accuracy']:.4f}")
        for k, v in r["subsets"].items():
            print(f"    {k:>9}: {v['n']:4d}, accuracy {v['accuracy']:.4f}")
        print(f"[sim] wrong-approach decisions on {r['entering']} tracks seen entering: {r['wrong_approach_entering']} "
              f"{r['wrong_approach_examples']}")
        print(f"    errors {r['errors']}")
        c = r["ceiling"]
        print(f"[sim] whole tracks seen entering: {r['seen_entering_whole']}, accuracy {r['seen_entering_whole_accuracy']:.4f}")
        print(f"[ceiling] {c['indistinguishable']} tracks indistinguishable within {c['overlap_m']} m "
              f"({c['indistinguishable_fragments']} of {c['fragments']} fragments); errors {c['errors']}, of them "
              f"indistinguishable {c['indistinguishable_errors']} (fragments: {c['indistinguishable_fragment_errors']} of "
              f"{c['fragment_errors']}); ceiling {c['ceiling']:.4f}; accuracy on the distinguishable {c['accuracy_distinguishable']:.4f}")
        print("    bands on the distinguishable: " + ", ".join(f"{b} {v:.4f}" for b, v in c["bands_distinguishable"].items()))
        print("[classes] " + "; ".join(f"{k} {v['errors']}/{v['tracks']}" for k, v in r["error_classes"].items())
              + " (errors/tracks)")
        for k, v in r["error_classes"].items():
            if v["errors"]:
                print(f"    {k}: {v['examples']}")
        if "oracle_accuracy" in c:
            print(f"[oracle] true-label model: accuracy {c['oracle_accuracy']:.4f}, whole tracks {c['oracle_whole_accuracy']:.4f}")
    if a.vtp:
        v = res["vtp"] = run_vtp(a.vtp, a.folds, a.seed, stages.Params(along="arc", seed=a.seed))
        print(f"[vtp] {a.folds}-fold CV by track: accuracy {v['accuracy']:.4f} on {v['n']}, decided {v['decided_accuracy']:.4f}, "
              f"unknown {v['unknown_fraction']:.4f}; K per fold {v['k_per_fold']}")
        print(f"    errors {v['errors']}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

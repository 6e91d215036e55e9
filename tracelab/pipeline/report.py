"""Scores and reports: the one score function (:func:`score`, on
:mod:`tracelab.method.metrics`), the figures of a session's ``report.json``
(:func:`evaluate_session`) and the summary ``tracelab run`` prints (:func:`run_summary`)."""

from __future__ import annotations

import numpy as np

from tracelab.data.jsonsafe import json_safe
from tracelab.method import metrics
from tracelab.method.align.online import UNDECIDED, UNKNOWN
from tracelab.method.cluster import majority_map

__all__ = ["score", "cluster_map", "evaluate_session", "run_summary"]


def score(final: np.ndarray, truth: np.ndarray, times: np.ndarray | None = None, *, replay=None, cluster_labels=None,
          cluster_truth=None, cmap: dict[int, str] | None = None) -> dict:
    """Clustering and classification scores against ground-truth movements ("" where a
    track has none; only labelled tracks count).

    ``cluster_labels`` / ``cluster_truth``: the training tracks' clusters and movements
    (purity, ARI and the cluster -> movement map; None: no clustering scores, ``cmap``
    given). ``final`` / ``truth``: the test tracks' final decisions and movements;
    ``times`` their classification times (inf: never settled), or ``replay`` (their
    :class:`~tracelab.method.classify.Replay`) to compute them from. Returns ``clustering``
    (:func:`metrics.cluster_scores` or None), ``cluster_to_movement``, ``accuracy`` (None
    without labelled test tracks), ``times`` / ``truth`` (of the labelled test tracks) and
    ``by_movement`` (:func:`metrics.summarise_times`; None without ``times``)."""
    cs = None
    if cluster_labels is not None:
        ct = np.asarray(cluster_truth, dtype=object)
        has = ct != ""
        if has.any():
            cs = metrics.cluster_scores(np.asarray(cluster_labels)[has], ct[has])
        if cmap is None:
            cmap = cs["cluster_to_movement"] if cs is not None else {}
    cmap = cmap or {}
    final = np.asarray(final)
    truth = np.asarray(truth, dtype=object)
    lab = truth != ""
    if times is None and replay is not None:
        times = metrics.classification_times(replay, truth, cmap)
    out = {"clustering": cs, "cluster_to_movement": cmap, "accuracy": None, "times": None, "truth": truth[lab],
           "by_movement": None}
    if lab.any():
        out["accuracy"] = metrics.final_accuracy(final[lab], truth[lab].astype(str), cmap)
    if times is not None:
        t = np.asarray(times, dtype=np.float64)[lab]
        out["times"] = t
        if lab.any():
            with np.errstate(invalid="ignore"):  # percentiles of inf (never settled) are inf, not a warning
                out["by_movement"] = metrics.summarise_times(t, truth[lab])
    return out


def cluster_map(sess) -> dict[int, str]:
    """Cluster id -> majority movement of its labelled training tracks (session clusters)."""
    _, tbl = sess.clusters()
    if "movement" not in tbl.column_names:
        return {}
    mv = np.asarray(tbl.column("movement").to_pylist(), dtype=object)
    cl = np.asarray(tbl.column("cluster").to_numpy())
    has = mv != ""
    return majority_map(cl[has], mv[has]) if has.any() else {}


def evaluate_session(sess) -> dict:
    """The figures of ``report.json`` from a session's artifacts (labels optional)."""
    ing = sess.json("ingest.json")
    pre = sess.json("preprocess.json")
    clusters, ctbl = sess.clusters()
    ftbl, _ = sess.table("final.parquet", "final")
    model = sess.model()
    sizes = np.bincount(clusters.labels, minlength=clusters.k).tolist()
    rep = {
        "schema": "report/1",
        "inputs": [{"path": s["input"]["path"], "role": s["input"]["role"], "source": s["input"]["source"],
                    "detections": s["detections"], "tracks": s["tracks"]} for s in ing["inputs"]],
        "tracks_in": int(sum(s["tracks"] for s in ing["inputs"] if s["input"]["role"] == "train")),
        "test_tracks_in": int(sum(s["tracks"] for s in ing["inputs"] if s["input"]["role"] == "test")),
        "preprocess": {r: v["counts"] for r, v in pre["reports"].items()},
        "holdout": pre["holdout"],
        "train_tracks": int(ctbl.num_rows),
        "test_tracks": int(ftbl.num_rows),
        "k": int(clusters.k),
        "cluster_sizes": sizes,
        "cluster_names": list(model.names),
        "silhouette": {str(k): v for k, v in clusters.silhouette.items()},
        "labels": "movement" in ctbl.column_names,
        "purity": None, "ari": None, "accuracy": None, "cluster_to_movement": None, "classification_time_s": None,
    }
    fdec = np.asarray(ftbl.column("decision").to_numpy(), dtype=np.int64) if ftbl.num_rows else np.zeros(0, np.int64)
    # final decisions that name no movement: -1 undecided (no grid point reached), -2 unknown
    # (no movement plausible, docs/method.md §22); accuracy counts them as wrong
    rep["undecided"] = int(np.sum(fdec == UNDECIDED))
    rep["unknown"] = int(np.sum(fdec == UNKNOWN))
    rep["kept"] = rep["train_tracks"] + rep["test_tracks"]
    if "movement" in ctbl.column_names:
        labelled = "movement" in ftbl.column_names and ftbl.num_rows
        if labelled:
            final = np.asarray(ftbl.column("decision").to_numpy(), dtype=np.int64)
            truth = np.asarray(ftbl.column("movement").to_pylist(), dtype=object)
            ct = np.asarray(ftbl.column("classification_time").to_numpy(zero_copy_only=False), dtype=np.float64)
            times = np.where(np.isnan(ct), np.inf, ct)
        else:
            final, truth, times = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=object), np.zeros(0)
        sc = score(final, truth, times, cluster_labels=np.asarray(ctbl.column("cluster").to_numpy()),
                   cluster_truth=np.asarray(ctbl.column("movement").to_pylist(), dtype=object))
        cs = sc["clustering"]
        if cs is not None:
            rep.update(purity=cs["purity"], ari=cs["ari"], cluster_to_movement={str(k): v for k, v in cs["cluster_to_movement"].items()})
        if sc["accuracy"] is not None:
            fin = sc["times"][np.isfinite(sc["times"])]
            rep["accuracy"] = sc["accuracy"]
            lab = truth != ""
            dec = lab & (final >= 0)
            rep["decided_accuracy"] = (metrics.final_accuracy(final[dec], truth[dec].astype(str), sc["cluster_to_movement"])
                                       if dec.any() else None)
            rep["classification_time_s"] = {
                "median": float(np.median(fin)) if fin.size else None,
                "mean": float(np.mean(fin)) if fin.size else None,
                "never": int(sc["times"].size - fin.size),
                "by_movement": sc["by_movement"],
            }
    return json_safe(rep)


def run_summary(sess, ran: dict, pdict: dict, holdout: float, total_s: float) -> dict:
    """The summary of a run (what ``tracelab run --json`` prints)."""
    rep = sess.report()
    return {
        "session": str(sess.path),
        "tracks_in": rep["tracks_in"] + rep["test_tracks_in"],
        "kept": rep["kept"],
        "train_tracks": rep["train_tracks"],
        "test_tracks": rep["test_tracks"],
        "clusters": rep["k"],
        "cluster_sizes": rep["cluster_sizes"],
        "accuracy": rep["accuracy"],
        "unknown": rep.get("unknown", 0),
        "undecided": rep.get("undecided", 0),
        "purity": rep["purity"],
        "classification_time_median_s": (rep["classification_time_s"] or {}).get("median"),
        "stages": {k: {"seconds": round(v["seconds"], 4), "cached": v["cached"], "computed_s": round(v["computed_s"], 4),
                       "counts": v["counts"]} for k, v in ran.items()},
        "total_s": round(total_s, 4),
        "artifacts": sorted({a["path"] for r in sess.manifest["stages"].values() for a in r.get("artifacts", [])}),
        "params": pdict,
        "holdout": holdout,
        "report": rep,
    }


#: a cluster whose model rests on fewer training tracks is flagged (the run's warning, the audit)
FEW_TRACKS = 10


def split_warnings(n_train: int, n_test: int, holdout: float, test_logs: bool) -> list[str]:
    """The run's warning when the holdout left no test track: nothing is classified, scored
    or predicted, which a summary of zeros would not say."""
    if n_test or test_logs or not holdout > 0:
        return []
    return [f"no test tracks: holding out {holdout:.0%} of {n_train} tracks (by track, --holdout) left none, so nothing "
            "is classified, scored or predicted (give --test LOG, or more tracks)"]


#: what a dropped track's reason means and what changes it (:func:`dropped_warnings`)
DROP_HINTS = {
    "never_crosses_gate": "the arc-length gate is never entered (--gate, --gate-radius move it)",
    "too_little_motion_inside_gate": "first seen inside the gate and hardly moving there (parked or waiting)",
}


def dropped_warnings(dropped, show: int = 5) -> list[str]:
    """One line per reason of the tracks ``dropped`` [(source, track_id, reason)] by the
    reconstruction: how many, the first ``show`` of them and what the reason means; every
    one is listed in the manifest (a line per track flooded the console of a fleet)."""
    by: dict[str, list] = {}
    for src, tid, why in dropped:
        by.setdefault(str(why), []).append((str(src), str(tid)))
    out = []
    for why, rows in sorted(by.items(), key=lambda kv: (-len(kv[1]), kv[0])):
        srcs = {s for s, _ in rows}
        name = (lambda s, t: f"'{t}'") if len(srcs) == 1 else (lambda s, t: f"'{t}' of '{s}'")
        shown = ", ".join(name(s, t) for s, t in rows[:show]) + (", ..." if len(rows) > show else "")
        where = f" of '{next(iter(srcs))}'" if len(srcs) == 1 else ""
        hint = f"; {DROP_HINTS[why]}" if why in DROP_HINTS else ""
        out.append(f"{len(rows)} track{'s' if len(rows) != 1 else ''}{where} not reconstructed: {why} ({shown}){hint}; "
                   "all listed in the manifest")
    return out


def cluster_warnings(sizes, few: int = FEW_TRACKS) -> list[str]:
    """One line naming the clusters whose model rests on fewer than ``few`` training tracks:
    their spread leans on the pooled shape and their decisions on little evidence."""
    small = [(c, int(n)) for c, n in enumerate(sizes) if n < few]
    if not small:
        return []
    shown = ", ".join(f"c{c} {n}" for c, n in small[:8]) + (", ..." if len(small) > 8 else "")
    return [f"{len(small)} of {len(sizes)} clusters rest on fewer than {few} training tracks ({shown}): their models are "
            "rough (more data, or fewer clusters: --k-max, --k; tracelab audit lists them)"]

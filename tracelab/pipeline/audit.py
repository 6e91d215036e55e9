"""The offline audit of a pile of logs (``tracelab audit``).

Audits a session (running the pipeline first when given logs) and reports, per input file
and per source (``"<file>:<topic>"``):

* messages, detections, tracks;
* track durations and sampling intervals (distributions: quantiles and a histogram);
* the dropped-frame rate: within a track, a gap of ``dt`` where the source's nominal frame
  interval (the median interval of that source) is ``h`` hides ``round(dt / h) - 1`` frames;
  the rate is hidden / (observed + hidden);
* tracks dropped (by reason), truncated to the horizon and extrapolated to it, and those
  kept that the reconstruction dropped (``not_reconstructed``, by reason);

and for the model:

* clusters and their sizes, the clusters whose model rests on fewer than ``FEW_TRACKS``
  tracks (flagged: their spread leans on the pooled prior, docs/method.md §22), and along
  arc how many members of each were seen entering the gate, and each cluster's mean
  silhouette on the clustering features (evidence of its purity: near 0 or below, it
  overlaps another cluster), and how many of its members were not observed over the whole
  model grid (``partial_members``: fragments, tracks first seen inside the gate);
* outliers: tracks far from every cluster. For each reconstructed track (training and
  held out) and cluster, the squared Mahalanobis distance of its trajectory over the model
  grid, summed over the classified dimensions (x, y: d2 = sum_d |L_kd^-1 (v_d - m_kd)|^2,
  with L the model's Cholesky factor); a training track's distance to its own cluster is
  taken with the track left out of that cluster (:func:`loo_own_distance`; in clusters of
  at least ``LOO_MIN`` = 10 members: left-one-out covariances of fewer are degenerate). Two rules, a track is listed when either holds:
  *chi2*: under a Gaussian model d2 ~ chi2(D N), so the smallest d2 above the chi2 quantile
  ``1 - outlier_p`` (default 1e-3); *robust*: the regularised covariances make d2 much
  smaller than D N in practice (see ``d2_per_dof`` in the report), so also
  ``log(d2 / dof)`` more than 5 MADs above the median of the training tracks'.
* calibration: the fraction of held-out reconstructed grid points inside their cluster's
  ellipses (cluster: the nearest k-means centre of the track's start/end, the clustering
  rule). The model's per-dimension covariances make each ellipse axis-aligned with
  semi-axes r*sd_x, r*sd_y. Reported for the ellipse that should hold 95% of a Gaussian
  (r = 2.448, chi2 with 2 dof) -- the headline figure, near 0.95 for a calibrated model --
  and for the literal 2-sigma ellipse (r = 2, which holds 1 - exp(-2) = 86.5%). Without
  held-out tracks the training tracks are used and the report says so.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.linalg import solve_triangular

from tracelab.errors import UsageError
from tracelab.method import align
from tracelab.method.cluster import endpoint_features, majority_map, silhouette_samples
from tracelab.pipeline.report import FEW_TRACKS
from tracelab.pipeline.run import run
from tracelab.session.directory import Session, is_session

__all__ = ["audit", "audit_session", "distribution", "mahalanobis", "R95"]

LOO_MIN = 10  # leave-one-out only in clusters this large: a covariance from fewer is degenerate
SILHOUETTE_SAMPLE = 2000  # training tracks the per-cluster silhouettes are measured on (n^2 distances)
ROBUST_Z = 5.0  # MADs above the median log(d2/dof) of the training tracks
R95 = math.sqrt(-2.0 * math.log(0.05))  # 2.4477: radius of the 95% ellipse of a 2-D Gaussian
_Q = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)


def distribution(v, bins: int = 10) -> dict:
    """Quantiles, mean and a histogram of ``v`` (finite values only)."""
    v = np.asarray(v, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0}
    q = np.quantile(v, _Q)
    try:
        cnt, edges = np.histogram(v, bins=bins)
    except ValueError:  # all values (almost) equal: one bin
        cnt, edges = np.array([v.size]), np.array([q[0], q[-1]])
    return {
        "n": int(v.size), "mean": float(v.mean()), "min": float(q[0]), "p5": float(q[1]), "p25": float(q[2]),
        "median": float(q[3]), "p75": float(q[4]), "p95": float(q[5]), "max": float(q[6]),
        "histogram": {"edges": edges.tolist(), "counts": cnt.tolist()},
    }


def mahalanobis(values: np.ndarray, valid: np.ndarray, model) -> tuple[np.ndarray, np.ndarray]:
    """Squared Mahalanobis distances (B, K) of trajectories ``values`` (B, D, N; the
    model's dims) to every cluster over their leading valid grid points, summed over the
    classified dimensions, and the degrees of freedom (B,)."""
    di = model.dim_index()
    B = values.shape[0]
    n_valid = np.argmin(np.concatenate([valid, np.zeros((B, 1), dtype=bool)], axis=1), axis=1)  # leading run
    d2 = np.zeros((B, model.k))
    for k in range(model.k):
        for d in di:
            r = values[:, d, :] - model.mean[k, d][None, :]  # (B, N)
            w = solve_triangular(model.chol[k, d], r.T, lower=True, check_finite=False).T  # prefix-exact
            cs = np.cumsum(w * w, axis=1)
            d2[:, k] += np.where(n_valid > 0, cs[np.arange(B), np.maximum(n_valid - 1, 0)], 0.0)
    return d2, n_valid * di.size


def loo_own_distance(values: np.ndarray, valid: np.ndarray, labels: np.ndarray, model, chunk: int = 1000,
                     min_members: int = 3) -> np.ndarray:
    """Squared Mahalanobis distance (B,) of each *training* trajectory to its own cluster
    with that trajectory left out of the cluster's mean and covariance.

    A member pulls its cluster's empirical covariance towards itself: in-sample its
    distance cannot exceed about the cluster size, so a gross outlier hides inside its own
    cluster (masking). Leaving it out: mean m_j = (J m - v_j) / (J - 1), empirical
    covariance S_j = (sum_i r_i r_i^T - J/(J-1) r_j r_j^T) / (J - 2) with r = v - m, plus the
    model's regulariser (its covariance minus the empirical one, unchanged). A model whose
    covariances were shrunk towards the pooled one (``params["prior_tracks"]``, docs/method.md
    §22) keeps the cluster's weight w on the empirical part: C_j = w S_j + (cov - w S).
    Clusters with fewer than ``min_members`` (at least 3) members keep the in-sample
    distance."""
    di = model.dim_index()
    B, N = values.shape[0], values.shape[2]
    n_valid = np.argmin(np.concatenate([valid, np.zeros((B, 1), dtype=bool)], axis=1), axis=1)
    out = np.zeros(B)
    own = model.own_spread_weights()
    for k in range(model.k):
        members = np.flatnonzero(labels == k)
        J = members.size
        wk = float(own[k])
        for d in di:
            V = values[members, d, :]
            m = V.mean(axis=0)
            R = V - m
            G = R.T @ R
            if J < max(3, min_members):
                w = np.linalg.solve(model.chol[k, d][None], (V - model.mean[k, d])[..., None])[..., 0]
            else:
                reg = model.cov[k, d] - wk * G / (J - 1)
                w = np.empty((J, N))
                for a in range(0, J, chunk):
                    r = R[a:a + chunk]
                    C = wk * (G[None] - (J / (J - 1)) * r[:, :, None] * r[:, None, :]) / (J - 2) + reg[None]
                    L = np.linalg.cholesky(C)
                    w[a:a + chunk] = np.linalg.solve(L, (J / (J - 1) * r)[..., None])[..., 0]
            cs = np.cumsum(w * w, axis=1)
            nv = n_valid[members]
            out[members] += np.where(nv > 0, cs[np.arange(J), np.maximum(nv - 1, 0)], 0.0)
    return out


def _by_source(det, horizon: float | None) -> dict[str, dict]:
    """Per-source statistics of a raw detections table."""
    out: dict[str, dict] = {}
    if len(det) == 0:
        return out
    src = det.source.astype(str)
    key = np.char.add(np.char.add(src, "\x1f"), det.track_id.astype(str))
    uk, code = np.unique(key, return_inverse=True)
    order = np.lexsort((det.t, code))
    t, c = det.t[order], code[order]
    starts = np.flatnonzero(np.concatenate([[True], c[1:] != c[:-1]]))
    ends = np.append(starts[1:], c.size) - 1
    dur = t[ends] - t[starts]
    npts = ends - starts + 1
    same = c[1:] == c[:-1]
    dt = np.diff(t)[same]
    dt_code = c[1:][same]
    track_src = np.array([k.partition("\x1f")[0] for k in uk.tolist()], dtype=object)
    track_tid = np.array([k.partition("\x1f")[2] for k in uk.tolist()], dtype=object)
    row_src = track_src[dt_code] if dt.size else np.zeros(0, dtype=object)
    for s in sorted(set(track_src.tolist())):
        tm = track_src == s
        iv = dt[row_src == s] if dt.size else np.zeros(0)
        iv_pos = iv[iv > 0]
        h = float(np.median(iv_pos)) if iv_pos.size else float("nan")
        hidden = 0
        if iv_pos.size and h > 0:
            gaps = iv_pos[iv_pos > 1.5 * h]
            hidden = int(np.sum(np.maximum(np.round(gaps / h) - 1, 0)))
        observed = int(npts[tm].sum())
        rec = {
            "source": s, "detections": observed, "tracks": int(tm.sum()),
            "durations_s": distribution(dur[tm]), "intervals_s": distribution(iv_pos),
            "frame_interval_s": h if h == h else None, "hidden_frames": hidden,
            "dropped_frame_rate": hidden / (observed + hidden) if observed + hidden else None,
            "_dur": dict(zip(track_tid[tm].tolist(), dur[tm].tolist())),
        }
        out[s] = rec
    return out


def audit_session(sess, *, outlier_p: float = 1e-3, max_outliers: int = 50) -> dict:
    """The audit of one session's artifacts (see the module docstring), read under the
    session's shared lock from one complete run (:meth:`Session.reading`)."""
    with sess.reading():
        return _audit_session(sess, outlier_p, max_outliers)


def _audit_session(sess, outlier_p: float, max_outliers: int) -> dict:
    from scipy.stats import chi2  # lazy: scipy.stats takes about 0.5 s to import; only the audit needs it

    ing = sess.json("ingest.json")
    pre = sess.json("preprocess.json")
    params = sess.manifest.get("params", {})
    horizon = align.get(params.get("along", "time")).horizon(params)
    det = sess.detections()
    per_src = _by_source(det, horizon)
    del det
    if sess.has("test_detections.parquet"):
        tdet = sess.detections("test_detections.parquet")
        per_src.update(_by_source(tdet, horizon))
        del tdet
    tracks, split = sess.tracks()
    kept = {}
    for s, i, sp in zip(tracks.source.tolist(), tracks.track_id.tolist(), split.tolist()):
        kept[(s, i)] = sp
    dropped: dict[str, dict[str, int]] = {}
    for role in pre["reports"].values():
        for d in role["dropped"]:
            r = dropped.setdefault(d["source"], {})
            r[d["reason"]] = r.get(d["reason"], 0) + 1
    # tracks kept by preprocessing that the reconstruction dropped (along arc: never entering
    # the gate, hardly moving inside it), per source and reason, as the run warned them
    unrec: dict[str, dict[str, int]] = {}
    for d in ((sess.stage("reconstruct") or {}).get("counts") or {}).get("dropped_tracks", []):
        r = unrec.setdefault(d["source"], {})
        r[d["reason"]] = r.get(d["reason"], 0) + 1
    for s, rec in per_src.items():
        durs = rec.pop("_dur")
        trunc = ext = nk = 0
        for tid, du in durs.items():
            if (s, tid) not in kept:
                continue
            nk += 1
            if horizon is not None:
                trunc += du > horizon + 1e-9
                ext += du < horizon - 1e-9
        rec["preprocess"] = {"kept": nk, "dropped": dropped.get(s, {}), "truncated": int(trunc), "extrapolated": int(ext),
                             "not_reconstructed": unrec.get(s, {})}

    files = []
    for item in ing["inputs"]:
        summ = item.get("summary") or {}
        topics = summ.get("topics") or {}
        srcs = []
        for s in item.get("sources", []):
            rec = dict(per_src.get(s, {"source": s}))
            tinfo = topics.get(s, {})
            rec["topic"] = tinfo.get("topic")
            rec["type"] = tinfo.get("type")
            rec["messages"] = tinfo.get("messages")
            srcs.append(rec)
        files.append({
            "path": item["input"]["path"], "role": item["input"]["role"],
            "format": ((summ.get("inputs") or [{}])[0]).get("format"),
            "messages": summ.get("messages_read"), "detections": item["detections"], "tracks": item["tracks"],
            "skipped": summ.get("skipped", {}), "rows_dropped": summ.get("rows_dropped", {}),
            "warnings": summ.get("warnings", []), "sources": srcs,
        })

    # model figures
    model = sess.model()
    clusters, ctbl = sess.clusters()
    traj, tsplit = sess.trajectories()
    if model.k != clusters.k or len(model.names) != clusters.k:
        raise UsageError(f"session {sess.path}: its model has {model.k} clusters, its clustering {clusters.k}; "
                         "they come from different runs: run tracelab run again")
    sizes = np.bincount(clusters.labels, minlength=clusters.k).tolist()
    own_w = model.own_spread_weights()
    cl_info = [{"cluster": c, "name": model.names[c], "size": sizes[c], "few_tracks": sizes[c] < FEW_TRACKS,
                "own_spread_weight": float(own_w[c])} for c in range(clusters.k)]
    entry = model.arc.entry if model.arc is not None else None
    if entry is not None and len(entry["n"]) == clusters.k:
        for c in cl_info:  # members seen entering the gate: the evidence of the movement's approach
            c["seen_entering"] = int(entry["n"][c["cluster"]])
    if "movement" in ctbl.column_names:
        mv = np.asarray(ctbl.column("movement").to_pylist(), dtype=object)
        mm = majority_map(clusters.labels, mv)
        for c in cl_info:
            c["movement"] = mm.get(c["cluster"])
    # members not observed over the whole model grid (fragments, tracks first seen inside the
    # gate or lost before its end): modelled from extended values, docs/method.md §24
    tr_rows = np.flatnonzero(tsplit == "train")
    if tr_rows.size == clusters.labels.size:
        partial = np.bincount(clusters.labels[~traj.valid[tr_rows].all(axis=1)], minlength=clusters.k)
        for c in cl_info:
            c["partial_members"] = int(partial[c["cluster"]])
    # evidence of each cluster's purity: the mean silhouette of its members on the clustering
    # features (near 1: apart from every other cluster; near 0 or below: it overlaps another,
    # a mixed or split movement), on a seeded sample of at most SILHOUETTE_SAMPLE tracks
    if tr_rows.size == clusters.labels.size and clusters.k > 1:
        pick = np.arange(tr_rows.size)
        if pick.size > SILHOUETTE_SAMPLE:
            pick = np.sort(np.random.default_rng(0).choice(pick.size, SILHOUETTE_SAMPLE, replace=False))
        sil = silhouette_samples(endpoint_features(traj.values[tr_rows[pick]], traj.dims), clusters.labels[pick])
        for c in cl_info:
            m = clusters.labels[pick] == c["cluster"]
            c["silhouette"] = float(np.mean(sil[m])) if m.any() else None
    # the trajectory values in the model's dims
    idx = [traj.dims.index(d) for d in model.dims]
    values = traj.values[:, idx, :]
    d2, dof = mahalanobis(values, traj.valid, model)
    tr = np.flatnonzero(tsplit == "train")
    if tr.size == clusters.labels.size and tr.size:  # training tracks: leave-one-out to their own cluster
        own = loo_own_distance(values[tr], traj.valid[tr], clusters.labels, model, min_members=LOO_MIN)
        d2[tr, clusters.labels] = own
    dmin = d2.min(axis=1) if d2.size else np.zeros(0)
    nearest = d2.argmin(axis=1) if d2.size else np.zeros(0, dtype=np.int64)
    ok = dof > 0
    thr = chi2.ppf(1.0 - outlier_p, np.maximum(dof, 1))
    by_chi2 = ok & (dmin > thr)
    # robust, data-relative rule: log d2 per dof far above the training tracks' (median + 5 MAD)
    lz = np.log(np.maximum(dmin, 1e-300) / np.maximum(dof, 1))
    ref = lz[ok & (tsplit == "train")] if np.any(ok & (tsplit == "train")) else lz[ok]
    med = float(np.median(ref)) if ref.size else 0.0
    mad = float(1.4826 * np.median(np.abs(ref - med))) if ref.size else 0.0
    robust_thr = med + ROBUST_Z * mad
    by_robust = ok & (lz > robust_thr) if mad > 0 else np.zeros_like(ok)
    flagged = np.flatnonzero(by_chi2 | by_robust)
    flagged = flagged[np.argsort(-(dmin[flagged] / np.maximum(dof[flagged], 1)))]
    outliers = {
        "rule": (f"chi2: min over clusters of the squared Mahalanobis distance d2 > chi2 quantile 1-{outlier_p:g} "
                 f"(dof = dims x grid points); robust: log(d2/dof) > median + {ROBUST_Z:g} MAD of the training tracks'"),
        "p": outlier_p, "checked": int(len(traj)), "count": int(flagged.size),
        "count_chi2": int(by_chi2.sum()), "count_robust": int(by_robust.sum()),
        "fraction": float(flagged.size / max(1, len(traj))),
        "robust_threshold_d2_per_dof": float(math.exp(robust_thr)),
        "tracks": [{"source": str(traj.source[i]), "track_id": str(traj.track_id[i]), "split": str(tsplit[i]),
                    "nearest": int(nearest[i]), "mahalanobis": float(math.sqrt(dmin[i])), "d2": float(dmin[i]),
                    "dof": int(dof[i]), "chi2_threshold": float(thr[i]), "chi2": bool(by_chi2[i]),
                    "robust": bool(by_robust[i])} for i in flagged[:max_outliers]],
        "listed": int(min(flagged.size, max_outliers)),
        "d2_per_dof": distribution(dmin / np.maximum(dof, 1)),
    }
    calib = calibration(traj, tsplit, model, clusters)
    return {
        "schema": "audit/1",
        "session": str(sess.path),
        "params": params,
        "files": files,
        "preprocess": {r: v["counts"] for r, v in pre["reports"].items()},
        "clusters": {"k": int(clusters.k), "sizes": sizes, "clusters": cl_info, "few_tracks_below": FEW_TRACKS,
                     "few_tracks": [c["cluster"] for c in cl_info if c["few_tracks"]]},
        "outliers": outliers,
        "calibration": calib,
    }


def calibration(traj, split, model, clusters) -> dict:
    """Fraction of held-out grid points inside their cluster's ellipses (module docstring)."""
    test = split == "test"
    sample = "held-out"
    if not test.any():
        test = np.ones(len(traj), dtype=bool)
        sample = "training (no held-out tracks: in-sample)"
    idx = np.flatnonzero(test)
    if idx.size == 0:
        return {"sample": sample, "tracks": 0, "points": 0}
    ix, iy = model.dims.index("x"), model.dims.index("y")
    tx, ty = traj.dims.index("x"), traj.dims.index("y")
    feats = endpoint_features(traj.values[idx], traj.dims)
    cen = np.asarray(clusters.centers)
    assign = np.argmin(((feats[:, None, :] - cen[None]) ** 2).sum(-1), axis=1)
    sd = model.sd()
    zx = (traj.values[idx, tx, :] - model.mean[assign, ix, :]) / sd[assign, ix, :]
    zy = (traj.values[idx, ty, :] - model.mean[assign, iy, :]) / sd[assign, iy, :]
    r2 = zx * zx + zy * zy
    ok = traj.valid[idx]
    n = int(ok.sum())
    in95 = (r2 <= R95 * R95) & ok
    in2 = (r2 <= 4.0) & ok
    per_cluster = []
    for c in range(model.k):
        m = (assign == c)[:, None] & ok
        per_cluster.append({"cluster": c, "tracks": int((assign == c).sum()), "points": int(m.sum()),
                            "inside": float(in95[m].sum() / m.sum()) if m.any() else None})
    per_point = [float(in95[:, j].sum() / ok[:, j].sum()) if ok[:, j].any() else None for j in range(ok.shape[1])]
    return {
        "sample": sample, "tracks": int(idx.size), "points": n,
        "inside": float(in95.sum() / n) if n else None, "expected": 0.95, "radius_sd": R95,
        "inside_2sigma": float(in2.sum() / n) if n else None, "expected_2sigma": 1.0 - math.exp(-2.0),
        "per_cluster": per_cluster, "per_grid_point": per_point,
    }


def audit(targets, *, session=None, console=None, outlier_p: float = 1e-3, max_outliers: int = 50, **run_kwargs) -> dict:
    """Audit sessions and/or logs. Session directories are audited as they are; logs are
    run through the pipeline (cached) in ``session`` (default the run default) first.
    Returns ``{"schema": "audit/1", "sessions": [...]}``."""
    targets = [targets] if isinstance(targets, (str, Path)) else list(targets)
    if not targets:
        raise UsageError("give at least one log or session directory to audit")
    sessions, logs = [], []
    for t in targets:
        (sessions if is_session(t) else logs).append(t)
    reports = []
    if logs:
        res = run(logs, session=session, console=console, **run_kwargs)
        reports.append(audit_session(res.session, outlier_p=outlier_p, max_outliers=max_outliers))
    for s in sessions:
        reports.append(audit_session(Session(s, create=False), outlier_p=outlier_p, max_outliers=max_outliers))
    return {"schema": "audit/1", "sessions": reports}

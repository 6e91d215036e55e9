"""Scoring trajectory prediction (issue 16), with the protocol of the INTERACTION
prediction benchmark.

Windows: along each test track, every ``every`` (1) s, ``observed`` (1) s seen and
``future`` (3) s to predict, kept when the track is observed until the end of the future
and has at least two detections in the observed second.
``history="window"`` (the benchmark): the predictor sees only the observed second (each
window is replayed as a track of its own); ``"full"``: the online use, the predictor has
followed the track from its first detection. Truth: the track's own detections,
interpolated linearly at the target times (a gap over 0.5 s around a target: no truth).

Per horizon (1, 2, 3 s): ADE and FDE of the most probable mode, minADE / minFDE over the
modes (k <= 6), negative log-likelihood of the true position under the mixture (modes
without a position at that horizon left out, weights renormalised), the fraction of true
positions inside the mixture's 95 % highest-density region (its density threshold
estimated from samples of the mixture), and for the movement probabilities the Brier
score and the expected calibration error (10 bins of the top probability). A window is
*standing* when the vehicle moved less than a tenth of the model's median speed times
the observed time over the observed time; moving and standing windows are reported
apart.

Baselines on the same windows: ``cv`` (constant velocity from the classifier's own Kalman
filter, with its covariance), ``ctrv`` (constant turn rate and velocity: the turn rate from
the heading change over the observed second, the CV covariance), ``knn`` (the ``k`` training
windows whose observed second is nearest to the vehicle's, three positions 0.5 s apart;
their futures are the modes, the mean of the 5 nearest is the most probable, their shared
spread the covariance), ``unconditioned`` (the predictor's modes placed on each cluster's
unconditioned mean, an ablation).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.method.predict import Predictor
from tracelab.method.predict import horizon as hz
from tracelab.method.predict.calibrate import standing_parameters

__all__ = ["Windows", "ctrv_baseline", "knn_baseline", "make_windows", "mixture_scores", "replay", "score", "window_tracks"]

SCORED = (1.0, 2.0, 3.0)
HORIZONS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)


@dataclass
class Windows:
    track: np.ndarray  # (W,) index into the tracks
    t_end: np.ndarray  # (W,) end of the observed part [s since the track's start]
    truth: np.ndarray  # (W, H, 2)
    past: np.ndarray  # (W, 3, 2) positions at t_end - observed, t_end - observed/2, t_end
    standing: np.ndarray  # (W,) bool


def _interp(t, v, q, max_gap):
    out = np.interp(q, t, v)
    i = np.clip(np.searchsorted(t, q), 1, t.size - 1)
    bad = (q < t[0] - 1e-9) | (q > t[-1] + 1e-9) | (t[i] - t[i - 1] > max_gap)
    return np.where(bad, np.nan, out)


def make_windows(tracks: Tracks, speed: float, observed=1.0, future=3.0, every=1.0, horizons=HORIZONS, max_gap=0.5) -> Windows:
    tau = np.asarray(horizons, dtype=np.float64)
    rows = []
    for i in range(len(tracks)):
        t, x, y = tracks.track(i)
        ends = np.arange(t[0] + observed, t[-1] - future + 1e-9, every)
        for te in ends:
            if np.count_nonzero((t > te - observed - 1e-9) & (t <= te + 1e-9)) < 2:
                continue  # a gap over the observed second: nothing to predict from
            q = te + tau
            tx, ty = _interp(t, x, q, max_gap), _interp(t, y, q, max_gap)
            pq = te - np.array([observed, 0.5 * observed, 0.0])
            px, py = _interp(t, x, pq, max_gap), _interp(t, y, pq, max_gap)
            rows.append((i, te, np.stack([tx, ty], -1), np.stack([px, py], -1)))
    if not rows:
        z = np.zeros(0)
        return Windows(z.astype(np.int64), z, np.zeros((0, tau.size, 2)), np.zeros((0, 3, 2)), z.astype(bool))
    tr = np.array([r[0] for r in rows])
    te = np.array([r[1] for r in rows])
    truth = np.stack([r[2] for r in rows])
    past = np.stack([r[3] for r in rows])
    moved = np.hypot(*(past[:, 2] - past[:, 0]).T)
    return Windows(tr, te, truth, past, moved < 0.1 * speed * observed)


def window_tracks(tracks: Tracks, win: Windows, observed=1.0) -> Tracks:
    """Each window's observed part as a track of its own (times from its first row)."""
    ts, xs, ys, offs, src, ids = [], [], [], [0], [], []
    for i, te in zip(win.track.tolist(), win.t_end.tolist()):
        t, x, y = tracks.track(i)
        m = (t > te - observed - 1e-9) & (t <= te + 1e-9)
        ts.append(t[m] - t[m][0])
        xs.append(x[m])
        ys.append(y[m])
        offs.append(offs[-1] + int(m.sum()))
        src.append(tracks.source[i])
        ids.append(f"{tracks.track_id[i]}@{te:.2f}")
    cat = lambda a: np.concatenate(a) if a else np.zeros(0)
    return Tracks(cat(ts), cat(xs), cat(ys), np.asarray(offs, dtype=np.int64), np.array(src, dtype=object),
                  np.array(ids, dtype=object), np.zeros(len(ids)))


def replay(make, tracks: Tracks, capture: np.ndarray) -> dict:
    """Feed ``tracks`` frame by frame (all at once) to ``make(capacity)`` (a Predictor) and
    keep its prediction at the rows ``capture`` (flat row indices into ``tracks``); also
    the constant-velocity baseline of its Kalman filter. Returns arrays in ``capture``
    order and the predictor's timing."""
    n = len(tracks)
    P = make(max(1, n))
    t, x, y, mask = tracks.padded()
    row = tracks.offsets[:-1, None] + np.arange(t.shape[1])[None, :]
    pos = {int(r): j for j, r in enumerate(capture.tolist())}
    W = capture.size
    H, M, K = P.tau.size, P.M, P.model.k
    out = {"movement": np.full((W, M), -1), "weight": np.zeros((W, M)), "mean": np.full((W, M, H, 2), np.nan),
           "cov": np.full((W, M, H, 2, 2), np.nan), "status": np.zeros((W, M, H), dtype=np.int8),
           "posterior": np.full((W, K), np.nan), "cv_mean": np.full((W, H, 2), np.nan), "cv_cov": np.full((W, H, 2, 2), np.nan),
           "vel": np.full((W, 2), np.nan), "pos": np.full((W, 2), np.nan)}
    want = np.zeros_like(mask)
    for r in capture.tolist():
        b = int(np.searchsorted(tracks.offsets, r, side="right") - 1)
        want[b, r - tracks.offsets[b]] = True
    for i in range(t.shape[1]):
        idx = np.flatnonzero(mask[:, i])
        if idx.size == 0:
            continue
        pr = P.step(idx, t[idx, i], x[idx, i], y[idx, i])
        sel = np.flatnonzero(want[idx, i])
        if sel.size:
            j = np.array([pos[int(row[idx[s], i])] for s in sel])
            for k in ("movement", "weight", "mean", "cov", "status", "posterior"):
                out[k][j] = getattr(pr, k)[sel]
            out["cv_mean"][j], out["cv_cov"][j] = P.cv(idx[sel])
            p_now, _, vel, _ = P.kalman_state(idx[sel])
            out["pos"][j], out["vel"][j] = p_now, vel
    out["timing"] = dict(P.timing)
    return out


# ------------------------------------------------------------------------------ metrics
def _logpdf(d, cov):
    """log N(d; 0, cov) for d (..., 2), cov (..., 2, 2)."""
    a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
    det = np.maximum(a * c - b * b, 1e-300)
    q = (c * d[..., 0] ** 2 - 2 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2) / det
    return -0.5 * q - 0.5 * np.log(det) - np.log(2 * np.pi)


def _mix_logpdf(p, w, mean, cov):
    """p (W, ..., 2) against modes (W, M, ...): log sum_m w_m N(p; mean_m, cov_m)."""
    lp = _logpdf(p[:, None] - mean, cov) + np.log(np.maximum(w, 1e-300))
    lp = np.where(w > 0, lp, -np.inf)
    mx = np.max(lp, axis=1)
    mxs = np.where(np.isfinite(mx), mx, 0.0)
    return mxs + np.log(np.sum(np.exp(lp - mxs[:, None]), axis=1))


def mixture_scores(weight, mean, cov, truth, top=None, samples=256, seed=0, chunk=512) -> dict:
    """Per window and horizon: ``fde`` (most probable mode, or ``top`` (W, H, 2)), ``min_fde``,
    ``nll``, ``inside95`` (float, NaN where there is no prediction) for a mixture of modes
    ``weight`` (W, M), ``mean`` (W, M, H, 2), ``cov`` (W, M, H, 2, 2) and ``truth`` (W, H, 2)."""
    W, M, H, _ = mean.shape
    ok = np.isfinite(mean[..., 0]) & (weight[:, :, None] > 0)  # (W, M, H)
    wh = np.where(ok, weight[:, :, None], 0.0)
    s = wh.sum(axis=1, keepdims=True)
    wh = np.divide(wh, s, out=np.zeros_like(wh), where=s > 0)  # (W, M, H)
    mean0 = np.where(ok[..., None], mean, 0.0)
    cov0 = np.where(ok[..., None, None], cov, np.eye(2))
    err = np.hypot(*(mean - truth[:, None]).transpose(3, 0, 1, 2))  # (W, M, H)
    has = ok.any(axis=1) & np.isfinite(truth[..., 0])
    if top is None:
        best = np.argmax(weight, axis=1)
        fde = err[np.arange(W), best]
    else:
        fde = np.hypot(*(top - truth).transpose(2, 0, 1))
    min_fde = np.min(np.where(ok, err, np.inf), axis=1)
    wt = wh.transpose(0, 2, 1)  # (W, H, M)
    mt, ct = mean0.transpose(0, 2, 1, 3), cov0.transpose(0, 2, 1, 3, 4)  # (W, H, M, ...)
    nll = np.full((W, H), np.nan)
    inside = np.full((W, H), np.nan)
    rng = np.random.default_rng(seed)
    for a in range(0, W, chunk):
        sl = slice(a, min(W, a + chunk))
        w_, m_, c_ = wt[sl].reshape(-1, M), mt[sl].reshape(-1, M, 2), ct[sl].reshape(-1, M, 2, 2)
        tr_ = np.nan_to_num(truth[sl].reshape(-1, 2))
        lp = _mix_logpdf(tr_, w_, m_, c_)
        # the density threshold of the 95 % region, from samples of the mixture
        n = w_.shape[0]
        cum = np.cumsum(w_, axis=1)
        u = rng.random((n, samples))
        comp = np.minimum((u[:, :, None] > cum[:, None, :]).sum(-1), M - 1)
        Lc = np.linalg.cholesky(c_ + 1e-12 * np.eye(2))
        e = rng.standard_normal((n, samples, 2))
        rows = np.arange(n)[:, None]
        xs = m_[rows, comp] + np.einsum("nsij,nsj->nsi", Lc[rows, comp], e)
        lps = _mix_logpdf(xs.reshape(n * samples, 2), np.repeat(w_, samples, 0), np.repeat(m_, samples, 0),
                          np.repeat(c_, samples, 0)).reshape(n, samples)
        thr = np.quantile(lps, 0.05, axis=1)
        nll[sl] = -lp.reshape(-1, H)
        inside[sl] = (lp >= thr).astype(float).reshape(-1, H)
    for v in (fde, min_fde, nll, inside):
        v[~has] = np.nan
    return {"fde": fde, "min_fde": min_fde, "nll": nll, "inside95": inside, "err": np.where(ok, err, np.nan)}


def movement_scores(prob: np.ndarray, truth: np.ndarray, bins: int = 10) -> dict:
    """Brier score and expected calibration error of movement probabilities ``prob``
    (n, C) against the true class ``truth`` (n,) (rows with NaN or truth < 0 left out)."""
    ok = np.isfinite(prob).all(axis=1) & (truth >= 0)
    p, y = prob[ok], truth[ok]
    if p.shape[0] == 0:
        return {"brier": None, "ece": None, "n": 0}
    onehot = np.zeros_like(p)
    onehot[np.arange(p.shape[0]), y] = 1.0
    brier = float(np.mean(np.sum((p - onehot) ** 2, axis=1)))
    conf = p.max(axis=1)
    hit = (p.argmax(axis=1) == y).astype(float)
    b = np.minimum((conf * bins).astype(np.int64), bins - 1)
    ece = sum(abs(hit[b == i].mean() - conf[b == i].mean()) * np.mean(b == i) for i in range(bins) if np.any(b == i))
    return {"brier": brier, "ece": float(ece), "n": int(p.shape[0]), "accuracy": float(hit.mean())}


# ---------------------------------------------------------------------------- baselines
def ctrv_baseline(pos, vel, past, tau, observed=1.0):
    """Constant turn rate and velocity: ``pos``, ``vel`` (W, 2) the filter's state, the
    turn rate from the heading change between the two halves of the observed second."""
    h1 = np.arctan2(*(past[:, 1] - past[:, 0])[:, ::-1].T)
    h2 = np.arctan2(*(past[:, 2] - past[:, 1])[:, ::-1].T)
    om = np.angle(np.exp(1j * (h2 - h1))) / (0.5 * observed)
    om = np.nan_to_num(om)
    v = np.hypot(vel[:, 0], vel[:, 1])
    th = np.arctan2(vel[:, 1], vel[:, 0])
    T = tau[None, :]
    small = np.abs(om) < 1e-3
    oms = np.where(small, 1.0, om)[:, None]
    dx = np.where(small[:, None], v[:, None] * T * np.cos(th)[:, None],
                  v[:, None] / oms * (np.sin(th[:, None] + oms * T) - np.sin(th)[:, None]))
    dy = np.where(small[:, None], v[:, None] * T * np.sin(th)[:, None],
                  v[:, None] / oms * (np.cos(th)[:, None] - np.cos(th[:, None] + oms * T)))
    return pos[:, None, :] + np.stack([dx, dy], -1)


def knn_baseline(train: Windows, train_future: np.ndarray, train_class: np.ndarray, query_past: np.ndarray, n_classes: int,
                 k: int = 6, top_k: int = 5):
    """Nearest training windows by their three observed positions: modes (W, k, H, 2),
    weights, shared covariance, the most probable (mean of ``top_k``) and class
    probabilities (W, n_classes)."""
    fa = train.past.reshape(len(train.track), -1)
    okt = np.isfinite(fa).all(axis=1) & np.isfinite(train_future).all(axis=(1, 2))
    fa, fut, cls = fa[okt], train_future[okt], train_class[okt]
    q = query_past.reshape(query_past.shape[0], -1)
    W = q.shape[0]
    nn = np.zeros((W, k), dtype=np.int64)
    for a in range(0, W, 1024):
        d = np.sum((np.nan_to_num(q[a:a + 1024])[:, None] - fa[None]) ** 2, axis=-1)
        nn[a:a + 1024] = np.argsort(d, axis=1)[:, :k]
    modes = fut[nn]  # (W, k, H, 2)
    top = modes[:, :top_k].mean(axis=1)
    r = modes - modes.mean(axis=1, keepdims=True)
    cov = np.einsum("wkhi,wkhj->whij", r, r) / max(k - 1, 1) + 0.05 * np.eye(2)
    cov = np.broadcast_to(cov[:, None], modes.shape + (2,)).copy()
    prob = np.zeros((W, n_classes))
    for j in range(k):
        c = cls[nn[:, j]]
        prob[np.arange(W)[c >= 0], c[c >= 0]] += 1.0 / k
    bad = ~np.isfinite(q).all(axis=1)
    modes[bad] = np.nan
    top[bad] = np.nan
    prob[bad] = np.nan
    return modes, np.full((W, k), 1.0 / k), cov, top, prob


# ------------------------------------------------------------------------------ scoring
def _summary(sc: dict, sel: np.ndarray, tau: np.ndarray, scored) -> dict:
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: windows without a prediction
        return _summary_rows(sc, sel, tau, scored)


def _summary_rows(sc: dict, sel: np.ndarray, tau: np.ndarray, scored) -> dict:
    out = {}
    for h in scored:
        j = int(np.argmin(np.abs(tau - h)))
        upto = tau <= h + 1e-9
        fde_all = sc["fde"][sel]  # (n, H)
        ade = np.nanmean(np.where(np.isfinite(fde_all[:, upto]).all(axis=1, keepdims=True), fde_all[:, upto], np.nan), axis=1) \
            if upto.any() else np.full(sel.sum(), np.nan)
        em = sc["err"][sel][:, :, upto]  # (n, M, h)
        with np.errstate(all="ignore"):
            min_ade = np.nanmin(np.where(np.isfinite(em).all(axis=2), em.mean(axis=2), np.nan), axis=1) if em.shape[1] else ade
        f = fde_all[:, j]
        ok = np.isfinite(f)

        def mean(v, ok=ok):
            return float(np.nanmean(v[ok])) if ok.any() else None

        out[f"{h:g}s"] = {"n": int(ok.sum()), "ade": mean(ade), "fde": mean(f), "min_ade": mean(min_ade),
                          "min_fde": mean(sc["min_fde"][sel][:, j]), "nll": mean(sc["nll"][sel][:, j]),
                          "inside95": mean(sc["inside95"][sel][:, j])}
    return out


def score(model, train_tracks: Tracks, train_class: np.ndarray, test_tracks: Tracks, test_class: np.ndarray,
          cluster_class: np.ndarray, n_classes: int, *, history: str = "window", horizons=HORIZONS, scored=SCORED,
          predictor: dict | None = None, baselines: bool = True, seed: int = 0, calibrate: bool = True, keep: bool = False) -> dict:
    """Score the predictor and the baselines on the windows of ``test_tracks`` (module
    docstring). ``calibrate``: the temperature of the movement probabilities is fitted on
    training windows (:func:`fit_temperature`) unless ``predictor`` sets one. ``*_class`` (n,): each track's movement as a class index (-1 unknown);
    ``cluster_class`` (K,): the class of each cluster (the training majority)."""
    tau = np.asarray(horizons, dtype=np.float64)
    kw = dict(predictor or {})
    speed = float((model.arc.to_dict() if model.arc is not None else {}).get("speed", np.nan))
    if not np.isfinite(speed):
        d = test_tracks.durations
        speed = float(np.median([np.sum(np.hypot(np.diff(test_tracks.track(i)[1]), np.diff(test_tracks.track(i)[2]))) / max(d[i], 1e-9)
                                 for i in range(len(test_tracks))]))
    if calibrate and "temperature" not in kw:  # movement probabilities, calibrated on training windows
        if kw.get("method") == "path":
            top = kw.pop("calibrate_top", False)
            kw["temperature"], recal = fit_path_temperature(model, train_tracks, train_class, cluster_class, n_classes, kw, speed,
                                                            history=history, seed=seed,
                                                            objective=kw.pop("calibrate_objective", "nll"), top_map=True)
            if top and recal is not None:  # the top probability recalibrated on the same held-out windows
                kw["path_opts"] = {**(kw.get("path_opts") or {}), "recalibrate": recal}
        else:
            kw["temperature"] = fit_temperature(model, train_tracks, train_class, cluster_class, n_classes, kw, seed=seed)
    if "wait_rate" not in kw and "accel" not in kw:  # standing vehicles, measured on the training tracks
        sp = standing_parameters(train_tracks, speed)
        kw.update(wait_rate=sp["wait_rate"], accel=sp["accel"])
    if calibrate and "cov_scale" not in kw:  # the 95 % regions, calibrated on held-out training windows
        kw["cov_scale"] = fit_cov_scale(model, train_tracks, kw, speed, tau, history=history, seed=seed)
    win = make_windows(test_tracks, speed, horizons=tau)
    W = win.track.size
    if history == "window":
        tin = window_tracks(test_tracks, win)
        capture = tin.offsets[1:] - 1
    elif history == "full":
        tin = test_tracks
        capture = np.array([test_tracks.offsets[b] + np.searchsorted(test_tracks.track(b)[0], te + 1e-9, side="right") - 1
                            for b, te in zip(win.track.tolist(), win.t_end.tolist())], dtype=np.int64)
    else:
        raise ValueError(f"history must be 'window' or 'full', not {history!r}")
    res = replay(lambda cap: Predictor(model, tau, capacity=cap, **kw), tin, capture)
    methods = {"predictor": mixture_scores(res["weight"], res["mean"], res["cov"], win.truth, seed=seed)}
    ours_ok = np.isfinite(methods["predictor"]["fde"])  # (W, H)
    probs = {}
    post = np.nan_to_num(res["posterior"], nan=np.nan)
    pc = np.zeros((W, n_classes))
    for c in range(model.k):
        if cluster_class[c] >= 0:
            pc[:, cluster_class[c]] += post[:, c]
    pc[~np.isfinite(post).all(axis=1)] = np.nan
    probs["predictor"] = pc
    timing = {"predictor": res["timing"]}
    if baselines:
        one = np.ones((W, 1))
        methods["cv"] = mixture_scores(one, res["cv_mean"][:, None], res["cv_cov"][:, None], win.truth, seed=seed)
        ct = ctrv_baseline(res["pos"], res["vel"], win.past, tau)
        methods["ctrv"] = mixture_scores(one, ct[:, None], res["cv_cov"][:, None], win.truth, seed=seed)
        trw = make_windows(train_tracks, speed, every=0.5, horizons=tau)
        modes, w, cov, top, kp = knn_baseline(trw, trw.truth, train_class[trw.track], win.past, n_classes)
        methods["knn"] = mixture_scores(w, modes, cov, win.truth, top=top, seed=seed)
        probs["knn"] = kp
        unc = replay(lambda cap: Predictor(model, tau, capacity=cap, condition=False, **kw), tin, capture)
        methods["unconditioned"] = mixture_scores(unc["weight"], unc["mean"], unc["cov"], win.truth, seed=seed)
    truth_cls = test_class[win.track]
    groups = {"all": np.ones(W, dtype=bool), "moving": ~win.standing, "standing": win.standing}
    out = {"windows": W, "history": history, "standing_windows": int(win.standing.sum()),
           "no_model": float(np.mean(res["status"][:, 0, 0] == hz.NO_MODEL)) if W else None,
           "beyond_model": {f"{h:g}s": float(np.mean(res["status"][:, 0, int(np.argmin(np.abs(tau - h)))] == hz.BEYOND)) if W else None
                            for h in scored},
           "methods": {}, "movement": {}, "timing": timing,
           "predictor": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in kw.items()
                         if isinstance(v, (int, float, bool, str)) or k == "cov_scale"}}
    for name, sc in methods.items():
        # every method on the windows where the predictor has a position (the common support)
        masked = {k: np.where(ours_ok[:, None] if v.ndim == 3 else ours_ok, v, np.nan) for k, v in sc.items()}
        out["methods"][name] = {g: _summary(masked, m, tau, scored) for g, m in groups.items()}
    for name, p in probs.items():
        out["movement"][name] = {g: movement_scores(p[m], truth_cls[m]) for g, m in groups.items()}
    if keep:
        out["raw"] = {"windows": win, "replay": res, "horizons": tau, "truth_class": truth_cls, "kw": kw, "probs": probs,
                      "knn": (modes, top) if baselines else None}
    return out


def fit_temperature(model, tracks: Tracks, track_class: np.ndarray, cluster_class: np.ndarray, n_classes: int, kw: dict,
                    betas=(1.0, 0.5, 0.3, 0.2, 0.1, 0.05, 0.02), max_tracks: int = 300, seed: int = 0) -> float:
    """The temperature (the exponent of the prefix likelihoods) that minimises the
    negative log-probability of the true movement on windows of (at most ``max_tracks``)
    training tracks, full history. The replay runs once at temperature 1; the posterior
    at temperature b is ``softmax(b (log p - log prior) + log prior)`` per component,
    then summed per movement."""
    rng = np.random.default_rng(seed)
    idx = np.arange(len(tracks)) if len(tracks) <= max_tracks else np.sort(rng.choice(len(tracks), max_tracks, replace=False))
    sub = tracks.subset(idx)
    speed = float((model.arc.to_dict() if model.arc is not None else {}).get("speed", 1.0))
    win = make_windows(sub, speed, horizons=(1.0,))
    if win.track.size == 0:
        return 1.0
    capture = np.array([sub.offsets[b] + np.searchsorted(sub.track(b)[0], te + 1e-9, side="right") - 1
                        for b, te in zip(win.track.tolist(), win.t_end.tolist())], dtype=np.int64)
    base = {k: v for k, v in kw.items() if k != "temperature"}
    holder = {}

    def make(cap):
        holder["P"] = Predictor(model, (1.0,), capacity=cap, **base)
        return holder["P"]

    n = len(sub)
    P = make(max(1, n))
    t, x, y, mask = sub.padded()
    want = np.zeros_like(mask)
    for r in capture.tolist():
        b = int(np.searchsorted(sub.offsets, r, side="right") - 1)
        want[b, r - sub.offsets[b]] = True
    rows, post = [], []
    for i in range(t.shape[1]):
        ii = np.flatnonzero(mask[:, i])
        if ii.size == 0:
            continue
        P.step(ii, t[ii, i], x[ii, i], y[ii, i])
        sel = ii[want[ii, i]]
        if sel.size:
            rows.append(sel)
            post.append(P.posterior(sel, t[sel, i]))  # components, temperature 1
    if not rows:
        return 1.0
    tr_idx = np.concatenate(rows)
    lp = np.log(np.maximum(np.concatenate(post), 1e-300)) - P.log_prior[None]
    ok = np.isfinite(lp).all(axis=1)
    y_true = track_class[idx][tr_idx]
    ok &= y_true >= 0
    cls_of_comp = cluster_class[P.comp_cluster]
    best, best_nll = 1.0, np.inf
    for b in betas:
        z = b * lp[ok] + P.log_prior[None]
        z = np.exp(z - z.max(axis=1, keepdims=True))
        z /= z.sum(axis=1, keepdims=True)
        pc = np.zeros((z.shape[0], n_classes))
        for c in range(P.C):
            if cls_of_comp[c] >= 0:
                pc[:, cls_of_comp[c]] += z[:, c]
        nll = -np.mean(np.log(np.maximum(pc[np.arange(z.shape[0]), y_true[ok]], 1e-12)))
        if nll < best_nll:
            best, best_nll = float(b), nll
    return best


def _held_out(model, tracks: Tracks, kw: dict, speed: float, tau, history: str, max_tracks: int, seed: int):
    """Calibration windows of training tracks, and the predictor's arguments for them: with
    the path method's ``members`` given with their track ids (``(values, labels, track_id)``),
    members of half the tracks, windows of the other half (no window's own future in the
    tables); otherwise in-sample. Returns ``(kw, windows, replay input, capture rows)``."""
    rng = np.random.default_rng(seed)
    kw = dict(kw)
    cal = np.arange(len(tracks))
    mem = kw.get("members")
    if mem is not None and len(mem) > 2:
        ids = np.asarray(tracks.track_id).astype(str)
        half = rng.permutation(len(tracks)) % 2 == 0
        keep = np.isin(np.asarray(mem[2]).astype(str), ids[half])
        kw["members"] = (np.asarray(mem[0])[keep], np.asarray(mem[1])[keep], np.asarray(mem[2])[keep])
        cal = np.flatnonzero(~half)
    if cal.size > max_tracks:
        cal = np.sort(rng.choice(cal, max_tracks, replace=False))
    sub = tracks.subset(cal)
    win = make_windows(sub, speed, horizons=tau)
    if history == "window":
        tin = window_tracks(sub, win)
        capture = tin.offsets[1:] - 1
    else:
        tin = sub
        capture = np.array([sub.offsets[b] + np.searchsorted(sub.track(b)[0], te + 1e-9, side="right") - 1
                            for b, te in zip(win.track.tolist(), win.t_end.tolist())], dtype=np.int64)
    return kw, win, tin, capture, cal


def fit_path_temperature(model, tracks: Tracks, track_class: np.ndarray, cluster_class: np.ndarray, n_classes: int, kw: dict,
                         speed: float, history: str = "window", betas=(1.0, 0.7, 0.5, 0.4, 0.3, 0.2, 0.15, 0.1, 0.05),
                         max_tracks: int = 300, seed: int = 0, objective: str = "nll", top_map: bool = False):
    """:func:`fit_temperature` on held-out windows (:func:`_held_out`) with the scoring's
    own history: the temperature minimising the negative log-probability of the true
    movement (``objective="nll"``) or the expected calibration error (``"ece"``).
    ``top_map``: also return the top-label map (confidences, accuracies) at that
    temperature: the held-out windows in 10 bins of equal count of their largest cluster
    probability, the share whose most probable cluster has the true movement, made
    increasing (None with fewer than 50 windows)."""
    kw, win, tin, capture, cal = _held_out(model, tracks, {**kw, "temperature": 1.0}, speed, (1.0,), history, max_tracks, seed)
    if win.track.size == 0:
        return (1.0, None) if top_map else 1.0
    P = Predictor(model, (1.0,), capacity=1, **kw)
    res = replay(lambda cap: Predictor(model, (1.0,), capacity=cap, **kw), tin, capture)
    y = np.asarray(track_class)[cal][win.track]
    lp = np.log(np.maximum(res["posterior"], 1e-300)) - P.log_prior[None, : model.k]
    ok = np.isfinite(lp).all(axis=1) & (y >= 0)
    best, best_nll, best_z = 1.0, np.inf, None
    for b in betas:
        z = b * lp[ok] + P.log_prior[None, : model.k]
        z = np.exp(z - z.max(axis=1, keepdims=True))
        z /= z.sum(axis=1, keepdims=True)
        pc = np.zeros((z.shape[0], n_classes))
        for c in range(model.k):
            if cluster_class[c] >= 0:
                pc[:, cluster_class[c]] += z[:, c]
        nll = -np.mean(np.log(np.maximum(pc[np.arange(z.shape[0]), y[ok]], 1e-12)))
        if objective == "ece":
            nll = movement_scores(pc, y[ok])["ece"]
        if nll < best_nll:
            best, best_nll, best_z = float(b), nll, z
    if not top_map:
        return best
    if not np.isfinite(best_nll) or best_z.shape[0] < 50:
        return best, None
    p1 = best_z.max(axis=1)
    hit = cluster_class[np.argmax(best_z, axis=1)] == y[ok]
    order = np.argsort(p1, kind="stable")
    bins = np.array_split(order, 10)
    conf = np.array([p1[b].mean() for b in bins])
    acc = np.maximum.accumulate(np.array([hit[b].mean() for b in bins]))
    return best, (conf.tolist(), acc.tolist())


def fit_cov_scale(model, tracks: Tracks, kw: dict, speed: float, tau, history: str = "window", target: float = 0.95,
                  scales=(0.6, 0.8, 1.0, 1.25, 1.6, 2.0, 2.5, 3.2, 4.0, 5.0, 6.5), max_tracks: int = 300, seed: int = 0) -> np.ndarray:
    """Per horizon, the factor on the predicted covariances that puts ``target`` of the true
    positions of moving vehicles inside the mixtures' 95 % regions, on held-out windows of
    training tracks (:func:`_held_out`)."""
    kw, win, tin, capture, _ = _held_out(model, tracks, {**kw, "cov_scale": 1.0}, speed, tau, history, max_tracks, seed)
    mv = ~win.standing
    if mv.sum() < 20:
        return np.ones(len(tau))
    res = replay(lambda cap: Predictor(model, tau, capacity=cap, **kw), tin, capture)
    cover = np.array([np.nanmean(mixture_scores(res["weight"][mv], res["mean"][mv], res["cov"][mv] * s, win.truth[mv],
                                                seed=seed)["inside95"], axis=0) for s in scales])  # (S, H)
    out = np.ones(len(tau))
    ls = np.log(np.asarray(scales, dtype=np.float64))
    for h in range(len(tau)):
        c = np.maximum.accumulate(np.nan_to_num(cover[:, h], nan=0.0))  # coverage grows with the scale
        out[h] = float(np.exp(np.interp(target, c + 1e-9 * np.arange(c.size), ls)))
    return out

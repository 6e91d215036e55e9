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

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.method.predict import Predictor
from tracelab.method.predict import horizon as hz
from tracelab.method.predict.calibrate import standing_parameters
from tracelab.method.predict.heldout import fit_cov_scale, fit_path_temperature, fit_temperature
from tracelab.method.predict.mixture import mixture_scores, movement_scores
from tracelab.method.predict.windows import HORIZONS, Windows, capture_rows, make_windows, replay, window_tracks

__all__ = ["HORIZONS", "SCORED", "Windows", "ctrv_baseline", "fit_cov_scale", "fit_path_temperature", "fit_temperature",
           "knn_baseline", "make_windows", "mixture_scores", "movement_scores", "replay", "score", "window_tracks"]

SCORED = (1.0, 2.0, 3.0)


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
    if kw.get("method") == "auto":  # (each of its methods calibrated by the caller: auto={"grid": ..., "path": ..., "choice": ...})
        calibrate = False
    if calibrate and "temperature" not in kw:  # movement probabilities, calibrated on training windows
        # the whole posterior tempered (prior_power = temperature): the most probable movement
        # is the untempered one (tempering the likelihoods alone drifts it to the prior's favourite)
        post_t = kw.pop("temper_posterior", True)
        if kw.get("method") == "path":
            top = kw.pop("calibrate_top", False)
            kw["temperature"], recal = fit_path_temperature(model, train_tracks, train_class, cluster_class, n_classes, kw, speed,
                                                            history=history, seed=seed,
                                                            objective=kw.pop("calibrate_objective", "nll"), top_map=True,
                                                            posterior=post_t)
            if top and recal is not None:  # the top probability recalibrated on the same held-out windows
                kw["path_opts"] = {**(kw.get("path_opts") or {}), "recalibrate": recal}
        else:
            kw["temperature"] = fit_temperature(model, train_tracks, train_class, cluster_class, n_classes, kw, seed=seed,
                                                posterior=post_t)
        if post_t:
            kw["prior_power"] = kw["temperature"]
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
        tin, capture = test_tracks, capture_rows(test_tracks, win)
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

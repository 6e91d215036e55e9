"""Calibration of the predictor on held-out training windows (issue 16).

Two numbers make a predictor's probabilities honest: the *temperature* of the movement
probabilities (the exponent of the prefix likelihoods) and a *covariance factor* per
horizon (the predicted covariances times it put 95 % of the true positions of moving
vehicles inside the mixtures' 95 % regions). Both are fitted on windows
(:mod:`tracelab.method.predict.windows`) of training tracks that the model predicting them
did not see: :func:`crossfit` splits (a sample of) the training tracks into folds and asks
the caller for a model built without each fold (``refit``). Measured in-sample, on the very
tracks a cluster was estimated from, the regions look far narrower than they are on new
data: on the VTP crossroad, whose clusters rest on 2 to 17 tracks, the factor fitted
in-sample left the regions holding 67-72 % of new vehicles' positions (docs/method.md §28).

:func:`fit_temperature`, :func:`fit_path_temperature` and :func:`fit_cov_scale` are the
single-model fits the scoring uses (:func:`tracelab.experiments.prediction.score`).
"""

from __future__ import annotations

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.method.predict.auto import METHODS, PLACES, place_of
from tracelab.method.predict.mixture import Region, mixture_scores, movement_scores
from tracelab.method.predict.predictor import Predictor, horizon_limit
from tracelab.method.predict.windows import capture_rows, make_windows, replay, window_tracks

__all__ = ["BETAS", "LARGEST", "LOWEST", "MIN_GROUP", "SCALES", "best_temperature", "critical_scales", "crossfit", "fit_cov_scale",
           "fit_choice", "fit_factors", "fit_path_temperature", "fit_temperature", "fold_replay", "temperature_terms"]

#: the temperatures tried
BETAS = (1.0, 0.5, 0.3, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005)
#: a group of windows (moving, standing) with fewer than this many takes the pooled temperature (:func:`crossfit`)
MIN_GROUP = 30
#: the smallest and largest covariance factors of a calibration (:func:`fit_factors`)
LOWEST, LARGEST = 0.5, 64.0
#: the covariance factors the scoring's :func:`fit_cov_scale` tries (in log between them)
SCALES = (0.6, 0.8, 1.0, 1.25, 1.6, 2.0, 2.5, 3.2, 4.0, 5.0, 6.5, 8.0, 10.0, 13.0, 16.0, 20.0, 25.0, 32.0, 40.0, 50.0, 64.0)


def temperature_terms(model, tracks: Tracks, track_class: np.ndarray, cluster_class: np.ndarray, kw: dict,
                      max_tracks: int = 300, seed: int = 0, future: float = 3.0):
    """What the temperature search needs from windows of (at most ``max_tracks``) of
    ``tracks`` replayed with full history at temperature 1: ``(lp, log_prior, class of
    each component, true class)`` (None when there is no window), ``lp`` the log-posterior
    of every component minus its log-prior."""
    rng = np.random.default_rng(seed)
    idx = np.arange(len(tracks)) if len(tracks) <= max_tracks else np.sort(rng.choice(len(tracks), max_tracks, replace=False))
    sub = tracks.subset(idx)
    speed = float((model.arc.to_dict() if model.arc is not None else {}).get("speed", 1.0))
    win = make_windows(sub, speed, horizons=(1.0,), future=future)
    if win.track.size == 0:
        return None
    capture = capture_rows(sub, win)
    base = {k: v for k, v in kw.items() if k != "temperature"}
    P = Predictor(model, (1.0,), capacity=max(1, len(sub)), **base)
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
        P.observe(ii, t[ii, i], x[ii, i], y[ii, i])
        sel = ii[want[ii, i]]
        if sel.size:
            rows.append(sel)
            post.append(P.posterior(sel, t[sel, i]))  # components, temperature 1
    if not rows:
        return None
    tr_idx = np.concatenate(rows)
    lp = np.log(np.maximum(np.concatenate(post), 1e-300)) - P.log_prior[None]
    y_true = np.asarray(track_class)[idx][tr_idx]
    ok = np.isfinite(lp).all(axis=1) & (y_true >= 0)
    return lp[ok], P.log_prior, np.asarray(cluster_class)[P.comp_cluster], y_true[ok]


def best_temperature(terms: list, n_classes: int, betas=BETAS, posterior: bool = False, rows: list | None = None) -> tuple[float, float | None]:
    """The temperature of ``betas`` minimising the mean negative log-probability of the true
    class over every window of ``terms`` (:func:`temperature_terms` of one or several
    models: the folds of a cross-fit; ``rows``: a bool mask of the windows to count per
    term); ``(1.0, None)`` without windows. The likelihoods are
    raised to it (``prior x likelihood^b``), or with ``posterior`` the whole posterior
    (``(prior x likelihood)^b``: the most probable class unchanged)."""
    if rows is not None:
        terms = [None if q is None else (q[0][r], q[1], q[2], q[3][r]) for q, r in zip(terms, rows)]
    terms = [q for q in terms if q is not None and q[0].shape[0]]
    if not terms:
        return 1.0, None
    best, best_nll = 1.0, np.inf
    for b in betas:
        tot, n = 0.0, 0
        for lp, log_prior, cls_of_comp, y_true in terms:
            z = b * (lp + log_prior[None]) if posterior else b * lp + log_prior[None]
            z = np.exp(z - z.max(axis=1, keepdims=True))
            z /= z.sum(axis=1, keepdims=True)
            pc = np.zeros((z.shape[0], n_classes))
            for c in range(z.shape[1]):
                if cls_of_comp[c] >= 0:
                    pc[:, cls_of_comp[c]] += z[:, c]
            tot -= float(np.sum(np.log(np.maximum(pc[np.arange(z.shape[0]), y_true], 1e-12))))
            n += z.shape[0]
        if tot / n < best_nll:
            best, best_nll = float(b), tot / n
    return best, best_nll


def fit_temperature(model, tracks: Tracks, track_class: np.ndarray, cluster_class: np.ndarray, n_classes: int, kw: dict,
                    betas=BETAS, max_tracks: int = 300, seed: int = 0, posterior: bool = True) -> float:
    """The temperature (the exponent of the prefix likelihoods) that minimises the
    negative log-probability of the true movement on windows of (at most ``max_tracks``)
    training tracks, full history. The replay runs once at temperature 1; the posterior
    at temperature b is ``softmax(b log p)`` per component (``posterior``: the whole
    posterior tempered, the most probable component unchanged; the predictor then takes
    ``prior_power=b``) or ``softmax(b (log p - log prior) + log prior)`` (the likelihoods
    only), then summed per movement."""
    terms = temperature_terms(model, tracks, track_class, cluster_class, kw, max_tracks=max_tracks, seed=seed)
    return best_temperature([terms], n_classes, betas, posterior=posterior)[0]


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
        capture = capture_rows(sub, win)
    return kw, win, tin, capture, cal


def fit_path_temperature(model, tracks: Tracks, track_class: np.ndarray, cluster_class: np.ndarray, n_classes: int, kw: dict,
                         speed: float, history: str = "window", betas=(1.0, 0.7, 0.5, 0.4, 0.3, 0.2, 0.15, 0.1, 0.05),
                         max_tracks: int = 300, seed: int = 0, objective: str = "nll", top_map: bool = False, posterior: bool = True):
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
        z = b * (lp[ok] + P.log_prior[None, : model.k]) if posterior else b * lp[ok] + P.log_prior[None, : model.k]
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


def fold_replay(model, tracks: Tracks, track_class: np.ndarray, cluster_class: np.ndarray, kw: dict, tau,
                betas=BETAS, max_windows: int | None = None, seed: int = 0) -> dict | None:
    """One replay of ``tracks`` (held out from ``model``), full history, with both halves of a
    calibration: at the end of each window (:func:`make_windows`, ``max(tau)`` s to
    predict) the temperature terms of :func:`temperature_terms` (``"terms"``), and for each
    temperature of ``betas`` the predictions of the moving windows (``"preds"``: beta ->
    ``(weight, mean, cov, truth)``, covariances unscaled, modes not split: ``submodes=1``). The temperature enters only the
    mode weights, when predicting, so one replay serves every temperature. At most
    ``max_windows`` moving windows (a random choice) are predicted (the temperature terms
    come from every window). A horizon past ``model``'s span (a fold's model rests on fewer
    tracks than the run's, so its span can be shorter) is not predicted: its positions stay
    NaN, so it has no window and takes the factor of a shorter horizon (:func:`crossfit`'s
    ``extrapolated``). None without a window, or when ``model`` answers none of ``tau``."""
    speed = float((model.arc.to_dict() if model.arc is not None else {}).get("speed", 1.0))
    tau = np.asarray(tau, dtype=np.float64)
    win = make_windows(tracks, speed, horizons=tau, future=float(tau.max()))
    if win.track.size == 0:
        return None
    capture = capture_rows(tracks, win)
    tracks, capture = _through_last(tracks, win.track, capture)  # nothing after a track's last window end is needed
    base = {**{k: v for k, v in kw.items() if k not in ("temperature", "cov_scale", "prior_power", "standing_temperature")},
            "submodes": 1}  # unsplit: the factor is of the modes' own covariances (submodes.py splits the scaled ones)
    answered = tau <= horizon_limit(model) + 1e-9
    if not answered.any():
        return None
    try:
        P = Predictor(model, tau[answered], capacity=max(1, len(tracks)), **base)
    except np.linalg.LinAlgError:  # regime components that do not factorise: one per cluster (as make_predictor)
        base.pop("regimes", None)
        P = Predictor(model, tau[answered], capacity=max(1, len(tracks)), **base)
    log_prior = P.log_prior.copy()
    t, x, y, mask = tracks.padded()
    where = np.full(mask.shape, -1, dtype=np.int64)  # window of each captured (track, frame)
    for j, r in enumerate(capture.tolist()):
        b = int(np.searchsorted(tracks.offsets, r, side="right") - 1)
        where[b, r - tracks.offsets[b]] = j
    W, M, H = win.track.size, P.M, tau.size
    mv = ~win.standing
    if max_windows is not None and mv.sum() > max_windows:
        pick = np.random.default_rng(seed).choice(np.flatnonzero(mv), max_windows, replace=False)
        mv = np.zeros(W, dtype=bool)
        mv[pick] = True
    lp = np.full((W, P.C), np.nan)
    place = np.zeros(W, dtype=np.int64)  # where the vehicle is at each window end (auto.place_of; the auto method's choice)
    g = model.arc.gate if model.arc is not None else None
    stand = np.zeros(W, dtype=bool)  # the predictor's own standing flag at each window end (its standing temperature)
    out = {b: (np.zeros((W, M)), np.full((W, M, H, 2), np.nan), np.full((W, M, H, 2, 2), np.nan)) for b in betas}
    for i in range(t.shape[1]):
        ii = np.flatnonzero(mask[:, i])
        if ii.size == 0:
            continue
        dec = P.observe(ii, t[ii, i], x[ii, i], y[ii, i])
        sel = np.flatnonzero(where[ii, i] >= 0)
        if sel.size == 0:
            continue
        j = where[ii[sel], i]
        P.temperature, P.log_prior = 1.0, log_prior
        lp[j] = np.log(np.maximum(P.posterior(ii[sel], t[ii[sel], i]), 1e-300)) - log_prior[None]
        stand[j] = P.is_standing(ii[sel])
        p_now, _, vel, _ = P.kalman_state(ii[sel])
        place[j] = place_of(p_now, vel, None if g is None else g.centre, None if g is None else g.radius)
        q = mv[j]
        if not q.any():
            continue
        j, rows = j[q], ii[sel][q]
        for b in betas:  # the posterior tempered: prior and likelihoods to the power b
            P.temperature, P.log_prior = float(b), float(b) * log_prior
            pr = P.predict(rows, t[rows, i], dec[sel][q])
            mean, cov = np.full((j.size, M, H, 2), np.nan), np.full((j.size, M, H, 2, 2), np.nan)
            mean[:, :, answered], cov[:, :, answered] = pr.mean, pr.cov
            out[b][0][j], out[b][1][j], out[b][2][j] = pr.weight, mean, cov
    y_true = np.asarray(track_class)[win.track]
    ok = np.isfinite(lp).all(axis=1) & (y_true >= 0)
    P.temperature, P.log_prior = 1.0, log_prior
    return {"terms": (lp[ok], log_prior, np.asarray(cluster_class)[P.comp_cluster], y_true[ok]), "standing": stand[ok],
            "preds_standing": stand[mv], "place": place[mv],
            "preds": {b: (w[mv], m[mv], c[mv], win.truth[mv]) for b, (w, m, c) in out.items()}}


def _temperatures(runs: list, n_classes: int, split: bool) -> tuple[float, float, float | None, int]:
    """``(moving temperature, standing temperature, held-out negative log-probability, standing
    windows)`` of :func:`fold_replay` results ``runs``: one pooled temperature, or (``split``,
    both groups with at least :data:`MIN_GROUP` windows) one per group, the standing flag the
    predictor's own at each window end."""
    terms = [r["terms"] for r in runs]
    st = [r["standing"] for r in runs]
    n_st = int(sum(int(s.sum()) for s in st))
    n_mv = int(sum(s.size for s in st)) - n_st
    beta, nll = best_temperature(terms, n_classes, posterior=True)
    if not split or min(n_st, n_mv) < MIN_GROUP:
        return beta, beta, nll, n_st
    b_m, nll_m = best_temperature(terms, n_classes, posterior=True, rows=[~s for s in st])
    b_s, nll_s = best_temperature(terms, n_classes, posterior=True, rows=st)
    return b_m, b_s, (nll_m * n_mv + nll_s * n_st) / (n_mv + n_st), n_st


def _at_temperatures(run: dict, beta: float, beta_s: float) -> tuple:
    """The moving windows' predictions of a :func:`fold_replay` result at temperature ``beta``,
    those the predictor calls standing at ``beta_s`` (the weights alone differ)."""
    w, m, c, truth = run["preds"][beta]
    ps = run["preds_standing"]
    if beta_s == beta or not ps.any():
        return w, m, c, truth
    ws, ms, cs, _ = run["preds"][beta_s]
    pick = lambda a, b: np.where(ps.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)  # noqa: E731
    return pick(w, ws), pick(m, ms), pick(c, cs), truth


def _through_last(tracks: Tracks, track: np.ndarray, capture: np.ndarray) -> tuple[Tracks, np.ndarray]:
    """The tracks that have a window, each cut after its last captured row, and the
    captured rows renumbered into them."""
    have, inv = np.unique(track, return_inverse=True)
    last = np.full(have.size, -1, dtype=np.int64)
    np.maximum.at(last, inv, capture - tracks.offsets[track])
    n = last + 1
    offs = np.concatenate([[0], np.cumsum(n)]).astype(np.int64)
    rows = np.concatenate([np.arange(tracks.offsets[i], tracks.offsets[i] + k) for i, k in zip(have.tolist(), n.tolist())])
    cut = Tracks(tracks.t[rows], tracks.x[rows], tracks.y[rows], offs, tracks.source[have], tracks.track_id[have],
                 tracks.t0[have])
    return cut, capture - tracks.offsets[track] + offs[inv]


def critical_scales(preds: list, lo: float = LOWEST, hi: float = LARGEST, chunk: int = 128, seed: int = 0) -> np.ndarray:
    """(windows, H): for every window of ``preds`` (:func:`held_out_predictions` of one or
    several models) the smallest factor on its predicted covariances that puts its true
    position inside the mixture's 95 % region
    (:meth:`tracelab.method.predict.mixture.Region.critical_scale`), ``chunk`` windows at a
    time (the samples of a chunk: chunk x H x 256 x modes)."""
    out = []
    for p in preds:
        if p is None:
            continue
        for a in range(0, p[0].shape[0], chunk):
            sl = slice(a, a + chunk)
            out.append(Region(p[0][sl], p[1][sl], p[2][sl], p[3][sl], seed=seed).critical_scale(lo, hi))
    return np.concatenate(out) if out else np.zeros((0, 0))


def fit_factors(crit: np.ndarray, target: float = 0.95, hi: float = LARGEST) -> dict:
    """Per horizon, the smallest factor on the predicted covariances that puts ``target`` of
    the true positions inside the mixtures' 95 % regions: the ``target`` quantile of the
    windows' critical factors (:func:`critical_scales`); ``hi`` and ``saturated`` where
    that is beyond ``hi``. Also the coverage at the factors and unscaled, and the windows."""
    H = crit.shape[1]
    f, got, one, n = np.ones(H), np.full(H, np.nan), np.full(H, np.nan), np.zeros(H, dtype=np.int64)
    sat = np.zeros(H, dtype=bool)
    for h in range(H):
        c = crit[:, h][~np.isnan(crit[:, h])]
        n[h] = c.size
        if c.size:
            q = float(np.quantile(c, target, method="inverted_cdf"))
            sat[h] = not np.isfinite(q)
            f[h] = hi if sat[h] else q
            one[h] = float(np.mean(c <= 1.0))
            got[h] = float(np.mean(c <= f[h] * (1 + 1e-12)))
    return {"factor": f, "coverage": got, "unscaled": one, "windows": n, "saturated": sat}


def fit_cov_scale(model, tracks: Tracks, kw: dict, speed: float, tau, history: str = "window", target: float = 0.95,
                  scales=SCALES, max_tracks: int = 300, seed: int = 0) -> np.ndarray:
    """Per horizon, the factor on the predicted covariances that puts ``target`` of the true
    positions of moving vehicles inside the mixtures' 95 % regions, on held-out windows of
    training tracks (:func:`_held_out`)."""
    # unscaled and unsplit: the factor is of the modes' own covariances, the sub-modes (submodes.py) split the scaled ones
    kw, win, tin, capture, _ = _held_out(model, tracks, {**kw, "cov_scale": 1.0, "submodes": 1}, speed, tau, history, max_tracks, seed)
    mv = ~win.standing
    if mv.sum() < 20:
        return np.ones(len(tau))
    res = replay(lambda cap: Predictor(model, tau, capacity=cap, **kw), tin, capture)
    rows = []  # the coverage at each factor (S, H), in order, until every horizon has reached the target:
    for s in scales:  # the interpolation below reads nothing past that, so the result is the whole grid's
        rows.append(np.nanmean(mixture_scores(res["weight"][mv], res["mean"][mv], res["cov"][mv] * s, win.truth[mv],
                                              seed=seed)["inside95"], axis=0))
        if np.all(np.max(np.nan_to_num(np.array(rows), nan=0.0), axis=0) >= target):
            break
    cover = np.array(rows)
    out = np.ones(len(tau))
    ls = np.log(np.asarray(scales[:len(rows)], dtype=np.float64))
    for h in range(len(tau)):
        c = np.maximum.accumulate(np.nan_to_num(cover[:, h], nan=0.0))  # coverage grows with the scale
        out[h] = float(np.exp(np.interp(target, c + 1e-9 * np.arange(c.size), ls)))
    return out


def crossfit(model, tracks: Tracks, labels: np.ndarray, kw: dict, tau, refit, *, folds: int = 5, max_tracks: int = 200,
             share: float = 0.2, max_windows: int = 1500, min_windows: int = 50, seed: int = 0, split_standing: bool = True,
             runs_out: list | None = None) -> dict:
    """The temperature and the covariance factors of ``model``'s predictor (keyword
    arguments ``kw``) fitted on training windows that the predicting model did not see.

    ``tracks``: the training tracks, ``labels`` (n,) their cluster (-1: none, never held
    out). At most ``max_tracks`` of them are held out, in folds of at most ``share`` of the
    tracks (up to ``folds``); for each fold ``refit(keep)`` (``keep``: bool (n,), the tracks to
    build from) returns ``(model, kw, clusters)``: a model of the kept tracks, its predictor's
    arguments and the original cluster of each of its clusters (a cluster left with too few
    tracks is dropped, as a movement missing from the training data is at test time). The
    true class of a held-out window is its track's cluster; the held-out tracks are followed
    from their first detection (the online use; :func:`fold_replay`); the factors are
    fitted at the fitted temperature on at most ``max_windows`` moving windows. With
    ``split_standing`` the windows whose vehicle the predictor calls standing at the window
    end (:meth:`Predictor.is_standing`) get a temperature of their own
    (``standing_temperature``; each group with fewer than :data:`MIN_GROUP` windows takes the
    pooled one; :func:`_temperatures`). Returns a dict (the
    ``prediction-calibration/2`` fields of docs/ARTIFACTS.md): ``temperature``, ``standing_temperature``,
    ``cov_scale`` (H,), the held-out ``coverage`` at the fitted factors, ``saturated``
    horizons, and the counts; a horizon with fewer than ``min_windows`` moving windows
    takes the factor of the longest shorter horizon that has them (``extrapolated``), and
    ``fitted`` is False (factors 1) when none has. ``runs_out``: a list, extended by each
    fold's held-out moving windows at the fitted temperatures (``(weight, mean, cov, truth)``
    and their ``place``, for :func:`fit_choice`)."""
    labels = np.asarray(labels, dtype=np.int64)
    tau = np.asarray(tau, dtype=np.float64)
    n = len(tracks)
    rng = np.random.default_rng(seed)
    pool = np.flatnonzero(labels >= 0)
    held = np.sort(rng.choice(pool, min(pool.size, max_tracks), replace=False)) if pool.size else pool
    F = int(min(folds, max(1, np.ceil(held.size / max(share * n, 1.0))))) if held.size else 0
    fold = rng.permutation(np.arange(held.size) % max(F, 1))
    runs, folds_out, used = [], [], 0
    for f in range(F):
        out = held[fold == f]
        keep = np.ones(n, dtype=bool)
        keep[out] = False
        m_f, kw_f, clusters = refit(keep)
        runs.append(fold_replay(m_f, tracks.subset(out), labels[out], np.asarray(clusters), kw_f, tau,
                                max_windows=int(np.ceil(max_windows / F)), seed=seed + f))
        folds_out.append({"held_out": int(out.size), "clusters": int(m_f.k)})
        used += int(out.size)
    runs = [r for r in runs if r is not None]
    beta, beta_s, nll, n_st = _temperatures(runs, model.k, split_standing)
    preds = [_at_temperatures(r, beta, beta_s) for r in runs]
    if runs_out is not None:
        runs_out.extend({"preds": q, "place": r["place"]} for q, r in zip(preds, runs))
    fit = fit_factors(critical_scales(preds, seed=seed) if preds else np.zeros((0, tau.size)))
    n_win = fit["windows"]
    res = {"temperature": beta, "standing_temperature": beta_s, "standing_windows": n_st, "horizons_s": tau.tolist(), "history": "full", "held_out_tracks": used, "folds": F,
           "fold_models": folds_out, "moving_windows": n_win.tolist(), "movement_nll": nll,
           "needs_track_s": float(1.0 + tau.max())}
    ok = n_win >= min_windows
    if not ok.any():
        return {**res, "fitted": False, "cov_scale": np.ones(tau.size).tolist(), "coverage": None, "coverage_unscaled": None,
                "saturated": [], "extrapolated": [], "temperature": beta if nll is not None else 1.0,
                "standing_temperature": beta_s if nll is not None else 1.0}
    # a horizon with too few windows (tracks too short to reach it) takes the factor of the
    # longest horizon that has enough
    last = np.maximum.accumulate(np.where(ok, np.arange(tau.size), -1))
    src = np.where(last >= 0, last, int(np.flatnonzero(ok)[0]))
    nan = lambda v: np.where(ok, v, np.nan).tolist()  # noqa: E731
    return {**res, "fitted": True, "cov_scale": fit["factor"][src].tolist(), "coverage": nan(fit["coverage"]),
            "coverage_unscaled": nan(fit["unscaled"]), "saturated": [float(h) for h in tau[fit["saturated"] & ok]],
            "extrapolated": [float(h) for h in tau[~ok]]}


def fit_choice(runs: dict, min_windows: int = MIN_GROUP, z: float = 2.0) -> dict:
    """The auto method's choice (:mod:`tracelab.method.predict.auto`) from held-out windows:
    ``runs`` maps each method of :data:`METHODS` to its :func:`crossfit` ``runs_out`` (the same
    folds and windows for both: the folds are seeded, the models rebuilt alike). Per place of
    :data:`PLACES`, on the windows both methods predict at the longest horizon, the error of
    each most probable mode there: the path method where its mean error is below the grid
    method's by more than ``z`` standard errors of the paired difference, else the grid
    method (the default: changed only on evidence). A place with fewer than ``min_windows``
    windows takes the same test over all windows. Returns ``choice`` (a method name per
    place) and, per place, the ``windows``, each method's mean error (``fde``) and the paired
    difference path - grid with its standard error (``diff``, ``se``)."""
    fde, place = {}, None
    for name in METHODS:
        e, pl = [], []
        for r in runs[name]:
            w, m, _, truth = r["preds"]
            top = m[np.arange(w.shape[0]), np.argmax(w, axis=1), -1]
            e.append(np.hypot(*(top - truth[:, -1]).T))
            pl.append(r["place"])
        fde[name] = np.concatenate(e) if e else np.zeros(0)
        p = np.concatenate(pl) if pl else np.zeros(0, dtype=np.int64)
        if place is not None and (p.shape != place.shape or np.any(p != place)):
            raise ValueError("fit_choice: the methods' held-out windows differ (not the same folds)")
        place = p
    ok = np.isfinite(fde["grid"]) & np.isfinite(fde["path"])
    mean = lambda v, sel: float(np.mean(v[sel])) if sel.any() else None  # noqa: E731

    def test(sel):
        d = fde["path"][sel] - fde["grid"][sel]
        se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else np.inf
        return ("path" if d.size and np.mean(d) + z * se < 0 else "grid"), (float(np.mean(d)) if d.size else None), se

    overall = test(ok)[0]
    out = {"choice": [], "places": list(PLACES), "windows": [], "fde": {k: [] for k in METHODS}, "diff": [], "se": [],
           "overall": overall}
    for i in range(len(PLACES)):
        sel = ok & (place == i)
        c, d, se = test(sel)
        out["choice"].append(c if sel.sum() >= min_windows else overall)
        out["windows"].append(int(sel.sum()))
        out["diff"].append(d)
        out["se"].append(se if np.isfinite(se) else None)
        for k in METHODS:
            out["fde"][k].append(mean(fde[k], sel))
    return out

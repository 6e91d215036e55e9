"""Where the prediction error comes from (issue 16): a breakdown of a
:func:`tracelab.experiments.prediction.score` run made with ``keep=True``.

At one horizon, on the moving windows whose true movement is known:

* ``top_correct``: the share of windows whose most probable mode is of the true movement;
  the most-probable FDE on those (``fde_correct``) and on the others (``fde_wrong``);
* ``oracle_true_mode``: the FDE of the best mode of the true movement (the error left if
  the mode weights were perfect), ``oracle_true_mixture``: of the weighted mean of the true
  movement's modes;
* ``along`` / ``across``: the error of a prediction split on the true movement's extended
  mean path (its most probable cluster): arc of the prediction minus arc of the truth
  (timing, speed) and across-path offset difference (which way it went, lane position),
  for the predictor's most probable mode, constant velocity and the nearest training
  windows.
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = ["breakdown"]


def _stats(e, al, ac, ok, correct):
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        o = ok & np.isfinite(e)
        f = lambda v: float(np.nanmean(v)) if np.any(np.isfinite(v)) else None
        return {"fde": f(e[o]), "fde_correct": f(e[o & correct]), "fde_wrong": f(e[o & ~correct]),
                "along_mean": f(al[o]), "along_mae": f(np.abs(al[o])), "across_mae": f(np.abs(ac[o]))}


def breakdown(res: dict, cluster_class: np.ndarray, path, horizon: float = 3.0) -> dict:
    """The breakdown (module docstring) of ``res`` (a score with ``keep=True``);
    ``cluster_class`` (K,) the movement of each cluster, ``path`` the
    :class:`tracelab.method.predict.path.PathTables` of the model (for the projection)."""
    raw = res["raw"]
    win, rp, y = raw["windows"], raw["replay"], np.asarray(raw["truth_class"])
    cc = np.asarray(cluster_class)
    h = int(np.argmin(np.abs(np.asarray(raw["horizons"]) - horizon)))
    W = y.size
    T = win.truth[:, h]
    best = np.argmax(rp["weight"], axis=1)
    top = rp["mean"][np.arange(W), best, h]
    mv = rp["movement"]
    topc = mv[np.arange(W), best]
    correct = (topc >= 0) & (cc[np.clip(topc, 0, None)] == y)
    post = np.nan_to_num(rp["posterior"])
    cstar = np.argmax(np.where(cc[None, :] == y[:, None], post, -1.0), axis=1)
    ok = ~win.standing & (y >= 0) & np.isfinite(T[:, 0]) & np.isfinite(top[:, 0]) & np.any(cc[None, :] == y[:, None], axis=1)
    k = np.arange(W)
    s0, d0 = (a[k, cstar] for a in path.project(np.nan_to_num(T))[:2])

    def split(pred):
        s1, d1 = (a[k, cstar] for a in path.project(np.nan_to_num(pred))[:2])
        return np.hypot(*(pred - T).T), s1 - s0, d1 - d0

    out = {"n": int(ok.sum()), "horizon_s": horizon, "top_correct": float(np.mean(correct[ok])) if ok.any() else None}
    out["predictor"] = _stats(*split(top), ok, correct)
    out["cv"] = _stats(*split(rp["cv_mean"][:, h]), ok, correct)
    if raw.get("knn") is not None:
        out["knn"] = _stats(*split(raw["knn"][1][:, h]), ok, correct)
    err = np.hypot(*(rp["mean"][:, :, h] - T[:, None]).transpose(2, 0, 1))  # (W, M)
    true_mode = (mv >= 0) & (cc[np.clip(mv, 0, None)] == y[:, None]) & np.isfinite(err)
    e_or = np.min(np.where(true_mode, err, np.inf), axis=1)
    has = ok & np.isfinite(e_or)
    wc = np.where(true_mode, rp["weight"], 0.0)
    mix = np.einsum("wm,wmc->wc", wc, np.nan_to_num(rp["mean"][:, :, h])) / np.maximum(wc.sum(axis=1), 1e-300)[:, None]
    out["true_movement_has_mode"] = float(np.mean(np.isfinite(e_or)[ok])) if ok.any() else None
    out["oracle_true_mode"] = float(np.mean(e_or[has])) if has.any() else None
    out["oracle_true_mixture"] = float(np.mean(np.hypot(*(mix - T).T)[has])) if has.any() else None
    return out

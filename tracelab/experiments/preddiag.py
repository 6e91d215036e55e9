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
  windows;
* ``where`` (with ``gate``: its centre and radius): the same by where the vehicle is at the
  window's end, from its distance ``r`` to the gate's centre and whether it came nearer
  over the observed second: ``approach_out`` (outside the gate, coming in), ``approach``,
  ``inside`` (``r`` under ``inner`` times the radius), ``exit``, ``exit_out``; per place the
  windows, the share whose most probable mode is right, the predictor's and constant
  velocity's FDE, and the predictor's FDE on the right and the wrong windows.
"""

from __future__ import annotations

import warnings

import numpy as np

__all__ = ["PLACES", "breakdown", "places"]

PLACES = ("approach_out", "approach", "inside", "exit", "exit_out")


def _stats(e, al, ac, ok, correct):
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        o = ok & np.isfinite(e)
        f = lambda v: float(np.nanmean(v)) if np.any(np.isfinite(v)) else None
        return {"fde": f(e[o]), "fde_correct": f(e[o & correct]), "fde_wrong": f(e[o & ~correct]),
                "along_mean": f(al[o]), "along_mae": f(np.abs(al[o])), "across_mae": f(np.abs(ac[o]))}


def places(past: np.ndarray, centre, radius: float, inner: float = 0.4) -> np.ndarray:
    """(W,) index into :data:`PLACES` of each window's place (module docstring) from its
    observed positions ``past`` (W, 3, 2), the first and the last used."""
    c = np.asarray(centre, dtype=np.float64)
    r0 = np.hypot(*(past[:, -1] - c).T)
    r1 = np.hypot(*(past[:, 0] - c).T)
    coming = r0 < r1
    out = np.where(coming, 1, 3)
    out = np.where(r0 < inner * radius, 2, out)
    return np.where(r0 > radius, np.where(coming, 0, 4), out)


def breakdown(res: dict, cluster_class: np.ndarray, path, horizon: float = 3.0, gate=None) -> dict:
    """The breakdown (module docstring) of ``res`` (a score with ``keep=True``);
    ``cluster_class`` (K,) the movement of each cluster, ``path`` the
    :class:`tracelab.method.predict.path.PathTables` of the model (for the projection);
    ``gate`` ``(centre, radius)``: also the split by place."""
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
    if gate is not None:
        pl = places(win.past, gate[0], float(gate[1]))
        e_top, e_cv = np.hypot(*(top - T).T), np.hypot(*(rp["cv_mean"][:, h] - T).T)
        f = lambda v, sel: float(np.mean(v[sel])) if sel.any() else None
        out["where"] = {name: {"n": int((ok & (pl == i)).sum()), "top_correct": f(correct, ok & (pl == i)),
                               "fde": f(e_top, ok & (pl == i)), "fde_cv": f(e_cv, ok & (pl == i)),
                               "fde_correct": f(e_top, ok & (pl == i) & correct), "fde_wrong": f(e_top, ok & (pl == i) & ~correct)}
                        for i, name in enumerate(PLACES)}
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

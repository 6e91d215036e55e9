"""The calibrated uncertainty of a training run's predictions (issue 16): a session's ``calibration.json``.

The predictions a session writes (``predictions.parquet``) and those ``tracelab predict
--model SESSION`` makes use the movement-probability temperature and the per-horizon
covariance factors fitted here, on training tracks held out from the model that predicts
them (:func:`tracelab.method.predict.heldout.crossfit`): for each fold the model is rebuilt
from the other training tracks' trajectories and clusters (:func:`tracelab.pipeline.chain.build_model`,
the same parameters), a cluster left with fewer than two tracks dropped. Online use is
calibrated: the held-out tracks are followed from their first detection (``history="full"``).

Schema ``prediction-calibration/1`` (docs/ARTIFACTS.md).
"""

from __future__ import annotations

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.data.params import Params
from tracelab.data.trajectories import Trajectories
from tracelab.method.predict.heldout import LARGEST, crossfit
from tracelab.pipeline.chain import build_model

__all__ = ["NAME", "SCHEMA", "VERSION", "calibrate", "options_of", "session_calibration", "warnings_of"]

NAME = "calibration.json"

SCHEMA = "prediction-calibration"
VERSION = 1


def calibrate(model, tracks: Tracks, traj: Trajectories, traj_labels: np.ndarray, p: Params, kw: dict, tau, *,
              seed: int = 0) -> dict:
    """The ``calibration.json`` record of ``model`` (built from ``traj`` clustered as
    ``traj_labels`` and the training ``tracks``) for a predictor with keyword arguments
    ``kw`` at horizons ``tau`` (module docstring)."""
    traj_labels = np.asarray(traj_labels, dtype=np.int64)
    key = {(str(s), str(i)): j for j, (s, i) in enumerate(zip(traj.source, traj.track_id))}
    row = np.array([key.get((str(s), str(i)), -1) for s, i in zip(tracks.source, tracks.track_id)], dtype=np.int64)
    labels = np.where(row >= 0, traj_labels[np.maximum(row, 0)], -1)

    def refit(keep: np.ndarray):
        mine = np.zeros(len(traj), dtype=bool)
        mine[row[keep & (row >= 0)]] = True
        cnt = np.bincount(traj_labels[mine], minlength=model.k)
        kept = np.flatnonzero(cnt >= 2)
        new = np.full(model.k, -1, dtype=np.int64)
        new[kept] = np.arange(kept.size)
        rows = np.flatnonzero(mine & (new[traj_labels] >= 0))
        lab = new[traj_labels[rows]]
        sub = traj.subset(rows)
        m = build_model(sub, lab, p, tracks=tracks.subset(np.flatnonzero(keep)))
        kw_f = dict(kw)
        if "regimes" in kw_f:
            kw_f["regimes"] = (sub.values, lab)
        if "members" in kw_f:
            kw_f["members"] = (sub.values, lab, sub.track_id)
        return m, kw_f, kept

    res = crossfit(model, tracks, labels, kw, tau, refit, seed=seed)
    return {"schema": SCHEMA, "version": VERSION, "method": "cross-fitted on held-out training tracks", **res,
            "prior_power": res["temperature"],
            "largest_factor": float(LARGEST)}


def session_calibration(sess, model, p: Params, kw: dict, tau, *, seed: int = 0) -> dict:
    """:func:`calibrate` of a session's model from its training tracks, trajectories and
    clusters."""
    tracks, _ = sess.tracks("train")
    traj, _ = sess.trajectories("train")
    _, ctbl = sess.clusters()
    key = {(str(s), str(i)): c for s, i, c in zip(ctbl.column("source").to_pylist(), ctbl.column("track_id").to_pylist(),
                                                  ctbl.column("cluster").to_pylist())}
    lab = np.array([key.get((str(s), str(i)), -1) for s, i in zip(traj.source, traj.track_id)], dtype=np.int64)
    base = {k: v for k, v in kw.items() if k not in ("temperature", "cov_scale", "prior_power")}
    return calibrate(model, tracks, traj, lab, p, base, tau, seed=seed)


def options_of(cal: dict | None, tau=None) -> dict:
    """The predictor's keyword arguments of a calibration record (none when it was not
    fitted); ``tau``: the horizons predicted, when not the calibrated ones (the factors
    interpolated in log between the calibrated horizons, the nearest one's beyond them)."""
    if not cal or not cal.get("fitted"):
        return {}
    f = np.asarray(cal["cov_scale"], dtype=np.float64)
    if tau is not None:
        f = np.exp(np.interp(np.asarray(tau, dtype=np.float64), np.asarray(cal["horizons_s"], dtype=np.float64), np.log(f)))
    return {"temperature": float(cal["temperature"]), "prior_power": float(cal.get("prior_power", 1.0)), "cov_scale": f}


def warnings_of(cal: dict | None) -> list[str]:
    """One line per thing a user must know about a calibration record: not fitted (too few
    held-out windows), or horizons where even the largest factor leaves the 95 % regions too
    narrow."""
    if not cal:
        return []
    if not cal.get("fitted"):
        return [f"the predicted uncertainty is not calibrated: too few moving windows of held-out training tracks "
                f"({max(cal.get('moving_windows') or [0])}; tracks observed for at least {cal.get('needs_track_s', 4.0):g} s "
                "are needed)"]
    out = []
    if cal.get("extrapolated"):
        out.append(f"the predicted uncertainty at {', '.join(f'{h:g}' for h in cal['extrapolated'])} s is calibrated with the "
                   "factor of a shorter horizon: too few held-out training tracks last that long")
    for h in cal.get("saturated") or []:
        j = int(np.argmin(np.abs(np.asarray(cal["horizons_s"]) - h)))
        out.append(f"the predicted 95 % regions at {h:g} s hold only {cal['coverage'][j]:.0%} of held-out training positions "
                   f"even with the covariances times {cal['largest_factor']:g}: too narrow for this data")
    return out

"""The calibrated uncertainty of a training run's predictions (issue 16): a session's ``calibration.json``.

The predictions a session writes (``predictions.parquet``) and those ``tracelab predict
--model SESSION`` makes use the movement-probability temperature and the per-horizon
covariance factors fitted here, on training tracks held out from the model that predicts
them (:func:`tracelab.method.predict.heldout.crossfit`): for each fold the model is rebuilt
from the other training tracks' trajectories and clusters (:func:`tracelab.pipeline.chain.build_model`,
the same parameters), a cluster left with fewer than two tracks dropped. Online use is
calibrated: the held-out tracks are followed from their first detection (``history="full"``).

Schema ``prediction-calibration/2`` (docs/ARTIFACTS.md): version 1 without
``standing_temperature`` (a version-1 file reads: its standing vehicles take ``temperature``).
"""

from __future__ import annotations

import json

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.data.jsonsafe import json_safe
from tracelab.data.params import Params
from tracelab.data.trajectories import Trajectories
from tracelab.method.predict.heldout import LARGEST, crossfit
from tracelab.pipeline.chain import build_model
from tracelab.pipeline.params import digest

__all__ = ["NAME", "POOL", "SCHEMA", "VERSION", "brief", "cache_key", "calibrate", "meta_of", "options_of", "pool_rows",
           "session_calibration", "train_inputs", "warnings_of"]

NAME = "calibration.json"
#: the calibration reads at most this many training trajectories (a seeded choice, the same
#: in a single-process and a distributed run): its fold models are built from them
POOL = 2000

SCHEMA = "prediction-calibration"
VERSION = 2


def pool_rows(n: int, seed: int = 0) -> np.ndarray:
    """The training trajectories (indices, in order) a calibration reads of ``n``: all of
    them up to :data:`POOL`, else a seeded choice of :data:`POOL`."""
    if n <= POOL:
        return np.arange(n, dtype=np.int64)
    return np.sort(np.random.default_rng(seed).choice(n, POOL, replace=False)).astype(np.int64)


def calibrate(model, tracks: Tracks, traj: Trajectories, traj_labels: np.ndarray, p: Params, kw: dict, tau, *,
              seed: int = 0, pooled: bool = False, split_standing: bool = True, runs_out: list | None = None) -> dict:
    """The ``calibration.json`` record of ``model`` (built from ``traj`` clustered as
    ``traj_labels`` and the training ``tracks``) for a predictor with keyword arguments
    ``kw`` at horizons ``tau`` (module docstring), from the trajectories of
    :func:`pool_rows` (``pooled``: ``traj`` is that pool already) and their tracks, in the
    trajectories' order. ``split_standing``: standing vehicles tempered apart (:func:`crossfit`)."""
    traj_labels = np.asarray(traj_labels, dtype=np.int64)
    if not pooled:
        keep = pool_rows(len(traj), seed)
        if keep.size < len(traj):
            traj, traj_labels = traj.subset(keep), traj_labels[keep]
    at = {(str(s), str(i)): j for j, (s, i) in enumerate(zip(tracks.source, tracks.track_id))}
    mine = np.array([at.get((str(s), str(i)), -1) for s, i in zip(traj.source, traj.track_id)], dtype=np.int64)
    if np.any(mine < 0):
        traj, traj_labels, mine = traj.subset(np.flatnonzero(mine >= 0)), traj_labels[mine >= 0], mine[mine >= 0]
    tracks = tracks.subset(mine)  # the pool's tracks, in its order: track i is trajectory i

    def refit(keep: np.ndarray):
        cnt = np.bincount(traj_labels[keep], minlength=model.k)
        kept = np.flatnonzero(cnt >= 2)
        new = np.full(model.k, -1, dtype=np.int64)
        new[kept] = np.arange(kept.size)
        rows = np.flatnonzero(keep & (new[traj_labels] >= 0))
        lab = new[traj_labels[rows]]
        sub = traj.subset(rows)
        m = build_model(sub, lab, p, tracks=tracks.subset(np.flatnonzero(keep)))
        kw_f = dict(kw)
        if "regimes" in kw_f:
            kw_f["regimes"] = (sub.values, lab)
        if "members" in kw_f:
            kw_f["members"] = (sub.values, lab, sub.track_id)
        return m, kw_f, kept

    res = crossfit(model, tracks, traj_labels, kw, tau, refit, seed=seed, split_standing=split_standing, runs_out=runs_out)
    return {"schema": SCHEMA, "version": VERSION, "method": "cross-fitted on held-out training tracks", **res,
            "prior_power": res["temperature"], "pool_tracks": int(len(traj)), "largest_factor": float(LARGEST)}


def cache_key(model_hash: str, pool: tuple, kw: dict, tau, pdict: dict) -> str:
    """The own cache key of a ``calibration.json``: what :func:`calibrate` reads, and nothing
    of the test tracks (a rerun whose test logs alone changed reuses the calibration). The
    model (``model_hash``: its file's hash), the pool (``pool``: strings and arrays that
    identify its training tracks, their trajectories and clusters, e.g. the rows of the
    tracks, the hashes of the partitions they come from, the frozen reconstruction
    parameters and the clusters), the predictor's options ``kw`` (arrays hashed), the
    horizons ``tau``, the method parameters ``pdict`` (the seed among them) and this
    module's schema version."""
    plain, arrays = {}, []
    for k in sorted(kw):
        v = kw[k]
        seq = v if isinstance(v, (tuple, list)) else (v,)
        if any(isinstance(x, np.ndarray) for x in seq):
            arrays.append(digest(k, *seq))
        else:
            plain[k] = v
    spec = json.dumps(json_safe({"kw": plain, "tau": [float(t) for t in tau], "params": pdict}), sort_keys=True)
    return digest(f"{SCHEMA}/{VERSION}", model_hash, spec, *arrays, *pool)


def brief(cal: dict) -> dict:
    """The calibration's figures in the ``predict`` stage's counts."""
    return {k: cal.get(k) for k in ("fitted", "temperature", "standing_temperature", "cov_scale", "coverage", "saturated",
                                    "held_out_tracks")}


def meta_of(cal: dict | None) -> dict | None:
    """The calibration's part of the predictions' ``tracelab.meta``."""
    return None if cal is None else {k: cal.get(k) for k in ("fitted", "temperature", "standing_temperature", "prior_power", "cov_scale",
                                                             "horizons_s")}


def train_inputs(sess, traj: Trajectories | None = None) -> tuple[Tracks, Trajectories, np.ndarray]:
    """A session's training tracks, training trajectories (``traj``: when read already) and
    each trajectory's cluster (-1: none): what :func:`session_calibration` and the
    predictor's options (:func:`tracelab.pipeline.predictions.session_options`) read, read
    once for both."""
    tracks, _ = sess.tracks("train")
    traj = sess.trajectories("train")[0] if traj is None else traj
    _, ctbl = sess.clusters()
    key = {(str(s), str(i)): c for s, i, c in zip(ctbl.column("source").to_pylist(), ctbl.column("track_id").to_pylist(),
                                                  ctbl.column("cluster").to_pylist())}
    lab = np.array([key.get((str(s), str(i)), -1) for s, i in zip(traj.source, traj.track_id)], dtype=np.int64)
    return tracks, traj, lab


def session_calibration(sess, model, p: Params, kw: dict, tau, *, seed: int = 0, train=None) -> dict:
    """:func:`calibrate` of a session's model from its training tracks, trajectories and
    clusters (``train``: :func:`train_inputs` of the session, when read already)."""
    tracks, traj, lab = train_inputs(sess) if train is None else train
    base = {k: v for k, v in kw.items() if k not in ("temperature", "cov_scale", "prior_power", "standing_temperature")}
    return calibrate(model, tracks, traj, lab, p, base, tau, seed=seed)


def options_of(cal: dict | None, tau=None) -> dict:
    """The predictor's keyword arguments of a calibration record (none when it was not
    fitted); ``tau``: the horizons predicted, when not the calibrated ones (the factors
    interpolated in log between the calibrated horizons, the nearest one's beyond them).
    ``standing_temperature`` only when the record has one (version 2)."""
    if not cal or not cal.get("fitted"):
        return {}
    f = np.asarray(cal["cov_scale"], dtype=np.float64)
    if tau is not None:
        f = np.exp(np.interp(np.asarray(tau, dtype=np.float64), np.asarray(cal["horizons_s"], dtype=np.float64), np.log(f)))
    out = {"temperature": float(cal["temperature"]), "prior_power": float(cal.get("prior_power", 1.0)), "cov_scale": f}
    if cal.get("standing_temperature") is not None:
        out["standing_temperature"] = float(cal["standing_temperature"])
    return out


def warnings_of(cal: dict | None) -> list[str]:
    """One line per thing a user must know about a calibration record: not fitted (too few
    held-out windows), or horizons where even the largest factor leaves the 95 % regions too
    narrow."""
    if not cal:
        return []
    if not cal.get("fitted"):
        return [f"the predicted uncertainty is not calibrated: too few moving windows of held-out training tracks "
                f"({max(cal.get('moving_windows') or [0])}; a window needs a moving track observed for at least "
                f"{cal.get('needs_track_s', 4.0):g} s with 2 or more detections in its first second: are the times in "
                "seconds? a frame-numbered table needs --frame-rate)"]
    out = []
    if cal.get("extrapolated"):
        out.append(f"the predicted uncertainty at {', '.join(f'{h:g}' for h in cal['extrapolated'])} s is calibrated with the "
                   "factor of a shorter horizon: too few held-out training tracks last that long")
    for h in cal.get("saturated") or []:
        j = int(np.argmin(np.abs(np.asarray(cal["horizons_s"]) - h)))
        out.append(f"the predicted 95 % regions at {h:g} s hold only {cal['coverage'][j]:.0%} of held-out training positions "
                   f"even with the covariances times {cal['largest_factor']:g}: too narrow for this data")
    return out

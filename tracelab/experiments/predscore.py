"""Prediction scores for ``tracelab evaluate``, the Python API and a session (issue 16).

The scoring is :func:`tracelab.experiments.prediction.score` (the INTERACTION protocol:
windows of 1 s observed and 3 s to predict every 1 s along each test track; per horizon
1, 2, 3 s ADE/FDE of the most probable mode, minADE/minFDE over the modes, NLL, the share
inside the 95 % region; Brier score and ECE of the movement probabilities; moving and
standing vehicles apart; the baselines constant velocity, CTRV, nearest training windows
and the unconditioned cluster means on the same windows). This module feeds it from a
trained model and labelled tracks: :func:`score_split` (the chain's results, as
``tracelab evaluate`` has them) and :func:`score_session` (a session of ``tracelab run``
with ground-truth labels). :func:`brief` keeps the headline figures.

The predictor's wall-clock timings are under ``timings_s`` (not compared by the golden
digests).
"""

from __future__ import annotations

import numpy as np

from tracelab.errors import UsageError
from tracelab.experiments import prediction as ep
from tracelab.method.cluster import majority_map
from tracelab.method.model import TrafficModel
from tracelab.pipeline.predictions import make_predictor
from tracelab.pipeline.uncertainty import NAME as CALIBRATION
from tracelab.pipeline.uncertainty import options_of as calibration_options

__all__ = ["score_split", "score_session", "brief", "overconfident"]


def _classes(train_truth, test_truth):
    mov = sorted({str(v) for v in list(train_truth) + list(test_truth) if v})
    return mov, {m: i for i, m in enumerate(mov)}


def score_split(model: TrafficModel, train_tracks, train_truth, test_tracks, test_truth, traj, cluster_labels,
                traj_truth, *, history: str = "window", baselines: bool = True, calibration: dict | None = None) -> dict:
    """Scores of ``model`` on ``test_tracks``. ``*_truth``: the movement of each track ("" unknown);
    ``traj`` / ``cluster_labels`` / ``traj_truth``: the clustered training trajectories, their
    clusters and movements (along arc they give the predictor its regime components, and
    the clusters their movement). ``calibration``: a ``prediction-calibration`` record (version 1 or 2) (a
    session's ``calibration.json``): scored with its temperature and factors, with
    ``history="full"`` (what the session's predictions are); otherwise the scoring fits
    its own on the training tracks (:func:`tracelab.experiments.prediction.score`), and
    ``calibration`` in the result says which."""
    mov, ci = _classes(train_truth, test_truth)
    if not mov:
        raise UsageError("prediction scores need ground-truth movement labels (a .labels.csv beside the log)")
    known = np.asarray(traj_truth, dtype=object) != ""
    c2m = majority_map(np.asarray(cluster_labels)[known], np.asarray(traj_truth, dtype=object)[known].astype(str))
    cc = np.array([ci.get(c2m.get(c, ""), -1) for c in range(model.k)], dtype=np.int64)
    trc = np.array([ci.get(str(v), -1) for v in train_truth], dtype=np.int64)
    tec = np.array([ci.get(str(v), -1) for v in test_truth], dtype=np.int64)
    # a test track with a gap longer than the observed second can leave a window with no
    # observation, which the window replay cannot take: left out, counted
    gap = np.array([np.max(np.diff(test_tracks.track(i)[0]), initial=0.0) for i in range(len(test_tracks))])
    keep = np.flatnonzero(gap <= 1.0 + 1e-9)
    left_out = int(len(test_tracks) - keep.size)
    if left_out:
        test_tracks, test_truth, tec = test_tracks.subset(keep), np.asarray(test_truth, dtype=object)[keep], tec[keep]
    speed = float((model.arc.to_dict() if model.arc is not None else {}).get("speed", 1.0))
    n_test = int(ep.make_windows(test_tracks, speed).track.size)
    n_train = int(ep.make_windows(train_tracks, speed, every=0.5).track.size)
    if n_test == 0 or n_train == 0:  # counted and said, not scored on nothing
        return {"windows": n_test, "training_windows": n_train, "movements": mov,
                "skipped": f"no {'test' if n_test == 0 else 'training'} track is observed for 4 s (1 s observed + 3 s to "
                           "predict, the INTERACTION protocol); the tracks are too short (e.g. the paper set-up's "
                           "3 s tracks; tracelab evaluate --realistic has longer ones)"}
    kw = {}
    if model.along == "arc" and traj is not None and traj.values.shape[1:] == model.mean.shape[1:]:
        kw["regimes"] = (traj.values, np.asarray(cluster_labels, dtype=np.int64))
    note = None
    if "regimes" in kw:  # regime components that do not factorise: one component per cluster, said
        _, note = make_predictor(model, (1.0,), modes=6, capacity=1, options=kw)
        if note is not None:
            kw.pop("regimes")
    own = calibration_options(calibration, ep.HORIZONS) if history == "full" else {}
    kw.update(own)
    res = ep.score(model, train_tracks, trc, test_tracks, tec, cc, len(mov), history=history, predictor=kw,
                   baselines=baselines)
    res["calibration"] = ("the session's (cross-fitted on held-out training tracks)" if own else
                          f"fitted by the scoring on the training tracks ({history} history)")
    res["components"] = "regimes" if "regimes" in kw else "clusters"
    res["test_tracks_left_out"] = {"gap_over_1s": left_out}
    if note:
        res["note"] = note
    res["timings_s"] = res.pop("timing", {})
    res["movements"] = mov
    return res


def score_session(sess, *, history: str = "window", baselines: bool = True) -> dict:
    """:func:`score_split` on a session of ``tracelab run``: its model, training tracks,
    trajectories and clusters, and its test tracks (held out or ``--test``), with the
    ground-truth labels the session ingested."""
    labels = sess.labels()
    if not labels:
        raise UsageError(f"session {sess.path} has no ground-truth labels (labels.parquet); prediction scores need them")
    model = sess.model()
    tracks, split = sess.tracks()
    train, test = tracks.subset(np.flatnonzero(split == "train")), tracks.subset(np.flatnonzero(split == "test"))
    if len(test) == 0:
        raise UsageError(f"session {sess.path} has no test tracks (run it with --holdout > 0 or --test LOG)")
    traj, _ = sess.trajectories("train")
    clusters, _ = sess.clusters()

    def truth(src, ids):
        return np.array([labels.get((str(s), str(i)), "") for s, i in zip(src, ids)], dtype=object)

    cal = sess.json(CALIBRATION) if sess.has(CALIBRATION) else None
    return score_split(model, train, truth(train.source, train.track_id), test, truth(test.source, test.track_id), traj,
                       clusters.labels, truth(traj.source, traj.track_id), history=history, baselines=baselines,
                       calibration=cal)


def brief(res: dict, group: str = "moving") -> dict:
    """The headline figures of a score: per method and horizon FDE, minFDE, NLL and the
    share inside the 95 % region (``group``: moving, standing or all), and the movement
    probabilities' ECE."""
    out = {"windows": res["windows"], "standing_windows": res["standing_windows"], "group": group}
    for name, m in res["methods"].items():
        out[name] = {h: {k: s.get(k) for k in ("n", "ade", "fde", "min_fde", "nll", "inside95")} for h, s in m[group].items()}
    out["movement_ece"] = {name: (m.get(group) or {}).get("ece") for name, m in res.get("movement", {}).items()}
    return out


#: a 95 % region holding less than this share of the true positions is overconfident (for 30
#: or more windows the binomial standard deviation around 95 % is at most 4 points: 80 % is
#: far outside what chance gives)
COVERAGE_FLOOR = 0.80
COVERAGE_MIN_WINDOWS = 30


def overconfident(res: dict, method: str = "predictor", floor: float = COVERAGE_FLOOR,
                  min_windows: int = COVERAGE_MIN_WINDOWS) -> list[str]:
    """One line per vehicle group (moving, standing) and horizon where the 95 % regions of
    ``method`` hold less than ``floor`` of the true positions over at least ``min_windows``
    windows: its predicted covariances are too narrow for this data (a result that would
    otherwise be read as calibrated). Empty when none is."""
    out = []
    for grp, g in ((res.get("methods") or {}).get(method) or {}).items():
        for h, s in (g or {}).items():
            x, n = s.get("inside95"), s.get("n") or 0
            if x is not None and n >= min_windows and x < floor:
                out.append(f"the predicted 95 % regions hold only {x:.0%} of the true positions at {h} ({grp}, {n} windows): "
                           "the predicted uncertainty is too narrow for this data")
    return out

"""The worker tasks of a distributed run's ``predict`` stage (:mod:`.predicting` is the
client's side): what the predictor needs of the training data, reduced exactly, and the
test tracks' predictions, one task and one ``predictions/part-BBBBB.parquet`` per batch.

* :func:`regime_block`: the moments of the regime groups (each cluster's stopped and not
  stopped training trajectories) of one block of the training order, the blocks the model's
  moments are reduced over: folded in block order by the client they give the regime
  components (:func:`tracelab.method.predict.gaussian.components_from_moments`) of the
  single-process run bit for bit, and no task holds more than one block (issue 12).
* :func:`standing_part`: the standing episodes of one tracks partition's training tracks
  (:func:`tracelab.method.predict.calibrate.standing_episodes`), reduced by the client in the
  single-process track order.
* :func:`predict_batch`: the test tracks of one batch replayed through the predictor
  (:func:`tracelab.pipeline.predictions.replay_batch`, the loop of the single-process stage).
  The model and the predictor's options (the spec file the client writes once,
  ``partitions/predictor.npz``) are loaded once per worker process and kept
  (:data:`SPECS`); a task builds only the predictor's per-track state (about 0.1 s) and
  returns small counts, never rows.
* :func:`classify_predict_batch`: the same, and the classify stage's part of the batch from
  the same replay (the predictor's classifier recorded), as the single-process run does.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np

from tracelab.data.params import Params
from tracelab.errors import TracelabError
from tracelab.method import align, stages
from tracelab.method.align.online import Recorder
from tracelab.method.model import load_model
from tracelab.method.modelstats import moments
from tracelab.method.predict.calibrate import standing_episodes
from tracelab.method.predict.gaussian import regime_labels
from tracelab.pipeline.distributed.tasks import (
    classified,
    gather_tracks,
    part_name,
    train_grid_values,
    user_errors,
    write_done,
)
from tracelab.pipeline.predictions import make_predictor, replay_batch
from tracelab.session.files import atomic_write_bytes
from tracelab.session.tables import (
    TableWriter,
    predictions_schema,
    read_table,
    tracks_from_table,
    trajectories_from_table,
)

__all__ = ["SPEC_NAME", "SPECS", "write_spec", "regime_block", "standing_part", "calibration_pool", "predict_batch",
           "classify_predict_batch"]

#: the predictor's spec in the session (model hash, horizons, options, regime components)
SPEC_NAME = "partitions/predictor.npz"
#: on a worker process: spec key -> (model, horizons, modes, every, predictor options, table meta);
#: the last few specs only
SPECS: dict = {}
KEEP_SPECS = 2
_COMPONENTS = ("mean", "cov", "cluster", "counts", "stops")


def write_spec(sess_dir: Path, spec: dict, components) -> dict:
    """Write the spec file (``spec``, JSON-able, with its ``key``; the regime components or
    None) into the session; returns its artifact record."""
    arrays = {"spec": np.frombuffer(json.dumps(spec).encode(), dtype=np.uint8)}  # (the meta in its order)
    if components is not None:
        arrays.update({f"comp_{n}": np.asarray(a) for n, a in zip(_COMPONENTS, components)})
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    (sess_dir / SPEC_NAME).parent.mkdir(parents=True, exist_ok=True)
    art = atomic_write_bytes(sess_dir / SPEC_NAME, buf.getvalue(), "predictor-spec/1")
    return dataclasses.replace(art, name=SPEC_NAME).to_dict()


def _spec(sess_dir: Path, key: str):
    if key in SPECS:
        return SPECS[key]
    with np.load(sess_dir / SPEC_NAME) as z:
        spec = json.loads(bytes(z["spec"]).decode())
        comps = tuple(np.array(z[f"comp_{n}"]) for n in _COMPONENTS) if "comp_mean" in z.files else None
    if spec["key"] != key:
        raise RuntimeError(f"{SPEC_NAME} is not the spec of this run (another run wrote it)")
    kw = dict(spec["options"])
    if comps is not None:
        kw["components"] = comps
    model = load_model(sess_dir / "model.npz")
    while len(SPECS) >= KEEP_SPECS:
        SPECS.pop(next(iter(SPECS)))
    SPECS[key] = (model, tuple(spec["tau"]), int(spec["modes"]), float(spec["every"]), kw, spec["meta"])
    return SPECS[key]


def regime_block(sess_dir, pieces: list, labels: np.ndarray, k: int, ti: int) -> dict:
    """The moments of the regime groups (:func:`tracelab.method.predict.gaussian.regime_labels`:
    each cluster's stopped and not stopped trajectories) of one block of the training
    trajectories (:func:`.gathered.block_pieces`: ``pieces`` [(batch, start, stop)], ``labels``
    their clusters, in order), and the shape of a trajectory's grid values."""
    def go():
        c0 = time.process_time()
        v = np.concatenate([train_grid_values(sess_dir, b)[lo:hi] for b, lo, hi in pieces])
        m = moments(v, regime_labels(v, labels, ti), 2 * int(k), blas=True)  # as regime_components
        return {"moments": m, "shape": list(v.shape[1:]), "cpu_s": time.process_time() - c0}
    return user_errors(go)


def standing_part(sess_dir, q: int, loc: np.ndarray, speed: float) -> dict:
    """The standing episodes of the tracks at local indices ``loc`` of tracks partition ``q``
    (``track``: the position in ``loc``)."""
    def go():
        c0 = time.process_time()
        path = Path(sess_dir) / part_name("tracks", q)
        tbl, _ = read_table(str(path), "tracks")
        tracks, _ = tracks_from_table(tbl)
        del tbl
        ep = standing_episodes(tracks.subset(np.asarray(loc, dtype=np.int64)), speed)
        return {"episodes": ep, "cpu_s": time.process_time() - c0}
    return user_errors(go)


def calibration_pool(sess_dir, b: int, loc: np.ndarray, rows: np.ndarray) -> dict:
    """The training trajectories at local indices ``loc`` of trajectory part ``b`` and their
    tracks (``rows``: the batch's track rows), for the calibration's pool
    (:func:`tracelab.pipeline.uncertainty.pool_rows`: at most 2000 tracks in all)."""
    def go():
        c0 = time.process_time()
        sd = Path(sess_dir)
        tbl, meta = read_table(str(sd / part_name("trajectories", b)), "trajectories")
        traj, _ = trajectories_from_table(tbl, meta, "train")
        del tbl
        traj = traj.subset(np.asarray(loc, dtype=np.int64))
        tracks, _ = gather_tracks(sd, rows, sorted(set(rows[:, 0].tolist())))
        at = {k: j for j, k in enumerate(zip(tracks.source.tolist(), tracks.track_id.tolist()))}
        mine = np.array([at[k] for k in zip(traj.source.tolist(), traj.track_id.tolist())], dtype=np.int64)
        return {"traj": traj, "tracks": tracks.subset(mine), "cpu_s": time.process_time() - c0}
    return user_errors(go)


def predict_batch(sess_dir, b: int, rows: np.ndarray, spec_key: str, key: str = "") -> dict:
    """Replay the test tracks at ``rows`` (batch ``b`` of the test order) through the
    predictor of the spec ``spec_key`` into ``predictions/part-B``; return its record and
    counts (``summary``: tracks, tracks reaching the model region, rows, observations, rows
    by status, the predictor's timings, the task's CPU seconds ``cpu_s``)."""
    def go():
        c0 = time.process_time()
        sd = Path(sess_dir)
        spec = _spec(sd, spec_key)
        tracks, _ = gather_tracks(sd, rows, sorted(set(rows[:, 0].tolist())))
        return _predicted(sd, b, tracks, spec, key, c0)[0]
    return user_errors(go)


def _predicted(sd: Path, b: int, tracks, spec, key: str, c0: float, record: bool = False):
    """``(record, recorder)``: :func:`predict_batch` of ``tracks``; ``record``: with the
    :class:`tracelab.method.align.online.Recorder` of the predictor's classifier (else None)."""
    model, tau, modes, every, kw, meta = spec
    P, _ = make_predictor(model, tau, modes=modes, capacity=max(len(tracks), 1), options=kw)
    rec = Recorder(P.clf) if record else None
    name = part_name("predictions", b)
    (sd / "predictions").mkdir(parents=True, exist_ok=True)
    with TableWriter(sd / name, "predictions", predictions_schema(), meta) as w:
        r = replay_batch(P, tracks, list(model.names), every, w.write)
    arts = [dataclasses.replace(w.artifact, name=name).to_dict()]
    summary = {"tracks": len(tracks), "reached": int(r["reached"].sum()), "rows": int(r["rows"]),
               "observations": int(r["observations"]), "status": r["status"].tolist(),
               "timing": {k: float(v) for k, v in P.timing.items()},
               # (the recorded classifier's steps are the classify stage's)
               "cpu_s": time.process_time() - c0 - (rec.cpu_seconds if rec is not None else 0.0)}
    write_done(sd, "predictions", b, key, arts, summary)
    return {"artifacts": arts, "summary": summary}, rec


def classify_predict_batch(sess_dir, b: int, rows: np.ndarray, pdict: dict, truth, cmap, spec_key: str,
                           key: str = "") -> dict:
    """:func:`.tasks.classify_batch` and :func:`predict_batch` of the test tracks at ``rows``
    in one replay, as the single-process run does (:func:`tracelab.pipeline.steps.classify_predict`):
    the tracks read and the model loaded once, the predictor's classifier recorded into the
    classify stage's tables (one classifier run instead of two). When the two replays would
    differ (observations past the classifier's horizon, which the predictor sees; the
    predictor not stepping its classifier frame by frame; a prediction error), the
    classifier replays the batch on its own. Returns ``{"classify": classify_batch's
    record, "predict": predict_batch's record (or its error), "classify_cpu_s": the
    classify stage's CPU seconds}``."""
    def go():
        c0 = time.process_time()
        sd = Path(sess_dir)
        spec = _spec(sd, spec_key)
        model = spec[0]
        tracks, _ = gather_tracks(sd, rows, sorted(set(rows[:, 0].tolist())))
        al = align.get(model)
        horizon = al.replay_horizon(model)
        shared = not (horizon is not None and len(tracks) and float(np.max(tracks.t)) > horizon + 1e-9)
        try:
            pred, rec = _predicted(sd, b, tracks, spec, key, c0, record=shared)
        except TracelabError as e:
            pred, rec = {"error": str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}, None
        c1 = time.process_time()
        shared = rec is not None and rec.frames == tracks.t.size
        if shared:
            rp = rec.replay(al.final_times(model, tracks))
            cpu = rec.cpu_seconds
        else:
            rp = stages.classify(model, tracks, Params.from_dict(pdict))
            cpu = 0.0
        cls = classified(sd, b, tracks, model, rp, truth, cmap)
        return {"classify": cls, "predict": pred, "classify_cpu_s": cpu + time.process_time() - c1, "shared": shared}
    return user_errors(go)

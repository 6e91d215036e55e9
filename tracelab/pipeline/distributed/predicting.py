"""The ``predict`` stage of a distributed run, the client's side (the tasks are
:mod:`.predicttasks`): the test tracks' trajectory predictions written by the workers as
``predictions/part-BBBBB.parquet``, one part per batch of ``RUN_DEFAULTS["chunk"]`` test
tracks in the single-process order (its batches), the same rows as the single-process
``predictions.parquet``.

What the predictor needs of the training data is reduced exactly, without gathering it:
along arc, the regime components (the moments of each cluster's stopped and not stopped
training trajectories, reduced block by block of the training order on the workers, in the
model stage's pass over the blocks) and the standing-vehicle parameters (the standing
episodes of every training track, a few floats per track, summed in the single-process
order; their tasks, and the calibration pool's, launched ahead once the reconstruction is
done: :func:`launch`). The client
writes them once into the spec file ``partitions/predictor.npz``; every worker loads it
with the model once. The client gathers no test track and no prediction row: the stage's
counts are reduced from each part's counts. Every part has its own cache key (the spec's
key, its rows and the hashes of the tracks parts they come from), listed with its file in
the manifest and in its done record, so that a rerun recomputes only the parts whose key
changed.
"""

from __future__ import annotations

import json
import time

import numpy as np

from tracelab.data.trajectories import Trajectories
from tracelab.errors import InputError, UsageError
from tracelab.method.modelstats import merge
from tracelab.method.predict import STATUS_NAMES
from tracelab.method.predict.calibrate import standing_from_episodes
from tracelab.method.predict.gaussian import components_from_moments
from tracelab.pipeline import chain, uncertainty
from tracelab.pipeline.distributed import predicttasks as pt
from tracelab.pipeline.distributed import tasks
from tracelab.pipeline.distributed.gathered import block_pieces, part_hashes, sources_of
from tracelab.pipeline.inputs import concat_tracks
from tracelab.pipeline.params import digest, stage_key
from tracelab.pipeline.predictions import make_predictor, predict_counts, predict_summary, resolve_horizons
from tracelab.session.files import atomic_write_json, read_verified

__all__ = ["predict_key", "predict", "launch", "start", "finish", "calibration_key", "training_speed", "regimes_dim"]

def predict_key(d, opts: dict) -> str:
    """The stage's key: every partition of the run (its run key) and the options."""
    return stage_key("predict", {"distributed": d.run_key, "options": opts}, d.pdict)


def regimes(d, model):
    """The regime components of the model's clusters (``regime_components``'s five arrays,
    clusters in order), or None when the trajectories do not match the model's grid: the
    moments of the regime groups reduced over the blocks of the training order on the
    workers, with the model's moments (:func:`.tasks.block_moments`, when the model stage
    reduced them for this model: :func:`regimes_dim`), else by tasks of their own
    (:func:`.predicttasks.regime_block`); folded in block order as they come in (as the
    model's moments are), so that no task holds more than a few blocks' trajectories and the
    values are the single-process run's bit for bit."""
    k, ti = int(model.k), model.dims.index("t")
    shape = tuple(model.mean.shape[1:])
    got = getattr(d, "regime_moments", None)
    if got is not None and got["token"] == (k, ti):
        d.task_cpu += got["cpu_s"]
        if got["shapes"] != {shape} or not got["moments"]:
            return None
        return components_from_moments(np.asarray(model.mean), np.array(model.cov, dtype=np.float64), got["moments"][0])
    lab = np.asarray(d.clusters.labels, dtype=np.int64)
    calls = [(pt.regime_block, (d.dir, pieces, lab[a:z], k, ti)) for a, z, pieces in block_pieces(d.train_bounds)]
    acc: list = []
    other: list = []

    def fold(i, r):
        if "error" in r:
            raise UsageError(r["error"])
        d.task_cpu += r["cpu_s"]
        if tuple(r["shape"]) != shape:
            other.append(i)
        elif not other:
            acc[:] = [r["moments"] if not acc else merge(acc[0], r["moments"])]

    d.fold("predictor regimes", calls, fold)
    if other or not acc:
        return None
    return components_from_moments(np.asarray(model.mean), np.array(model.cov, dtype=np.float64), acc[0])


def regimes_dim(d, dims: list) -> int | None:
    """The time dimension's index in ``dims`` when the predict stage will want the regime
    components (along arc, predictions on, test tracks), for the model stage to reduce their
    moments with the model's (:func:`regimes`); else None."""
    if d.predict is not None and np.any(d.split == "test") and d.batches.grid.along == "arc" and "t" in dims:
        return dims.index("t")
    return None


def launch(d) -> None:
    """The tasks of the stage whose inputs are known once the reconstruction is done, launched
    ahead (:class:`.runner.Runner`): along arc the standing episodes (with the training speed
    that the model's arc state will hold), and the calibration pool; folded by
    :func:`standing` and :func:`calibration` when their calls are these."""
    opts = d.predict
    if opts is None or not np.any(d.split == "test"):
        return
    res = d.batches
    if res.grid.along == "arc":
        speed = training_speed(res.extra)
        d.launch("standing episodes", standing_calls(d, speed)[0], repr(speed))
    if opts.get("calibrate", True):
        d.launch("calibration pool", pool_calls(d), tuple(d.train_bounds.tolist()))


def training_speed(extra: dict) -> float:
    """The training speed of the model's arc state (the reconstruction's ``model_arc``), as
    :func:`_spec` reads it from the model."""
    s = (extra.get("model_arc") or {}).get("speed")
    return 1.0 if s is None else float(s)


def standing_calls(d, speed: float) -> tuple[list, list]:
    """``(calls, positions)``: one task per tracks partition of the training tracks, and the
    positions of its tracks in the training order."""
    train = d.rows[d.split == "train"]
    qs = np.unique(train[:, 0])
    pos = [np.flatnonzero(train[:, 0] == q) for q in qs]
    return [(pt.standing_part, (d.dir, int(q), train[p, 1], speed)) for q, p in zip(qs, pos)], pos


def standing(d, speed: float) -> dict:
    """The standing-vehicle parameters of the training tracks (their episodes gathered per
    tracks partition, ordered as the single-process run orders the tracks)."""
    calls, pos = standing_calls(d, speed)
    res = d.map("standing episodes", calls, ahead="standing episodes", token=repr(float(speed)))
    eps, at = [], []
    for r, p in zip(res, pos):
        if "error" in r:
            raise UsageError(r["error"])
        eps.append(r["episodes"])
        at.append(p[r["episodes"]["track"]])
        d.task_cpu += r["cpu_s"]
    o = np.argsort(np.concatenate(at), kind="stable") if at else np.zeros(0, dtype=np.int64)
    ep = {f: np.concatenate([e[f] for e in eps])[o] for f in ("duration", "departed", "distance")} if eps else \
        {"duration": np.zeros(0), "departed": np.zeros(0, dtype=bool), "distance": np.zeros(0)}
    return standing_from_episodes(ep, speed)


def calibration_key(d, model, kw: dict, tau) -> str:
    """The calibration's own cache key (:func:`tracelab.pipeline.uncertainty.cache_key`): the
    model, the predictor's options (the regime components among them), the horizons, the
    parameters and the pool, identified without reading it: the rows of its training tracks,
    the hashes of the tracks partitions they come from, the frozen reconstruction parameters
    (a trajectory is its track reconstructed with them) and the pool's clusters. The test
    tracks are not in it."""
    idx = uncertainty.pool_rows(int(d.train_bounds[-1]), d.p.seed)
    rows = d.trows[d.tsplit == "train"][idx]
    frozen = (d.sess.stage("reconstruct") or {}).get("frozen")
    pool = (rows, sources_of(part_hashes(d.sess), rows), json.dumps(frozen, sort_keys=True),
            np.asarray(d.clusters.labels, dtype=np.int64)[idx])
    return uncertainty.cache_key(d.sess.artifact_hashes("model")["model.npz"], pool, kw, tau, d.pdict)


def reused_calibration(d, key: str) -> tuple[dict, dict] | None:
    """``(record, artifact)`` of the previous run's ``calibration.json`` when it was made
    with the cache key ``key`` and its file is intact (else None: calibrate again)."""
    prev = d.sess.stage("predict") or {}
    if d.force or prev.get("calibration_key") != key:
        return None
    art = next((a for a in prev.get("artifacts", []) if a["path"] == uncertainty.NAME), None)
    data = None if art is None else read_verified(d.sess.file(uncertainty.NAME), art["blake2b"])
    return None if data is None else (json.loads(data), art)


def pool_calls(d) -> list:
    """One task per trajectory part holding training trajectories of the calibration's pool."""
    bounds = d.train_bounds
    idx = uncertainty.pool_rows(int(bounds[-1]), d.p.seed)
    batch = np.searchsorted(bounds, idx, side="right") - 1
    rows_of = list(chain.batches(len(d.rows), d.chunk))
    return [(pt.calibration_pool, (d.dir, int(b), idx[batch == b] - bounds[b], d.rows[rows_of[b]])) for b in np.unique(batch)]


def calibration(d, model, kw: dict, tau) -> dict:
    """The predictor's calibration (:func:`tracelab.pipeline.uncertainty.calibrate`) from the
    training trajectories of :func:`tracelab.pipeline.uncertainty.pool_rows` and their
    tracks, gathered (at most 2000), so that it equals the single-process run's."""
    bounds = d.train_bounds
    idx = uncertainty.pool_rows(int(bounds[-1]), d.p.seed)
    got = d.map("calibration pool", pool_calls(d), ahead="calibration pool", token=tuple(bounds.tolist()))
    for r in got:
        if "error" in r:
            raise UsageError(r["error"])
        d.task_cpu += r["cpu_s"]
    traj = Trajectories.concat([r["traj"] for r in got])
    tracks = concat_tracks([r["tracks"] for r in got])
    lab = np.asarray(d.clusters.labels, dtype=np.int64)[idx]
    base = {k: v for k, v in kw.items() if k != "components"}
    if "components" in kw:  # the regime components (calibrate rebuilds them per fold from the pool)
        base["regimes"] = (traj.values, lab)
    return uncertainty.calibrate(model, tracks, traj, lab, d.p, base, tau, seed=d.p.seed, pooled=True)


def _spec(d, model, opts: dict):
    """``(spec, components)`` of the predictor (see the module docstring), its note and its
    calibration record."""
    tau = resolve_horizons(model, opts.get("horizons"))
    kw, comps = {}, None
    if model.along == "arc":  # as session_options: the regimes and the standing parameters of the training tracks
        comps = regimes(d, model)
        sp = standing(d, float((model.arc.to_dict() if model.arc is not None else {}).get("speed", 1.0)))
        kw.update(wait_rate=sp["wait_rate"], accel=sp["accel"])
    kw["rule"] = d.p.rule
    modes, every = int(opts["modes"]), float(opts["every"])
    _, note = make_predictor(model, tau, modes=modes, capacity=1,
                             options={**kw, **({"components": comps} if comps is not None else {})})
    if note is not None:
        comps = None
    cal = None
    d.cal_key, d.cal_art = None, None  # the calibration's cache key; its file's record when reused
    if opts.get("calibrate", True):
        full = {**kw, **({"components": comps} if comps is not None else {})}
        d.cal_key = calibration_key(d, model, full, tau)
        old = reused_calibration(d, d.cal_key)
        if old is not None:
            cal, d.cal_art = old
        else:
            d.sess.file(uncertainty.NAME).unlink(missing_ok=True)  # an earlier run's (rewritten by predict)
            cal = calibration(d, model, full, tau)
    else:
        d.sess.file(uncertainty.NAME).unlink(missing_ok=True)
    if cal is not None:
        kw.update({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in uncertainty.options_of(cal, tau).items()})
    meta = {"along": model.along, "horizons_s": list(tau), "max_modes": modes, "every_s": every,
            "status": list(STATUS_NAMES), "names": list(model.names), "calibration": uncertainty.meta_of(cal),
            "components": "regimes" if comps is not None else "clusters"}
    spec = {"tau": list(tau), "modes": modes, "every": every, "options": kw, "meta": meta}
    model_hash = d.sess.artifact_hashes("model")["model.npz"]
    spec["key"] = digest(model_hash, json.dumps(spec, sort_keys=True), *(comps if comps is not None else ()))
    return spec, comps, note, cal


def predict(d, opts: dict) -> None:
    """The stage (``opts``: the run's predict options): parts, manifest record, counts."""
    st = start(d, opts)
    if st is None:
        return
    calls = [(b, (pt.predict_batch, (d.dir, b, rows, st["spec"]["key"], k))) for b, rows, k in st["todo"]]
    finish(d, st, dict(zip([b for b, _ in calls], d.map("predict", [c for _, c in calls]))))


def start(d, opts: dict) -> dict | None:
    """The stage up to its tasks: the predictor's spec (written), its calibration, the parts'
    keys; ``todo``: ``[(batch, rows, key)]`` of the parts to compute (the others cached).
    None when there is no test track (the stage committed). Says nothing (:func:`finish`
    says the stage's warnings: the classify stage may be committed in between)."""
    t0, c0 = time.perf_counter(), time.process_time()
    d.task_cpu = 0.0  # the CPU seconds of the stage's tasks (in the workers)
    key = predict_key(d, opts)
    test_rows = d.rows[d.split == "test"]
    if len(test_rows) == 0:
        d.commit("predict", [], {"tracks": 0, "rows": 0, "skipped": "no test tracks"}, t0, key=key)
        return None
    model = d.sess.model()
    spec, comps, note, cal = _spec(d, model, opts)
    spec_art = pt.write_spec(d.sess.path, spec, comps)
    cal_arts = []
    if cal is not None:
        cal_arts.append(d.cal_art or atomic_write_json(d.sess.file(uncertainty.NAME), cal,
                                                       f"{uncertainty.SCHEMA}/{uncertainty.VERSION}").to_dict())
    hashes = part_hashes(d.sess)
    todo, keys, hits = [], [], {}
    idxs = list(chain.batches(len(test_rows), d.chunk))
    for b, idx in enumerate(idxs):
        rows = test_rows[idx]
        k = digest(spec["key"], rows, sources_of(hashes, rows))
        keys.append(k)
        hits[b] = None if d.force else tasks.cached_record(d.sess, "predict", "predictions", b, k)
        if hits[b] is None or "summary" not in hits[b]:
            hits[b] = None
            todo.append((b, rows, k))
    return {"t0": t0, "c0": c0, "key": key, "n": len(test_rows), "model": model, "spec": spec, "note": note, "cal": cal,
            "arts": [spec_art] + cal_arts, "idxs": idxs, "keys": keys, "hits": hits, "todo": todo}


def finish(d, st: dict, res: dict) -> None:
    """The stage from its parts' records ``res`` {batch: record} (:func:`start`'s ``todo``):
    its warnings, counts and manifest record."""
    t0, c0, spec, cal, note, hits = st["t0"], st["c0"], st["spec"], st["cal"], st["note"], st["hits"]
    if cal is not None:
        for w in uncertainty.warnings_of(cal):
            d.con.warn(f"predict: {w}")
    parts, tot = [], {"reached": 0, "rows": 0, "observations": 0, "status": np.zeros(len(STATUS_NAMES), dtype=np.int64),
                      "timing": {"classification": 0.0, "prediction": 0.0, "steps": 0}}
    errors = [r["error"] for r in res.values() if "error" in r]
    for b in range(len(st["idxs"])):
        r = hits[b] if hits[b] is not None else res[b]
        if "error" in r:
            continue
        s = r["summary"]
        parts.append({"index": b, "key": st["keys"][b], "artifacts": r["artifacts"], "summary": s})
        for f in ("reached", "rows", "observations"):
            tot[f] += int(s[f])
        tot["status"] += np.asarray(s["status"], dtype=np.int64)
        for f in tot["timing"]:
            tot["timing"][f] += s["timing"][f]
        d.task_cpu += float(s.get("cpu_s", 0.0)) if hits[b] is None else 0.0
    if errors:
        raise UsageError(errors[0])
    if not tot["reached"]:  # nothing is kept (as the single-process stage writes nothing)
        for q in parts:
            for a in q["artifacts"]:
                (d.sess.path / a["path"]).unlink(missing_ok=True)
        raise InputError(f"no track of the test tracks reaches the model region ({st['model'].along} grid of the model); "
                         "predict tracks of the same scene as the model (or run without predictions: --no-predictions)")
    s = predict_summary(st["n"], tot["reached"], tot["rows"], tot["observations"], spec["tau"], spec["modes"],
                        spec["every"], tot["status"], tot["timing"], spec["meta"]["components"], note)
    idxs = st["idxs"]
    counts = {**predict_counts(s), "partitions": len(idxs), "partitions_reused": len(idxs) - len(st["todo"])}
    counts["calibration"] = uncertainty.brief(cal) if cal is not None else "off (--no-calibration)"
    if note:
        d.con.warn(f"predict: {note}")
    arts = st["arts"] + [a for q in parts for a in q["artifacts"]]
    # CPU seconds: the client's and its tasks' (a single-process stage records its process's)
    extra = {"partitions": parts, "cpu_seconds": round(time.process_time() - c0 + d.task_cpu, 6),
             "task_cpu_seconds": round(d.task_cpu, 6), **st.get("extra", {})}
    if d.cal_key is not None:  # calibration.json's own key, and whether this run reused it
        extra.update(calibration_key=d.cal_key, calibration_reused=d.cal_art is not None)
    d.commit("predict", arts, counts, t0, extra, key=st["key"])

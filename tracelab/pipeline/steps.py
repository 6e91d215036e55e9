"""The session body of every stage of ``tracelab run``: read the previous artifacts from the
session, call the chain (:mod:`tracelab.pipeline.chain`), write the artifacts.

Each body is ``body(ctx) -> (artifacts, counts, extra)``: ``ctx`` a
:class:`tracelab.pipeline.run.RunContext` (session, parameters, console, inputs), ``extra``
the fields added to the stage's manifest record (digests of what the next stages read) or
None. :data:`BODIES` maps stage names to bodies.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import numpy as np

from tracelab.data.detections import Detections
from tracelab.errors import InputError, UsageError
from tracelab.ingest.tableio import detections_to_arrow
from tracelab.method import align, metrics, stages
from tracelab.method.model import MODEL_VERSION
from tracelab.method.predict import STATUS_NAMES
from tracelab.pipeline import chain, uncertainty
from tracelab.pipeline.inputs import InputStream, concat_tracks, holdout_mask, track_keys
from tracelab.pipeline.params import NO_REFERENCE_TEMPLATES, RUN_DEFAULTS, digest, gate_templates
from tracelab.pipeline.predictions import predict_counts, predict_into, resolve_horizons, session_options
from tracelab.pipeline.report import cluster_map, cluster_warnings, dropped_warnings, evaluate_session, split_warnings
from tracelab.session.directory import keep_written, write_kept
from tracelab.session.files import atomic_write_bytes, atomic_write_json
from tracelab.session.tables import (
    TableWriter,
    classifications_meta,
    classifications_schema,
    classifications_to_table,
    clusters_to_table,
    final_to_table,
    labels_to_table,
    tracks_to_table,
    trajectories_to_table,
    write_table,
)
from tracelab.session.templates import TEMPLATES_FILE, write_templates

__all__ = ["BODIES", "Classified", "classify_into", "classify_predict", "ingest_warnings", "write_model"]

_DETECTIONS = {"train": "detections.parquet", "test": "test_detections.parquet"}
#: detections the ingest stage holds for the preprocess stage (which reads them whole), not to
#: read them back; more (a large log): none held, ingest's memory stays one chunk
KEEP_DETECTIONS = 5_000_000


def ingest(ctx):
    """Stream every input chunk by chunk into detections.parquet (test inputs into
    test_detections.parquet): one chunk in memory at a time, whatever the log size."""
    schema = detections_to_arrow(Detections.empty()).schema
    roles = [r for r in ("train", "test") if any(i.role == r for i in ctx.inputs)]
    totals = {r: [0, 0] for r in roles}  # detections, tracks
    labelled: dict[tuple[str, str], str] = {}
    train_labelled: set[tuple[str, str]] = set()
    summaries = []
    with contextlib.ExitStack() as stack:
        # the detections written are also held (up to KEEP_DETECTIONS rows) for the preprocess stage
        writers = {r: stack.enter_context(TableWriter(ctx.sess.file(_DETECTIONS[r]), "detections", schema, keep=KEEP_DETECTIONS))
                   for r in roles}
        with ctx.con.progress("ingest", total=len(ctx.inputs)) as adv:
            for inp in ctx.inputs:
                stream = InputStream(inp, ctx.ingest_options)
                keys: set[tuple[str, str]] = set()
                n = 0
                for det in stream:
                    writers[inp.role].write(detections_to_arrow(det))
                    n += len(det)
                    keys.update(track_keys(det))
                if stream.labels:
                    for s_, i_ in keys:
                        m = stream.labels.get(i_)
                        if m is not None:
                            labelled[(s_, i_)] = str(m)
                            if inp.role == "train":
                                train_labelled.add((s_, i_))
                totals[inp.role][0] += n
                totals[inp.role][1] += len(keys)
                summaries.append({"input": inp.to_dict(), "summary": stream.summary, "tracks": len(keys), "detections": n,
                                  "sources": sorted({s_ for s_, _ in keys})})
                adv(1)
    arts = [writers[r].artifact for r in roles]
    for r in roles:
        if (kept := writers[r].kept()) is not None:
            keep_written(ctx.sess, writers[r].artifact, kept, "detections")
    counts = {"inputs": len(ctx.inputs), "detections": totals["train"][0], "tracks_in": totals["train"][1]}
    if "test" in totals:
        counts.update(test_detections=totals["test"][0], test_tracks_in=totals["test"][1])
    if labelled:
        ks = sorted(labelled)
        arts.append(write_table(ctx.sess.file("labels.parquet"),
                                labels_to_table([k[0] for k in ks], [k[1] for k in ks], [labelled[k] for k in ks]), "labels"))
        counts["labelled_tracks"] = len(ks)
    arts.append(atomic_write_json(ctx.sess.file("ingest.json"), {"schema": "ingest/1", "inputs": summaries}))
    # what clustering reads of the labels: the training tracks' (test logs do not retrain)
    tl = sorted(train_labelled)
    extra = {"train_labels_digest": digest("\x1e".join(f"{a}\x1f{b}\x1f{labelled[(a, b)]}" for a, b in tl))}
    if counts["detections"] == 0:
        raise InputError("the training logs hold no detections" + why_empty([q for q in summaries if q["input"].get("role") != "test"]))
    return arts, counts, extra


def why_empty(summaries: list) -> str:
    """What the importers skipped and dropped of inputs that gave no detection, for the
    error: ``" (messages skipped: no_adapter 12; detections dropped: ...)"`` ("" if nothing)."""
    parts = []
    for key, what in _COUNTED:
        tot = counted(summaries, key)
        if tot:
            parts.append(f"{what}: " + ", ".join(f"{r} {n}" for r, (n, _) in sorted(tot.items(), key=lambda kv: -kv[1][0])[:4]))
    return f" ({'; '.join(parts)})" if parts else ""


def counted(items: list, key: str) -> dict[str, list[int]]:
    """``{reason: [count, inputs]}`` of an importer count (``key``: ``skipped`` or
    ``rows_dropped``) over the ingest records ``items`` (each ``{"summary": ...}``)."""
    tot: dict[str, list[int]] = {}
    for it in items:
        for reason, n in ((it.get("summary") or {}).get(key) or {}).items():
            if isinstance(n, (int, float)) and n:
                t = tot.setdefault(str(reason), [0, 0])
                t[0] += int(n)
                t[1] += 1
    return tot


_COUNTED = (("skipped", "messages skipped"), ("rows_dropped", "detections dropped"))
_SCALARS = (("non_monotonic_times", "times going backwards within a track"),
            ("duplicate_ids_across_sources", "track ids occurring in more than one source"),
            ("duplicate_rows", "rows repeated exactly (kept)"))
MAX_WARNINGS = 10


def ingest_warnings(ingest_json: dict) -> list[str]:
    """The importers' warnings of ``ingest.json``, one line per kind over every input, with
    counts: messages skipped and detections dropped by reason, times going backwards,
    duplicated ids and rows, then each distinct warning of the importers (those naming no
    count, at most ``MAX_WARNINGS``) with the number of inputs it came from."""
    items = ingest_json.get("inputs") or []
    n_inputs = len(items)
    out = []

    def of(k: int) -> str:
        return f" in {k} of {n_inputs} inputs" if n_inputs > 1 else ""

    for key, what in _COUNTED:
        out += [f"{n} {what} ({reason}){of(k)}" for reason, (n, k) in sorted(counted(items, key).items())]
    for key, what in _SCALARS:
        vals = [int(n) for it in items if isinstance(n := (it.get("summary") or {}).get(key), (int, float)) and n]
        if vals:
            out.append(f"{sum(vals)} {what}{of(len(vals))}")
    locs = sorted({str(q["location"]) for it in items for q in ((it.get("summary") or {}).get("inputs") or []) if q.get("location")})
    if len(locs) > 1:  # e.g. inD's recordings of four junctions: one model would mix them
        out.append(f"the inputs come from {len(locs)} locations (locationId {', '.join(locs)} of their recording meta): "
                   "one model of one junction needs one run per location")
    seen: dict[str, int] = {}
    for it in items:
        for w in (it.get("summary") or {}).get("warnings") or []:
            seen[str(w)] = seen.get(str(w), 0) + 1
    for w, k in list(seen.items())[:MAX_WARNINGS]:
        out.append(w + (f" ({k} inputs)" if k > 1 else ""))
    if len(seen) > MAX_WARNINGS:
        out.append(f"... and {len(seen) - MAX_WARNINGS} more warnings of the importers (see ingest.json)")
    return out


def preprocess(ctx):
    sess, p = ctx.sess, ctx.p
    det = sess.detections()
    tracks, rep = stages.preprocess(det, p)
    del det
    reports = {"train": rep.to_dict()}
    if sess.has("test_detections.parquet") and "test_detections.parquet" in sess.artifact_hashes("ingest"):
        tdet = sess.detections("test_detections.parquet")
        ttracks, trep = stages.preprocess(tdet, p)
        del tdet
        reports["test"] = trep.to_dict()
        split = np.concatenate([np.full(len(tracks), "train", dtype=object), np.full(len(ttracks), "test", dtype=object)])
        tracks = concat_tracks([tracks, ttracks])
    else:
        split = np.where(holdout_mask(tracks.source, tracks.track_id, ctx.holdout), "test", "train").astype(object)
    n_train = int(np.sum(split == "train"))
    if n_train < 2:
        held = int(np.sum(split == "test"))
        hint = f"; {held} held out for testing (--holdout 0 keeps every track for training)" if held and ctx.holdout > 0 else ""
        drops = ", ".join(f"{k.removeprefix('dropped_')} {v}" for k, v in sorted(rep.counts.items()) if k.startswith("dropped") and v)
        raise UsageError(f"only {n_train} usable training tracks after preprocessing; need at least 2 "
                         f"({'dropped: ' + drops if drops else 'nothing dropped'}){hint}")
    arts = [write_kept(sess, "tracks.parquet", tracks_to_table(tracks, split), "tracks")]  # kept for the next stages
    arts.append(atomic_write_json(sess.file("preprocess.json"), {"schema": "preprocess/1", "holdout": ctx.holdout, "reports": reports}))
    counts = {"kept": len(tracks), "train": n_train, "test": int(np.sum(split == "test"))}
    for w in split_warnings(n_train, counts["test"], ctx.holdout, "test" in reports):
        ctx.con.warn(w)
    for role, r in reports.items():
        for k, v in r["counts"].items():
            counts[f"{role}_{k}" if role == "test" else k] = v
    return arts, counts, None


def _alignment_counts(ctx, traj, counts: dict) -> None:
    """What the alignment reports of a reconstruction (arc: the gate, counts and dropped
    tracks), warned and kept in the manifest."""
    al = align.get(traj.grid)
    counts.update(al.reconstruct_counts(traj))
    dropped = al.dropped(traj)
    for w in dropped_warnings(dropped):
        ctx.con.warn(w)
    if dropped:
        counts["dropped_tracks"] = [{"source": a, "track_id": b, "reason": c} for a, b, c in dropped]


def reconstruct(ctx):
    tracks, split = ctx.sess.tracks()
    n = len(tracks)
    p, reference, referenced = gate_templates(ctx.p)
    # one gate, grid length and set of alignment templates for every batch, chosen from the
    # training tracks only (or an earlier session's, --gate)
    p, templates = chain.freeze(p, tracks.subset(np.flatnonzero(split == "train")), reference)
    if referenced and templates is None:
        ctx.con.warn(NO_REFERENCE_TEMPLATES)
    with ctx.con.progress("reconstruct", total=n) as adv:
        traj = chain.reconstruct(tracks, p, templates=templates, chunk=int(RUN_DEFAULTS["chunk"]), advance=adv)
    # a reconstruction may leave tracks out (e.g. arc length: never reaching the gate)
    of = dict(zip(zip(tracks.source.tolist(), tracks.track_id.tolist()), split.tolist()))
    tsplit = np.array([of[k] for k in zip(traj.source.tolist(), traj.track_id.tolist())], dtype=object)
    counts = {"tracks": len(traj), "grid_points": int(traj.grid.n), "along": traj.grid.along}
    if len(traj) != n:
        counts["not_reconstructed"] = n - len(traj)
    _alignment_counts(ctx, traj, counts)
    del tracks
    if not np.any(tsplit == "train"):
        raise UsageError("no training track could be reconstructed")
    tbl, meta = trajectories_to_table(traj, tsplit)
    art = write_kept(ctx.sess, "trajectories.parquet", tbl, "trajectories", meta)  # kept for the next stages
    arts = [art]
    if templates is not None:  # for a later run frozen to this one (--gate SESSION)
        arts.append(write_templates(ctx.sess.file(TEMPLATES_FILE), templates))
    # what clustering and modelling read: the training trajectories only, so that other
    # test logs (or another holdout draw of the same training tracks) do not retrain
    tr = np.flatnonzero(tsplit == "train")
    extra = {"train_digest": digest(traj.grid.values, traj.values[tr], traj.var[tr], traj.valid[tr], traj.theta[tr],
                                    traj.sigma2[tr], traj.loglik[tr], traj.source[tr], traj.track_id[tr],
                                    json.dumps(meta, sort_keys=True, default=str))}
    return arts, counts, extra


def cluster(ctx):
    traj, _ = ctx.trajectories("train")
    res = stages.cluster_tracks(traj, ctx.p)
    labels = ctx.sess.labels()
    movement = None
    if labels:
        movement = np.array([labels.get((s, i), "") for s, i in zip(traj.source.tolist(), traj.track_id.tolist())], dtype=object)
    tbl, meta = clusters_to_table(traj.source, traj.track_id, res, movement)
    art = write_table(ctx.sess.file("clusters.parquet"), tbl, "clusters", meta)
    sizes = np.bincount(res.labels, minlength=res.k).tolist()
    for w in cluster_warnings(sizes):
        ctx.con.warn(w)
    return [art], {"k": int(res.k), "sizes": sizes}, None


def write_model(model, path):
    """Save a TrafficModel atomically (the session's writer); returns its Artifact."""
    return atomic_write_bytes(path, model.to_npz_bytes(), f"model/{MODEL_VERSION}")


def model(ctx):
    traj, _ = ctx.trajectories("train")
    res, _ = ctx.sess.clusters()
    tracks = None
    if align.get(traj.grid).model_needs_tracks:
        # the training tracks: the model's covariance includes the online reconstruction
        # error measured on them (stages.build_model; the arc model does not read them)
        tracks, _ = ctx.sess.tracks("train")
    m = chain.build_model(traj, res.labels, ctx.p, tracks=tracks)
    art = write_model(m, ctx.sess.file("model.npz"))
    return [art], {"k": int(m.k), "thresholds": int(m.thr_pairs.shape[0])}, None


class Classified:
    """The classify stage's tables, batch by batch: ``add(idx, sub, replay)`` of every batch of
    ``tracks`` (in any order), then ``close()`` -> ``(artifacts, final decisions, frames,
    final table)`` (:func:`classify_into`), or ``abort()``."""

    def __init__(self, out_dir, model, tracks, truth=None, cmap=None):
        self.out_dir, self.model, self.tracks, self.truth, self.cmap = Path(out_dir), model, tracks, truth, cmap
        n = len(tracks)
        self.final = -np.ones(n, dtype=np.int64)
        self.frames = 0
        self.ctime = np.full(n, np.inf) if truth is not None else None
        schema = classifications_schema(model.k, int(model.thr_pairs.shape[0]))
        self.w = TableWriter(self.out_dir / "classifications.parquet", "classifications", schema, classifications_meta(model))

    def add(self, idx, sub, rp) -> None:
        self.w.write(classifications_to_table(rp, sub))
        self.final[idx] = rp.final_decisions(len(sub))
        self.frames += int(rp.track.size)
        if self.truth is not None:
            self.ctime[idx] = metrics.classification_times(rp, self.truth[idx], self.cmap)

    def close(self):
        art = self.w.close()
        predicted = metrics.map_decisions(self.final, self.cmap) if self.truth is not None else None
        ftbl = final_to_table(self.tracks, self.final, self.model.names, self.truth, predicted, self.ctime)
        return [art, write_table(self.out_dir / "final.parquet", ftbl, "final")], self.final, self.frames, ftbl

    def abort(self) -> None:
        self.w.abort()


def classify_into(out_dir, model, tracks, p, truth=None, cmap=None, advance=None):
    """Replay ``tracks`` through ``model`` into ``out_dir/classifications.parquet`` (per
    frame, batch by batch) and ``out_dir/final.parquet`` (per track; with ``truth``, the
    movements, the decisions mapped by ``cmap`` and the classification times). Returns
    ``(artifacts, final decisions, frames, final table)``."""
    out = Classified(out_dir, model, tracks, truth, cmap)
    try:
        for idx, sub, rp in chain.classify_batches(model, tracks, p, int(RUN_DEFAULTS["chunk"]), advance):
            out.add(idx, sub, rp)
    except BaseException:
        out.abort()
        raise
    return out.close()


def _test_inputs(sess):
    """The classify stage's inputs: the model, the test tracks, their true movements and the
    cluster map (None, None without labels)."""
    model = sess.model()
    tracks, _ = sess.tracks("test")
    labels = sess.labels()
    truth = cmap = None
    if labels:
        truth = np.array([labels.get((s, i), "") for s, i in zip(tracks.source.tolist(), tracks.track_id.tolist())], dtype=object)
        cmap = cluster_map(sess)
    return model, tracks, truth, cmap


def classify(ctx):
    sess = ctx.sess
    model, tracks, truth, cmap = _test_inputs(sess)
    with ctx.con.progress("classify", total=len(tracks)) as adv:
        arts, _, frames, _ = classify_into(sess.path, model, tracks, ctx.p, truth, cmap, adv)
    return arts, {"tracks": len(tracks), "frames": frames}, None


def evaluate(ctx):
    rep = evaluate_session(ctx.sess)
    art = atomic_write_json(ctx.sess.file("report.json"), rep)
    counts = {k: rep[k] for k in ("accuracy", "purity") if rep.get(k) is not None}
    return [art], counts, None


def predict(ctx, model=None, tracks=None, classified=None):
    """The trajectory predictions of the test tracks (``predictions.parquet``, schema
    ``predictions/1``): every track replayed through the predictor, at every frame the
    classifier saw (or every ``ctx.predict["every"]`` seconds), at the model's default
    horizons (or ``ctx.predict["horizons"]``). ``model``, ``tracks``: the session's, when
    read already; ``classified``: the classify stage's tables from the same replay
    (:func:`classify_predict`)."""
    sess, opts = ctx.sess, ctx.predict
    model = sess.model() if model is None else model
    tracks = sess.tracks("test")[0] if tracks is None else tracks
    tau = resolve_horizons(model, opts.get("horizons"))
    loaded = []  # the training inputs, read once for both

    def train():
        if not loaded:
            loaded.append(uncertainty.train_inputs(sess, ctx.trajectories("train")[0]))
        return loaded[0]

    kw, _ = session_options(sess, model, train=train)
    kw["rule"] = ctx.p.rule
    arts, cal = [], None
    if opts.get("calibrate", True) and len(tracks):
        cal = uncertainty.session_calibration(sess, model, ctx.p, kw, tau, seed=ctx.p.seed, train=train())
        arts.append(atomic_write_json(sess.file(uncertainty.NAME), cal, f"{uncertainty.SCHEMA}/{uncertainty.VERSION}"))
        kw.update(uncertainty.options_of(cal, tau))
        for w in uncertainty.warnings_of(cal):
            ctx.con.warn(f"predict: {w}")
    else:
        sess.file(uncertainty.NAME).unlink(missing_ok=True)  # an earlier run's: not this one's
    meta = {"along": model.along, "horizons_s": list(tau), "max_modes": int(opts["modes"]), "every_s": float(opts["every"]),
            "status": list(STATUS_NAMES), "names": list(model.names),
            "calibration": uncertainty.meta_of(cal)}
    if len(tracks) == 0:
        return [], {"tracks": 0, "rows": 0, "skipped": "no test tracks"}, None
    try:
        with ctx.con.progress("predict", total=len(tracks)) as adv:
            art, s = predict_into(sess.file("predictions.parquet"), model, tracks, tau, modes=int(opts["modes"]),
                                  every=float(opts["every"]), options=kw, meta=meta, chunk=int(RUN_DEFAULTS["chunk"]),
                                  advance=adv, where="the test tracks", classified=classified)
    except InputError as e:
        raise InputError(f"{e} (or run without predictions: --no-predictions)") from None
    arts.insert(0, art)  # the predictions first, then their calibration
    counts = predict_counts(s)
    counts["calibration"] = uncertainty.brief(cal) if cal is not None else "off (--no-calibration)"
    if s["note"]:
        ctx.con.warn(f"predict: {s['note']}")
    return arts, counts, None


def classify_predict(ctx):
    """The classify and predict stages in one replay of the test tracks: the predictor steps
    its own online classifier (the same classifier, the same batches), whose every step is
    recorded (:class:`tracelab.method.align.online.Recorder`) into the classify stage's
    tables; the same artifacts as the two stages one after the other, one classifier run
    instead of two. Returns ``(classify (artifacts, counts, seconds, CPU seconds), predict
    (artifacts, counts, extra))``, or None when the replays differ (no test tracks, or
    observations past the classifier's horizon, which the predictor sees): then the stages
    run one after the other."""
    sess = ctx.sess
    model, tracks, truth, cmap = _test_inputs(sess)
    horizon = align.get(model).replay_horizon(model)
    if len(tracks) == 0 or (horizon is not None and float(np.max(tracks.t)) > horizon + 1e-9):
        return None
    out = Classified(sess.path, model, tracks, truth, cmap)
    cost = [0.0, 0.0]  # the classify stage's share: its classifier's steps and its tables
    final_times = align.get(model).final_times

    def classified(idx, sub, rec):
        t0, c0 = time.perf_counter(), time.process_time()
        if rec.frames != sub.t.size:  # the predictor did not step its classifier frame by frame: the stages alone
            raise RuntimeError(f"the predictor's classifier saw {rec.frames} of {sub.t.size} observations")
        out.add(idx, sub, rec.replay(final_times(model, sub)))
        cost[0] += rec.seconds + time.perf_counter() - t0
        cost[1] += rec.cpu_seconds + time.process_time() - c0

    try:
        pred = predict(ctx, model, tracks, classified)
    except BaseException:
        out.abort()
        raise
    t0, c0 = time.perf_counter(), time.process_time()
    arts, _, frames, _ = out.close()
    cost[0] += time.perf_counter() - t0
    cost[1] += time.process_time() - c0
    return (arts, {"tracks": len(tracks), "frames": frames}, cost[0], cost[1]), pred


BODIES = {"ingest": ingest, "preprocess": preprocess, "reconstruct": reconstruct, "cluster": cluster, "model": model,
          "classify": classify, "predict": predict, "evaluate": evaluate}
#: stages that draw their own progress bars
OWN_PROGRESS = ("ingest", "reconstruct", "classify", "predict")

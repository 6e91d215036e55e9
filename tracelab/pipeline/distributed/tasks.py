"""The tasks of a distributed run, executed on the Dask workers (plain functions of
picklable arguments). Each reads its inputs from the session directory, writes its part
files there atomically (:class:`tracelab.session.files.AtomicFile`, hashed) and returns a
small summary; a user error (a corrupt input, ...) is returned as ``{"error": message}``
so that the client reports it and the other partitions go on.

Layout inside the session (one Parquet file per partition, together one dataset)::

    detections/part-IIIII.parquet      the detections of input I
    tracks/part-IIIII.parquet          its preprocessed tracks (with the train/test split)
    trajectories/part-BBBBB.parquet    the reconstruction of batch B of the global track order
    classifications/part-BBBBB.parquet the per-frame classification of test batch B
    predictions/part-BBBBB.parquet     the trajectory predictions of test batch B (:mod:`.predicttasks`)
    partitions/tracks-IIIII.json       input I's importer summary, preprocessing report, labels
    partitions/*.done.json             a finished partition's cache key and file hashes
    partitions/alignment-templates.npy arc: the frozen alignment templates every batch reads
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from tracelab.data.detections import Detections
from tracelab.data.params import Params
from tracelab.errors import TracelabError
from tracelab.ingest import LIMITS
from tracelab.ingest.partition import RangeError, TimeRange, owned, write_window
from tracelab.ingest.tableio import arrow_to_detections, detections_to_arrow, find_labels
from tracelab.method import align, metrics, modelstats, stages
from tracelab.method.cluster import endpoint_features
from tracelab.method.model import load_model
from tracelab.method.predict.gaussian import regime_labels
from tracelab.pipeline.inputs import InputStream, concat_tracks, holdout_mask, track_keys
from tracelab.session.files import Artifact, atomic_write_json, read_verified
from tracelab.session.tables import (
    TableWriter,
    classifications_meta,
    classifications_schema,
    classifications_to_table,
    final_to_table,
    read_table,
    table_meta,
    tracks_from_table,
    tracks_to_table,
    trajectories_from_table,
    trajectories_to_table,
    write_table,
)
from tracelab.session.templates import read_templates, write_templates

__all__ = ["part_name", "side_name", "done_name", "cached_record", "write_part", "write_done", "user_errors", "gather_tracks",
           "prepare_partition", "partition_summary", "freeze_gate", "save_templates", "load_templates", "take_tracks", "reconstruct_batch", "batch_summary",
           "train_grid_values", "block_moments", "var_bracket", "online_error", "classify_batch", "classify_tracks", "classified",
           "KILL_ONCE_ENV"]

#: crash test: a worker whose environment names a marker file that does not exist yet
#: creates it and kills its own process in its first reconstruction task
KILL_ONCE_ENV = "TRACELAB_TEST_KILL_WORKER_ONCE"


def part_name(folder: str, i: int, suffix: str = ".parquet") -> str:
    return f"{folder}/part-{i:05d}{suffix}"


def side_name(folder: str, i: int, suffix: str) -> str:
    """A partition's JSON sidecar, outside the dataset folders (which hold Parquet only)."""
    return f"partitions/{folder}-{i:05d}{suffix}"


def write_part(sess_dir: Path, name: str, fn) -> dict:
    path = sess_dir / name
    path.parent.mkdir(parents=True, exist_ok=True)
    art = fn(path)
    return dataclasses.replace(art, name=name).to_dict()


def user_errors(fn):
    """Run ``fn``; a user error becomes ``{"error": message}``."""
    try:
        return fn()
    except TracelabError as e:
        return {"error": str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}


# ----------------------------------------------------------------------------- ingest + preprocess
def done_name(folder: str, i: int) -> str:
    """The record a task writes last, beside its part files: its cache key and their
    hashes, so that a client killed before its manifest commit resumes from the finished
    partitions."""
    return side_name(folder, i, ".done.json")


def write_done(sess_dir: Path, folder: str, i: int, key: str, arts: list[dict], summary: dict | None = None) -> None:
    """The done record of partition ``i`` (``summary``: what the client reduces, kept with it)."""
    atomic_write_json(sess_dir / done_name(folder, i), {"key": key, "artifacts": arts,
                                                        **({"summary": summary} if summary is not None else {})})


def cached_record(sess, stage: str, folder: str, i: int, key: str) -> dict | None:
    """The record of partition ``i`` of ``stage`` (its parts in ``folder``) if it was finished
    with ``key`` and its files are intact: from the manifest, else from the partition's done
    record (with its ``summary`` where the stage keeps one)."""
    recs = [q for q in (sess.stage(stage) or {}).get("partitions", []) if q.get("index") == i]
    try:
        recs.append(json.loads((sess.path / done_name(folder, i)).read_text()))
    except (OSError, ValueError):
        pass
    for rec in recs:
        if rec.get("key") == key and rec.get("artifacts") and all(
                read_verified(sess.path / a["path"], a["blake2b"]) is not None for a in rec["artifacts"]):
            return rec
    return None


def prepare_partition(sess_dir, i: int, inp, options: dict, pdict: dict, holdout: float, key: str = "",
                      rng: TimeRange | None = None) -> dict:
    """Ingest input ``inp`` (streamed into its detections part; with ``rng``, only the tracks
    of that time range of it: :mod:`tracelab.ingest.partition`), preprocess it, write its
    tracks part and summary; return :func:`partition_summary` (or the error)."""
    return user_errors(lambda: _prepare(Path(sess_dir), i, inp, options, pdict, holdout, key, rng))


def _range_chunks(sess_dir: Path, i: int, inp, options: dict, rng: TimeRange):
    """``(detections chunks, stream)`` of time range ``rng`` of ``inp``: its window copied into
    a scratch MCAP file of the same name, read by the importer, the range's own tracks kept."""
    scratch = sess_dir / "partitions" / f"window-{i:05d}"
    scratch.mkdir(parents=True, exist_ok=True)
    sub = scratch / inp.path.name
    try:
        write_window(inp.path, sub, rng, int(options.get("max_chunk_bytes") or LIMITS["max_chunk_bytes"]))
        stream = InputStream(dataclasses.replace(inp, path=sub), options)
        det = Detections.concat(list(stream))
    finally:
        sub.unlink(missing_ok=True)
        scratch.rmdir()
    if stream.summary.get("associated"):
        raise RangeError(f"{inp.path.name}: its detections carry no track ids (associated frame to frame); "
                         "time ranges need ids: run without them")
    if len(det):
        key = np.char.add(np.char.add(det.source.astype(str), "\x1f"), det.track_id.astype(str))
        det = det.take(np.flatnonzero(owned(np.asarray(det.t, dtype=np.float64), key, rng, inp.path.name)))
    stream.summary["inputs"] = [dict(x, path=str(inp.path)) for x in stream.summary.get("inputs", [])]
    stream.summary["time_range"] = rng.to_dict()
    stream.labels = find_labels(inp.path)
    return [det], stream


def _prepare(sess_dir: Path, i: int, inp, options: dict, pdict: dict, holdout: float, key: str,
             rng: TimeRange | None = None) -> dict:
    p = Params.from_dict(pdict)
    schema = detections_to_arrow(Detections.empty()).schema
    if rng is None:
        stream = InputStream(inp, options)
        chunks = stream
    else:
        chunks, stream = _range_chunks(sess_dir, i, inp, options, rng)
    keys: set = set()
    n = 0
    name = part_name("detections", i)
    (sess_dir / "detections").mkdir(parents=True, exist_ok=True)
    with TableWriter(sess_dir / name, "detections", schema) as w:
        for det in chunks:
            w.write(detections_to_arrow(det))
            n += len(det)
            keys.update(track_keys(det))
    det_art = dataclasses.replace(w.artifact, name=name).to_dict()
    tbl, _ = read_table(str(sess_dir / name), "detections")
    det = arrow_to_detections(tbl, where=str(sess_dir / name))
    del tbl
    tracks, rep = stages.preprocess(det, p)
    del det
    if inp.role == "test":
        split = np.full(len(tracks), "test", dtype=object)
    else:
        split = np.where(holdout_mask(tracks.source, tracks.track_id, holdout), "test", "train").astype(object)
    tr_art = write_part(sess_dir, part_name("tracks", i), lambda pth: write_table(pth, tracks_to_table(tracks, split), "tracks"))
    labels = []
    if stream.labels:
        labels = sorted([s_, i_, str(m)] for s_, i_ in keys if (m := stream.labels.get(i_)) is not None)
    side = {"schema": "partition/1", "index": i, "input": inp.to_dict(), "summary": stream.summary, "tracks": len(keys),
            "detections": n, "sources": sorted({s_ for s_, _ in keys}), "report": rep.to_dict(), "labels": labels}
    js_art = write_part(sess_dir, side_name("tracks", i, ".json"), lambda pth: atomic_write_json(pth, side))
    out = partition_summary(sess_dir, i)
    out["artifacts"] = [det_art, tr_art, js_art]
    write_done(sess_dir, "tracks", i, key, out["artifacts"])
    return out


def _interned(a: np.ndarray) -> np.ndarray:
    """An object array of strings whose equal values are one object (pickled once: a source
    or split name repeated on every track costs a pointer a track, not a string)."""
    if a.size == 0:
        return a.astype(object)
    u, inv = np.unique(a.astype(str), return_inverse=True)
    return np.asarray(u.astype(object), dtype=object)[inv]


def _track_keys_of(sess_dir: Path, i: int):
    """Per track of partition ``i`` (in its order): source, track id, split."""
    tbl = pq.read_table(sess_dir / part_name("tracks", i), columns=["source", "track_id", "split"])
    src = np.asarray(tbl.column("source").to_pylist(), dtype=object)
    tid = np.asarray(tbl.column("track_id").to_pylist(), dtype=object)
    first = np.ones(src.shape[0], dtype=bool)
    first[1:] = (src[1:] != src[:-1]) | (tid[1:] != tid[:-1])
    split = np.asarray(tbl.column("split").to_pylist(), dtype=object)
    return src[first], tid[first], split[first]


def partition_summary(sess_dir, i: int) -> dict:
    """What the client needs of a prepared partition: its summary sidecar (its labels as
    arrays) and per track its key, split and labelled movement ("" when none), read from its
    part files; repeated strings shared (:func:`_interned`), so a track costs the client
    about its track id."""
    sess_dir = Path(sess_dir)
    side = json.loads((sess_dir / side_name("tracks", i, ".json")).read_text())
    src, tid, split = _track_keys_of(sess_dir, i)
    src, split = _interned(src), _interned(split)
    lab = side.pop("labels")
    of = {(a, b): m for a, b, m in lab}
    movement = _interned(np.array([of.get(k, "") for k in zip(src.tolist(), tid.tolist())], dtype=object))
    # the labelled tracks (preprocessing may have dropped some): the same string objects as
    # the tracks' where they are kept
    same = {k: j for j, k in enumerate(zip(src.tolist(), tid.tolist()))}
    lab_src = _interned(np.array([a for a, _, _ in lab], dtype=object))
    lab_tid = np.array([tid[same[(a, b)]] if (a, b) in same else b for a, b, _ in lab], dtype=object)
    lab_mov = _interned(np.array([m for _, _, m in lab], dtype=object))
    return {"index": i, "side": side, "source": src, "track_id": tid, "split": split, "movement": movement,
            "labels": (lab_src, lab_tid, lab_mov)}


def gather_tracks(sess_dir: Path, rows: np.ndarray, parts: list[int]):
    """The tracks at ``rows`` ((partition, local index) pairs, in that order); one partition
    in memory at a time besides the tracks taken from those before it."""
    pieces, splits = [], []
    for q in parts:
        tbl, _ = read_table(str(sess_dir / part_name("tracks", q)), "tracks")
        tr, sp = tracks_from_table(tbl)
        del tbl
        sel = rows[rows[:, 0] == q, 1]
        pieces.append(tr.subset(sel))
        splits.append(sp[sel])
        del tr, sp
    tracks = concat_tracks(pieces)
    split = np.concatenate(splits)
    # back to the order of ``rows``
    order = np.concatenate([np.flatnonzero(rows[:, 0] == q) for q in parts])
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    return tracks.subset(inv), split[inv]


def take_tracks(sess_dir, rows: np.ndarray) -> dict:
    """The tracks at ``rows`` (of a few partitions), to be gathered: the arc gate's sample is
    collected by several of these in parallel, not by one task reading every partition."""
    return user_errors(lambda: {"tracks": gather_tracks(Path(sess_dir), rows, sorted(set(rows[:, 0].tolist())))[0]})


# ----------------------------------------------------------------------------- gate
TEMPLATES = "partitions/alignment-templates.npy"  #: the frozen alignment templates (arc)


def freeze_gate(sess_dir, tracks, pdict: dict) -> dict:
    """The frozen parameters (arc: the gate chosen from the sampled training ``tracks``) and,
    where the alignment freezes templates with them (:meth:`Alignment.frozen`), their
    artifact ``TEMPLATES``, which every batch's :func:`reconstruct_batch` reads."""
    def go():
        p = Params.from_dict(pdict)
        pf, templates = align.get(p).frozen(tracks, p)
        out = {"pdict": pf.to_dict(), "templates": None}
        if templates is not None:
            out["templates"] = save_templates(Path(sess_dir), templates)
        return out
    return user_errors(go)


def save_templates(sess_dir, templates: np.ndarray) -> dict:
    """Write the run's alignment templates as the session's artifact ``TEMPLATES``; its record."""
    return write_part(Path(sess_dir), TEMPLATES, lambda pth: write_templates(pth, templates))


def load_templates(sess_dir: Path, art: dict | None) -> np.ndarray | None:
    """The templates of :func:`freeze_gate` (``art`` its artifact; None: none), verified."""
    if art is None:
        return None
    a = Artifact.from_dict(art)
    out = read_templates(sess_dir / a.name, a.blake2b)
    if out is None:
        raise TracelabError(f"{sess_dir / a.name} is missing or changed; rerun with --force")
    return out


# ----------------------------------------------------------------------------- reconstruction
def _maybe_die(b: int) -> None:
    marker = os.environ.get(KILL_ONCE_ENV)
    if marker and b == 0:
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return
        os.close(fd)
        os._exit(1)


def reconstruct_batch(sess_dir, b: int, rows: np.ndarray, pdict_frozen: dict, key: str = "",
                      templates: dict | None = None) -> dict:
    """Reconstruct the tracks at ``rows`` (one batch of the global order) with the frozen
    parameters (and the frozen alignment templates, artifact ``templates``), write
    ``trajectories/part-B``; return :func:`batch_summary`."""
    def go():
        _maybe_die(b)
        sd = Path(sess_dir)
        p = Params.from_dict(pdict_frozen)
        tmpl = load_templates(sd, templates)
        parts = sorted(set(rows[:, 0].tolist()))
        tracks, split = gather_tracks(sd, rows, parts)
        # the per-run extras (arc: the online error, a replay of 300 tracks) only in batch 0,
        # the one whose extras the client keeps (:class:`.gathered.Batches`), as the
        # single-process run computes them in its first batch only
        traj = stages.reconstruct(tracks, p, model_extras=b == 0, templates=tmpl)
        pos = _positions(traj, tracks.source, tracks.track_id)
        tsplit = split[pos]
        tbl, meta = trajectories_to_table(traj, tsplit)
        art = write_part(sd, part_name("trajectories", b), lambda pth: write_table(pth, tbl, "trajectories", meta))
        out = _summary(traj, tsplit, pos)
        out["artifacts"] = [art]
        write_done(sd, "trajectories", b, key, out["artifacts"])
        return out
    return user_errors(go)


def _read_traj(sess_dir: Path, b: int):
    tbl, meta = read_table(str(sess_dir / part_name("trajectories", b)), "trajectories")
    return trajectories_from_table(tbl, meta)


def train_grid_values(sess_dir, b: int, prefix: str = "") -> np.ndarray:
    """(B, D, N) grid values of the training trajectories of trajectory part ``b``: the
    columns ``prefix + dim`` (``""``: the posterior means, ``"var_"``: their variances), as
    :func:`tracelab.session.tables.trajectories_from_table` builds them, reading only those
    columns and the split (a third of the part's bytes)."""
    path = Path(sess_dir) / part_name("trajectories", b)
    _, meta = table_meta(path)
    dims, N = list(meta["dims"]), int(meta["n"])
    tbl = pq.read_table(path, columns=[prefix + d for d in dims] + ["split"])
    B = tbl.num_rows // N
    train = np.asarray(tbl.column("split").to_numpy(zero_copy_only=False), dtype=object)[np.arange(B) * N] == "train"
    vals = np.stack([np.asarray(tbl.column(prefix + d).to_numpy(zero_copy_only=False), dtype=np.float64).reshape(B, N)
                     for d in dims], axis=1) if B else np.zeros((0, len(dims), N))
    return vals[train]


def _positions(traj, source, track_id) -> np.ndarray:
    """Where each reconstructed track of ``traj`` is among the batch's tracks (keys
    ``source``, ``track_id`` in the order of its rows)."""
    at = {k: j for j, k in enumerate(zip(source.tolist(), track_id.tolist()))}
    return np.array([at[k] for k in zip(traj.source.tolist(), traj.track_id.tolist())], dtype=np.int64)


def batch_summary(sess_dir, b: int, rows: np.ndarray) -> dict:
    """The summary of a reconstructed batch (its tracks at ``rows``), from its part files (a
    cached batch)."""
    def go():
        sd = Path(sess_dir)
        traj, tsplit = _read_traj(sd, b)
        src = np.empty(len(rows), dtype=object)
        tid = np.empty(len(rows), dtype=object)
        for q in sorted(set(rows[:, 0].tolist())):
            m = rows[:, 0] == q
            s_, i_, _ = _track_keys_of(sd, q)
            src[m], tid[m] = s_[rows[m, 1]], i_[rows[m, 1]]
        return _summary(traj, tsplit, _positions(traj, src, tid))
    return user_errors(go)


#: order statistics per batch and grid point of the posterior variances that the client keeps
#: until the model (:func:`tracelab.method.modelstats.median_bracket`): fewer than its default
#: (256) keeps the client's memory per training track small (64: 3 x 60 grid values x 65 floats
#: per 2000-track batch, about 60 bytes a track); the median stays exact, its bracket is wider
#: (more values inside it gathered by :func:`var_bracket`, a few MB at a million tracks)
VAR_SAMPLES = 64


def _summary(traj, tsplit, pos) -> dict:
    """Per track: its position among the batch's rows (``pos``: the client knows their keys)
    and split; per training track: the clustering features, the fitted
    hyperparameters, the two first grid values of x and y (the online prior) and the
    order statistics of the posterior variances (to bracket their median, which regularises
    the model: :func:`var_bracket`); the alignment's counts,
    dropped tracks and fitted state."""
    tr = np.flatnonzero(tsplit == "train")
    al = align.get(traj.grid)
    return {
        "pos": pos, "split": _interned(np.asarray(tsplit, dtype=object)), "n": len(traj),
        "features": endpoint_features(traj.values[tr], traj.dims), "theta": traj.theta[tr], "sigma2": traj.sigma2[tr],
        "head": traj.values[tr][:, :2, :2], "var": (int(tr.size),) + modelstats.order_stats(traj.var[tr], VAR_SAMPLES),
        "grid": traj.grid, "dims": traj.dims, "attach": {k: v[tr] for k, v in al.attach_inputs(traj).items()},
        "counts": al.reconstruct_counts(traj), "dropped": al.dropped(traj),
        "extra": {k: v for k, v in traj.extra.items() if not (isinstance(v, np.ndarray) and v.shape[:1] == (len(traj),))},
    }


def block_moments(sess_dir, blocks: list, k: int, ti: int | None = None):
    """The model's sufficient statistics of consecutive blocks of the training trajectories
    (:func:`tracelab.method.modelstats.blocks`), one each, in order: ``blocks`` [(pieces,
    labels)], ``pieces`` [(batch, start, stop)] a block's training rows in the batches' part
    files, ``labels`` their clusters. Each part is read once (a block reads one or two, and
    most parts hold rows of two blocks). ``ti`` (the time dimension; None: not wanted): also
    the moments of each block's regime groups (each cluster's stopped and not stopped
    trajectories, :func:`tracelab.method.predict.gaussian.regime_labels`, as the predictor's
    regime components reduce them) and the shape of a trajectory's grid values."""
    def go():
        c0 = time.process_time()
        parts = sorted({b for pieces, _ in blocks for b, _, _ in pieces})
        vals = {b: train_grid_values(sess_dir, b) for b in parts}
        out: dict = {"moments": [], "regimes": [], "shape": None}
        for pieces, labels in blocks:
            v = np.concatenate([vals[b][lo:hi] for b, lo, hi in pieces])
            out["moments"].append(modelstats.moments(v, labels, k))
            if ti is not None:
                out["regimes"].append(modelstats.moments(v, regime_labels(v, labels, ti), 2 * int(k), blas=True))
                out["shape"] = list(v.shape[1:])
        out["cpu_s"] = time.process_time() - c0
        return out
    return user_errors(go)


def var_bracket(sess_dir, b: int, lo: np.ndarray, hi: np.ndarray) -> dict:
    """The posterior variances of batch ``b``'s training trajectories counted below ``lo``
    and listed in ``(lo, hi]``, per column (:func:`tracelab.method.modelstats.bracket_part`)."""
    def go():
        return {"bracket": modelstats.bracket_part(train_grid_values(sess_dir, b, "var_"), lo, hi)}
    return user_errors(go)


def online_error(sess_dir, pieces: list, track_rows: np.ndarray, theta, sigma2, p0, seed: int) -> dict:
    """The alignment's online-error covariance (time: measured on a sample of the training
    tracks) on the sampled training trajectories ``pieces`` [(batch, local training
    indices)] and their tracks ``track_rows``, with the hyperparameters of all of them (the
    medians ``theta``, ``sigma2``: every sampled track is given them, so that the sample's
    median is theirs)."""
    def go():
        sd = Path(sess_dir)
        subs = []
        for b, loc in pieces:
            traj, split = _read_traj(sd, b)
            subs.append(traj.subset(np.flatnonzero(split == "train")[loc]))
        sub = type(subs[0]).concat(subs) if len(subs) > 1 else subs[0]
        n = len(sub)
        sub = dataclasses.replace(sub, theta=np.tile(np.asarray(theta, dtype=np.float64), (n, 1)),
                                  sigma2=np.tile(np.asarray(sigma2, dtype=np.float64), (n, 1)))
        tracks, _ = gather_tracks(sd, track_rows, sorted(set(track_rows[:, 0].tolist())))
        return {"cov": align.get(sub.grid).online_error(sub, tracks, p0, seed=seed)}
    return user_errors(go)


# ----------------------------------------------------------------------------- classification
def classify_batch(sess_dir, b: int, rows: np.ndarray, pdict: dict, truth, cmap) -> dict:
    """Replay the session's test tracks at ``rows`` through the session's model into
    ``classifications/part-B``; :func:`classify_tracks`."""
    def go():
        sd = Path(sess_dir)
        parts = sorted(set(rows[:, 0].tolist()))
        sub, _ = gather_tracks(sd, rows, parts)
        return classify_tracks(sd, b, sub, load_model(sd / "model.npz"), pdict, truth, cmap)
    return user_errors(go)


def classify_tracks(out_dir, b: int, tracks, model, pdict: dict, truth=None, cmap=None) -> dict:
    """Replay ``tracks`` through ``model`` (``tracelab classify``'s batches too) into
    ``OUT/classifications/part-B.parquet``; return its record, the rows of ``final.parquet``
    (with ``truth``: the movements, mapped decisions and classification times) and the
    frame count."""
    return user_errors(lambda: classified(out_dir, b, tracks, model, stages.classify(model, tracks, Params.from_dict(pdict)),
                                          truth, cmap))


def classified(out_dir, b: int, tracks, model, rp, truth=None, cmap=None) -> dict:
    """:func:`classify_tracks`'s part file and record from the replay ``rp`` of ``tracks`` (the
    classifier's own, or recorded from the predictor's: :func:`.predicttasks.classify_predict_batch`)."""
    out = Path(out_dir)
    schema = classifications_schema(model.k, int(model.thr_pairs.shape[0]))
    name = part_name("classifications", b)
    (out / "classifications").mkdir(parents=True, exist_ok=True)
    with TableWriter(out / name, "classifications", schema, classifications_meta(model)) as w:
        w.write(classifications_to_table(rp, tracks))
    final = rp.final_decisions(len(tracks))
    predicted = ctime = None
    if truth is not None:
        ctime = metrics.classification_times(rp, truth, cmap)
        predicted = metrics.map_decisions(final, cmap)
    ftbl = final_to_table(tracks, final, model.names, truth, predicted, ctime)
    return {"artifacts": [dataclasses.replace(w.artifact, name=name).to_dict()], "final": ftbl,
            "frames": int(rp.track.size)}

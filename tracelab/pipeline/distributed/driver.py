"""The client's side of a distributed run (:mod:`tracelab.pipeline.distributed`).

Partitions: one per input file (ingest + preprocess, :func:`.tasks.prepare_partition`);
then the tracks in the order of the single-process run (training inputs' tracks sorted by
(source, track_id), then the test inputs') are cut into the same batches of
``RUN_DEFAULTS["chunk"]`` tracks the single-process run reconstructs and classifies, one
task each. What is gathered to the client is small and exactly what the single-process
computation reads: the tracks the gate is frozen from (a bounded sample), per training
track its clustering features (4 floats), hyperparameters and the first grid values; per
block of training tracks the model's sufficient statistics (:mod:`tracelab.method.modelstats`),
merged in block order; and for the median posterior variance that regularises the model, 256
order statistics per batch and grid point, then only the values inside the bracket they
give (exact: :func:`tracelab.method.modelstats.median_bracket`). Every
partition has its own cache key, listed with its part files in the manifest; a rerun
recomputes only the partitions whose key changed.

What the client would otherwise compute alone runs on the workers while it waits: the
k-means fits of the candidate K and their silhouettes (:func:`.ahead.fits_on`), the model's
moments by one task per group of blocks (:func:`.gathered.block_groups`: each trajectory part
read once, the predictor's regime moments in the same pass), and the tasks whose inputs the
reconstruction settles (the regulariser's bracket, the predictor's standing episodes and
calibration pool) are launched ahead (:mod:`.ahead`, :class:`.runner.Runner`) and computed
while the client clusters; each stage folds its results in the same fixed order as before.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pyarrow as pa

from tracelab.data.detections import Detections, to_tracks
from tracelab.data.params import Params
from tracelab.data.trajectories import Trajectories, online_hyper
from tracelab.errors import InputError, ModelError, UsageError
from tracelab.ingest.partition import plan_ranges
from tracelab.method import align
from tracelab.method.align.kalman import online_prior
from tracelab.method.align.online import error_sample
from tracelab.method.cluster import cluster as kmeans
from tracelab.method.model import PRIOR_TRACKS, model_from_moments
from tracelab.method.modelstats import BLOCK, median_from_brackets, merge
from tracelab.pipeline import chain
from tracelab.pipeline.distributed import ahead, engine, predicting, predicttasks, tasks
from tracelab.pipeline.distributed.gathered import (
    Batches,
    block_groups,
    key_order,
    labels_digest,
    part_hashes,
    sources_of,
)
from tracelab.pipeline.distributed.runner import Runner
from tracelab.pipeline.inputs import concat_tracks
from tracelab.pipeline.params import NO_REFERENCE_TEMPLATES, RUN_DEFAULTS, STAGES, digest, gate_templates, stage_key
from tracelab.pipeline.report import cluster_map, cluster_warnings, dropped_warnings, evaluate_session, split_warnings
from tracelab.pipeline.steps import ingest_warnings, write_model
from tracelab.session.files import Artifact, atomic_write_json, read_verified
from tracelab.session.tables import clusters_to_table, final_to_table, labels_to_table, write_table

__all__ = ["run_stages", "classify_on", "FOLDERS"]

#: a file larger than ``max_bytes`` whose format has an index (MCAP chunk indexes, bag chunk infos) is cut in
#: time ranges of at most that many bytes of chunks each, every track in the range where it is
#: first seen, read from a window ``margin_s`` wider on both sides
#: (:mod:`tracelab.ingest.partition`)
PARTITIONING = {"max_bytes": 256 << 20, "margin_s": 300.0}

#: the part folder of the partitioned stages (where their done records are)
FOLDERS = {"preprocess": "tracks", "reconstruct": "trajectories", "predict": "predictions"}


def said_since(con, mark: int) -> tuple[list[str], int]:
    """The warnings ``con`` said since its ``mark``-th, and its new mark (a console that keeps
    them: :class:`tracelab.pipeline.run.WarningLog`; else none)."""
    lines = getattr(con, "lines", [])
    return lines[mark:], len(lines)


def plan_partitions(inputs) -> list:
    """``[(input, time range or None)]``: one partition per input, a large MCAP file's or ROS 1
    bag's time ranges (:data:`PARTITIONING`) one each."""
    out = []
    for inp in inputs:
        rr = None
        if inp.path is not None and inp.simulated is None and inp.path.is_file():
            rr = plan_ranges(inp.path, int(PARTITIONING["max_bytes"]), float(PARTITIONING["margin_s"]))
        out.extend([(inp, r) for r in rr] if rr else [(inp, None)])
    return out


class Driver(Runner):
    """One distributed run: the session, the client, the parameters, what ran."""

    def __init__(self, sess, con, client, inputs, pdict: dict, holdout: float, force: bool, ingest_options: dict,
                 predict: dict | None = None):
        self.sess, self.con, self.client, self.inputs = sess, con, client, inputs
        self.predict = predict  # the predict stage's options (None: predictions off)
        #: the partitions: (input, time range or None), a large indexed file cut in ranges
        self.plan = plan_partitions(inputs)
        self.p = Params.from_dict(pdict)
        self.pdict = self.p.to_dict()
        self.holdout, self.force, self.options = holdout, force, ingest_options
        self.dir = str(sess.path)
        self.chunk = int(RUN_DEFAULTS["chunk"])
        self.ran: dict[str, dict] = {}
        self.failed: list[str] = []
        self.mark = said_since(con, 0)[1]  # the warnings said before a stage is committed are its own
        self.keys = [stage_key("preprocess", {"input": (i.role, i.label, i.blake2b, i.simulated), "options": self.options,
                                              "holdout": self.holdout, **({"range": r.to_dict()} if r else {})},
                               self.pdict) for i, r in self.plan]
        #: what every stage of this run depends on: the partitions' keys and the batching
        self.run_key = digest(json.dumps([self.keys, self.chunk, BLOCK], sort_keys=True))

    def stage_key(self, stage: str) -> str:
        return stage_key(stage, {"distributed": self.run_key}, self.pdict)

    def all_cached(self) -> bool:
        """Whether every stage was finished with this run's key and its files are intact."""
        stages = {s: self.stage_key(s) for s in STAGES}
        if self.predict is not None:
            stages["predict"] = predicting.predict_key(self, self.predict)
        if self.force or not all(self.intact(s, k) for s, k in stages.items()):
            return False
        for s in stages:
            rec = self.sess.stage(s)
            self.ran[s] = {"seconds": 0.0, "cached": True, "computed_s": rec["seconds"], "counts": rec.get("counts", {})}
        ing = self.sess.json("ingest.json")
        for f in ing.get("failed") or []:
            self.con.warn(f"input skipped: {f}")
        for w in ingest_warnings(ing):
            self.con.warn(f"ingest: {w}")
        for s in stages:  # what each stage said when it ran still holds
            for w in self.sess.stage(s).get("warnings", []):
                self.con.warn(w)
        return True

    def intact(self, stage: str, key: str) -> bool:
        """:meth:`tracelab.session.directory.Session.check`, one artifact in memory at a time
        (``check`` holds the bytes of all of a stage's artifacts together: every trajectory
        part of a large run, 0.45 GB of client memory at 150,000 tracks)."""
        rec = self.sess.stage(stage)
        if not rec or rec.get("key") != key:
            return False
        for a in rec.get("artifacts", []):
            art = Artifact.from_dict(a)
            p = self.sess.path / art.name
            try:
                if p.stat().st_size != art.size:
                    return False
            except OSError:
                return False
            if read_verified(p, art.blake2b) is None:
                return False
        return True

    # ------------------------------------------------------------------ tasks
    def cached(self, stage: str, b: int, key: str) -> list[dict] | None:
        """The artifacts of partition ``b`` of ``stage`` if it was finished with ``key`` and its
        files are intact (from the manifest, else from the partition's own done record)."""
        rec = None if self.force else tasks.cached_record(self.sess, stage, FOLDERS[stage], b, key)
        return None if rec is None else rec["artifacts"]

    def commit(self, stage: str, arts: list[dict], counts: dict, t0: float, extra: dict | None = None, key: str = "") -> None:
        dt = time.perf_counter() - t0
        said, self.mark = said_since(self.con, self.mark)
        if said and stage != "ingest":  # (the importers' warnings are said from ingest.json, cached or not)
            extra = {**(extra or {}), "warnings": said}
        self.sess.commit(stage, key or self.stage_key(stage),
                         [Artifact.from_dict(a) for a in arts], dt, counts, extra)
        self.ran[stage] = {"seconds": dt, "cached": False, "computed_s": dt, "counts": counts}

    # ------------------------------------------------------------------ stages
    def prepare(self):
        t0 = time.perf_counter()
        calls, keys, reused, hits = [], [], 0, {}
        for i, (inp, rng) in enumerate(self.plan):
            key = self.keys[i]
            keys.append(key)
            hit = self.cached("preprocess", i, key)
            hits[i] = hit
            reused += hit is not None
            calls.append((tasks.partition_summary, (self.dir, i)) if hit
                         else (tasks.prepare_partition, (self.dir, i, inp, self.options, self.pdict, self.holdout, key, rng)))
        res = self.map("ingest + preprocess", calls)
        parts, ok = [], []
        for i, r in enumerate(res):
            if "error" in r:
                inp, rng = self.plan[i]
                where = f"{inp.path}" + (f" (time range {rng.index + 1}/{rng.count})" if rng else "")
                self.failed.append(f"{where}: {r['error']}")
                self.con.warn(f"input skipped: {where}: {r['error']}")
                continue
            arts = r.get("artifacts") or hits[i]
            inp, rng = self.plan[i]
            parts.append({"index": i, "input": str(inp.path), "key": keys[i], "artifacts": arts,
                          **({"time_range": rng.to_dict()} if rng else {})})
            ok.append(r)
        if not ok:
            raise InputError(f"no input could be read ({len(self.failed)} failed; first: {self.failed[0]})")
        self.index_tracks(ok)
        self.write_ingest(ok, parts, t0)
        self.order(ok)
        for r in ok:  # the per-track arrays are in index_tracks's and order's arrays now
            for f in ("source", "track_id", "split", "movement", "labels"):
                r.pop(f, None)
        rep_tot = {}
        for r in ok:
            role = r["side"]["input"]["role"]
            for k, v in r["side"]["report"]["counts"].items():
                name = f"test_{k}" if role == "test" and any(i.role == "test" for i in self.inputs) else k
                rep_tot[name] = rep_tot.get(name, 0) + v
        n_train = int(np.sum(self.split == "train"))
        if n_train < 2:
            raise UsageError(f"only {n_train} usable training tracks after preprocessing; need at least 2")
        counts = {"kept": int(self.split.size), "train": n_train, "test": int(np.sum(self.split == "test")), **rep_tot,
                  "partitions": len(calls), "partitions_reused": reused}
        for w in split_warnings(n_train, counts["test"], self.holdout, any(i.role == "test" for i in self.inputs)):
            self.con.warn(w)
        reports = {}
        for role in ("train", "test"):
            rs = [r["side"]["report"] for r in ok if r["side"]["input"]["role"] == role]
            if rs:
                c: dict = {}
                for x in rs:
                    for k, v in x["counts"].items():
                        c[k] = c.get(k, 0) + v
                reports[role] = {"counts": dict(sorted(c.items())), "dropped": [d for x in rs for d in x["dropped"]]}
        js = atomic_write_json(self.sess.file("preprocess.json"), {"schema": "preprocess/1", "holdout": self.holdout,
                                                                   "reports": reports}).to_dict()
        arts = [a for q in parts for a in q["artifacts"][1:]] + [js]
        self.commit("preprocess", arts, counts, t0, {"partitions": parts})

    def index_tracks(self, ok) -> None:
        """Every prepared track's source, id and labelled movement, one array each over the
        partitions; track ``j`` of partition ``q`` at ``self.off[q] + j``."""
        self.off = np.full(max(r["index"] for r in ok) + 1, -1, dtype=np.int64)
        n = 0
        for r in ok:
            self.off[r["index"]] = n
            n += len(r["source"])
        cat = lambda f: np.concatenate([r[f] for r in ok]) if n else np.zeros(0, dtype=object)  # noqa: E731
        self.src_all, self.tid_all, self.mov_all = cat("source"), cat("track_id"), cat("movement")
        self.labelled = any(len(r["labels"][0]) for r in ok)

    def at(self, rows: np.ndarray) -> np.ndarray:
        """Indices into :meth:`index_tracks`'s arrays of ``rows`` ((partition, local index) pairs)."""
        return self.off[rows[:, 0]] + rows[:, 1] if len(rows) else np.zeros(0, dtype=np.int64)

    def write_ingest(self, ok, parts, t0) -> None:
        summaries = [{k: r["side"][k] for k in ("input", "summary", "tracks", "detections", "sources")} for r in ok]
        arts = [q["artifacts"][0] for q in parts]
        train = [r for r in ok if r["side"]["input"]["role"] == "train"]
        test = [r for r in ok if r["side"]["input"]["role"] == "test"]
        counts = {"inputs": len(self.inputs), "detections": sum(r["side"]["detections"] for r in train),
                  "tracks_in": sum(r["side"]["tracks"] for r in train)}
        if test:
            counts.update(test_detections=sum(r["side"]["detections"] for r in test),
                          test_tracks_in=sum(r["side"]["tracks"] for r in test))
        if self.failed:
            counts["failed_inputs"] = len(self.failed)
        if self.labelled:
            ls, li, lm = (np.concatenate([r["labels"][c] for r in ok]) for c in range(3))
            o = key_order(ls, li)
            arts.append(write_table(self.sess.file("labels.parquet"), labels_to_table(ls[o], li[o], lm[o]),
                                    "labels").to_dict())
            counts["labelled_tracks"] = int(o.size)
        arts.append(atomic_write_json(self.sess.file("ingest.json"), {"schema": "ingest/1", "inputs": summaries,
                                                                      "failed": self.failed}).to_dict())
        if train:
            ts, ti, tm = (np.concatenate([r["labels"][c] for r in train]) for c in range(3))
        else:
            ts = ti = tm = np.zeros(0, dtype=object)
        o = key_order(ts, ti)
        extra = {"train_labels_digest": labels_digest(ts[o], ti[o], tm[o])}
        del ts, ti, tm, o
        self.commit("ingest", arts, counts, t0, extra)
        for w in ingest_warnings({"inputs": summaries}):
            self.con.warn(f"ingest: {w}")

    def order(self, ok) -> None:
        """The global track order of the single-process run: rows (partition, local index)."""
        rows, split = [], []
        for role in ("train", "test"):
            rr = [r for r in ok if r["side"]["input"]["role"] == role]
            if not rr:
                continue
            src = np.concatenate([r["source"] for r in rr])
            tid = np.concatenate([r["track_id"] for r in rr])
            loc = np.concatenate([np.stack([np.full(len(r["source"]), r["index"]), np.arange(len(r["source"]))], axis=1)
                                  for r in rr]).astype(np.int64)
            sp = np.concatenate([r["split"] for r in rr])
            o, same = key_order(src, tid, dups=True)
            if same.any():
                j = o[1:][same][0]
                raise UsageError(f"track '{tid[j]}' of source '{src[j]}' occurs in more than one input; a distributed "
                                 "run needs each track in one file (rename the sources or run without --workers)")
            rows.append(loc[o])
            split.append(sp[o])
            del src, tid, loc, sp
        self.rows = np.concatenate(rows)
        self.split = np.concatenate(split)



#: partitions read by one task gathering the gate's sample
GATHER_PARTS = 8


def gather_sample(d: Driver, rows: np.ndarray):
    """The tracks at ``rows`` (the gate's bounded sample), read by tasks of a few partitions
    each, in the order of ``rows``."""
    qs = np.unique(rows[:, 0])
    groups = [qs[a:a + GATHER_PARTS] for a in range(0, qs.size, GATHER_PARTS)]
    picks = [np.flatnonzero(np.isin(rows[:, 0], g)) for g in groups]
    res = d.map("gate sample", [(tasks.take_tracks, (d.dir, rows[i])) for i in picks])
    for r in res:
        if "error" in r:
            raise UsageError(r["error"])
    order = np.concatenate(picks)
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    return concat_tracks([r["tracks"] for r in res]).subset(inv)


def reconstruct(d: Driver) -> None:
    t0 = time.perf_counter()
    p, reference, referenced = gate_templates(d.p)  # a gate frozen to an earlier run (--gate): its templates
    train_rows = d.rows[d.split == "train"]
    sample = align.get(p).freeze_sample(len(train_rows), p)
    frozen = pdict = p.to_dict()
    hashes = part_hashes(d.sess)
    gate_key = digest(json.dumps(pdict, sort_keys=True), train_rows[sample], sources_of(hashes, train_rows[sample]))
    prev = d.sess.stage("reconstruct") or {}
    templates = prev.get("templates") if sample.size else None  # (arc) not intact or not there: the gate again
    if sample.size and not d.force and prev.get("gate_key") == gate_key and prev.get("frozen") and "templates" in prev \
            and (templates is None or read_verified(d.sess.path / templates["path"], templates["blake2b"]) is not None):
        frozen = prev["frozen"]  # the same sampled tracks: the same gate and templates
    elif sample.size:
        r = d.map("gate", [(tasks.freeze_gate, (d.dir, gather_sample(d, train_rows[sample]), pdict))])[0]
        if "error" in r:
            raise UsageError(r["error"])
        frozen, templates = r["pdict"], r["templates"]
    elif reference is not None:  # the reference run's, kept in this session too (for a run frozen to it)
        templates = tasks.save_templates(d.dir, reference)
    elif referenced:
        d.con.warn(NO_REFERENCE_TEMPLATES)
    tkey = templates["blake2b"] if templates else ""
    calls, keys, reused, hits = [], [], 0, {}
    for b, idx in enumerate(chain.batches(len(d.rows), d.chunk)):
        rows = d.rows[idx]
        key = digest(json.dumps(frozen, sort_keys=True), tkey, rows, sources_of(hashes, rows))
        keys.append(key)
        hit = hits[b] = d.cached("reconstruct", b, key)
        reused += hit is not None
        calls.append((tasks.batch_summary, (d.dir, b, rows)) if hit else
                     (tasks.reconstruct_batch, (d.dir, b, rows, frozen, key, templates)))
    res = Batches()
    parts: list[dict] = []
    idxs = list(chain.batches(len(d.rows), d.chunk))

    def take(b, r):
        if "error" in r:
            raise UsageError(r["error"])
        parts.append({"index": b, "key": keys[b], "artifacts": r.get("artifacts") or hits[b]})
        res.add(r, d.rows[idxs[b]])

    d.fold("reconstruct", calls, take)
    res.close()
    d.batches = res
    d.tsplit, d.trows = res.split, res.rows
    # the training trajectories of each batch start at (the model's blocks, the predictor's regimes read them)
    d.train_bounds = np.concatenate([[0], np.cumsum(res.ntr)]).astype(np.int64)
    if not np.any(d.tsplit == "train"):
        raise UsageError("no training track could be reconstructed")
    g = res.grid
    n = res.n
    counts = {"tracks": n, "grid_points": int(g.n), "along": g.along, "partitions": len(calls), "partitions_reused": reused}
    if n != len(d.rows):
        counts["not_reconstructed"] = len(d.rows) - n
    for c in res.counts:
        for k, v in c.items():
            counts[k] = counts.get(k, 0) + v if isinstance(v, int) else v
    dropped = res.dropped
    for w in dropped_warnings(dropped):
        d.con.warn(w)
    if dropped:
        counts["dropped_tracks"] = [{"source": a, "track_id": b, "reason": c} for a, b, c in dropped]
    arts = [a for q in parts for a in q["artifacts"]] + ([templates] if templates else [])
    d.commit("reconstruct", arts, counts, t0, {"partitions": parts, "frozen": frozen, "gate_key": gate_key,
                                               "templates": templates})


def cluster(d: Driver) -> None:
    t0 = time.perf_counter()
    feats = d.batches.features
    if feats.shape[0] < 2:
        raise UsageError(f"need at least 2 reconstructed tracks to cluster, got {feats.shape[0]}")
    cl = kmeans(feats, k=d.p.k, k_range=(d.p.k_min, d.p.k_max), seed=d.p.seed, fits=ahead.fits_on(d, feats))
    at = d.at(d.trows[d.tsplit == "train"])
    src, tid = d.src_all[at], d.tid_all[at]
    movement = d.mov_all[at] if d.labelled else None
    tbl, meta = clusters_to_table(src, tid, cl, movement)
    art = write_table(d.sess.file("clusters.parquet"), tbl, "clusters", meta).to_dict()
    d.clusters = cl
    sizes = np.bincount(cl.labels, minlength=cl.k).tolist()
    for w in cluster_warnings(sizes):
        d.con.warn(w)
    d.commit("cluster", [art], {"k": int(cl.k), "sizes": sizes}, t0)


def model(d: Driver) -> None:
    t0 = time.perf_counter()
    res, cl, p = d.batches, d.clusters, d.p
    bounds = d.train_bounds
    # with the predictor's regime moments where it needs them (one read of each part for both)
    ti = predicting.regimes_dim(d, list(res.dims))
    calls = [(tasks.block_moments, (d.dir, [(pieces, cl.labels[a:z]) for a, z, pieces in g], cl.k, ti))
             for g in block_groups(bounds)]
    # folded in block order as the blocks come in (the left fold of merge_all, without
    # holding every block's scatter matrices: K x D x N x N floats each)
    acc: list = []
    reg: dict = {"moments": [], "shapes": set(), "cpu_s": 0.0}

    def fold(i, r):
        if "error" in r:
            raise UsageError(r["error"])
        for mo in r["moments"]:
            acc[:] = [mo if not acc else merge(acc[0], mo)]
        for mo in r["regimes"]:
            reg["moments"][:] = [mo if not reg["moments"] else merge(reg["moments"][0], mo)]
        reg["shapes"].add(tuple(r["shape"] or ()))
        reg["cpu_s"] += r["cpu_s"]

    d.fold("model moments", calls, fold, eager=False)  # (a few MB a block: one result at a time in the client)
    if ti is not None:
        d.regime_moments = {"token": (int(cl.k), ti), **reg}
    m = acc[0]
    if np.any(m.count < 2):
        bad = np.flatnonzero(m.count < 2).tolist()
        raise ModelError(f"clusters {bad} have fewer than 2 tracks: use fewer clusters or more data")
    g, dims = res.grid, res.dims
    theta, sigma2 = online_hyper(res.theta, res.sigma2)
    p0 = online_prior(res.head, g.values, theta, sigma2)
    extra = online_error_of(d, bounds, theta, sigma2, p0) if align.get(g).model_needs_tracks else None
    noise = None
    if extra is None:
        # the median posterior variance, exact, without gathering the variances: bracketed from
        # each batch's order statistics, then only the values inside the bracket are gathered
        calls, token = getattr(d, "brackets", None) or ahead.bracket_calls(d)
        br = d.map("model regulariser", calls, ahead="model regulariser", token=token)
        for r in br:
            if "error" in r:
                raise UsageError(r["error"])
        noise = median_from_brackets([r["bracket"] for r in br], int(bounds[-1]))
    model = model_from_moments(m.mean, m.cov(), m.count, g, dims, noise_median=noise, jitter=p.jitter,
                               hyper_theta=theta, hyper_sigma2=sigma2, default_cluster=p.default_cluster,
                               extra_cov=extra, online_p0=p0, prior_tracks=PRIOR_TRACKS)
    model.params.update({"method": p.to_dict()})
    D, N = len(dims), g.n
    holder = Trajectories(g, dims, np.zeros((0, D, N)), np.zeros((0, D, N)), np.zeros((0, N), dtype=bool),
                          np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=object),
                          np.zeros(0, dtype=object), dict(res.extra))
    align.get(g).attach(model, holder, cl.labels, dict(res.attach))
    art = write_model(model, d.sess.file("model.npz")).to_dict()
    d.batches = None  # the reconstructed batches' summaries end with the model (classification reads the model)
    d.commit("model", [art], {"k": int(model.k), "thresholds": int(model.thr_pairs.shape[0])}, t0)


def online_error_of(d: Driver, bounds: np.ndarray, theta, sigma2, p0) -> np.ndarray:
    """The online-error covariance of an alignment that measures it on (a seeded sample of)
    the training tracks (time), on that sample only (:func:`.tasks.online_error`)."""
    idx = error_sample(int(bounds[-1]), seed=d.p.seed)
    batch = np.searchsorted(bounds, idx, side="right") - 1
    pieces = [(int(b), idx[batch == b] - bounds[b]) for b in np.unique(batch)]
    # the sampled training trajectories' tracks, in the order of the pieces
    track_rows = d.trows[d.tsplit == "train"][np.concatenate([idx[batch == b] for b, _ in pieces])]
    r = d.map("online error", [(tasks.online_error, (d.dir, pieces, track_rows, theta, sigma2, p0, d.p.seed))])[0]
    if "error" in r:
        raise UsageError(r["error"])
    return r["cov"]


def classify(d: Driver) -> None:
    """The classify stage; with predictions on, the predict stage too, in one replay of each
    batch of test tracks (:func:`.predicttasks.classify_predict_batch`, as the single-process
    run does), each stage committed as if run alone (its share of the time)."""
    t0 = time.perf_counter()
    test_rows = d.rows[d.split == "test"]
    truth = cmap = None
    if d.labelled:
        truth = d.mov_all[d.at(test_rows)]
        cmap = cluster_map(d.sess)
    batches = [(b, test_rows[idx], None if truth is None else truth[idx])
               for b, idx in enumerate(chain.batches(len(test_rows), d.chunk))]
    st = predicting.start(d, d.predict) if d.predict is not None and batches else None
    todo = {b: k for b, _, k in st["todo"]} if st is not None else {}
    calls = [(predicttasks.classify_predict_batch, (d.dir, b, rows, d.pdict, tr, cmap, st["spec"]["key"], todo[b]))
             if b in todo else (tasks.classify_batch, (d.dir, b, rows, d.pdict, tr, cmap)) for b, rows, tr in batches]
    t1 = time.perf_counter()
    got = d.map("classify + predict" if todo else "classify", calls)
    res = [r["classify"] if b in todo and "classify" in r else r for (b, _, _), r in zip(batches, got)]
    for r in res:
        if "error" in r:
            raise UsageError(r["error"])
    if st is not None:
        # the classify stage's share of the replays' time: its CPU share of the shared tasks
        shared = [r for (b, _, _), r in zip(batches, got) if b in todo]
        c_cls = sum(r["classify_cpu_s"] for r in shared)
        c_all = c_cls + sum(r["predict"]["summary"]["cpu_s"] for r in shared if "summary" in r["predict"])
        dt_p = (time.perf_counter() - t1) * (1.0 - c_cls / c_all if c_all > 0 and len(shared) == len(res) else 0.0)
        t0 += dt_p
        st["t0"] -= dt_p
        if shared:
            st["extra"] = {"replay": "shared" if all(r["shared"] for r in shared) else "separate"}
    model = d.sess.model()
    if res:
        ftbl = pa.concat_tables([r["final"] for r in res])
    else:
        empty = to_tracks(Detections.empty())
        ftbl = final_to_table(empty, np.zeros(0, dtype=np.int64), model.names, None if truth is None else truth,
                              None if truth is None else truth, None if truth is None else np.zeros(0))
    arts = [a for r in res for a in r["artifacts"]]
    arts.append(write_table(d.sess.file("final.parquet"), ftbl, "final").to_dict())
    d.commit("classify", arts, {"tracks": int(len(test_rows)), "frames": int(sum(r["frames"] for r in res))}, t0,
             {"partitions": [{"index": b, "artifacts": r["artifacts"]} for b, r in enumerate(res)]})
    if st is not None:
        predicting.finish(d, st, {b: r["predict"] for (b, _, _), r in zip(batches, got) if b in todo})


def evaluate(d: Driver) -> None:
    t0 = time.perf_counter()
    rep = evaluate_session(d.sess)
    art = atomic_write_json(d.sess.file("report.json"), rep).to_dict()
    d.commit("evaluate", [art], {k: rep[k] for k in ("accuracy", "purity") if rep.get(k) is not None}, t0)


def run_stages(sess, con, client, inputs, pdict: dict, holdout: float, force: bool, ingest_options: dict,
               predict: dict | None = None) -> dict:
    """Every stage of ``tracelab run`` on the Dask ``client`` (``predict``: the predict
    stage's options, None: no predictions, :mod:`.predicting`); returns what ran (as
    :class:`tracelab.pipeline.run.RunContext` records it)."""
    d = Driver(sess, con, client, inputs, pdict, holdout, force, ingest_options, predict)
    if d.all_cached():
        con.debug("distributed run: every stage cached")
        return d.ran
    d.prepare()
    engine.release_memory()
    try:
        for stage in (reconstruct, ahead.launch_ahead, cluster, model, classify, predict_stage, evaluate):
            stage(d)
            engine.release_memory()
    finally:
        d.drop_all()
    return d.ran


def predict_stage(d: Driver) -> None:
    if d.predict is not None and "predict" not in d.ran:  # (not with the classify stage: :func:`classify`)
        predicting.predict(d, d.predict)


def classify_on(client, con, out, model, tracks, p: Params, truth=None, cmap=None):
    """``tracelab classify --workers/--scheduler``: ``tracks`` replayed through ``model`` in
    batches of ``RUN_DEFAULTS["chunk"]`` tracks, one task each, into
    ``OUT/classifications/part-B.parquet``; ``OUT/final.parquet`` written here. Returns
    ``(artifacts, final decisions, frames, final table)`` like
    :func:`tracelab.pipeline.steps.classify_into`."""
    d = Driver.__new__(Driver)
    d.client, d.con = client, con
    pdict = p.to_dict()
    calls = [(tasks.classify_tracks, (str(out), b, tracks.subset(idx), model, pdict,
                                      None if truth is None else truth[idx], cmap))
             for b, idx in enumerate(chain.batches(len(tracks), int(RUN_DEFAULTS["chunk"])))]
    res = d.map("classify", calls)
    for r in res:
        if "error" in r:
            raise UsageError(r["error"])
    if not res:
        raise UsageError("no track to classify")
    ftbl = pa.concat_tables([r["final"] for r in res])
    arts = [Artifact.from_dict(a) for r in res for a in r["artifacts"]]
    arts.append(write_table(out / "final.parquet", ftbl, "final"))
    final = np.asarray(ftbl.column("decision").to_numpy(), dtype=np.int64)
    return arts, final, int(sum(r["frames"] for r in res)), ftbl

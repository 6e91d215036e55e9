"""``tracelab run``: the stages end to end inside a :class:`~tracelab.session.directory.Session`,
cached by content.

Stages, each a pure function of its input artifacts and its parameters (the numeric work
is :mod:`tracelab.method.stages`; this module only loads, saves and caches)::

    ingest       input logs                      -> detections.parquet [test_detections.parquet]
                                                    [labels.parquet] ingest.json
    preprocess   detections                      -> tracks.parquet (split train/test) preprocess.json
    reconstruct  tracks                          -> trajectories.parquet
    cluster      trajectories (train)            -> clusters.parquet
    model        trajectories, clusters          -> model.npz
    classify     model, tracks (test), labels    -> classifications.parquet final.parquet
    evaluate     everything above                -> report.json

The cache key of a stage is a hash of the content hashes of its inputs, the parameters that
stage uses (:data:`STAGE_PARAMS`; a parameter not listed there counts for every stage from
preprocessing on), the artifact schema versions and the tracelab version. A stage whose key
and artifact hashes match the manifest is reused; changing a parameter therefore reruns
the stages downstream of it only, and ``force=True`` reruns all.

Units of work that could run as tasks on a distributed engine, unchanged: ingestion is per
input (:class:`_InputStream`, chunk by chunk), reconstruction and classification per batch
of tracks (``RUN_DEFAULTS["chunk"]``; results are concatenated in order and do not depend
on the batching), and every stage reads only its input artifacts from the session.

Without test logs, a deterministic fraction ``holdout`` of the kept tracks is held out for
testing, chosen by a hash of (source, track_id) (independent of order and of the other
tracks; 0 disables it).

Test hook (for the crash-safety tests): ``TRACELAB_DEBUG_HOOK`` holds comma-separated
directives ``sleep=SECONDS`` (pause after every committed stage) and
``kill=POINT:NAME[:N]`` (SIGKILL this process the N-th time, default 1st, it reaches a
point: ``tmp_written`` / ``renamed`` with an artifact file name, including
``manifest.json``; ``before_manifest`` / ``committed`` with a stage name; ``*`` matches any
name).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracelab.data.params import DEFAULT_ALONG
from tracelab.errors import InputError, UsageError

__all__ = ["RUN_DEFAULTS", "STAGES", "STAGE_PARAMS", "run", "RunResult", "classify_log", "ClassifyResult", "sample_logs",
           "holdout_mask", "param_fields", "param_dict", "resolve_params", "evaluate_session", "load_model_or_session"]

#: defaults of ``tracelab run`` / :func:`run` that differ from (or are not) method
#: parameters; the ONE place to change them.
RUN_DEFAULTS = {
    "along": DEFAULT_ALONG,  # the model grid: arc length from a gate (README "Results": time fails on real junctions)
    "holdout": 0.2,  # fraction of tracks held out for testing when no --test logs are given
    "session": "tracelab-session",  # session directory, relative to the working directory
    "chunk": 2000,  # tracks per reconstruction / classification batch (bounds memory)
}

STAGES = ("ingest", "preprocess", "reconstruct", "cluster", "model", "classify", "evaluate")
#: the method parameters each stage uses (stages.Params fields)
STAGE_PARAMS = {
    "ingest": (),
    "preprocess": ("along", "horizon", "min_duration", "max_duration", "nonfinite"),
    "reconstruct": ("along", "horizon", "rate"),
    "cluster": ("k", "k_min", "k_max", "seed"),
    "model": ("jitter", "default_cluster"),
    "classify": ("rule",),
    "evaluate": (),
}
#: parameters of the arc-length grid only: they count (for reconstruct) when along="arc"
ARC_PARAMS = ("gate", "gate_radius", "arc_length", "arc_factor", "arc_n")
SAMPLE_STEM = "intersection"
_SAMPLE_SUFFIXES = (".parquet", ".csv", ".mcap", ".bag", ".db3", ".csv.gz")


# ------------------------------------------------------------------------------ test hook
def _parse_hook() -> tuple[float, list[tuple[str, str, int]]]:
    sleep, kills = 0.0, []
    for d in filter(None, (s.strip() for s in os.environ.get("TRACELAB_DEBUG_HOOK", "").split(","))):
        k, _, v = d.partition("=")
        if k == "sleep":
            sleep = float(v)
        elif k == "kill":
            point, _, rest = v.partition(":")
            name, _, nth = rest.partition(":")
            kills.append((point, name or "*", int(nth or 1)))
    return sleep, kills


_HOOK_SEEN: dict[tuple[str, str], int] = {}


def debug_hook(point: str, name: str) -> None:
    """Crash-test hook points (no-op unless ``TRACELAB_DEBUG_HOOK`` is set)."""
    if "TRACELAB_DEBUG_HOOK" not in os.environ:
        return
    sleep, kills = _parse_hook()
    for p, n, nth in kills:
        if p == point and n in ("*", name):
            _HOOK_SEEN[(p, n)] = _HOOK_SEEN.get((p, n), 0) + 1
            if _HOOK_SEEN[(p, n)] == nth:
                os.kill(os.getpid(), signal.SIGKILL)
    if sleep and point == "committed":
        time.sleep(sleep)


# ------------------------------------------------------------------------------ helpers
class _Quiet:
    """The console protocol the pipeline needs, silent (for the Python API)."""

    def info(self, msg): ...

    def debug(self, msg): ...

    def warn(self, msg): ...

    @contextlib.contextmanager
    def progress(self, description, total=None):
        yield lambda n=1: None


def _key(stage: str, inputs: dict, params: dict) -> str:
    from tracelab import __version__
    from tracelab.session.artifacts import VERSIONS

    doc = {"stage": stage, "tracelab": __version__, "schemas": VERSIONS, "inputs": inputs, "params": params}
    return hashlib.blake2b(json.dumps(doc, sort_keys=True, default=str).encode(), digest_size=16).hexdigest()


def holdout_mask(source, track_id, fraction: float) -> np.ndarray:
    """True for the tracks held out for testing: a hash of (source, track_id) mapped to
    [0, 1) below ``fraction``. Deterministic and independent of the other tracks."""
    if fraction <= 0:
        return np.zeros(len(source), dtype=bool)
    u = np.array([
        int.from_bytes(hashlib.blake2b(f"{s}\x1f{i}".encode(), digest_size=8).digest(), "little") / 2.0**64
        for s, i in zip(source, track_id)
    ])
    return u < fraction


def sample_logs() -> Path | None:
    """The bundled sample log (``sample_logs/intersection.*`` next to the package), if any."""
    import tracelab

    d = Path(tracelab.__file__).resolve().parents[1] / "sample_logs"
    for suf in _SAMPLE_SUFFIXES:
        p = d / f"{SAMPLE_STEM}{suf}"
        if p.exists():
            return p
    if d.is_dir():
        for p in sorted(d.glob(f"{SAMPLE_STEM}.*")):
            if not p.name.endswith(".labels.csv"):
                return p
    return None


def param_fields() -> list[tuple[str, str, object]]:
    """``(name, annotation, default)`` of every :class:`tracelab.method.stages.Params` field.

    Read from the source of ``tracelab/stages.py`` (its ``ast``) rather than by importing
    it: importing the stages pulls in scikit-learn (about 1 s), which a fully cached run
    and the CLI's option parsing must not pay. Falls back to importing when a default is
    not a literal."""
    import ast
    import importlib.util

    try:
        spec = importlib.util.find_spec("tracelab.data.params")
        tree = ast.parse(Path(spec.origin).read_text())
        cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Params")
        out = []
        for n in cls.body:
            if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name):
                if n.value is None:
                    raise ValueError("field without a default")
                out.append((n.target.id, ast.unparse(n.annotation), ast.literal_eval(n.value)))
        return out
    except Exception:  # noqa: BLE001 - any surprise: ask the dataclass itself
        import dataclasses

        from tracelab.data.params import Params

        return [(f.name, str(f.type), f.default) for f in dataclasses.fields(Params)]


def param_dict(params=None, **overrides) -> dict:
    """The method parameters as a plain dict: Params defaults, RUN_DEFAULTS, ``params``
    (a Params or a dict), then overrides (None values ignored). Not validated: see
    :func:`resolve_params`."""
    base = {name: default for name, _, default in param_fields()}
    base["along"] = RUN_DEFAULTS["along"]
    if params is not None:
        base.update(params.to_dict() if hasattr(params, "to_dict") else dict(params))
    base.update({k: v for k, v in overrides.items() if v is not None})
    return base


def resolve_params(params=None, **overrides):
    """A validated :class:`tracelab.method.stages.Params` (see :func:`param_dict`)."""
    from tracelab.method.stages import Params

    return Params.from_dict(param_dict(params, **overrides))


def _stage_params(stage: str, d: dict) -> dict:
    known = {n for names in STAGE_PARAMS.values() for n in names} | set(ARC_PARAMS)
    out = {n: d[n] for n in STAGE_PARAMS[stage]}
    if stage == "reconstruct" and d.get("along") == "arc":
        out.update({n: d[n] for n in ARC_PARAMS if n in d})
    if stage not in ("ingest", "evaluate"):
        out.update({n: v for n, v in d.items() if n not in known})  # new parameters: conservative
    return out


@dataclass
class Input:
    role: str  # "train" or "test"
    path: Path | None  # None for the in-memory simulated sample
    label: str  # the source name given to rows without one
    blake2b: str
    size: int
    simulated: dict | None = None

    def to_dict(self) -> dict:
        d = {"role": self.role, "path": str(self.path) if self.path else None, "source": self.label,
             "size": self.size, "blake2b": self.blake2b}
        if self.simulated:
            d["simulated"] = self.simulated
        return d


@dataclass
class RunResult:
    """What :func:`run` returns: the session, the summary (the same as ``--json``) and
    each stage's record for this run."""

    session: object
    summary: dict
    stages: dict = field(default_factory=dict)

    @property
    def report(self) -> dict:
        return self.summary.get("report", {})

    def model(self):
        return self.session.model()


# ------------------------------------------------------------------------------ the run
def run(
    logs=(),
    test=(),
    *,
    session=None,
    params=None,
    holdout: float | None = None,
    force: bool = False,
    rrd=None,
    ingest_options: dict | None = None,
    console=None,
    **overrides,
) -> RunResult:
    """Run the pipeline on ``logs`` (training; none: the bundled sample) and optionally
    ``test`` logs, in the session directory ``session`` (default
    ``RUN_DEFAULTS["session"]``). ``params``: a :class:`~tracelab.method.stages.Params` or dict;
    keyword overrides (``k=3``, ``along="arc"``, ...) win. Returns a :class:`RunResult`."""
    from tracelab.session.directory import Session

    con = console or _Quiet()
    t_start = time.perf_counter()
    logs = [logs] if isinstance(logs, (str, os.PathLike)) else list(logs or [])
    test = [test] if isinstance(test, (str, os.PathLike)) else list(test or [])
    pdict = param_dict(params, **overrides)
    unknown = set(pdict) - {n for n, _, _ in param_fields()}
    if unknown:
        raise UsageError(f"unknown parameters: {', '.join(sorted(unknown))}")
    holdout = RUN_DEFAULTS["holdout"] if holdout is None else float(holdout)
    if not 0 <= holdout < 1:
        raise UsageError(f"holdout must be in [0, 1), not {holdout:g}")
    if test:
        holdout = 0.0
    ingest_options = dict(ingest_options or {})
    sess = session if isinstance(session, Session) else Session(session or RUN_DEFAULTS["session"])
    sess.lock()
    try:
        return _run_locked(sess, con, t_start, logs, test, pdict, holdout, force, rrd, ingest_options)
    finally:
        sess.unlock()


def _run_locked(sess, con, t_start, logs, test, pdict, holdout, force, rrd, ingest_options) -> RunResult:
    from tracelab.session.directory import dependency_versions

    inputs, notes = _resolve_inputs(sess, logs, test)
    for n in notes:
        con.info(n)
    config = {"params": pdict, "holdout": holdout, "inputs": [i.to_dict() for i in inputs], "ingest_options": ingest_options}
    from tracelab.session.artifacts import atomic_write_json
    from tracelab.data.jsonsafe import dumps

    cfg = sess.file("config.json")
    if not cfg.is_file() or cfg.read_text() != dumps(config, indent=1) + "\n":
        atomic_write_json(cfg, config)
    sess.manifest.update({
        "inputs": [i.to_dict() for i in inputs], "params": pdict, "holdout": holdout,
        "ingest_options": ingest_options, "dependencies": dependency_versions(), "complete": False,
    })
    sess.save_manifest()

    ctx = _Ctx(sess, pdict, con, force, holdout, inputs, ingest_options)
    for stage in STAGES:
        ctx.do(stage)
    if rrd is not None:
        ctx.record(rrd)
    sess.manifest["complete"] = True
    sess.manifest["last_run"] = {"seconds": time.perf_counter() - t_start,
                                 "stages": {k: {"seconds": v["seconds"], "cached": v["cached"]} for k, v in ctx.ran.items()}}
    sess.save_manifest()
    summary = _summary(sess, ctx, time.perf_counter() - t_start)
    return RunResult(sess, summary, ctx.ran)


def _resolve_inputs(sess, logs, test) -> tuple[list[Input], list[str]]:
    notes = []
    out: list[Input] = []
    if not logs:
        sample = sample_logs()
        if sample is not None:
            notes.append(f"no log given: running on the bundled sample {sample}")
            logs = [sample]
        else:
            sim = {"n_tracks": 1000, "seed": 0, "approaches": 1, "realistic": False}
            notes.append("no log given and no bundled sample found: simulating 1000 tracks (paper set-up, seed 0) in memory")
            h = hashlib.blake2b(json.dumps(sim, sort_keys=True).encode(), digest_size=32).hexdigest()
            out.append(Input("train", None, "simulated", h, 0, sim))
    every = [Path(p) for p in list(logs) + list(test)]
    for path in every:
        if not path.exists():
            raise InputError(f"{path}: no such file or directory")
    from tracelab.ingest import source_labels

    labels = source_labels(every)
    for role, paths in (("train", logs), ("test", test)):
        for raw in paths:
            path = Path(raw)
            label = labels[str(path)]
            size = path.stat().st_size if path.is_file() else sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
            out.append(Input(role, path, label, sess.input_hash(path), size))
    return out, notes


class _Ctx:
    """State of one run: which stages ran, what they cost."""

    def __init__(self, sess, pdict, con, force, holdout, inputs, ingest_options):
        self.sess, self.pdict, self.con, self.force, self.holdout = sess, pdict, con, force, holdout
        self.inputs, self.ingest_options = inputs, ingest_options
        self.ran: dict[str, dict] = {}
        self._p = None
        self._extra = None  # extra fields of the stage record being written

    @property
    def p(self):
        """The validated Params, built when a stage first has to run (a fully cached run
        never imports the numeric stages). Values were validated when cached."""
        if self._p is None:
            from tracelab.method.stages import Params

            self._p = Params.from_dict(self.pdict)
            self.pdict = self._p.to_dict()
        return self._p

    # --- generic caching ----------------------------------------------------------
    def _inputs_of(self, stage: str) -> dict:
        h = self.sess.artifact_hashes
        if stage == "ingest":
            return {"inputs": [(i.role, i.label, i.blake2b, i.simulated) for i in self.inputs], "options": self.ingest_options}
        if stage == "preprocess":  # the detections only (not the importer's summary)
            ing = h("ingest")
            return {"detections": ing.get("detections.parquet"), "test_detections": ing.get("test_detections.parquet"),
                    "holdout": self.holdout}
        if stage == "reconstruct":
            return {"tracks": h("preprocess").get("tracks.parquet")}
        train_traj = (self.sess.stage("reconstruct") or {}).get("train_digest") or h("reconstruct")
        if stage == "cluster":
            train_labels = (self.sess.stage("ingest") or {}).get("train_labels_digest") or h("ingest").get("labels.parquet")
            return {"train_trajectories": train_traj, "labels": train_labels}
        if stage == "model":
            return {"train_trajectories": train_traj, "cluster": h("cluster")}
        if stage == "classify":
            return {"model": h("model"), "tracks": h("preprocess").get("tracks.parquet"), "cluster": h("cluster"),
                    "labels": h("ingest").get("labels.parquet")}
        return {s: h(s) for s in STAGES[:-1]}

    def do(self, stage: str) -> None:
        key = _key(stage, self._inputs_of(stage), _stage_params(stage, self.pdict))
        if not self.force and self.sess.check(stage, key):
            rec = self.sess.stage(stage)
            self.ran[stage] = {"seconds": 0.0, "cached": True, "computed_s": rec["seconds"], "counts": rec.get("counts", {})}
            self.con.debug(f"{stage}: cached")
            return
        if self._p is None:
            self.p  # noqa: B018 - validate the parameters before running anything
            key = _key(stage, self._inputs_of(stage), _stage_params(stage, self.pdict))
        t0 = time.perf_counter()
        if stage in ("ingest", "reconstruct", "classify"):  # these draw their own progress bars
            artifacts, counts = getattr(self, f"_{stage}")()
        else:
            with self.con.progress(stage, total=None):
                artifacts, counts = getattr(self, f"_{stage}")()
        dt = time.perf_counter() - t0
        extra, self._extra = self._extra, None
        self.sess.commit(stage, key, artifacts, dt, counts, extra)
        self.ran[stage] = {"seconds": dt, "cached": False, "computed_s": dt, "counts": counts}
        self.con.debug(f"{stage}: {dt:.2f} s {counts}")

    # --- stages ---------------------------------------------------------------------
    def _ingest(self):
        """Stream every input chunk by chunk into detections.parquet (test inputs into
        test_detections.parquet): one chunk in memory at a time, whatever the log size."""
        import contextlib as _cl

        from tracelab.session.artifacts import TableWriter, atomic_write_json, labels_to_table, write_table
        from tracelab.data.detections import Detections
        from tracelab.ingest.tableio import detections_to_arrow

        schema = detections_to_arrow(Detections.empty()).schema
        names = {"train": "detections.parquet", "test": "test_detections.parquet"}
        roles = [r for r in ("train", "test") if any(i.role == r for i in self.inputs)]
        totals = {r: [0, 0] for r in roles}  # detections, tracks
        labelled: dict[tuple[str, str], str] = {}
        train_labelled: set[tuple[str, str]] = set()
        summaries = []
        with _cl.ExitStack() as stack:
            writers = {r: stack.enter_context(TableWriter(self.sess.file(names[r]), "detections", schema)) for r in roles}
            with self.con.progress("ingest", total=len(self.inputs)) as adv:
                for inp in self.inputs:
                    stream = _InputStream(inp, self.ingest_options)
                    keys: set[tuple[str, str]] = set()
                    n = 0
                    for det in stream:
                        writers[inp.role].write(detections_to_arrow(det))
                        n += len(det)
                        keys.update(_track_keys(det))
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
        counts = {"inputs": len(self.inputs), "detections": totals["train"][0], "tracks_in": totals["train"][1]}
        if "test" in totals:
            counts.update(test_detections=totals["test"][0], test_tracks_in=totals["test"][1])
        if labelled:
            ks = sorted(labelled)
            arts.append(write_table(self.sess.file("labels.parquet"),
                                    labels_to_table([k[0] for k in ks], [k[1] for k in ks], [labelled[k] for k in ks]), "labels"))
            counts["labelled_tracks"] = len(ks)
        arts.append(atomic_write_json(self.sess.file("ingest.json"), {"schema": "ingest/1", "inputs": summaries}))
        # what clustering reads of the labels: the training tracks' (test logs do not retrain)
        tl = sorted(train_labelled)
        self._extra = {"train_labels_digest": _digest("\x1e".join(f"{a}\x1f{b}\x1f{labelled[(a, b)]}" for a, b in tl))}
        if counts["detections"] == 0:
            raise InputError("the training logs hold no detections")
        return arts, counts

    def _preprocess(self):
        from tracelab.method import stages
        from tracelab.session.artifacts import atomic_write_json, tracks_to_table, write_table

        det = self.sess.detections()
        tracks, rep = stages.preprocess(det, self.p)
        del det
        reports = {"train": rep.to_dict()}
        if self.sess.has("test_detections.parquet") and "test_detections.parquet" in self.sess.artifact_hashes("ingest"):
            tdet = self.sess.detections("test_detections.parquet")
            ttracks, trep = stages.preprocess(tdet, self.p)
            del tdet
            reports["test"] = trep.to_dict()
            split = np.concatenate([np.full(len(tracks), "train", dtype=object), np.full(len(ttracks), "test", dtype=object)])
            tracks = _concat_tracks([tracks, ttracks])
        else:
            split = np.where(holdout_mask(tracks.source, tracks.track_id, self.holdout), "test", "train").astype(object)
        n_train = int(np.sum(split == "train"))
        if n_train < 2:
            held = int(np.sum(split == "test"))
            hint = f"; {held} held out for testing (--holdout 0 keeps every track for training)" if held and self.holdout > 0 else ""
            raise UsageError(f"only {n_train} usable training tracks after preprocessing; need at least 2 "
                             f"({', '.join(f'{k} {v}' for k, v in sorted(rep.counts.items())) or 'nothing dropped'}){hint}")
        arts = [write_table(self.sess.file("tracks.parquet"), tracks_to_table(tracks, split), "tracks")]
        arts.append(atomic_write_json(self.sess.file("preprocess.json"), {"schema": "preprocess/1", "holdout": self.holdout, "reports": reports}))
        counts = {"kept": len(tracks), "train": n_train, "test": int(np.sum(split == "test"))}
        for role, r in reports.items():
            for k, v in r["counts"].items():
                counts[f"{role}_{k}" if role == "test" else k] = v
        return arts, counts

    def _reconstruct(self):
        from tracelab.method import stages
        from tracelab.session.artifacts import trajectories_to_table, write_table

        tracks, split = self.sess.tracks()
        n = len(tracks)
        chunk = int(RUN_DEFAULTS["chunk"])
        p = self.p
        if p.along == "arc":
            # one gate and grid length for every batch, chosen from the training tracks only
            from tracelab.method.align import arc

            p = arc.freeze(tracks.subset(np.flatnonzero(split == "train")), p)
        parts = []
        with self.con.progress("reconstruct", total=n) as adv:
            for a in range(0, n, chunk):
                idx = np.arange(a, min(n, a + chunk))
                parts.append(stages.reconstruct(tracks.subset(idx), p))
                adv(idx.size)
        traj = stages.Trajectories.concat(parts) if len(parts) > 1 else parts[0]
        del parts
        # a reconstruction may leave tracks out (e.g. arc length: never reaching the gate)
        of = dict(zip(zip(tracks.source.tolist(), tracks.track_id.tolist()), split.tolist()))
        tsplit = np.array([of[k] for k in zip(traj.source.tolist(), traj.track_id.tolist())], dtype=object)
        counts = {"tracks": len(traj), "grid_points": int(traj.grid.n), "along": traj.grid.along}
        if len(traj) != n:
            counts["not_reconstructed"] = n - len(traj)
        if "model_arc" in traj.extra:
            g = traj.extra["model_arc"].get("gate", {})
            if g.get("kind") == "circle":
                counts["gate"] = f"circle r={g['radius']:.4g} at ({g['centre'][0]:.4g}, {g['centre'][1]:.4g})"
            else:
                counts["gate"] = str(g.get("kind"))
            counts.update({k: int(v) for k, v in traj.extra.get("arc_counts", {}).items() if v})
            dropped = traj.extra.get("arc_dropped", [])
            for src, tid, why in dropped[:20]:
                self.con.warn(f"track '{tid}' of '{src}' not reconstructed: {why}")
            if len(dropped) > 20:
                self.con.warn(f"... and {len(dropped) - 20} more tracks not reconstructed (listed in the manifest)")
            if dropped:
                counts["dropped_tracks"] = [{"source": a, "track_id": b, "reason": c} for a, b, c in dropped]
        del tracks
        if not np.any(tsplit == "train"):
            raise UsageError("no training track could be reconstructed")
        tbl, meta = trajectories_to_table(traj, tsplit)
        art = write_table(self.sess.file("trajectories.parquet"), tbl, "trajectories", meta)
        # what clustering and modelling read: the training trajectories only, so that other
        # test logs (or another holdout draw of the same training tracks) do not retrain
        tr = np.flatnonzero(tsplit == "train")
        self._extra = {"train_digest": _digest(traj.grid.values, traj.values[tr], traj.var[tr], traj.valid[tr],
                                               traj.theta[tr], traj.sigma2[tr], traj.loglik[tr], traj.source[tr],
                                               traj.track_id[tr], json.dumps(meta, sort_keys=True, default=str))}
        return [art], counts

    def _cluster(self):
        from tracelab.method import stages
        from tracelab.session.artifacts import clusters_to_table, write_table

        traj, _ = self.sess.trajectories("train")
        res = stages.cluster_tracks(traj, self.p)
        labels = self.sess.labels()
        movement = None
        if labels:
            movement = np.array([labels.get((s, i), "") for s, i in zip(traj.source.tolist(), traj.track_id.tolist())], dtype=object)
        tbl, meta = clusters_to_table(traj.source, traj.track_id, res, movement)
        art = write_table(self.sess.file("clusters.parquet"), tbl, "clusters", meta)
        sizes = np.bincount(res.labels, minlength=res.k).tolist()
        return [art], {"k": int(res.k), "sizes": sizes}

    def _model(self):
        from tracelab.method import stages
        from tracelab.session.artifacts import _finish

        traj, _ = self.sess.trajectories("train")
        res, _ = self.sess.clusters()
        tracks = None
        if traj.grid.along == "time":
            # the training tracks, in the trajectories' order: the model's covariance includes
            # the online reconstruction error measured on them (stages.build_model)
            tracks, _ = self.sess.tracks("train")
            pos = {k: i for i, k in enumerate(zip(tracks.source.tolist(), tracks.track_id.tolist()))}
            tracks = tracks.subset(np.array([pos[k] for k in zip(traj.source.tolist(), traj.track_id.tolist())], dtype=np.int64))
        model = stages.build_model(traj, res.labels, self.p, tracks=tracks)
        final = self.sess.file("model.npz")
        tmp = final.with_name(f".model.npz.tmp-{os.getpid()}")
        model.save(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        art = _finish(tmp, final, f"model/{_model_version()}")
        return [art], {"k": int(model.k), "thresholds": int(model.thr_pairs.shape[0])}

    def _classify(self):
        from tracelab.method import stages
        from tracelab.session.artifacts import (TableWriter, classifications_meta, classifications_schema, classifications_to_table,
                                        final_to_table, write_table)

        model = self.sess.model()
        tracks, _ = self.sess.tracks("test")
        n = len(tracks)
        chunk = int(RUN_DEFAULTS["chunk"])
        schema = classifications_schema(model.k, int(model.thr_pairs.shape[0]))
        final = -np.ones(n, dtype=np.int64)
        frames = 0
        replays = []
        truth = self._truth(tracks)
        with TableWriter(self.sess.file("classifications.parquet"), "classifications", schema, classifications_meta(model)) as w:
            with self.con.progress("classify", total=n) as adv:
                for a in range(0, n, chunk):
                    idx = np.arange(a, min(n, a + chunk))
                    sub = tracks.subset(idx)
                    rp = stages.classify(model, sub, self.p)
                    w.write(classifications_to_table(rp, sub))
                    final[idx] = rp.final_decisions(len(sub))
                    frames += int(rp.track.size)
                    if truth is not None:
                        replays.append((idx, rp))
                    adv(idx.size)
        arts = [w.artifact]
        movement = predicted = ctime = None
        if truth is not None:
            from tracelab.method import metrics

            cmap = self._cluster_map()
            movement = truth
            predicted = metrics.map_decisions(final, cmap)
            ctime = np.full(n, np.inf)
            for idx, rp in replays:
                ctime[idx] = metrics.classification_times(rp, truth[idx], cmap)
        arts.append(write_table(self.sess.file("final.parquet"), final_to_table(tracks, final, model.names, movement, predicted, ctime), "final"))
        return arts, {"tracks": n, "frames": frames}

    def _truth(self, tracks):
        labels = self.sess.labels()
        if not labels:
            return None
        return np.array([labels.get((s, i), "") for s, i in zip(tracks.source.tolist(), tracks.track_id.tolist())], dtype=object)

    def _cluster_map(self) -> dict[int, str]:
        from tracelab.method.cluster import majority_map

        _, tbl = self.sess.clusters()
        if "movement" not in tbl.column_names:
            return {}
        mv = np.asarray(tbl.column("movement").to_pylist(), dtype=object)
        cl = np.asarray(tbl.column("cluster").to_numpy())
        has = mv != ""
        return majority_map(cl[has], mv[has]) if has.any() else {}

    def _evaluate(self):
        from tracelab.session.artifacts import atomic_write_json

        rep = evaluate_session(self.sess)
        art = atomic_write_json(self.sess.file("report.json"), rep)
        counts = {k: rep[k] for k in ("accuracy", "purity") if rep.get(k) is not None}
        return [art], counts

    def record(self, rrd) -> None:
        try:
            from tracelab.sinks.rerun import record as rec_mod
        except ImportError:
            raise UsageError("--rrd needs tracelab.sinks.rerun.record (Rerun recording), which is not available in this build") from None
        t0 = time.perf_counter()
        write_recording = getattr(rec_mod, "write_recording")
        if hasattr(rec_mod, "session_inputs"):  # the same recording as `tracelab view SESSION`
            write_recording(Path(rrd), **rec_mod.session_inputs(self.sess))
        else:
            train, test, det = _results_for_record(self.sess)
            write_recording(Path(rrd), model=self.sess.model(), train=train, test=test, detections=det,
                            recording_id=f"tracelab-{self.sess.manifest['stages']['model']['key'][:12]}")
        self.ran["record"] = {"seconds": time.perf_counter() - t0, "cached": False, "computed_s": time.perf_counter() - t0,
                              "counts": {"rrd": str(rrd)}}


def _digest(*parts) -> str:
    """BLAKE2b of arrays and strings (dtype, shape and bytes; object arrays as text)."""
    h = hashlib.blake2b(digest_size=32)
    for a in parts:
        if isinstance(a, str):
            h.update(b"s" + a.encode())
            continue
        a = np.asarray(a)
        h.update(f"{a.dtype.str if a.dtype != object else 'O'}{a.shape}".encode())
        if a.dtype == object:
            h.update("\x1f".join(map(str, a.reshape(-1).tolist())).encode())
        else:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _model_version() -> int:
    from tracelab.method.model import MODEL_VERSION

    return MODEL_VERSION


def _concat_tracks(parts):
    from tracelab.data.detections import Tracks

    offs, base = [np.zeros(1, dtype=np.int64)], 0
    for p in parts:
        offs.append(p.offsets[1:] + base)
        base += int(p.offsets[-1])
    cat = lambda n: np.concatenate([getattr(p, n) for p in parts])  # noqa: E731
    return Tracks(cat("t"), cat("x"), cat("y"), np.concatenate(offs), cat("source"), cat("track_id"), cat("t0"))


class _InputStream:
    """Detections chunks of one input, every row's source set (rows without one get the
    input's name); after iteration, ``summary`` (the importer's) and ``labels``
    (``{track_id: movement}`` from the ground-truth sidecar, or None)."""

    def __init__(self, inp: Input, options: dict):
        self.inp, self.options = inp, options
        self.summary: dict = {}
        self.labels: dict | None = None

    def __iter__(self):
        inp = self.inp
        if inp.simulated is not None:
            from tracelab.synth.simulate import simulate

            sim = simulate(**inp.simulated)
            det = sim.detections
            self.summary = {"inputs": [{"path": None, "format": "simulated"}], "messages_read": 0, "detections": len(det),
                            "topics": {inp.label: {"topic": "", "type": "simulated", "messages": 0, "detections": len(det)}}}
            self.labels = sim.labels
            yield self._fill(det)
            return
        try:
            from tracelab import ingest
        except ImportError:  # the importers are not part of this build: canonical tables only
            from tracelab.ingest.tableio import read_detections

            det = read_detections(inp.path)
            self.summary = {"inputs": [{"path": str(inp.path), "format": "table"}], "detections": len(det)}
            yield self._fill(det)
        else:
            stream = ingest.iter_chunks(inp.path, **self.options)
            for det in stream:
                yield self._fill(det)
            self.summary = stream.summary
        from tracelab.ingest.tableio import find_labels

        self.labels = find_labels(inp.path)

    def _fill(self, det):
        from tracelab.data.detections import Detections

        if not len(det):
            return det
        src = det.source
        empty = np.asarray(src == "", dtype=bool)
        if empty.any():
            src = src.copy()
            src[empty] = self.inp.label
        name = self.inp.path.name if self.inp.path is not None else None
        if name is not None and self.inp.label != name:
            # another input has the same file name: the importer's "<name>[:topic]" sources
            # would merge their tracks; use the disambiguated label instead
            u = np.unique(src)
            ren = {v: self.inp.label + v[len(name):] for v in u.tolist() if v == name or v.startswith(name + ":")}
            if ren:
                src = np.array([ren.get(v, v) for v in src.tolist()], dtype=object)
        if src is not det.source:
            det = Detections(det.t, det.track_id, det.x, det.y, src)
        return det


def _read_input(inp: Input, options: dict):
    """(Detections of the whole input, ingest summary, labels {track_id: movement})."""
    from tracelab.data.detections import Detections

    stream = _InputStream(inp, options)
    det = Detections.concat(list(stream))
    return det, stream.summary, stream.labels


def _track_keys(det) -> set[tuple[str, str]]:
    if not len(det):
        return set()
    key = np.unique(np.char.add(np.char.add(det.source.astype(str), "\x1f"), det.track_id.astype(str)))
    return {tuple(k.split("\x1f", 1)) for k in key.tolist()}


def _results_for_record(sess, p=None):
    """The stages' TrainResult / TestResult and the detections, rebuilt from the session's
    artifacts (used by ``--rrd`` and by ``tracelab.sinks.rerun.record.session_inputs``; ``p`` unused,
    kept for callers)."""
    from tracelab.method import stages
    from tracelab.session.artifacts import replay_from_table
    from tracelab.data.detections import Report

    tracks, split = sess.tracks()
    tr_idx, te_idx = np.flatnonzero(split == "train"), np.flatnonzero(split == "test")
    pre = sess.json("preprocess.json")["reports"]

    def rep(d):
        return Report(dict(d["counts"]), [(x["source"], x["track_id"], x["reason"]) for x in d["dropped"]])

    traj, _ = sess.trajectories("train")
    clusters, _ = sess.clusters()
    model = sess.model()
    train = stages.TrainResult(tracks.subset(tr_idx), rep(pre["train"]), traj, clusters, model, {})
    test_tracks = tracks.subset(te_idx)
    tbl, _ = sess.table("classifications.parquet", "classifications")
    replay = replay_from_table(tbl, test_tracks)
    test = stages.TestResult(test_tracks, rep(pre.get("test", {"counts": {}, "dropped": []})), replay,
                             replay.final_decisions(len(test_tracks)), {})
    return train, test, sess.detections()


# ------------------------------------------------------------------------------ evaluation
def evaluate_session(sess) -> dict:
    """The figures of ``report.json`` from a session's artifacts (labels optional)."""
    ing = sess.json("ingest.json")
    pre = sess.json("preprocess.json")
    clusters, ctbl = sess.clusters()
    ftbl, _ = sess.table("final.parquet", "final")
    model = sess.model()
    sizes = np.bincount(clusters.labels, minlength=clusters.k).tolist()
    rep = {
        "schema": "report/1",
        "inputs": [{"path": s["input"]["path"], "role": s["input"]["role"], "source": s["input"]["source"],
                    "detections": s["detections"], "tracks": s["tracks"]} for s in ing["inputs"]],
        "tracks_in": int(sum(s["tracks"] for s in ing["inputs"] if s["input"]["role"] == "train")),
        "test_tracks_in": int(sum(s["tracks"] for s in ing["inputs"] if s["input"]["role"] == "test")),
        "preprocess": {r: v["counts"] for r, v in pre["reports"].items()},
        "holdout": pre["holdout"],
        "train_tracks": int(ctbl.num_rows),
        "test_tracks": int(ftbl.num_rows),
        "k": int(clusters.k),
        "cluster_sizes": sizes,
        "cluster_names": list(model.names),
        "silhouette": {str(k): v for k, v in clusters.silhouette.items()},
        "labels": "movement" in ctbl.column_names,
        "purity": None, "ari": None, "accuracy": None, "cluster_to_movement": None, "classification_time_s": None,
    }
    rep["kept"] = rep["train_tracks"] + rep["test_tracks"]
    if "movement" in ctbl.column_names:
        from tracelab.method import metrics

        mv = np.asarray(ctbl.column("movement").to_pylist(), dtype=object)
        cl = np.asarray(ctbl.column("cluster").to_numpy())
        has = mv != ""
        if has.any():
            cs = metrics.cluster_scores(cl[has], mv[has])
            rep.update(purity=cs["purity"], ari=cs["ari"], cluster_to_movement={str(k): v for k, v in cs["cluster_to_movement"].items()})
        if "movement" in ftbl.column_names and ftbl.num_rows:
            fm = np.asarray(ftbl.column("movement").to_pylist(), dtype=object)
            ok = np.asarray(ftbl.column("correct").to_pylist(), dtype=bool)
            ct = np.asarray(ftbl.column("classification_time").to_numpy(zero_copy_only=False), dtype=np.float64)
            lab = fm != ""
            if lab.any():
                rep["accuracy"] = float(np.mean(ok[lab]))
                times = np.where(np.isnan(ct), np.inf, ct)[lab]
                with np.errstate(invalid="ignore"):  # percentiles of inf (never settled) are inf, not a warning
                    st = metrics.summarise_times(times, fm[lab])
                fin = times[np.isfinite(times)]
                rep["classification_time_s"] = {
                    "median": float(np.median(fin)) if fin.size else None,
                    "mean": float(np.mean(fin)) if fin.size else None,
                    "never": int(times.size - fin.size),
                    "by_movement": st,
                }
    from tracelab.session.artifacts import json_safe

    return json_safe(rep)


def _summary(sess, ctx: _Ctx, total_s: float) -> dict:
    rep = sess.report()
    return {
        "session": str(sess.path),
        "tracks_in": rep["tracks_in"] + rep["test_tracks_in"],
        "kept": rep["kept"],
        "train_tracks": rep["train_tracks"],
        "test_tracks": rep["test_tracks"],
        "clusters": rep["k"],
        "cluster_sizes": rep["cluster_sizes"],
        "accuracy": rep["accuracy"],
        "purity": rep["purity"],
        "classification_time_median_s": (rep["classification_time_s"] or {}).get("median"),
        "stages": {k: {"seconds": round(v["seconds"], 4), "cached": v["cached"], "computed_s": round(v["computed_s"], 4),
                       "counts": v["counts"]} for k, v in ctx.ran.items()},
        "total_s": round(total_s, 4),
        "artifacts": sorted({a["path"] for r in sess.manifest["stages"].values() for a in r.get("artifacts", [])}),
        "params": ctx.pdict,
        "holdout": ctx.holdout,
        "report": rep,
    }


# ------------------------------------------------------------------------------ classify a log
@dataclass
class ClassifyResult:
    """What :func:`classify_log` returns: the summary (the same as ``--json``), the paths
    written and the final decision table (pyarrow)."""

    summary: dict
    classifications: Path
    final: Path
    final_table: object = None


def load_model_or_session(path):
    """``(TrafficModel, Session or None)`` from a ``model.npz`` or a session directory."""
    from tracelab.errors import ModelError
    from tracelab.method.model import load_model
    from tracelab.session.directory import Session, is_session

    path = Path(path)
    if path.is_dir():
        if not is_session(path):
            raise ModelError(f"{path} is a directory but not a tracelab session (no manifest.json)")
        sess = Session(path, create=False)
        if not sess.has("model.npz"):
            raise ModelError(f"session {path} has no model yet; run tracelab run --session {path}")
        return sess.model(), sess
    return load_model(path), None


def _params_of_model(model, **overrides):
    import dataclasses

    from tracelab.method.stages import Params

    names = {f.name for f in dataclasses.fields(Params)}
    method = dict((model.params or {}).get("method") or {})
    method = {k: v for k, v in method.items() if k in names}
    method["along"] = model.along
    method.update({k: v for k, v in overrides.items() if v is not None})
    return Params.from_dict(method)


def classify_log(log, model, *, out=None, rule: str | None = None, ingest_options: dict | None = None, console=None) -> ClassifyResult:
    """Replay the tracks of ``log`` frame by frame through the online classifier of
    ``model`` (a ``model.npz``, a session directory or a TrafficModel). Writes
    ``OUT/classifications.parquet`` (per frame) and ``OUT/final.parquet`` (per track)."""
    from tracelab.method import stages
    from tracelab.session.artifacts import (TableWriter, classifications_meta, classifications_schema, classifications_to_table,
                                    final_to_table, write_table)

    con = console or _Quiet()
    sess = None
    model_name = str(model) if isinstance(model, (str, os.PathLike)) else "(in memory)"
    if isinstance(model, (str, os.PathLike)):
        model, sess = load_model_or_session(model)
    p = _params_of_model(model, rule=rule)
    path = Path(log)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    out = Path(out) if out is not None else Path("tracelab-classify")
    out.mkdir(parents=True, exist_ok=True)
    inp = Input("test", path, path.name, "", 0)
    det, summary, labels = _read_input(inp, ingest_options or {})
    tracks, rep = stages.preprocess(det, p)
    n_in = det.n_tracks()
    del det
    n = len(tracks)
    chunk = int(RUN_DEFAULTS["chunk"])
    final = -np.ones(n, dtype=np.int64)
    replays = []
    frames = 0
    with TableWriter(out / "classifications.parquet", "classifications",
                     classifications_schema(model.k, int(model.thr_pairs.shape[0])), classifications_meta(model)) as w:
        with con.progress("classify", total=n) as adv:
            for a in range(0, n, chunk):
                idx = np.arange(a, min(n, a + chunk))
                sub = tracks.subset(idx)
                rp = stages.classify(model, sub, p)
                w.write(classifications_to_table(rp, sub))
                final[idx] = rp.final_decisions(len(sub))
                frames += int(rp.track.size)
                replays.append((idx, rp))
                adv(idx.size)
    cmap = {}
    if sess is not None and sess.has("clusters.parquet"):
        from tracelab.method.cluster import majority_map

        _, ctbl = sess.clusters()
        if "movement" in ctbl.column_names:
            mv = np.asarray(ctbl.column("movement").to_pylist(), dtype=object)
            cl = np.asarray(ctbl.column("cluster").to_numpy())
            cmap = majority_map(cl[mv != ""], mv[mv != ""]) if np.any(mv != "") else {}
    movement = predicted = ctime = None
    accuracy = None
    if labels and cmap:
        from tracelab.method import metrics

        movement = np.array([labels.get(i, "") for i in tracks.track_id.tolist()], dtype=object)
        predicted = metrics.map_decisions(final, cmap)
        ctime = np.full(n, np.inf)
        for idx, rp in replays:
            ctime[idx] = metrics.classification_times(rp, movement[idx], cmap)
        lab = movement != ""
        accuracy = float(np.mean(predicted[lab] == movement[lab])) if lab.any() else None
    ftbl = final_to_table(tracks, final, model.names, movement, predicted, ctime)
    fart = write_table(out / "final.parquet", ftbl, "final")
    counts = np.bincount(final[final >= 0], minlength=model.k).tolist() if n else [0] * model.k
    summary_out = {
        "log": str(path), "model": model_name, "tracks_in": int(n_in), "tracks": n, "frames": frames,
        "preprocess": rep.counts, "decisions": {model.names[c]: counts[c] for c in range(model.k)},
        "accuracy": accuracy, "rule": p.rule, "along": p.along,
        "outputs": {"classifications": str(w.path), "final": str(out / fart.name)},
        "final": [{"source": s, "track_id": i, "decision": int(d), "name": model.names[d] if d >= 0 else None}
                  for s, i, d in zip(tracks.source.tolist(), tracks.track_id.tolist(), final.tolist())],
    }
    return ClassifyResult(summary_out, w.path, out / fart.name, ftbl)

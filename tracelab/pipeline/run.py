"""``tracelab run``: the stages end to end inside a :class:`~tracelab.session.directory.Session`,
cached by content.

Stages (the bodies are :mod:`tracelab.pipeline.steps`; the numeric work is
:mod:`tracelab.method.stages`, chained by :mod:`tracelab.pipeline.chain`)::

    ingest       input logs                      -> detections.parquet [test_detections.parquet]
                                                    [labels.parquet] ingest.json
    preprocess   detections                      -> tracks.parquet (split train/test) preprocess.json
    reconstruct  tracks                          -> trajectories.parquet
    cluster      trajectories (train)            -> clusters.parquet
    model        trajectories, clusters          -> model.npz
    classify     model, tracks (test), labels    -> classifications.parquet final.parquet
    predict      model, tracks (test) [train]    -> predictions.parquet (unless predictions=False)
    evaluate     everything above                -> report.json

``predict`` (issue 16) is not one of :data:`~tracelab.pipeline.params.STAGES` (the stages
every run has): it runs after ``classify`` when ``predictions`` is true (the default), with
``predict_every`` / ``predict_horizons`` (:mod:`tracelab.pipeline.predictions`); with
``predictions=False`` a previous run's predictions are removed from the session. A
distributed run writes them as Dask tasks too, one part per batch of test tracks
(:mod:`tracelab.pipeline.distributed.predicting`).

A stage whose key (:func:`tracelab.pipeline.params.stage_key`) and artifact hashes match the
manifest is reused; changing a parameter therefore reruns the stages downstream of it only,
and ``force=True`` reruns all.

Units of work: ingestion is per input (:class:`~tracelab.pipeline.inputs.InputStream`, chunk
by chunk), reconstruction and classification per batch of tracks (``RUN_DEFAULTS["chunk"]``),
and every stage reads only its input artifacts from the session. With ``workers`` /
``scheduler`` / ``client`` they run as Dask tasks (:mod:`tracelab.pipeline.distributed`), with
the same artifacts. Crash-test hooks: :mod:`tracelab.session.hooks`.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from threadpoolctl import threadpool_limits

from tracelab.data.jsonsafe import dumps
from tracelab.errors import UsageError
from tracelab.method.stages import Params
from tracelab.pipeline import recording, steps
from tracelab.pipeline.distributed import driver, engine
from tracelab.pipeline.inputs import Input, resolve_inputs
from tracelab.pipeline.params import RUN_DEFAULTS, STAGES, param_dict, param_fields, stage_key
from tracelab.pipeline.predictions import PREDICT_DEFAULTS
from tracelab.pipeline.report import run_summary
from tracelab.session.directory import Session, dependency_versions, drop_kept
from tracelab.session.files import atomic_write_json

__all__ = ["run", "RunResult", "RunContext", "Quiet", "WarningLog"]


class Quiet:
    """The console protocol the pipeline needs, silent (for the Python API)."""

    def info(self, msg): ...

    def debug(self, msg): ...

    def warn(self, msg): ...

    @contextlib.contextmanager
    def progress(self, description, total=None):
        yield lambda n=1: None


class WarningLog:
    """A console that keeps every warning it passes on (``lines``), so the run's summary (the
    API's result, ``--json``) carries them and a stage's record keeps its own, to repeat them
    when the stage is cached: the Python API's default console is silent, and a cached stage
    does not run again. ``forward=False``: it holds them back (``lines``) and says nothing."""

    def __init__(self, con, forward: bool = True):
        self.con, self.lines, self.forward = con, [], forward

    def warn(self, msg):
        self.lines.append(str(msg))
        if self.forward:
            self.con.warn(msg)

    def __getattr__(self, name):  # info, debug, progress, ... as the wrapped console
        return getattr(self.con, name)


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
    workers: int | None = None,
    scheduler: str | None = None,
    client=None,
    predictions: bool = True,
    predict_every: float | None = None,
    predict_horizons=None,
    predict_calibration: bool = True,
    **overrides,
) -> RunResult:
    """Run the pipeline on ``logs`` (training; none: the bundled sample) and optionally
    ``test`` logs, in the session directory ``session`` (default
    ``RUN_DEFAULTS["session"]``). ``params``: a :class:`~tracelab.method.stages.Params` or dict;
    keyword overrides (``k=3``, ``along="arc"``, ...) win. ``workers`` (a local Dask cluster of
    that many processes), ``scheduler`` (an existing Dask scheduler's address) or ``client`` (a
    ``distributed.Client``): run the stages on Dask, partition by partition, with the same
    artifacts (:mod:`tracelab.pipeline.distributed`). ``predictions`` (default True): also
    write the trajectory predictions of the test tracks (``predictions.parquet``), every
    ``predict_every`` seconds of each track (default 0: every frame the classifier saw) at
    ``predict_horizons`` (default: 0.5 .. 3 s by 0.5 s, those within the model's span),
    calibrated on held-out training tracks unless ``predict_calibration`` is False
    (:mod:`tracelab.pipeline.uncertainty`). Returns a :class:`RunResult`."""
    con = WarningLog(console or Quiet())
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
    if pdict.get("nonfinite") == "drop":  # --nonfinite drop also lets the table importers drop such rows
        ingest_options.setdefault("nonfinite", "drop")
    predict = _predict_options(predictions, predict_every, predict_horizons, predict_calibration)
    dist = {"workers": workers, "scheduler": scheduler, "client": client}
    sess = session if isinstance(session, Session) else Session(session or RUN_DEFAULTS["session"])
    sess.lock()
    try:
        return _run_locked(sess, con, t_start, logs, test, pdict, holdout, force, rrd, ingest_options, dist, predict)
    finally:
        sess.unlock()


def _predict_options(on, every, horizons, calibrate: bool = True) -> dict | None:
    """The options of the ``predict`` stage (None: predictions off), checked."""
    if not on:
        if every is not None or horizons is not None or not calibrate:
            raise UsageError("--predict-every / --predict-horizons / --no-calibration need predictions (drop --no-predictions)")
        return None
    every = PREDICT_DEFAULTS["every"] if every is None else float(every)
    if not every >= 0 or every != every:
        raise UsageError(f"--predict-every must be 0 (every frame) or a positive number of seconds, not {every:g}")
    if isinstance(horizons, str):
        try:
            horizons = [float(v) for v in horizons.replace(" ", "").split(",") if v]
        except ValueError:
            raise UsageError(f"--predict-horizons must be comma-separated seconds, e.g. 1,2,3 (got {horizons!r})") from None
    if horizons is not None:
        horizons = [float(h) for h in horizons]
        if not horizons or not all(h > 0 for h in horizons):  # past the model: checked when the model is there
            raise UsageError(f"--predict-horizons must be positive numbers of seconds (got {', '.join(f'{h:g}' for h in horizons) or 'none'})")
    opts = {"every": every, "modes": PREDICT_DEFAULTS["modes"], "horizons": horizons}
    if not calibrate:  # (only then in the options: the default's cache key is unchanged)
        opts["calibrate"] = False
    return opts


def _run_locked(sess, con, t_start, logs, test, pdict, holdout, force, rrd, ingest_options, dist=None,
                predict=None) -> RunResult:
    inputs, notes = resolve_inputs(sess, logs, test)
    for n in notes:
        con.info(n)
    config = {"params": pdict, "holdout": holdout, "inputs": [i.to_dict() for i in inputs], "ingest_options": ingest_options}
    cfg = sess.file("config.json")
    if not cfg.is_file() or cfg.read_text() != dumps(config, indent=1) + "\n":
        atomic_write_json(cfg, config)
    sess.manifest.update({
        "inputs": [i.to_dict() for i in inputs], "params": pdict, "holdout": holdout,
        "ingest_options": ingest_options, "dependencies": dependency_versions(), "complete": False,
    })
    sess.save_manifest()

    ctx = RunContext(sess, pdict, con, force, holdout, inputs, ingest_options, predict)
    if dist and engine.wanted(**dist):
        with engine.engine(console=con, **dist) as client:
            ctx.ran = driver.run_stages(sess, con, client, inputs, ctx.p.to_dict(), holdout, force, ingest_options, predict)
        if predict is None:  # (on: a Dask stage, predictions/part-BBBBB.parquet)
            ctx.predictions()
    else:
        for stage in STAGES:
            ctx.do(stage)
            if stage == "ingest":  # the importers' warnings, once per run, whether ingest ran or was cached
                for w in steps.ingest_warnings(sess.json("ingest.json")):
                    con.warn(f"ingest: {w}")
            if stage == "classify":
                ctx.predictions()
    if rrd is not None:
        ctx.record(rrd)
    sess.manifest["complete"] = True
    sess.manifest["last_run"] = {"seconds": time.perf_counter() - t_start,
                                 "stages": {k: {"seconds": v["seconds"], "cached": v["cached"], "cpu_seconds": v.get("cpu_s", 0.0)}
                                            for k, v in ctx.ran.items()}}
    sess.save_manifest()
    summary = run_summary(sess, ctx.ran, ctx.pdict, ctx.holdout, time.perf_counter() - t_start)
    summary["warnings"] = list(con.lines)
    return RunResult(sess, summary, ctx.ran)


class RunContext:
    """State of one run: its session, parameters and inputs; which stages ran, what they cost."""

    def __init__(self, sess, pdict, con, force, holdout, inputs: list[Input], ingest_options, predict: dict | None = None):
        self.sess, self.pdict, self.con, self.force, self.holdout = sess, pdict, con, force, holdout
        self.inputs, self.ingest_options = inputs, ingest_options
        self.predict = predict  # the predict stage's options; None: predictions off
        self.ran: dict[str, dict] = {}
        self._p = None
        self._traj: dict = {}

    @property
    def p(self) -> Params:
        """The validated Params, built when a stage first has to run (values were validated
        when cached)."""
        if self._p is None:
            self._p = Params.from_dict(self.pdict)
            self.pdict = self._p.to_dict()
        return self._p

    def trajectories(self, split: str | None = None):
        """``sess.trajectories(split)``, read and converted once per run and reconstruction
        (the cluster, model and predict stages all read the training ones); its arrays
        read-only, since every stage sees the same ones."""
        key = (split, tuple(sorted(self.sess.artifact_hashes("reconstruct").items())))
        if key not in self._traj:
            traj, sp = self.sess.trajectories(split)
            drop_kept(self.sess, "trajectories.parquet")  # held converted from now on: the table's memory freed
            for a in (traj.values, traj.var, traj.valid, traj.theta, traj.sigma2, traj.loglik):
                a.flags.writeable = False
            self._traj = {key: (traj, sp)}  # (the last one only)
        return self._traj[key]

    def inputs_of(self, stage: str) -> dict:
        """The content hashes a stage's cache key covers."""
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
        if stage == "predict":  # the training trajectories and clusters give the regime components
            # (a distributed run's tracks are partitions: every one of them)
            return {"model": h("model"), "tracks": h("preprocess").get("tracks.parquet") or h("preprocess"),
                    "cluster": h("cluster"), "train_trajectories": train_traj, "options": self.predict}
        return {s: h(s) for s in STAGES[:-1]}

    def do(self, stage: str) -> None:
        key = stage_key(stage, self.inputs_of(stage), self.pdict)
        if not self.force and self.sess.check(stage, key):
            rec = self.sess.stage(stage)
            self.ran[stage] = {"seconds": 0.0, "cached": True, "computed_s": rec["seconds"], "counts": rec.get("counts", {})}
            self.con.debug(f"{stage}: cached")
            for w in rec.get("warnings", []):  # what it said when it ran still holds
                self.con.warn(w)
            return
        if self._p is None:
            self.p  # noqa: B018 - validate the parameters before running anything
            key = stage_key(stage, self.inputs_of(stage), self.pdict)
        if stage == "classify" and self._shared(key):
            return
        t0, c0 = time.perf_counter(), time.process_time()
        said = len(self.con.lines) if isinstance(self.con, WarningLog) else None
        body = steps.BODIES[stage]
        # one BLAS thread: the stages' matrices are small (at most a few hundred rows), where
        # OpenBLAS threads only spin; on a busy machine they cost far more CPU than they save
        # (the predict stage of 20 k tracks: 15.8 -> 7.7 s CPU, an eigh of 3 x 60 x 60 126 ->
        # 1 ms; the Dask workers already run with OMP_NUM_THREADS=1). Results are the same.
        with threadpool_limits(1, user_api="blas"):
            if stage in steps.OWN_PROGRESS:
                artifacts, counts, extra = body(self)
            else:
                with self.con.progress(stage, total=None):
                    artifacts, counts, extra = body(self)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        # the CPU time of the process (every thread) beside the wall time: on a shared
        # machine it says more about the stage's cost
        extra = {**(extra or {}), "cpu_seconds": round(cpu, 6)}
        if said is not None and len(self.con.lines) > said:
            extra["warnings"] = self.con.lines[said:]
        self.sess.commit(stage, key, artifacts, dt, counts, extra)
        self.ran[stage] = {"seconds": dt, "cached": False, "computed_s": dt, "cpu_s": cpu, "counts": counts}
        self.con.debug(f"{stage}: {dt:.2f} s {counts}")

    def _shared(self, key: str) -> bool:
        """The classify stage (key ``key``, to run) and, when it has to run too, the predict
        stage in one replay of the test tracks (:func:`tracelab.pipeline.steps.classify_predict`),
        each committed as if run alone (the classify stage first; each its own share of the
        time). False (nothing done) when predictions are off or cached, or the replays
        differ; any error: False too, and the stages run one after the other (where it is
        raised again, by the stage it belongs to)."""
        if self.predict is None:
            return False
        key_p = stage_key("predict", self.inputs_of("predict"), self.pdict)
        if not self.force and self.sess.check("predict", key_p):
            return False
        t0, c0 = time.perf_counter(), time.process_time()
        con, self.con = self.con, WarningLog(self.con, forward=False)  # its warnings said once it has worked (else the stages say them)
        try:
            with threadpool_limits(1, user_api="blas"):  # (as do)
                res = steps.classify_predict(self)
        except Exception as e:  # noqa: BLE001 - the stages alone raise it where it belongs
            con.debug(f"classify + predict in one replay: {type(e).__name__}; one after the other")
            return False
        finally:
            held, self.con = self.con.lines, con
        if res is None:
            return False
        for w in held:  # (the predict stage's: classifying warns nothing)
            con.warn(w)
        (arts_c, counts_c, dt_c, cpu_c), (arts_p, counts_p, extra_p) = res
        if held:
            extra_p = {**(extra_p or {}), "warnings": held}
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        for stage, k, arts, sec, cp, counts, extra in (("classify", key, arts_c, dt_c, cpu_c, counts_c, None),
                                                        ("predict", key_p, arts_p, dt - dt_c, cpu - cpu_c, counts_p, extra_p)):
            self.sess.commit(stage, k, arts, sec, counts, {**(extra or {}), "cpu_seconds": round(cp, 6), "replay": "shared"})
            self.ran[stage] = {"seconds": sec, "cached": False, "computed_s": sec, "cpu_s": cp, "counts": counts}
            self.con.debug(f"{stage}: {sec:.2f} s {counts} (one replay)")
        return True

    def predictions(self) -> None:
        """The ``predict`` stage when predictions are on (unless it ran with the classify
        stage: :meth:`_shared`); off: a previous run's predictions leave the session (they
        may not match this run's model)."""
        if self.predict is not None:
            if "predict" not in self.ran:
                self.do("predict")
            return
        if self.sess.stage("predict") is not None:
            rec = self.sess.manifest["stages"].pop("predict")
            self.sess.save_manifest()
            self.sess.file("predictions.parquet").unlink(missing_ok=True)
            for a in rec.get("artifacts", []):  # a distributed run's parts and spec
                self.sess.file(a["path"]).unlink(missing_ok=True)
            self.con.debug("predict: off (the previous predictions removed)")

    def record(self, rrd) -> None:
        """Write the session's Rerun recording (the same as ``tracelab view SESSION``)."""
        t0 = time.perf_counter()
        recording.write_session_recording(self.sess, Path(rrd))
        self.ran["record"] = {"seconds": time.perf_counter() - t0, "cached": False, "computed_s": time.perf_counter() - t0,
                              "counts": {"rrd": str(rrd)}}

"""Trajectory predictions of tracks replayed frame by frame (issue 16): the one replay loop
behind ``tracelab predict`` and the ``predict`` stage of ``tracelab run``.

:func:`predict_into` feeds every track's observations, frame after frame, into one batched
:class:`tracelab.method.predict.Predictor` (``chunk`` tracks at a time) and streams the rows
of the ``predictions/1`` table (:func:`tracelab.session.tables.predictions_to_table`) into a
:class:`tracelab.session.tables.TableWriter`. ``every`` thins the rows: at most one
predicted observation per track every ``every`` seconds (0: every frame, which is the
classifier's frames: the rows of ``classifications.parquet``). :func:`session_options` gives
the predictor what a session knows beyond the model: the regime components (its training
trajectories and clusters) and the standing-vehicle parameters (its training tracks).
"""

from __future__ import annotations

import json
from dataclasses import fields, replace

import numpy as np

from tracelab.errors import InputError, ModelError
from tracelab.method.align.online import Recorder
from tracelab.method.predict import DEFAULT_HORIZONS, STATUS_NAMES, Predictor, check_horizons, horizon_limit
from tracelab.method.predict.calibrate import standing_parameters
from tracelab.method.predict.gaussian import regime_components
from tracelab.pipeline.chain import batches
from tracelab.pipeline.uncertainty import NAME, options_of
from tracelab.session.tables import TableWriter, predictions_schema, predictions_to_table, track_strings

__all__ = ["PREDICT_DEFAULTS", "check_model", "default_horizons", "make_predictor", "components_of", "resolve_horizons",
           "session_options", "predict_into", "replay_batch", "predict_summary", "predict_counts"]

#: defaults of the predictions of ``tracelab run`` (the ``predict`` stage)
PREDICT_DEFAULTS = {
    "every": 0.0,  # seconds between predicted observations of a track (0: every frame the classifier saw)
    "modes": 6,  # at most this many modes per observation
}


def check_model(model) -> None:
    """A :class:`tracelab.errors.ModelError` naming what to fix when ``model`` lacks what
    prediction needs: x and y dimensions; along arc, the time since the gate (``t``) and
    the fitted arc state (checked here, before the horizons are, since the model's span is
    read from them)."""
    missing = [d for d in ("x", "y") if d not in model.dims]
    if missing:
        raise ModelError(f"the model has no {' or '.join(repr(d) for d in missing)} dimension (dims {', '.join(model.dims)}); "
                         "prediction needs x and y: re-create it with tracelab run")
    if model.along == "arc" and "t" not in model.dims:
        raise ModelError("the arc-length model has no 't' dimension (time since the gate), which prediction needs; "
                         "re-create it with tracelab run --along arc")
    if model.along == "arc" and model.arc is None:
        raise ModelError("the arc-length model has no fitted arc state (gate, grid spacing); "
                         "re-create it with tracelab run --along arc")


def default_horizons(model) -> tuple[float, ...]:
    """The default horizons (0.5 .. 3 s by 0.5 s) the model can answer (its span; at least 0.5 s)."""
    lim = horizon_limit(model)
    return tuple(h for h in DEFAULT_HORIZONS if h <= lim + 1e-9) or DEFAULT_HORIZONS[:1]


def resolve_horizons(model, horizons=None) -> tuple[float, ...]:
    """``horizons`` checked against ``model`` (None: :func:`default_horizons`); a
    :class:`tracelab.errors.UsageError` names what to fix (a ModelError when the model lacks
    what prediction needs: :func:`check_model`)."""
    check_model(model)
    if horizons is None:
        horizons = default_horizons(model)
    return tuple(float(h) for h in check_horizons(model, horizons).tolist())


def session_options(sess, model, tau=None, train=None) -> tuple[dict, str]:
    """``(Predictor keyword arguments, components)`` a session provides for ``model``: along
    arc, the regime components (each cluster split into the training tracks that stopped
    and those that did not) and the standing-vehicle parameters measured on its training
    tracks; the calibration of its ``calibration.json`` (:mod:`tracelab.pipeline.uncertainty`,
    the factors at the horizons ``tau``); ``components`` is "regimes" or "clusters" (one
    component per cluster: a model file alone, or a time model). ``train``: a function returning the session's
    :func:`tracelab.pipeline.uncertainty.train_inputs` (read once for the calibration too)."""
    def there(name):  # whole, or in partitions (a distributed run)
        return sess.has(name) or bool(sess.parts(name))

    cal = options_of(sess.json(NAME), tau) if sess is not None and sess.has(NAME) else {}
    if sess is None or model.along != "arc" or not (there("trajectories.parquet") and there("clusters.parquet")):
        return cal, "clusters"
    tr = None
    if train is not None and there("tracks.parquet"):
        tr, traj, lab = train()
    else:
        traj, _ = sess.trajectories("train")
        _, ctbl = sess.clusters()
        key = {(s, i): c for s, i, c in zip(ctbl.column("source").to_pylist(), ctbl.column("track_id").to_pylist(),
                                            ctbl.column("cluster").to_pylist())}
        lab = np.array([key.get((str(s), str(i)), -1) for s, i in zip(traj.source, traj.track_id)], dtype=np.int64)
    kw = dict(cal)
    if lab.size and np.all(lab >= 0) and traj.values.shape[1:] == model.mean.shape[1:]:
        kw["regimes"] = (traj.values, lab)
    if there("tracks.parquet"):
        if tr is None:
            tr = sess.tracks("train")
            tr = tr[0] if isinstance(tr, tuple) else tr
        sp = standing_parameters(tr, float((model.arc.to_dict() if model.arc is not None else {}).get("speed", 1.0)))
        kw.update(wait_rate=sp["wait_rate"], accel=sp["accel"])
    return kw, "regimes" if "regimes" in kw else "clusters"


def make_predictor(model, tau, *, modes: int, capacity: int, options: dict | None = None) -> tuple[Predictor, str | None]:
    """``(Predictor, note)``: with the regime components of ``options`` when they factorise;
    when they do not (a component's covariance not positive definite), one component per
    cluster instead, and ``note`` says so (the run reports it; nothing is hidden)."""
    kw = dict(options or {})
    try:
        return Predictor(model, tau, max_modes=modes, capacity=capacity, **kw), None
    except np.linalg.LinAlgError as e:
        if components_of(kw) != "regimes":
            raise ModelError(f"the model's covariances do not factorise for prediction ({e}); re-create it with tracelab run") from None
        kw.pop("regimes", None)
        kw.pop("components", None)
        return (Predictor(model, tau, max_modes=modes, capacity=capacity, **kw),
                f"regime components not positive definite ({e}): one component per cluster instead")


def shared_components(model, options: dict) -> dict:
    """``options`` with the regime components of ``regimes`` computed once
    (:func:`tracelab.method.predict.gaussian.regime_components`, as :class:`Predictor` computes
    them; its ``components``), for the predictors of every batch; as given when the
    predictor would refuse the regimes (no arc-length t dimension, a joint covariance) or
    they do not decompose."""
    if "regimes" not in options or "components" in options or options.get("joint") is not None or "t" not in model.dims:
        return options
    try:
        comps = regime_components(model.mean, np.array(model.cov, dtype=np.float64), *options["regimes"], ti=model.dims.index("t"))
    except np.linalg.LinAlgError:  # as given: the first predictor meets it (make_predictor)
        return options
    return {**{k: v for k, v in options.items() if k != "regimes"}, "components": comps}


def components_of(options: dict) -> str:
    """"regimes" when the predictor options split the clusters into regimes (``regimes``, or
    their ``components`` computed elsewhere), else "clusters"."""
    return "regimes" if "regimes" in options or "components" in options else "clusters"


def _subset(pr, keep):
    return replace(pr, **{f.name: getattr(pr, f.name)[keep] for f in fields(pr)
                          if f.name != "horizons" and getattr(pr, f.name) is not None})  # (slice: None without sub-modes)


def replay_batch(P, sub, names, every: float, write) -> dict:
    """Feed the tracks ``sub`` frame by frame into the fresh predictor ``P`` (capacity at
    least ``len(sub)``), ``write(table)`` the rows of each frame (``predictions/1``; at most
    one observation per track every ``every`` seconds); returns per track whether it reached
    the model region (``reached``), and the rows, predicted observations and rows by status
    (``status``, over :data:`STATUS_NAMES`) written."""
    n = len(sub)
    reached = np.zeros(n, dtype=bool)
    rows = observations = 0
    counts = np.zeros(len(STATUS_NAMES), dtype=np.int64)
    t, x, y, mask = sub.padded()
    last = np.full(n, -np.inf)
    strings = track_strings(sub)  # converted once for every frame
    for i in range(t.shape[1]):
        ii = np.flatnonzero(mask[:, i])
        if ii.size == 0:
            continue
        pr = P.step(ii, t[ii, i], x[ii, i], y[ii, i])
        reached[ii] |= pr.movement[:, 0] >= 0
        keep = t[ii, i] >= last[ii] + every - 1e-9
        if not keep.any():
            continue
        last[ii[keep]] = t[ii[keep], i]
        part = pr if keep.all() else _subset(pr, keep)
        tbl = predictions_to_table(part, sub, names, strings)
        counts += np.bincount(part.status[part.weight > 0].ravel(), minlength=len(STATUS_NAMES))
        rows += tbl.num_rows
        observations += int(keep.sum())
        write(tbl)
    return {"reached": reached, "rows": rows, "observations": observations, "status": counts}


def predict_into(path, model, tracks, horizons, *, modes: int = PREDICT_DEFAULTS["modes"], every: float = 0.0,
                 options: dict | None = None, meta: dict | None = None, chunk: int | None = None,
                 schema_metadata: dict | None = None, advance=None, where: str = "the log",
                 classified=None) -> tuple[object, dict]:
    """Replay ``tracks`` through the predictor of ``model`` into the table ``path``
    (the session schema ``predictions/1`` with ``meta``; ``schema_metadata``: more
    key-value metadata). Returns ``(artifact, summary)``; the summary counts
    the tracks, those reaching the model region, rows, predicted observations and rows by
    status, and the predictor's time per step. Raises :class:`tracelab.errors.InputError`
    (nothing written) when no track reaches the model region. ``classified(idx, batch,
    recorder)``: called after each batch with the :class:`tracelab.method.align.online.Recorder`
    of the predictor's classifier (its ``replay(t_end)``: the classifier's own replay of the
    batch), for the classify stage's tables from the same replay."""
    n = len(tracks)
    tau = resolve_horizons(model, horizons)
    schema = predictions_schema()
    names = list(model.names)
    reached = np.zeros(n, dtype=bool)
    rows = observations = 0
    counts = np.zeros(len(STATUS_NAMES), dtype=np.int64)
    timing = {"classification": 0.0, "prediction": 0.0, "steps": 0}
    opts = shared_components(model, dict(options or {}))
    parts = list(batches(n, chunk))
    # regimes or clusters, decided once, by the first batch's predictor (which replays that batch)
    first, note = make_predictor(model, tau, modes=modes, capacity=max(parts[0].size if parts else 1, 1), options=opts)
    if note is not None:
        opts.pop("regimes", None)
        opts.pop("components", None)
    components = components_of(opts)
    meta = {**(meta or {}), "components": components}
    if schema_metadata and "tracelab" in schema_metadata:  # the predict command's description, the same
        schema_metadata = {**schema_metadata, "tracelab": json.dumps({**json.loads(schema_metadata["tracelab"]), "components": components})}
    with TableWriter(path, "predictions", schema, meta, extra=schema_metadata) as w:
        P = first
        for b, idx in enumerate(parts):
            if b:  # a fresh predictor of the same model and options, with the windows the last one made
                prev, P = P, make_predictor(model, tau, modes=modes, capacity=max(idx.size, 1), options=opts)[0]
                P.inc.adopt_windows(prev.inc)
            rec = Recorder(P.clf) if classified is not None else None
            sub = tracks.subset(idx)
            r = replay_batch(P, sub, names, every, w.write)
            if rec is not None:
                classified(idx, sub, rec)
            reached[idx] |= r["reached"]
            rows += r["rows"]
            observations += r["observations"]
            counts += r["status"]
            for k in ("classification", "prediction", "steps"):
                timing[k] += P.timing[k]
            if advance is not None:
                advance(idx.size)
        if n and not reached.any():  # nothing is written (the writer's temporary is removed)
            raise InputError(f"no track of {where} reaches the model region ({model.along} grid of the model); "
                             "predict tracks of the same scene as the model")
    return w.artifact, predict_summary(n, int(reached.sum()), rows, observations, tau, modes, every, counts, timing,
                                       components, note)


def predict_summary(n: int, reached: int, rows: int, observations: int, tau, modes: int, every: float, status,
                    timing: dict, components: str, note) -> dict:
    """The summary of :func:`predict_into` (a distributed run's predict stage: reduced from
    its partitions' counts)."""
    steps = max(timing["steps"], 1)
    return {"tracks": n, "tracks_in_model_region": int(reached), "rows": int(rows),
            "observations": int(observations), "horizons_s": list(tau), "max_modes": int(modes), "every_s": float(every),
            "status_rows": dict(zip(STATUS_NAMES, np.asarray(status).tolist())),
            "timing_ms_per_step": {k: 1e3 * timing[k] / steps for k in ("classification", "prediction")},
            "components": components, "note": note}


def predict_counts(s: dict) -> dict:
    """The ``predict`` stage's counts in the manifest, from a :func:`predict_summary`."""
    counts = {"tracks": s["tracks"], "rows": s["rows"], "observations": s["observations"],
              "tracks_in_model_region": s["tracks_in_model_region"], "horizons_s": s["horizons_s"],
              "components": s["components"], "status_rows": s["status_rows"], "ms_per_step": s["timing_ms_per_step"]}
    if s["note"]:
        counts["note"] = s["note"]
    return counts

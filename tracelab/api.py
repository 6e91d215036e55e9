"""The Python API, mirroring the CLI (for notebooks and scripts).

=========================================  =============================================
CLI                                        Python
=========================================  =============================================
``tracelab run LOG... --session S``        ``run(["LOG"], session="S", k=3, ...)``
``tracelab classify LOG --model M``        ``classify("LOG", "M", out="DIR")``
``tracelab predict LOG --model M``         ``predict("LOG", "M", out="DIR")``
``tracelab evaluate [--realistic]``        ``evaluate(realistic=True, ...)``
(prediction scores of a session)           ``score_predictions("S")``
``tracelab audit LOG_OR_SESSION...``       ``audit("S", ...)``
(a session directory)                      ``Session("S")``: artifacts, manifest
=========================================  =============================================

Example (runnable; it simulates its own data)::

    import tempfile, pathlib
    import pandas as pd
    import tracelab.api as tl
    from tracelab.synth.simulate import simulate
    from tracelab.ingest.tableio import write_detections, write_labels

    d = pathlib.Path(tempfile.mkdtemp())
    sim = simulate(n_tracks=300, seed=1)
    write_detections(d / "log.parquet", sim.detections)
    write_labels(d / "log.labels.csv", sim.labels)          # optional ground truth

    res = tl.run([d / "log.parquet"], session=d / "session", k=3)
    print(res.summary["clusters"], res.summary["accuracy"])  # 3 clusters, accuracy ~1.0

    s = tl.Session(d / "session")
    model = s.model()                                        # TrafficModel
    frames = pd.read_parquet(d / "session" / "classifications.parquet")
    traj, split = s.trajectories()                           # reconstructed, on the grid

    out = tl.classify(d / "log.parquet", d / "session", out=d / "replay")
    report = tl.audit(d / "session")
    print(report["sessions"][0]["calibration"]["inside"])    # near 0.95

    preds = pd.read_parquet(d / "session" / "predictions.parquet")  # the test tracks' predictions
    pout = tl.predict(d / "log.parquet", d / "session", out=d / "pred")  # any log, through the predictor
    scores = tl.score_predictions(d / "session")              # per horizon, moving / standing, baselines

Every function raises :class:`tracelab.errors.TracelabError` subclasses for bad input
(what the CLI prints as one line with exit code 2).
"""

from __future__ import annotations

from tracelab.experiments import predscore
from tracelab.experiments.evaluate import evaluate as _evaluate
from tracelab.method.stages import Params
from tracelab.pipeline import RUN_DEFAULTS, classify_log
from tracelab.pipeline import run as _run
from tracelab.pipeline.audit import audit as _audit
from tracelab.pipeline.predictlog import predict_log
from tracelab.session.directory import Session

__all__ = ["Session", "run", "classify", "predict", "evaluate", "score_predictions", "audit", "RUN_DEFAULTS"]


def run(logs=(), test=(), *, session=None, params=None, holdout=None, force=False, rrd=None, ingest_options=None,
        console=None, workers=None, scheduler=None, client=None, predictions=True, predict_every=None, predict_horizons=None,
        predict_calibration=True, **overrides):
    """``tracelab run``: see :func:`tracelab.pipeline.run.run`. Returns a
    :class:`~tracelab.pipeline.run.RunResult` (``.session``, ``.summary``, ``.report``).
    ``workers=N`` / ``scheduler="tcp://host:8786"`` / ``client=distributed.Client(...)``: on Dask.
    ``predictions=False``: no ``predictions.parquet`` (``--no-predictions``); ``predict_every``
    / ``predict_horizons`` / ``predict_calibration``: ``--predict-every`` / ``--predict-horizons`` /
    ``--no-calibration``."""
    return _run(logs, test, session=session, params=params, holdout=holdout, force=force, rrd=rrd,
                ingest_options=ingest_options, console=console, workers=workers, scheduler=scheduler, client=client,
                predictions=predictions, predict_every=predict_every, predict_horizons=predict_horizons,
                predict_calibration=predict_calibration, **overrides)


def classify(log, model, *, out=None, rule=None, ingest_options=None, console=None, workers=None, scheduler=None,
             client=None):
    """``tracelab classify``: see :func:`tracelab.pipeline.replay.classify_log`. ``model``: a
    ``model.npz``, a session directory or a :class:`~tracelab.method.model.TrafficModel`."""
    return classify_log(log, model, out=out, rule=rule, ingest_options=ingest_options, console=console,
                        workers=workers, scheduler=scheduler, client=client)


def audit(*targets, session=None, outlier_p: float = 1e-3, max_outliers: int = 50, console=None, **run_kwargs) -> dict:
    """``tracelab audit``: see :func:`tracelab.pipeline.audit.audit`. ``targets``: logs and/or
    session directories (or one list of them)."""
    if len(targets) == 1 and isinstance(targets[0], (list, tuple)):
        targets = tuple(targets[0])
    return _audit(list(targets), session=session, console=console, outlier_p=outlier_p, max_outliers=max_outliers, **run_kwargs)


def predict(log, model, *, out="tracelab-predict", horizons=None, modes: int = 6, every: float = 0.0, ingest_options=None) -> dict:
    """``tracelab predict``: every track of ``log`` through the trajectory predictor of
    ``model`` (a ``model.npz`` or a session directory) into ``OUT/predictions.parquet``
    (schema ``predictions/1``, docs/ARTIFACTS.md); returns the summary (``--json``)."""
    return predict_log(log, model, horizons=horizons, modes=modes, every=every, out=out, ingest_options=ingest_options)


def evaluate(*, approaches: int = 1, tracks: int = 1000, seed: int = 0, realistic: bool = False, along=("time",),
             params=None, plots_dir=None, prediction: bool = True) -> dict:
    """``tracelab evaluate``: the paper's experiment on simulated data (see
    :func:`tracelab.experiments.evaluate.evaluate`), with the trajectory prediction scores
    per parameterisation under ``runs[<along>]["prediction"]`` unless ``prediction`` is False."""
    along = (along,) if isinstance(along, str) else tuple(along)
    p = params if isinstance(params, Params) or params is None else Params.from_dict(dict(params))
    return _evaluate(approaches, tracks, seed, realistic, along, p, plots_dir, prediction=prediction)


def score_predictions(session, *, history: str = "window", baselines: bool = True) -> dict:
    """The trajectory prediction scores of a session of ``tracelab run`` with ground-truth
    labels, on its test tracks (the INTERACTION protocol: 1 s observed, 3 s predicted, every
    1 s; per horizon 1, 2, 3 s, moving and standing vehicles apart, with the baselines):
    see :mod:`tracelab.experiments.predscore`. ``warnings``: one line per group and horizon
    where the predictor's 95 % regions hold far fewer than 95 % of the true positions
    (:func:`tracelab.experiments.predscore.overconfident`). ``history="full"`` (vehicles
    followed from their first detection: what the session's predictions are) scores them
    with the session's ``calibration.json``; ``"window"`` (the benchmark's 1 s history) fits
    the scoring's own; ``calibration`` in the result says which."""
    s = session if isinstance(session, Session) else Session(session, create=False)
    res = predscore.score_session(s, history=history, baselines=baselines)
    res["warnings"] = predscore.overconfident(res)  # 95 % regions far too narrow for this data, named
    return res

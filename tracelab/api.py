"""The Python API, mirroring the CLI (for notebooks and scripts).

=========================================  =============================================
CLI                                        Python
=========================================  =============================================
``tracelab run LOG... --session S``        ``run(["LOG"], session="S", k=3, ...)``
``tracelab classify LOG --model M``        ``classify("LOG", "M", out="DIR")``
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

Every function raises :class:`tracelab.errors.TracelabError` subclasses for bad input
(what the CLI prints as one line with exit code 2).
"""

from __future__ import annotations

from tracelab.pipeline import RUN_DEFAULTS, classify_log
from tracelab.pipeline import run as _run
from tracelab.pipeline.audit import audit as _audit
from tracelab.session.directory import Session

__all__ = ["Session", "run", "classify", "audit", "RUN_DEFAULTS"]


def run(logs=(), test=(), *, session=None, params=None, holdout=None, force=False, rrd=None, ingest_options=None,
        console=None, workers=None, scheduler=None, client=None, **overrides):
    """``tracelab run``: see :func:`tracelab.pipeline.run.run`. Returns a
    :class:`~tracelab.pipeline.run.RunResult` (``.session``, ``.summary``, ``.report``).
    ``workers=N`` / ``scheduler="tcp://host:8786"`` / ``client=distributed.Client(...)``: on Dask."""
    return _run(logs, test, session=session, params=params, holdout=holdout, force=force, rrd=rrd,
                ingest_options=ingest_options, console=console, workers=workers, scheduler=scheduler, client=client,
                **overrides)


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

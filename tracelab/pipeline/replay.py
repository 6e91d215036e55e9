"""``tracelab classify``: replay the tracks of a log frame by frame through the online
classifier of a model (a ``model.npz`` or a session), with the same writers as the
session's classify stage."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracelab.errors import InputError, ModelError
from tracelab.method import stages
from tracelab.method.align.online import UNDECIDED, UNKNOWN
from tracelab.method.model import TrafficModel, load_model
from tracelab.method.stages import Params
from tracelab.pipeline.distributed import driver, engine
from tracelab.pipeline.inputs import Input, read_input
from tracelab.pipeline.report import cluster_map, score
from tracelab.pipeline.run import Quiet
from tracelab.pipeline.steps import classify_into
from tracelab.session.directory import Session, is_session

__all__ = ["classify_log", "ClassifyResult", "load_model_or_session", "params_of_model"]


@dataclass
class ClassifyResult:
    """What :func:`classify_log` returns: the summary (the same as ``--json``), the paths
    written and the final decision table (pyarrow)."""

    summary: dict
    classifications: Path
    final: Path
    final_table: object = None


def load_model_or_session(path) -> tuple[TrafficModel, Session | None]:
    """``(TrafficModel, Session or None)`` from a ``model.npz`` or a session directory."""
    path = Path(path)
    if path.is_dir():
        if not is_session(path):
            raise ModelError(f"{path} is a directory but not a tracelab session (no manifest.json)")
        sess = Session(path, create=False)
        with sess.reading():  # the manifest as of now, complete, no run writing
            if not sess.has("model.npz"):
                raise ModelError(f"session {path} has no model yet; run tracelab run --session {path}")
            model = sess.model()
            k = ((sess.stage("cluster") or {}).get("counts") or {}).get("k")
            if k is not None and k != model.k:
                raise ModelError(f"session {path}: its model has {model.k} clusters, its clustering {k}; they come "
                                 "from different runs: run tracelab run again")
            return model, sess
    return load_model(path), None


def params_of_model(model: TrafficModel, **overrides) -> Params:
    """The method parameters a model was built with (its grid's ``along``), overrides
    (None values ignored) applied."""
    names = {f.name for f in dataclasses.fields(Params)}
    method = dict((model.params or {}).get("method") or {})
    method = {k: v for k, v in method.items() if k in names}
    method["along"] = model.along
    method.update({k: v for k, v in overrides.items() if v is not None})
    return Params.from_dict(method)


def classify_log(log, model, *, out=None, rule: str | None = None, ingest_options: dict | None = None, console=None,
                 workers: int | None = None, scheduler: str | None = None, client=None) -> ClassifyResult:
    """Replay the tracks of ``log`` frame by frame through the online classifier of
    ``model`` (a ``model.npz``, a session directory or a TrafficModel). Writes
    ``OUT/classifications.parquet`` (per frame) and ``OUT/final.parquet`` (per track).
    ``workers`` / ``scheduler`` / ``client``: the batches of tracks replayed as Dask tasks,
    the per-frame table then partitioned, ``OUT/classifications/part-B.parquet``."""
    con = console or Quiet()
    sess = None
    model_name = str(model) if isinstance(model, (str, os.PathLike)) else "(in memory)"
    cmap = {}
    if isinstance(model, (str, os.PathLike)):
        model, sess = load_model_or_session(model)
        if sess is not None and sess.has("clusters.parquet"):
            cmap = cluster_map(sess)  # of the same run as the model (else refused: Session.reading)
    p = params_of_model(model, rule=rule)
    path = Path(log)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    out = Path(out) if out is not None else Path("tracelab-classify")
    out.mkdir(parents=True, exist_ok=True)
    det, summary, labels = read_input(Input("test", path, path.name, "", 0), ingest_options or {})
    tracks, rep = stages.preprocess(det, p)
    n_in = det.n_tracks()
    del det
    n = len(tracks)
    movement = None
    if labels and cmap:
        movement = np.array([labels.get(i, "") for i in tracks.track_id.tolist()], dtype=object)
    dist = {"workers": workers, "scheduler": scheduler, "client": client}
    if engine.wanted(**dist):
        with engine.engine(console=con, **dist) as c:
            arts, final, frames, ftbl = driver.classify_on(c, con, out, model, tracks, p, movement, cmap)
    else:
        with con.progress("classify", total=n) as adv:
            arts, final, frames, ftbl = classify_into(out, model, tracks, p, movement, cmap, adv)
    accuracy = score(final, movement, cmap=cmap)["accuracy"] if movement is not None else None
    counts = np.bincount(final[final >= 0], minlength=model.k).tolist() if n else [0] * model.k
    cls_path = out / ("classifications" if engine.wanted(**dist) else arts[0].name)
    final_path = out / arts[-1].name
    summary_out = {
        "log": str(path), "model": model_name, "tracks_in": int(n_in), "tracks": n, "frames": frames,
        "preprocess": rep.counts, "decisions": {model.names[c]: counts[c] for c in range(model.k)},
        "accuracy": accuracy, "rule": p.rule, "along": p.along,
        "outputs": {"classifications": str(cls_path), "final": str(final_path)},
        "unknown": int(np.sum(final == UNKNOWN)), "undecided": int(np.sum(final == UNDECIDED)),
        "final": [{"source": s, "track_id": i, "decision": int(d),
                   "name": model.names[d] if d >= 0 else "unknown" if d == UNKNOWN else None}
                  for s, i, d in zip(tracks.source.tolist(), tracks.track_id.tolist(), final.tolist())],
    }
    return ClassifyResult(summary_out, cls_path, final_path, ftbl)


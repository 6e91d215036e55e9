"""The levelX drone datasets (inD, rounD, exiD): what a recording's files beside its
``NN_tracks.csv`` say (:mod:`tracelab.ingest.table` reads the tracks with its ``levelx``
preset): the frame rate and location of ``NN_recordingMeta.csv`` and the road-user class of
each track in ``NN_tracksMeta.csv``, whose non-vehicles are skipped and counted by default."""

from __future__ import annotations

import builtins
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from tracelab.ingest.summary import Summary

__all__ = ["VEHICLE_CLASSES", "sibling", "track_classes", "recording_meta", "frame_rate_of", "of_classes"]

#: the levelX classes kept by default: vehicles (pedestrians and bicycles move elsewhere and
#: otherwise; ``classes=all`` keeps every class)
VEHICLE_CLASSES = ("car", "truck_bus", "truck", "bus", "van", "trailer", "motorcycle")


def sibling(path: Path, what: str) -> Path | None:
    """``NN_<what>.csv`` beside a levelX ``NN_tracks.csv`` (None when absent)."""
    name = Path(path).name
    if "tracks" not in name:
        return None
    p = Path(path).with_name(name.replace("tracks", what, 1).split(".")[0] + ".csv")
    return p if p.is_file() and p.name != name else None


def track_classes(path: Path) -> tuple[dict[str, str] | None, str | None]:
    """``({trackId: class}, file name)`` of the levelX tracks meta beside a tracks table
    (``NN_tracksMeta.csv``, its ``trackId`` and ``class`` columns), or ``(None, None)``."""
    meta = sibling(path, "tracksMeta")
    if meta is None:
        return None, None
    try:
        tbl = pacsv.read_csv(meta, convert_options=pacsv.ConvertOptions(include_columns=["trackId", "class"]))
    except (pa.ArrowInvalid, OSError, KeyError):
        return None, None
    ids = [str(int(v)) if isinstance(v, float) and v == int(v) else str(v) for v in tbl.column("trackId").to_pylist()]
    return dict(zip(ids, [str(c) for c in tbl.column("class").to_pylist()])), meta.name


def recording_meta(path: Path) -> tuple[dict, str | None]:
    """``({column: value}, file name)`` of the levelX recording meta beside a tracks table
    (``00_tracks.csv`` -> ``00_recordingMeta.csv``: its first row, as strings), or
    ``({}, None)`` when there is none."""
    meta = sibling(path, "recordingMeta")
    if meta is None:
        return {}, None
    try:
        with builtins.open(meta, encoding="utf-8", errors="replace") as f:
            head, row = f.readline(), f.readline()
    except OSError:
        return {}, None
    return dict(zip([c.strip() for c in head.split(",")], [v.strip() for v in row.split(",")])), meta.name


def frame_rate_of(meta: dict) -> float | None:
    """The positive ``frameRate`` of a recording meta (:func:`recording_meta`), else None."""
    try:
        fr = float(meta["frameRate"])
    except (KeyError, ValueError):
        return None
    return fr if fr > 0 else None


def of_classes(lay: dict, path: Path, t, ids, x, y, summary: Summary, base: str):
    """The rows of tracks whose class (``lay["track_class"]``) is kept; the others skipped,
    counted per class (``class_<name>``) and warned once."""
    u, inv = np.unique(ids.astype(str), return_inverse=True)
    cls = np.array([lay["track_class"].get(i, "unknown") for i in u.tolist()], dtype=object)
    ok_u = np.array([c in lay["keep_classes"] for c in cls.tolist()], dtype=bool)
    ok = ok_u[inv]
    if not ok.all():
        for c in sorted(set(cls[~ok_u].tolist())):
            summary.skip(f"class_{c}", int(np.sum(~ok & (cls[inv] == c))), topic=base)
        summary.warn(f"{path.name}: road users other than {', '.join(sorted(lay['keep_classes']))} skipped (classes from "
                     f"{lay['classes_from']}; --ingest-option classes=all keeps every class)", once_key="classes:" + str(path))
    return t[ok], ids[ok], x[ok], y[ok]

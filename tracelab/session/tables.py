"""Session tables: Parquet with versioned schemas, and the conversions of the pipeline's
values (tracks, trajectories, clusters, labels, classifications, final decisions) to and from
them.

Every table is plain Parquet that pandas, polars and duckdb read as it is. Its key-value
metadata carries ``tracelab.schema`` = ``"<kind>/<version>"`` (e.g. ``"tracks/1"``) and,
where a reader needs more than the columns (the model grid, cluster names),
``tracelab.meta`` = a JSON object. The schemas are documented in ``docs/ARTIFACTS.md``;
a reader here refuses a table of another kind or version with :class:`FormatError`.
Tables are written through :class:`tracelab.session.files.AtomicFile` (crash safe, hashed):
whole by :func:`write_table`, chunk by chunk (bounded memory) by :class:`TableWriter`.

Per-track tables carry ``source`` and ``track_id`` (both strings; a track is the pair).
"""

from __future__ import annotations

import json
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from tracelab.data.detections import Tracks
from tracelab.data.grid import GRID_COLUMNS, Grid
from tracelab.data.jsonsafe import dumps
from tracelab.data.status import STATUS_NAMES
from tracelab.errors import FormatError
from tracelab.method.classify import Replay
from tracelab.method.cluster import ClusterResult
from tracelab.method.stages import Trajectories
from tracelab.session.encoding import parquet_options
from tracelab.session.files import Artifact, AtomicFile

__all__ = [
    "SCHEMA_KEY",
    "META_KEY",
    "VERSIONS",
    "write_table",
    "as_read",
    "TableWriter",
    "read_table",
    "table_meta",
    "tracks_to_table",
    "tracks_from_table",
    "trajectories_to_table",
    "trajectories_from_table",
    "clusters_to_table",
    "clusters_from_table",
    "labels_to_table",
    "labels_from_table",
    "classifications_schema",
    "classifications_meta",
    "classifications_to_table",
    "replay_from_table",
    "final_to_table",
    "predictions_schema",
    "predictions_to_table",
    "track_strings",
]

SCHEMA_KEY = "tracelab.schema"
META_KEY = "tracelab.meta"
#: schema version of every table kind (bump on any incompatible change)
VERSIONS = {
    "detections": 1,  # written by tracelab.ingest.tableio (t, track_id, x, y, source)
    "labels": 1,
    "tracks": 1,
    "trajectories": 1,
    "clusters": 1,
    "classifications": 1,
    "final": 1,
    "predictions": 1,  # tracelab run (the test tracks) and tracelab predict --out
}


def _schema_md(kind: str, meta: dict | None) -> dict:
    md = {SCHEMA_KEY: f"{kind}/{VERSIONS[kind]}"}
    if meta is not None:
        md[META_KEY] = dumps(meta, indent=None)
    return md


def _with_md(table: pa.Table, kind: str, meta: dict | None) -> pa.Table:
    md = dict(table.schema.metadata or {})
    md.update({k.encode(): v.encode() for k, v in _schema_md(kind, meta).items()})
    return table.replace_schema_metadata(md)


def write_table(path, table: pa.Table, kind: str, meta: dict | None = None) -> Artifact:
    """Write ``table`` as Parquet of schema ``kind`` atomically; returns its record."""
    path = Path(path)
    if kind != "detections" or SCHEMA_KEY.encode() not in (table.schema.metadata or {}):
        table = _with_md(table, kind, meta)
    with AtomicFile(path, f"{kind}/{VERSIONS[kind]}") as af:
        with af.open() as f:
            pq.write_table(table, f, compression="zstd", **parquet_options(table.schema))
    return af.artifact


def as_read(table: pa.Table, kind: str, meta: dict | None = None) -> tuple[pa.Table, dict]:
    """What :func:`read_table` returns of the file ``write_table(path, table, kind, meta)``
    writes, without reading it: the table with the schema metadata written, and ``meta`` as
    the file holds it (through its JSON)."""
    if kind != "detections" or SCHEMA_KEY.encode() not in (table.schema.metadata or {}):
        table = _with_md(table, kind, meta)
    return table, _check_kind(table, kind, kind)


#: rows per Parquet row group of a :class:`TableWriter` (what it holds at most before writing)
ROW_GROUP_ROWS = 65_536


class TableWriter:
    """The streaming table writer (bounded memory), atomic like every artifact:
    ``with TableWriter(path, kind, schema, meta) as w: w.write(batch_table)``; ``w.artifact``
    afterwards. ``kind`` None keeps ``schema``'s own metadata (no session schema is
    recorded); ``fmt`` "parquet" (``compression``, default zstd) or "csv". ``extra``: more
    key-value metadata (strings) beside the session schema's. ``keep``: also hold the tables
    written while they add up to at most this many rows (:meth:`kept`; 0: none)."""

    def __init__(self, path, kind: str | None, schema: pa.Schema, meta: dict | None = None, *, fmt: str = "parquet",
                 compression: str = "zstd", extra: dict | None = None, keep: int = 0):
        self.path = Path(path)
        self.kind = kind
        if kind is not None:
            md = {**(extra or {}), **_schema_md(kind, meta)}
            schema = schema.with_metadata({k.encode(): v.encode() for k, v in md.items()})
        self.schema = schema
        self._file = AtomicFile(self.path, f"{kind}/{VERSIONS[kind]}" if kind is not None else None)
        self.tmp = self._file.tmp
        self._f = self._file.open()
        self._pending: list = []  # tables written but not yet flushed (write)
        self._pending_rows = 0
        # the Parquet row groups' thread (True: made at the first; None: written by the caller)
        self._thread: ThreadPoolExecutor | bool | None = fmt == "parquet" or None
        self._busy: Future | None = None  # the row group being written
        if fmt == "csv":
            self._w = pacsv.CSVWriter(self._f, schema)
        elif fmt == "parquet":
            self._w = pq.ParquetWriter(self._f, schema, compression=compression, **parquet_options(schema))
        else:
            raise ValueError(f"unknown table format {fmt!r}")
        self.artifact: Artifact | None = None
        self._keep, self._kept, self._kept_rows = int(keep), ([] if keep > 0 else None), 0

    def write(self, table: pa.Table) -> None:
        """Append ``table``'s rows. Small tables are gathered (at most :data:`ROW_GROUP_ROWS`
        rows held) and written together, as one Parquet row group: a replay writes a few rows per
        frame, and a row group per frame made files several times larger and tens of times
        slower to read. A Parquet row group is encoded and written on a thread of this writer
        while the caller goes on (Arrow releases the GIL: on two cores the encoding overlaps the
        caller's work), in order, one at a time; its error is raised by the next write or the
        close. With ``keep``, the tables are also held (:meth:`kept`)."""
        t = table.cast(self.schema)
        self._pending.append(t)
        self._pending_rows += t.num_rows
        if self._pending_rows >= ROW_GROUP_ROWS:
            self._flush()
        if self._kept is not None:
            self._kept_rows += t.num_rows
            if self._kept_rows <= self._keep:
                self._kept.append(t)
            else:  # too many to hold: none
                self._kept = None

    def _flush(self) -> None:
        if self._pending:
            t = pa.concat_tables(self._pending)
            self._pending, self._pending_rows = [], 0
            self._wait()
            if self._thread is None:  # CSV: written here (pyarrow's CSV writer calls back into Python)
                self._w.write_table(t)
                return
            if self._thread is True:
                self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracelab-table")
            self._busy = self._thread.submit(self._w.write_table, t)

    def _wait(self) -> None:
        """Wait for the row group being written (its error raised here)."""
        if self._busy is not None:
            busy, self._busy = self._busy, None
            busy.result()

    def kept(self) -> pa.Table | None:
        """The whole table written (its schema with the metadata written), when ``keep``
        held every row; else None."""
        if self._kept is None:
            return None
        return pa.concat_tables(self._kept) if self._kept else self.schema.empty_table()

    def _close(self, exc_type=None, exc=None, tb=None) -> None:
        if exc_type is None:
            try:
                self._flush()
                self._wait()
            except BaseException as e:  # nothing half-written appears under the final name
                self._pending = []
                self._close(type(e), e, e.__traceback__)
                raise
        self._pending = []
        try:
            try:
                self._wait()  # (failing: the file is given up anyway)
            except BaseException:
                pass
            finally:
                if not isinstance(self._thread, (bool, type(None))):
                    self._thread.shutdown()
                self._thread = None
            self._w.close()
        finally:
            self._f.close()
            self._file.__exit__(exc_type, exc, tb)
        self.artifact = self._file.artifact

    def close(self) -> Artifact:
        """Finish: the file appears under its final name; returns its Artifact."""
        self._close()
        return self.artifact

    def abort(self) -> None:
        """Give up: the temporary is removed, the final name untouched."""
        self._close(RuntimeError, None, None)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self._close(exc_type, exc, tb)
        return False


def _check_kind(tbl: pa.Table, kind: str, where: str) -> dict:
    md = tbl.schema.metadata or {}
    got = md.get(SCHEMA_KEY.encode(), b"").decode(errors="replace")
    want = f"{kind}/{VERSIONS[kind]}"
    if got != want:
        raise FormatError(f"{where}: schema {got or 'none'!r} is not {want!r}; re-create it with tracelab run")
    raw = md.get(META_KEY.encode())
    return json.loads(raw) if raw else {}


def read_table(source, kind: str, where: str | None = None) -> tuple[pa.Table, dict]:
    """Read a Parquet artifact (a path or bytes) of schema ``kind``: ``(table, meta)``."""
    where = where or (str(source) if not isinstance(source, (bytes, bytearray)) else kind)
    try:
        # one file: ParquetFile reads it as read_table does, without importing pyarrow.dataset
        # (and pandas with it: 0.7 s of CPU, once per process)
        tbl = pq.ParquetFile(pa.BufferReader(source) if isinstance(source, (bytes, bytearray)) else source).read()
    except (pa.ArrowInvalid, OSError) as e:
        raise FormatError(f"{where}: not a readable Parquet file ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    return tbl, _check_kind(tbl, kind, where)


def table_meta(path) -> tuple[str | None, dict]:
    """``(schema, meta)`` of a Parquet file without reading its data."""
    md = pq.read_schema(path).metadata or {}
    raw = md.get(META_KEY.encode())
    s = md.get(SCHEMA_KEY.encode())
    return (s.decode() if s else None), (json.loads(raw) if raw else {})


# --------------------------------------------------------------------------- helpers
def _str(a, take=None) -> pa.Array:
    """A string array of ``a`` (``a[take]`` when ``take`` is given: the few distinct values
    converted once, then gathered, instead of converting every repeated string)."""
    a = np.asarray(a, dtype=object)
    arr = pa.array(a, pa.string()) if a.size else pa.array([], pa.string())
    return arr if take is None else arr.take(pa.array(np.asarray(take, dtype=np.int64)))


def _np_str(col) -> np.ndarray:
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=object)


def _np(col, dtype=np.float64) -> np.ndarray:
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=dtype)


def _runs(source: np.ndarray, track_id: np.ndarray) -> np.ndarray:
    """Start rows of the runs of equal (source, track_id) in a row-ordered table."""
    n = source.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    change = np.ones(n, dtype=bool)
    change[1:] = (source[1:] != source[:-1]) | (track_id[1:] != track_id[:-1])
    return np.flatnonzero(change)


# --------------------------------------------------------------------------- tracks
def tracks_to_table(tracks, split: np.ndarray | None = None) -> pa.Table:
    """``tracks/1``: one row per point of the preprocessed tracks, track after track:
    source, track_id, split ("train"/"test"), t [s since the track's start], x, y, t0
    [s, add to t for the log's clock]."""
    rt = tracks.row_track()
    split = np.full(len(tracks), "train", dtype=object) if split is None else np.asarray(split, dtype=object)
    return pa.table({
        "source": _str(tracks.source, rt),
        "track_id": _str(tracks.track_id, rt),
        "split": _str(split, rt),
        "t": pa.array(tracks.t, pa.float64()),
        "x": pa.array(tracks.x, pa.float64()),
        "y": pa.array(tracks.y, pa.float64()),
        "t0": pa.array(tracks.t0[rt], pa.float64()),
    })


def _arrow_runs(a: pa.ChunkedArray, b: pa.ChunkedArray) -> np.ndarray:
    """:func:`_runs` of two Arrow string columns, compared in Arrow (no Python strings)."""
    n = len(a)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    change = pc.or_(pc.not_equal(a.slice(1), a.slice(0, n - 1)), pc.not_equal(b.slice(1), b.slice(0, n - 1)))
    ch = np.asarray(change.to_numpy(zero_copy_only=False), dtype=bool)
    return np.concatenate([[0], np.flatnonzero(ch) + 1]).astype(np.int64)


def tracks_from_table(tbl: pa.Table):
    """``(Tracks, split)`` from a ``tracks/1`` table (track order preserved); the string
    columns are compared in Arrow and only each track's first row converted."""
    scol, tcol = tbl.column("source"), tbl.column("track_id")
    starts = _arrow_runs(scol, tcol)
    first = pa.array(starts, pa.int64())
    offsets = np.append(starts, len(scol)).astype(np.int64)
    t0 = _np(tbl.column("t0"))
    tracks = Tracks(
        _np(tbl.column("t")), _np(tbl.column("x")), _np(tbl.column("y")), offsets,
        _np_str(scol.take(first)), _np_str(tcol.take(first)), t0[starts] if starts.size else np.zeros(0),
    )
    return tracks, _np_str(tbl.column("split").take(first))


# --------------------------------------------------------------------------- trajectories
def _grid_col(along: str) -> str:
    return GRID_COLUMNS[along]


def trajectories_to_table(traj, split: np.ndarray | None = None) -> pa.Table:
    """``trajectories/1``: one row per track and grid point: source, track_id, split, i
    (grid index), t or s (the grid coordinate: seconds, or metres of arc length), one column
    per dimension (x, y[, t]) with the posterior mean, var_<dim> its variance, valid, and the
    track's fitted hyperparameters theta_x, theta_y, sigma2_x, sigma2_y, loglik_x, loglik_y
    (repeated on each of its rows). The grid and dims are in the metadata."""
    B, D, N = traj.values.shape
    gc = _grid_col(traj.grid.along)
    if gc in traj.dims:
        raise ValueError(f"dimension name {gc!r} collides with the grid column")
    rep = lambda a: np.repeat(np.asarray(a), N)  # noqa: E731
    split = np.full(B, "train", dtype=object) if split is None else np.asarray(split, dtype=object)
    rows = np.repeat(np.arange(B), N)
    cols = {
        "source": _str(traj.source, rows) if B else _str([]),
        "track_id": _str(traj.track_id, rows) if B else _str([]),
        "split": _str(split, rows) if B else _str([]),
        "i": pa.array(np.tile(np.arange(N, dtype=np.int32), B), pa.int32()),
        gc: pa.array(np.tile(traj.grid.values, B), pa.float64()),
    }
    for j, d in enumerate(traj.dims):
        cols[d] = pa.array(traj.values[:, j, :].reshape(-1), pa.float64())
    for j, d in enumerate(traj.dims):
        cols[f"var_{d}"] = pa.array(traj.var[:, j, :].reshape(-1), pa.float64())
    cols["valid"] = pa.array(np.asarray(traj.valid, dtype=bool).reshape(-1), pa.bool_())
    for name in ("theta", "sigma2", "loglik"):
        a = np.asarray(getattr(traj, name), dtype=np.float64)
        for j, d in enumerate(("x", "y")):
            cols[f"{name}_{d}"] = pa.array(rep(a[:, j]), pa.float64())
    extra_json = {}
    for k, v in traj.extra.items():
        if isinstance(v, np.ndarray) and v.shape == (B,) and v.dtype.kind in "fiub":
            cols[f"extra_{k}"] = pa.array(rep(v))
        elif isinstance(v, np.ndarray) and v.shape == (B, N) and v.dtype.kind in "fiub":
            cols[f"extra_{k}"] = pa.array(v.reshape(-1))
        else:
            extra_json[k] = _jsonable(v)
    tbl = pa.table(cols)
    meta = {"grid": traj.grid.to_dict(), "dims": list(traj.dims), "n": N, "extra": extra_json}
    return tbl, meta


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return {"__ndarray__": v.tolist(), "dtype": str(v.dtype)}
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    return v


def _unjson(v):
    if isinstance(v, dict) and "__ndarray__" in v:
        return np.asarray(v["__ndarray__"], dtype=v["dtype"])
    return v


def trajectories_from_table(tbl: pa.Table, meta: dict, split: str | None = None):
    """``(Trajectories, split)``; ``split`` "train"/"test" keeps only those tracks (the rows
    ``tbl.filter`` would keep, selected column by column from the columns read: the table
    itself is not copied)."""
    rows = None  # the rows kept (all: None)
    if split is not None:
        rows = np.asarray(pc.fill_null(pc.equal(tbl.column("split"), split), False).to_numpy(zero_copy_only=False), dtype=bool)
    grid = Grid.from_dict(meta["grid"])
    dims = tuple(meta["dims"])
    N = int(meta["n"])
    R = tbl.num_rows if rows is None else int(np.count_nonzero(rows))
    B = R // N

    def kept(a):
        return a if rows is None else a[rows]

    def per_row(name, dtype=np.float64):
        return kept(_np(tbl.column(name), dtype)).reshape(B, N)

    values = np.stack([per_row(d) for d in dims], axis=1) if B else np.zeros((0, len(dims), N))
    var = np.stack([per_row(f"var_{d}") for d in dims], axis=1) if B else np.zeros((0, len(dims), N))
    valid = per_row("valid", bool) if B else np.zeros((0, N), dtype=bool)

    # each track's first row, in the table
    first = np.arange(B) * N if rows is None else np.flatnonzero(rows)[np.arange(B) * N]

    def hyp(name):
        return np.stack([_np(tbl.column(f"{name}_{d}"))[first] for d in ("x", "y")], axis=1) if B else np.zeros((0, 2))

    extra = {k: _unjson(v) for k, v in meta.get("extra", {}).items()}
    for c in tbl.column_names:
        if c.startswith("extra_"):
            a = kept(tbl.column(c).to_numpy(zero_copy_only=False)).reshape(B, N)
            extra[c[6:]] = a[:, 0] if np.all(a == a[:, :1]) else a
    take = pa.array(first, pa.int64())  # only those strings converted
    source = _np_str(tbl.column("source").take(take)) if B else np.zeros(0, dtype=object)
    tid = _np_str(tbl.column("track_id").take(take)) if B else np.zeros(0, dtype=object)
    spl = _np_str(tbl.column("split").take(take)) if B else np.zeros(0, dtype=object)
    traj = Trajectories(grid, dims, values, var, valid, hyp("theta"), hyp("sigma2"), hyp("loglik"), source, tid, extra)
    return traj, spl


# --------------------------------------------------------------------------- clusters / labels
def clusters_to_table(source, track_id, result, movement=None) -> tuple[pa.Table, dict]:
    """``clusters/1``: one row per training track: source, track_id, cluster (int32)
    [, movement (ground truth, when labels exist)]. Metadata: k, centers, silhouette."""
    cols = {"source": _str(source), "track_id": _str(track_id), "cluster": pa.array(np.asarray(result.labels, dtype=np.int32))}
    if movement is not None:
        cols["movement"] = _str(movement)
    meta = {
        "k": int(result.k),
        "centers": np.asarray(result.centers).tolist(),
        "silhouette": {str(k): float(v) for k, v in result.silhouette.items()},
        "features": ["x_start", "y_start", "x_end", "y_end"],
    }
    return pa.table(cols), meta


def clusters_from_table(tbl: pa.Table, meta: dict) -> ClusterResult:
    return ClusterResult(
        _np(tbl.column("cluster"), np.int64), int(meta["k"]), np.asarray(meta["centers"], dtype=np.float64),
        {int(k): float(v) for k, v in meta.get("silhouette", {}).items()},
    )


def labels_to_table(source, track_id, movement) -> pa.Table:
    """``labels/1``: ground truth, one row per labelled track: source, track_id, movement."""
    return pa.table({"source": _str(source), "track_id": _str(track_id), "movement": _str(movement)})


def labels_from_table(tbl: pa.Table) -> dict[tuple[str, str], str]:
    return dict(zip(zip(tbl.column("source").to_pylist(), tbl.column("track_id").to_pylist()), tbl.column("movement").to_pylist()))


# --------------------------------------------------------------------------- classifications
def classifications_schema(k: int, t: int) -> pa.Schema:
    fields = [
        ("source", pa.string()), ("track_id", pa.string()), ("t", pa.float64()), ("t_log", pa.float64()),
        ("k", pa.int32()), ("decision", pa.int32()), ("final", pa.bool_()),
    ]
    fields += [(f"d_{c}", pa.float64()) for c in range(k)]
    fields += [(f"thr_{i}", pa.float64()) for i in range(t)]
    return pa.schema(fields)


def classifications_meta(model) -> dict:
    return {
        "clusters": {str(c): model.names[c] if c < len(model.names) else f"c{c}" for c in range(model.k)},
        "thresholds": [{"column": f"thr_{i}", "default": int(a), "other": int(b)} for i, (a, b) in enumerate(model.thr_pairs.tolist())],
        "along": model.grid.along,
    }


def classifications_to_table(replay, tracks, offset: int = 0) -> pa.Table:
    """``classifications/1``: one row per frame of every replayed track (and one final row
    per track at the end of the grid, ``final`` True): source, track_id, t (since the track's
    start), t_log (log clock), k (grid points filled), decision (cluster id), final,
    d_<c> (distance to cluster c), thr_<i> (distance to threshold distribution i)."""
    tr = np.asarray(replay.track) - offset
    K = replay.distances.shape[1]
    T = replay.thresholds.shape[1]
    cols = {
        "source": _str(tracks.source, tr), "track_id": _str(tracks.track_id, tr),
        "t": pa.array(replay.t, pa.float64()), "t_log": pa.array(replay.t + tracks.t0[tr], pa.float64()),
        "k": pa.array(np.asarray(replay.k, dtype=np.int32)), "decision": pa.array(np.asarray(replay.decision, dtype=np.int32)),
        "final": pa.array(np.asarray(replay.final, dtype=bool)),
    }
    for c in range(K):
        cols[f"d_{c}"] = pa.array(replay.distances[:, c], pa.float64())
    for i in range(T):
        cols[f"thr_{i}"] = pa.array(replay.thresholds[:, i], pa.float64())
    return pa.table(cols, schema=classifications_schema(K, T))


def replay_from_table(tbl: pa.Table, tracks):
    """A :class:`tracelab.method.classify.Replay` (track indices into ``tracks``) from a
    ``classifications/1`` table."""
    index = {(s, i): j for j, (s, i) in enumerate(zip(tracks.source.tolist(), tracks.track_id.tolist()))}
    src = _np_str(tbl.column("source"))
    tid = _np_str(tbl.column("track_id"))
    starts = _runs(src, tid)
    lengths = np.diff(np.append(starts, src.shape[0]))
    try:
        tix = np.array([index[(src[s], tid[s])] for s in starts], dtype=np.int64)
    except KeyError as e:
        raise FormatError(f"classifications table names a track not among the test tracks: {e}") from None
    track = np.repeat(tix, lengths)
    dcols = sorted((c for c in tbl.column_names if c.startswith("d_")), key=lambda c: int(c[2:]))
    tcols = sorted((c for c in tbl.column_names if c.startswith("thr_")), key=lambda c: int(c[4:]))
    R = tbl.num_rows
    dist = np.stack([_np(tbl.column(c)) for c in dcols], axis=1) if dcols else np.zeros((R, 0))
    thr = np.stack([_np(tbl.column(c)) for c in tcols], axis=1) if tcols else np.zeros((R, 0))
    return Replay(track, _np(tbl.column("t")), _np(tbl.column("k"), np.int64), dist, thr,
                  _np(tbl.column("decision"), np.int64), _np(tbl.column("final"), bool))


def final_to_table(tracks, final: np.ndarray, names: list[str], movement=None, predicted=None,
                   classification_time=None) -> pa.Table:
    """``final/1``: one row per test track: source, track_id, decision (cluster id), name
    (the cluster's name) [, movement (truth), predicted (the decision's movement),
    correct, classification_time (s; NaN when it never settled on the truth)]."""
    final = np.asarray(final, dtype=np.int64)
    nm = np.array([names[c] if 0 <= c < len(names) else "" for c in final.tolist()], dtype=object)
    cols = {"source": _str(tracks.source), "track_id": _str(tracks.track_id), "decision": pa.array(final.astype(np.int32)),
            "name": _str(nm)}
    if movement is not None:
        movement = np.asarray(movement, dtype=object)
        predicted = np.asarray(predicted, dtype=object)
        cols["movement"] = _str(movement)
        cols["predicted"] = _str(predicted)
        cols["correct"] = pa.array((movement == predicted) & (movement != ""), pa.bool_())
        ct = np.asarray(classification_time, dtype=np.float64)
        cols["classification_time"] = pa.array(np.where(np.isfinite(ct), ct, np.nan), pa.float64())
    return pa.table(cols)


def predictions_schema() -> pa.Schema:
    """``predictions/1``: one row per (observation, mode, horizon) of the trajectory
    predictor (docs/ARTIFACTS.md): source, track_id, t (the observation's log time),
    horizon_s, mode (0 = most probable), movement (the mode's cluster name, "" for
    no_model), weight, x, y (mean at t + horizon_s), cov_xx, cov_xy, cov_yy, status."""
    f64 = pa.float64()
    return pa.schema([("source", pa.string()), ("track_id", pa.string()), ("t", f64), ("horizon_s", f64), ("mode", pa.int32()),
                      ("movement", pa.string()), ("weight", f64), ("x", f64), ("y", f64), ("cov_xx", f64), ("cov_xy", f64),
                      ("cov_yy", f64), ("status", pa.string())])


def track_strings(tracks) -> tuple[pa.Array, pa.Array]:
    """The source and track_id strings of ``tracks`` as Arrow arrays, for
    :func:`predictions_to_table` (converted once for every step of a replay)."""
    return _str(tracks.source), _str(tracks.track_id)


def predictions_to_table(pr, tracks, names: list[str], strings: tuple[pa.Array, pa.Array] | None = None) -> pa.Table:
    """One step's :class:`tracelab.method.predict.Prediction` (track indices into
    ``tracks``) -> rows of ``predictions/1`` (the modes present only, each at every horizon).
    ``strings``: :func:`track_strings` of ``tracks``, if already converted."""
    H = pr.status.shape[2]
    present = pr.weight > 0
    r, j = np.nonzero(present)
    r = np.repeat(r, H)
    j = np.repeat(j, H)
    h = np.tile(np.arange(H), int(present.sum()))
    tr = pr.track[r]
    nm = np.asarray(list(names) + [""], dtype=object)
    cov = pr.cov[r, j, h]
    src, tid = track_strings(tracks) if strings is None else strings
    take = pa.array(np.asarray(tr, dtype=np.int64))
    cols = {
        # strings: the few distinct values converted once, then gathered (not one per row)
        "source": src.take(take), "track_id": tid.take(take), "t": pa.array(pr.t[r] + tracks.t0[tr]),
        "horizon_s": pa.array(np.asarray(pr.horizons, dtype=np.float64)[h]), "mode": pa.array(j.astype(np.int32)),
        "movement": _str(nm, pr.movement[r, j] % len(nm)), "weight": pa.array(pr.weight[r, j]), "x": pa.array(pr.mean[r, j, h, 0]),
        "y": pa.array(pr.mean[r, j, h, 1]), "cov_xx": pa.array(cov[:, 0, 0]), "cov_xy": pa.array(cov[:, 0, 1]),
        "cov_yy": pa.array(cov[:, 1, 1]), "status": _str(np.asarray(STATUS_NAMES, dtype=object), pr.status[r, j, h]),
    }
    return pa.table(cols, schema=predictions_schema())

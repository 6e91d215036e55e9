"""Canonical detections tables on disk (CSV, Parquet) and the ground-truth labels sidecar.

Detections table (schema ``detections/1``)
------------------------------------------
========== ======= =====================================================
column     type    meaning
========== ======= =====================================================
t          float64 time [s]
track_id   string  track identifier (unique within a source)
x, y       float64 position [m]
source     string  the file / topic the row came from ("" if unknown)
========== ======= =====================================================

The format is chosen by suffix: ``.csv`` (also ``.csv.gz``) or ``.parquet`` / ``.pq``.
Parquet files carry ``tracelab.schema = "detections/1"`` in their key-value metadata. CSV
floats are written in shortest round-trip form, so both formats round-trip exactly. On
reading, ``source`` may be absent (then ``""``); ``track_id`` is always read as a string.

Labels sidecar
--------------
CSV with columns ``track_id,movement``. For an output ``OUT`` (file or directory) the
sidecar is ``OUT`` with its suffix replaced by ``.labels.csv``: ``sim.parquet`` ->
``sim.labels.csv``, ``log.csv.gz`` -> ``log.labels.csv``, a directory ``bag2/`` ->
``bag2.labels.csv`` (see :func:`labels_path_for`).
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from tracelab.data.detections import Detections
from tracelab.errors import FormatError, InputError

__all__ = [
    "SCHEMA",
    "SCHEMA_KEY",
    "COLUMNS",
    "table_format",
    "detections_to_arrow",
    "arrow_to_detections",
    "write_detections",
    "read_detections",
    "write_labels",
    "read_labels",
    "labels_path_for",
    "find_labels",
    "DecompressedFile",
    "is_compressed",
    "MAX_DECOMPRESSED_BYTES",
]

SCHEMA = "detections/1"
SCHEMA_KEY = "tracelab.schema"
COLUMNS = ("t", "track_id", "x", "y", "source")
_ARROW_SCHEMA = pa.schema(
    [("t", pa.float64()), ("track_id", pa.string()), ("x", pa.float64()), ("y", pa.float64()), ("source", pa.string())]
)
_COMPRESSION = (".gz", ".bz2", ".zst", ".lz4")
_CODECS = {".gz": "gzip", ".bz2": "bz2", ".zst": "zstd", ".lz4": "lz4"}
#: default bound on the decompressed bytes of one compressed table (a gzip bomb of a few MB
#: could otherwise expand to many GB: read by streaming, it costs time, not memory)
MAX_DECOMPRESSED_BYTES = 2 << 30


def is_compressed(path) -> bool:
    """Whether ``path`` ends in a compression suffix (.gz, .bz2, .zst, .lz4)."""
    return Path(path).suffix.lower() in _COMPRESSION


class DecompressedFile(io.RawIOBase):
    """The decompressed bytes of a ``.gz``/``.bz2``/``.zst``/``.lz4`` file, streamed (never
    held whole), refusing to yield more than ``limit`` bytes (:class:`InputError` naming
    the option ``max_decompressed_bytes``).  ``total`` counts the bytes read so far;
    ``last_byte`` is the last one (to tell a file cut inside its last row)."""

    def __init__(self, path, limit: int = MAX_DECOMPRESSED_BYTES):
        super().__init__()
        self.path = Path(path)
        self.limit = int(limit)
        self.total = 0
        self.last_byte = b""
        codec = _CODECS[self.path.suffix.lower()]
        try:
            self._raw = pa.OSFile(str(self.path), "rb")
        except (OSError, pa.ArrowInvalid) as e:
            raise InputError(f"{self.path}: cannot open ({e})") from None
        self._stream = pa.CompressedInputStream(self._raw, codec)

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        try:
            data = self._stream.read(min(len(b), self.limit + 1 - self.total))
        except (OSError, pa.ArrowInvalid) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise FormatError(f"{self.path}: cannot decompress after {self.total} bytes (damaged or cut?): {first}") from None
        k = len(data)
        if k:
            self.total += k
            if self.total > self.limit:
                raise InputError(f"{self.path}: decompresses to more than {self.limit} bytes, over the limit "
                                 f"max_decompressed_bytes={self.limit} (a decompression bomb? raise it with "
                                 "--ingest-option max_decompressed_bytes=N if genuine)")
            b[:k] = data
            self.last_byte = data[-1:]
        return k

    def close(self) -> None:
        if not self.closed:
            self._stream.close()
            self._raw.close()
        super().close()


def table_format(path) -> str:
    """``"csv"`` or ``"parquet"`` from a path's suffix; :class:`FormatError` otherwise."""
    suffixes = [s.lower() for s in Path(path).suffixes]
    if suffixes and suffixes[-1] in _COMPRESSION:
        suffixes = suffixes[:-1]
    last = suffixes[-1] if suffixes else ""
    if last == ".csv":
        return "csv"
    if last in (".parquet", ".pq"):
        return "parquet"
    raise FormatError(f"{path}: unknown table format '{last or Path(path).name}'; use a .csv or .parquet file")


def _string_array(a: np.ndarray, codes: tuple | None = None) -> pa.Array:
    """``a`` as an Arrow string array, each value as ``str`` gives it: values that are all
    ``str`` already go to Arrow as they are (a third of the CPU of the conversion through
    numpy's unicode array and new Python strings, which any other value takes). ``codes``:
    ``(codes, uniques)`` of ``a`` (:meth:`Detections.string_codes` as its reader gave them):
    the distinct values converted, then gathered."""
    if codes is not None and codes[1].dtype == object and set(map(type, codes[1].tolist())) <= {str}:
        return pa.array(codes[1].tolist(), pa.string()).take(pa.array(codes[0]))
    if a.dtype == object:
        vals = a.tolist()
        if set(map(type, vals)) <= {str}:
            return pa.array(vals, pa.string())
    return pa.array(a.astype(str).tolist(), pa.string())


def detections_to_arrow(det: Detections) -> pa.Table:
    """The canonical Arrow table of a :class:`Detections` (schema metadata included)."""
    tbl = pa.table(
        {
            "t": pa.array(det.t, pa.float64()),
            "track_id": _string_array(det.track_id, det.factorized.get("track_id")) if len(det) else pa.array([], pa.string()),
            "x": pa.array(det.x, pa.float64()),
            "y": pa.array(det.y, pa.float64()),
            "source": _string_array(det.source, det.factorized.get("source")) if len(det) else pa.array([], pa.string()),
        },
        schema=_ARROW_SCHEMA,
    )
    return tbl.replace_schema_metadata({SCHEMA_KEY: SCHEMA})


def arrow_to_detections(tbl: pa.Table, where: str = "table") -> Detections:
    """A :class:`Detections` from an Arrow table with the canonical columns.

    Raises :class:`FormatError` naming missing columns, and for a different
    ``tracelab.schema`` version in the metadata.
    """
    md = tbl.schema.metadata or {}
    ver = md.get(SCHEMA_KEY.encode())
    if ver is not None and ver.decode(errors="replace") != SCHEMA:
        raise FormatError(f"{where}: schema '{ver.decode(errors='replace')}' is not supported (expected '{SCHEMA}')")
    missing = [c for c in ("t", "track_id", "x", "y") if c not in tbl.column_names]
    if missing:
        raise FormatError(
            f"{where}: missing column(s) {', '.join(missing)}; a detections table needs t, track_id, x, y (and optionally source)"
        )

    def num(name):
        col = tbl.column(name)
        try:
            return col.cast(pa.float64()).to_numpy(zero_copy_only=False).astype(np.float64)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
            raise FormatError(f"{where}: column '{name}' is not numeric ({col.type})") from e

    factorized = {}

    def text(name):
        col = tbl.column(name)
        if pa.types.is_string(col.type) or pa.types.is_large_string(col.type):
            # each distinct value made a Python str once (Arrow hashes the rows), then gathered;
            # the codes and values (in order of first appearance, as Detections.track_keys
            # factorizes a column) kept for it
            arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
            if not len(arr):
                return np.empty(0, dtype=object)
            enc = pc.dictionary_encode(arr.fill_null(""))
            values = np.asarray(enc.dictionary.to_numpy(zero_copy_only=False), dtype=object)
            codes = np.asarray(enc.indices.to_numpy(zero_copy_only=False), dtype=np.int64)
            out = values[codes]
            factorized[name] = (out, codes, values)
            return out
        if col.null_count:
            raise FormatError(f"{where}: column '{name}' has {col.null_count} empty values")
        # numbers (e.g. integer ids): Detections gives them their canonical string form
        return col.to_numpy(zero_copy_only=False)

    n = tbl.num_rows
    source = text("source") if "source" in tbl.column_names else None
    return Detections.from_arrays(num("t"), text("track_id") if n else np.empty(0, dtype=object), num("x"), num("y"), source,
                                  factorized=factorized)


def write_detections(path, det: Detections, fmt: str | None = None) -> Path:
    """Write ``det`` to ``path``: ``fmt`` ``"csv"`` or ``"parquet"``, by default from the
    suffix (a ``.gz``/``.bz2``/``.zst``/``.lz4`` suffix compresses a CSV). Returns the path.

    Raises :class:`FormatError` for an unknown suffix; ``OSError`` if the file cannot be
    written.
    """
    path = Path(path)
    fmt = fmt or table_format(path)
    if fmt not in ("csv", "parquet"):
        raise FormatError(f"unknown table format '{fmt}'; use csv or parquet")
    tbl = detections_to_arrow(det)
    if fmt == "parquet":
        pq.write_table(tbl, path, write_page_checksum=True)  # readers verify them (page damage is detected)
    else:
        low = path.name.lower()
        if low.endswith(_COMPRESSION):
            codec = _CODECS[Path(low).suffix]
            with pa.CompressedOutputStream(str(path), codec) as out:
                pacsv.write_csv(tbl, out)
        else:
            pacsv.write_csv(tbl, path)
    return path


def read_detections(path, fmt: str | None = None, max_decompressed_bytes: int = MAX_DECOMPRESSED_BYTES) -> Detections:
    """Read a canonical detections table; ``fmt`` ``"csv"`` or ``"parquet"``, by default
    from the suffix.  A compressed CSV is decompressed by streaming, at most
    ``max_decompressed_bytes`` (:class:`InputError` beyond).

    Raises :class:`InputError` if the file does not exist and :class:`FormatError` if it
    cannot be decoded or lacks the canonical columns.
    """
    path = Path(path)
    fmt = fmt or table_format(path)
    if fmt not in ("csv", "parquet"):
        raise FormatError(f"unknown table format '{fmt}'; use csv or parquet")
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        if fmt == "parquet":
            tbl = pq.read_table(path, page_checksum_verification=True)
        else:
            if path.stat().st_size == 0:
                raise FormatError(f"{path}: empty file; expected a CSV header t,track_id,x,y[,source]")
            opts = pacsv.ConvertOptions(
                column_types={"track_id": pa.string(), "source": pa.string(), "t": pa.float64(), "x": pa.float64(), "y": pa.float64()},
                strings_can_be_null=False,
            )
            if is_compressed(path):
                with DecompressedFile(path, max_decompressed_bytes) as f:
                    # read on this thread (a background reader must not call into Python)
                    tbl = pacsv.read_csv(f, read_options=pacsv.ReadOptions(use_threads=False), convert_options=opts)
            else:
                tbl = pacsv.read_csv(path, convert_options=opts)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, OSError) as e:
        if isinstance(e, FileNotFoundError):
            raise InputError(f"{path}: no such file") from e
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise FormatError(f"{path}: cannot read as {fmt}: {first}") from e
    return arrow_to_detections(tbl, where=str(path))


def write_labels(path, labels: dict) -> Path:
    """Write the ground-truth sidecar: CSV ``track_id,movement`` (one row per track,
    in the dict's order). Returns the path written."""
    path = Path(path)
    keys = list(labels)
    tbl = pa.table(
        {"track_id": pa.array([str(k) for k in keys], pa.string()), "movement": pa.array([str(labels[k]) for k in keys], pa.string())}
    )
    pacsv.write_csv(tbl, path)
    return path


def read_labels(path) -> dict[str, str]:
    """Read a labels sidecar (CSV ``track_id,movement``) into ``{track_id: movement}``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        tbl = pacsv.read_csv(
            path,
            convert_options=pacsv.ConvertOptions(
                column_types={"track_id": pa.string(), "movement": pa.string()}, strings_can_be_null=False
            ),
        )
    except (pa.ArrowInvalid, OSError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise FormatError(f"{path}: cannot read labels: {first}") from e
    missing = [c for c in ("track_id", "movement") if c not in tbl.column_names]
    if missing:
        raise FormatError(f"{path}: missing column(s) {', '.join(missing)}; a labels file needs track_id,movement")
    return dict(zip(tbl.column("track_id").to_pylist(), tbl.column("movement").to_pylist()))


def labels_path_for(path) -> Path:
    """The labels sidecar of an output file or directory (see the module docstring).

    A directory (existing, or a path without suffix) gets ``.labels.csv`` appended to its
    name; a file has its suffix (a compression suffix and the one before it) replaced.
    """
    p = Path(os.fspath(path).rstrip("/\\") or ".")
    if p.is_dir() or not p.suffix:
        return p.with_name(p.name + ".labels.csv")
    name = p.name
    if p.suffix.lower() in _COMPRESSION and Path(p.stem).suffix:
        name = Path(p.stem).stem
    else:
        name = p.stem
    return p.with_name(name + ".labels.csv")


def find_labels(path) -> dict[str, str] | None:
    """The ground-truth labels next to ``path`` if its sidecar exists, else ``None``."""
    lp = labels_path_for(path)
    return read_labels(lp) if lp.is_file() else None

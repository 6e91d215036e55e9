"""Track tables: CSV, Parquet and whitespace-separated text, streamed in batches.

Presets (auto-detected from the header / first line; force one with ``preset=``):

=============== ============================================================ =========
preset          columns                                                      time
=============== ============================================================ =========
``canonical``   ``t, track_id, x, y[, source]`` (tracelab's own, see         seconds
                ``tracelab.ingest.tableio``: same schema and version check, but
                streamed in batches)
``interaction`` ``track_id, frame_id, timestamp_ms, x, y, ...`` (INTERACTION) ms
``frames``      no header, whitespace / tab separated ``frame id x y ...``   frames
                (ETH/UCY-style, ``vtp-crossroad-DJI_0592.txt``), or a header
                with a frame column (``frame``, ``frame_id``, ...), an id
                column (``id``, ``track_id``, ``agent_id``, ...), ``x``, ``y``;
                units px
``levelx``      ``trackId, frame, xCenter, yCenter, ...`` (the inD, rounD,       frames
                exiD drone datasets; metres); the frame rate from the
                recording's ``NN_recordingMeta.csv`` beside ``NN_tracks.csv``
                (its ``frameRate``) unless ``frame_rate`` is given
``columns``     any header, with ``columns={"t": .., "id": .., "x": ..,     ``time_unit``
                "y": ..}`` (``t`` may be a frame column with ``frame_rate``)
=============== ============================================================ =========

Text tables compressed as ``.gz``, ``.bz2``, ``.zst`` or ``.lz4`` (``log.csv.gz``) are read
the same way, decompressed by streaming (never whole), at most ``max_decompressed_bytes``
(2 GiB by default; more is refused: a decompression bomb costs neither memory nor hours).

Frame numbers become seconds with ``frame_rate`` [Hz]; without it ``t`` stays in frames
and ``summary["units"]["t"]`` says ``"frame"`` (with a warning). ``units`` names the
position unit (default ``m``, ``px`` for the ``frames`` preset). When no preset fits, the
error names the columns found and the option to pass.
"""

from __future__ import annotations

import builtins
import io
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from tracelab.data.detections import Detections
from tracelab.errors import FormatError, InputError, UsageError
from tracelab.ingest import levelx
from tracelab.ingest.summary import Collector, Summary
from tracelab.ingest.tableio import MAX_DECOMPRESSED_BYTES, SCHEMA, SCHEMA_KEY, DecompressedFile, is_compressed

__all__ = ["read", "list_topics", "layout", "parse_mapping"]

_UNIT = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
_BATCH = 200_000
# bytes of CSV read per batch of ``chunk`` rows: short rows ("0,a,0,0", 8 bytes: a bomb's)
# must not make a batch of millions of rows (its Python strings would take GBs)
_ROW_BYTES = 16


def _first_line_of(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0].strip() if text else ""


def _open_binary(path: Path, limits: dict | None):
    """The table's bytes: the file, or its decompressed stream (:class:`DecompressedFile`)."""
    if is_compressed(path):
        return DecompressedFile(path, (limits or {}).get("max_decompressed_bytes", MAX_DECOMPRESSED_BYTES))
    return builtins.open(path, "rb")


def _first_line(path: Path, limits: dict | None = None) -> str:
    with _open_binary(path, limits) as f:
        raw = f.read(65536)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise FormatError(f"{path}: unknown format (not UTF-8 text, nor a known binary log)") from None
    for line in text.splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            return line
    raise FormatError(f"{path}: the file has no data rows")


def _delimiter(line: str, given: str | None) -> str | None:
    if given:
        return {"tab": "\t", "\\t": "\t", "space": None, "whitespace": None}.get(given, given)
    if "," in line:
        return ","
    if ";" in line:
        return ";"
    if "\t" in line:
        return "\t"
    return None  # runs of whitespace


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def parse_mapping(spec, what: str = "columns") -> dict:
    """``{"t": "time", ...}`` from a dict or a ``"t=time,id=obj"`` string."""
    if not spec:
        return {}
    if isinstance(spec, dict):
        return dict(spec)
    out = {}
    for part in str(spec).split(","):
        if "=" not in part:
            raise UsageError(f"{what} must look like key=value,key=value (e.g. t=time,id=obj,x=px,y=py; got {spec!r})")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    return out


_FRAME_COLS = ("frame", "frame_id", "frame_number", "frame_idx", "frameid")
_ID_COLS = ("track_id", "id", "agent_id", "ped_id", "object_id", "obj_id", "vehicle_id", "trackid")


def _frame_col(lower: dict) -> str | None:
    return next((lower[c] for c in _FRAME_COLS if c in lower), None)


def _id_col(lower: dict) -> str | None:
    return next((lower[c] for c in _ID_COLS if c in lower), None)


def layout(path: Path, fmt: str, opts) -> dict:
    """Decide how to read a table: ``{preset, kind, delimiter, header, names, t, id, x, y,
    source, scale, units_t, units_xy}``."""
    topt = opts.table
    preset = topt.get("preset")
    cols_map = parse_mapping(topt.get("columns"))
    if cols_map and not preset:
        preset = "columns"
    if fmt == "parquet":
        try:
            schema = pq.ParquetFile(path).schema_arrow
            names = list(schema.names)
        except Exception as e:
            raise FormatError(f"{path}: cannot read the Parquet file ({type(e).__name__}: {_first_line_of(e)})") from None
        delim, header = None, True
        _check_schema_version(path, schema)
    else:
        line = _first_line(path, getattr(opts, "limits", None))
        delim = _delimiter(line, topt.get("delimiter"))
        fields = [f.strip().strip('"') for f in (line.split(delim) if delim else line.split())]
        header = not all(_is_number(f) for f in fields if f)
        names = fields if header else [f"c{i}" for i in range(len(fields))]
    lower = {n.lower(): n for n in names}
    lay = {"delimiter": delim, "header": header, "names": names, "kind": fmt, "source": None}

    def need(*cols):
        return all(c in lower for c in cols)

    if preset is None:
        if not header:
            preset = "frames"
        elif need("t", "track_id", "x", "y"):
            preset = "canonical"
        elif need("track_id", "frame_id", "timestamp_ms", "x", "y"):
            preset = "interaction"
        elif need("trackid", "frame", "xcenter", "ycenter"):
            preset = "levelx"
        elif _frame_col(lower) and _id_col(lower) and need("x", "y"):
            preset = "frames"
        else:
            raise InputError(
                f"{path}: cannot tell the table layout; columns found: {', '.join(names)}. "
                "Pass the mapping: --columns t=COL,id=COL,x=COL,y=COL (API: columns={...}) with "
                "--time-unit s|ms|us|ns|frame or --frame-rate HZ, or --preset canonical|interaction|frames"
            )
    units_xy = topt.get("units")
    frame_rate = topt.get("frame_rate")
    time_unit = topt.get("time_unit")
    if preset == "canonical":
        if not need("t", "track_id", "x", "y"):
            raise InputError(f"{path}: preset 'canonical' needs columns t, track_id, x, y; found: {', '.join(names)}")
        lay.update(t=lower["t"], id=lower["track_id"], x=lower["x"], y=lower["y"], source=lower.get("source"))
        time_unit = time_unit or "s"
    elif preset == "interaction":
        if not need("track_id", "timestamp_ms", "x", "y"):
            raise InputError(f"{path}: preset 'interaction' needs track_id, frame_id, timestamp_ms, x, y; found: {', '.join(names)}")
        lay.update(t=lower["timestamp_ms"], id=lower["track_id"], x=lower["x"], y=lower["y"])
        time_unit = time_unit or "ms"
    elif preset == "frames":
        if header and _frame_col(lower) and _id_col(lower) and need("x", "y"):
            lay.update(t=_frame_col(lower), id=_id_col(lower), x=lower["x"], y=lower["y"])
        elif len(names) < 4:
            raise InputError(f"{path}: preset 'frames' needs at least 4 columns (frame id x y); found {len(names)}")
        else:
            lay.update(t=names[0], id=names[1], x=names[2], y=names[3])
        time_unit = "frame"
        units_xy = units_xy or "px"
    elif preset == "levelx":
        if not need("trackid", "frame", "xcenter", "ycenter"):
            raise InputError(f"{path}: preset 'levelx' needs trackId, frame, xCenter, yCenter; found: {', '.join(names)}")
        lay.update(t=lower["frame"], id=lower["trackid"], x=lower["xcenter"], y=lower["ycenter"])
        time_unit = "frame"
        rec, rec_name = levelx.recording_meta(path)  # read once: frame rate and location
        if not frame_rate and (frame_rate := levelx.frame_rate_of(rec)) is not None:
            lay["frame_rate_from"] = rec_name
        loc = rec.get("locationId")
        if loc:
            lay["location"] = loc  # one junction per run: steps.ingest_warnings compares the inputs
        keep = str(topt.get("classes") or ",".join(levelx.VEHICLE_CLASSES))
        if keep != "all":
            classes, lay["classes_from"] = levelx.track_classes(path)
            if classes is not None:
                lay["track_class"], lay["keep_classes"] = classes, {c.strip() for c in keep.split(",") if c.strip()}
    elif preset == "columns":
        missing = [k for k in ("t", "id", "x", "y") if k not in cols_map]
        if missing:
            raise UsageError(f"columns mapping is missing {', '.join(missing)} (need t, id, x, y)")
        resolved = {}
        for k in ("t", "id", "x", "y", "source"):
            if k not in cols_map:
                continue
            v = cols_map[k]
            if v in names:
                resolved[k] = v
            elif v.lower() in lower:
                resolved[k] = lower[v.lower()]
            elif v.isdigit() and int(v) < len(names):
                resolved[k] = names[int(v)]
            else:
                raise InputError(f"{path}: column '{v}' (for {k}) not found; columns found: {', '.join(names)}")
        lay.update(resolved)
        if time_unit is None:
            time_unit = "frame" if frame_rate else "s"
    else:
        raise UsageError(f"unknown table preset {preset!r}; use canonical, interaction, levelx, frames or columns")
    if time_unit == "frame":
        if frame_rate:
            fr = float(frame_rate)
            if not fr > 0:
                raise UsageError(f"frame rate must be > 0 (got {frame_rate})")
            scale, units_t = 1.0 / fr, "s"
        else:
            scale, units_t = 1.0, "frame"
    elif time_unit in _UNIT:
        scale, units_t = _UNIT[time_unit], "s"
    else:
        raise UsageError(f"unknown time unit {time_unit!r}; use s, ms, us, ns or frame")
    lay.update(preset=preset, scale=scale, units_t=units_t, units_xy=units_xy or "m")
    return lay


def _check_schema_version(path: Path, schema) -> None:
    """A Parquet file written by tracelab carries ``tracelab.schema``; refuse other versions
    (the same rule as ``tracelab.ingest.tableio.read_detections``)."""
    ver = (schema.metadata or {}).get(SCHEMA_KEY.encode())
    if ver is not None and ver.decode(errors="replace") != SCHEMA:
        raise FormatError(f"{path}: schema '{ver.decode(errors='replace')}' is not supported (expected '{SCHEMA}')")


def _id_strings(col) -> np.ndarray:
    """Track ids as str (integral floats lose their '.0')."""
    arr = np.asarray(col)
    if arr.dtype.kind == "f":
        if np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            return arr.astype(np.int64).astype(str).astype(object)
        return np.array([repr(float(v)) for v in arr], dtype=object)
    if arr.dtype.kind in "iu":
        return arr.astype(str).astype(object)
    vals = arr.tolist()
    if arr.dtype == object and set(map(type, vals)) <= {str}:
        return arr.astype(object)  # str already: the same objects, without a Python loop
    return np.array(["" if v is None else str(v) for v in vals], dtype=object)


def _check_row_groups(path: Path, pf, limit: int) -> None:
    """Refuse a Parquet row group that decompresses to more than ``limit`` bytes (its
    ``total_byte_size``, all columns). The per-column sizes are not read: pyarrow's
    column-chunk metadata accessor aborts the process (an uncaught C++ exception, no Python
    error) on a damaged size-statistics histogram, which the readers below report as an
    ordinary error."""
    md = pf.metadata
    for g in range(md.num_row_groups):
        size = md.row_group(g).total_byte_size
        if size > limit:
            raise FormatError(f"{path}: row group {g} holds {size} uncompressed bytes, over the limit "
                              f"max_chunk_bytes={limit} (raise it with --ingest-option max_chunk_bytes=N if genuine)")


def _column(col, max_len: int, path: Path, name: str) -> np.ndarray:
    """A column as numpy; strings (plain or dictionary-encoded) checked against ``max_len``
    before any Python string is made, dictionary values shared (one object per distinct id)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    typ = col.type
    if pa.types.is_dictionary(typ):
        values = col.dictionary
        _check_lengths(values, max_len, path, name)
        vals = values.to_numpy(zero_copy_only=False)
        idx = col.indices.to_numpy(zero_copy_only=False)
        if col.null_count:
            vals = np.append(vals.astype(object), None)
            idx = np.where(col.is_null().to_numpy(zero_copy_only=False), len(vals) - 1, idx)
        return vals[idx.astype(np.int64)]
    if pa.types.is_string(typ) or pa.types.is_large_string(typ) or pa.types.is_binary(typ) or pa.types.is_large_binary(typ):
        _check_lengths(col, max_len, path, name)
    return col.to_numpy(zero_copy_only=False)


def _check_lengths(arr, max_len: int, path: Path, name: str) -> None:
    if len(arr) == 0:
        return
    longest = pc.max(pc.binary_length(arr)).as_py() or 0
    if longest > max_len:
        raise InputError(f"{path}: column '{name}' holds a value of {longest} bytes, over the limit max_id_length={max_len} "
                         "(raise it with --ingest-option max_id_length=N if genuine)")


def _batches(path: Path, lay: dict, chunk: int, limits: dict, src=None) -> Iterator[dict]:
    """Yield dicts of numpy columns t, id, x, y[, source]; ``src``: the open (decompressed)
    byte stream of a compressed text table."""
    wanted = {k: lay[k] for k in ("t", "id", "x", "y", "source") if lay.get(k)}
    if lay["kind"] == "parquet":
        strings = [wanted[k] for k in ("id", "source") if k in wanted]
        pf = pq.ParquetFile(path, read_dictionary=strings, page_checksum_verification=True)
        _check_row_groups(path, pf, limits["max_chunk_bytes"])
        for b in pf.iter_batches(batch_size=chunk, columns=list(dict.fromkeys(wanted.values()))):
            yield {k: _column(b.column(v), limits["max_id_length"], path, v) for k, v in wanted.items()}
        return
    if lay["header"] and lay["delimiter"]:
        types = {wanted["id"]: pa.string()}
        if "source" in wanted:
            types[wanted["source"]] = pa.string()
        for k in ("t", "x", "y"):
            types.setdefault(wanted[k], pa.float64())
        block = int(min(16 << 20, max(1 << 16, chunk * _ROW_BYTES)))
        parse = pacsv.ParseOptions(delimiter=lay["delimiter"])
        convert = pacsv.ConvertOptions(column_types=types, include_columns=list(dict.fromkeys(wanted.values())),
                                       strings_can_be_null=False)
        if src is None:
            reader = pacsv.open_csv(path, read_options=pacsv.ReadOptions(block_size=block), parse_options=parse,
                                    convert_options=convert)
            batches = iter(reader)
        else:
            # a decompressed (Python) stream: cut into blocks of whole lines on this thread and
            # parse each from memory, so that no Arrow thread ever calls into Python (a reader
            # thread still inside a Python read when the interpreter exits crashes it)
            batches = (b for part in _csv_line_blocks(src, path, block)
                       for b in pacsv.read_csv(pa.BufferReader(part), read_options=pacsv.ReadOptions(use_threads=False),
                                               parse_options=parse, convert_options=convert).to_batches())
        for b in batches:
            yield {k: _column(b.column(v), limits["max_id_length"], path, v) for k, v in wanted.items()}
        return
    # whitespace-separated text (with or without a header line)
    idx = {k: lay["names"].index(v) for k, v in wanted.items()}
    delim = lay["delimiter"]
    text = builtins.open(path, "r", encoding="utf-8-sig") if src is None else io.TextIOWrapper(io.BufferedReader(src), encoding="utf-8-sig")
    with text as raw:
        f = _bounded_lines(raw, path, _MAX_LINE)
        if lay["header"]:
            for line in f:
                if line.strip() and not line.lstrip().startswith("#"):
                    break
        while True:
            lines = []
            for line in f:
                s = line.strip()
                if s and not s.startswith("#"):
                    lines.append(s)
                    if len(lines) >= chunk:
                        break
            if not lines:
                return
            yield _parse_text(lines, idx, delim, path)


_MAX_LINE = 1 << 20  # characters of one line of a whitespace table (a row is a few dozen)


def _csv_line_blocks(src, path: Path, block: int) -> Iterator[bytes]:
    """The header line plus about ``block`` bytes of whole lines at a time, from a byte
    stream; a line longer than ``_MAX_LINE`` bytes is an error (bounded memory)."""
    header, carry = b"", b""
    while True:
        data = src.read(block)
        if not data:
            break
        carry += data
        if not header:
            cut = carry.find(b"\n")
            if cut < 0:
                if len(carry) > _MAX_LINE:
                    raise FormatError(f"{path}: the header line is longer than {_MAX_LINE} bytes (not a CSV table?)")
                continue
            header, carry = carry[: cut + 1], carry[cut + 1:]
        cut = carry.rfind(b"\n")
        if cut < 0:
            if len(carry) > _MAX_LINE:
                raise FormatError(f"{path}: a line longer than {_MAX_LINE} bytes (not a CSV table?)")
            continue
        yield header + carry[: cut + 1]
        carry = carry[cut + 1:]
    if carry or not header:
        yield (header or b"") + carry


def _bounded_lines(f, path: Path, limit: int) -> Iterator[str]:
    """The lines of text file ``f``, refusing one longer than ``limit`` characters (a file
    without line ends would otherwise be read whole as one line)."""
    while True:
        line = f.readline(limit + 1)
        if not line:
            return
        if len(line) > limit:
            raise FormatError(f"{path}: a line longer than {limit} characters: not a whitespace track table")
        yield line


def _parse_text(lines: list[str], idx: dict, delim, path) -> dict:
    ncol = max(idx.values()) + 1
    rows = [ln.split(delim) if delim else ln.split() for ln in lines]
    if any(len(r) < ncol for r in rows):
        bad = next(i for i, r in enumerate(rows) if len(r) < ncol)
        raise InputError(f"{path}: a row has {len(rows[bad])} fields, expected at least {ncol}: {lines[bad][:80]!r}")
    out = {}
    for k, j in idx.items():
        col = [r[j] for r in rows]
        if k in ("id", "source"):
            out[k] = np.array(col, dtype=object)
        else:
            try:
                out[k] = np.array(col, dtype=np.float64)
            except ValueError:
                raise InputError(f"{path}: column {j} ({k}) has non-numeric values") from None
    if "id" in out:
        try:
            out["id"] = np.array(out["id"], dtype=np.float64)
        except ValueError:
            pass
    return out


def _ends_inside_a_line(path: Path) -> bool:
    """Whether a text table's last byte is not a line end (the file was cut)."""
    size = path.stat().st_size
    if size == 0:
        return False
    with builtins.open(path, "rb") as f:
        f.seek(size - 1)
        return f.read(1) not in (b"\n", b"\r")


def _without_partial_last_row(path: Path, lay: dict, batches, summary: Summary, src=None) -> Iterator[dict]:
    """The batches, the last row dropped (and counted) when a text table ends inside it: a
    file cut mid-row can end inside a number that still parses (``12.3`` of ``12.34``).
    ``src``: the decompressed stream of a compressed table (its last byte tells)."""
    prev = None
    for b in batches:
        if prev is not None:
            yield prev
        prev = b
    if prev is None:
        return
    if lay["kind"] == "parquet":
        cut = False
    elif src is not None:
        cut = src.last_byte not in (b"\n", b"\r")
    else:
        cut = _ends_inside_a_line(path)
    if cut and len(prev["t"]):
        prev = {k: v[:-1] for k, v in prev.items()}
        summary.drop("partial_final_row")
        summary.warn(f"{path.name}: the file ends inside its last row (cut?); that row was dropped")
    yield prev


def read(path: Path, fmt: str, opts, summary: Summary, collector: Collector) -> Iterator[Detections]:
    path = Path(path)
    lay = layout(path, fmt, opts)
    summary.inputs[-1]["preset"] = lay["preset"]
    summary.units = {"t": lay["units_t"], "x": lay["units_xy"], "y": lay["units_xy"]}
    if lay["units_t"] == "frame":
        summary.warn(f"{path.name}: times are frame numbers (no frame rate given); pass --frame-rate HZ (frame_rate=) to get seconds")
    if lay.get("frame_rate_from"):
        summary.inputs[-1]["frame_rate"] = {"hz": 1.0 / lay["scale"], "from": lay["frame_rate_from"]}
    if lay.get("location"):
        summary.inputs[-1]["location"] = lay["location"]
    base = opts.label_for(path)
    tstat = summary.topic(base, "", f"table:{lay['preset']}", lay["preset"])
    nonfinite = opts.table.get("nonfinite", "error")
    row0 = 0
    raw = _open_binary(path, opts.limits) if lay["kind"] != "parquet" and is_compressed(path) else None
    batches = _batches(path, lay, max(1024, opts.chunk_size), opts.limits, raw)
    try:
        for b in _without_partial_last_row(path, lay, batches, summary, raw):
            n = len(b["t"])
            summary.messages_read += n
            tstat["messages"] += n
            t = np.asarray(b["t"], dtype=np.float64) * lay["scale"]
            x = np.asarray(b["x"], dtype=np.float64)
            y = np.asarray(b["y"], dtype=np.float64)
            ids = _id_strings(b["id"])
            if "track_class" in lay:
                t, ids, x, y = levelx.of_classes(lay, path, t, ids, x, y, summary, base)
            if "source" in b:
                src = _id_strings(b["source"])
                for s in np.unique(src.astype(str)).tolist():
                    m = src == s
                    name = s or base
                    ts = summary.topic(name, "", f"table:{lay['preset']}", lay["preset"]) if name != base else tstat
                    yield collector.add_arrays(name, ts, t[m], ids[m], x[m], y[m], nonfinite, str(path), row0)
            else:
                yield collector.add_arrays(base, tstat, t, ids, x, y, nonfinite, str(path), row0)
            row0 += n
    except (InputError, FormatError, UsageError):
        raise
    except Exception as e:  # pyarrow parse errors etc.: one line
        raise FormatError(f"{path}: cannot parse the table ({type(e).__name__}: {_first_line_of(e)})") from None
    finally:
        if raw is not None:
            batches.close()
            raw.close()
    if raw is not None:
        summary.inputs[-1]["decompressed_bytes"] = raw.total


def list_topics(path: Path, fmt: str, opts) -> list[dict]:
    lay = layout(Path(path), fmt, opts)
    n = None
    if fmt == "parquet":
        n = pq.ParquetFile(path).metadata.num_rows
    return [{"topic": "", "type": f"table:{lay['preset']}", "messages": n, "adapter": lay["preset"], "note": f"columns {lay['t']}, {lay['id']}, {lay['x']}, {lay['y']}"}]




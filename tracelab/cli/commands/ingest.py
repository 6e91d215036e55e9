"""``tracelab ingest PATH...``: read logs, tables or video into a detections table.

Streams: with ``-o out.parquet`` (or ``.csv``) chunks go straight into a Parquet / CSV
writer, so memory stays bounded whatever the log size; the file appears only when the
ingest succeeded (it is written to a temporary next to it first). Always ends with a summary
(``--json``: the summary document on stdout). ``--list`` prints topics, types, message
counts and whether an adapter handles each, and reads no messages.
"""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow as pa

from tracelab import ingest
from tracelab.cli.parsers import ingest as parser
from tracelab.data.detections import Detections
from tracelab.errors import TracelabError, UsageError
from tracelab.ingest.table import parse_mapping
from tracelab.ingest.tableio import detections_to_arrow
from tracelab.session.tables import TableWriter


def register(sub, common) -> None:
    """Add the ``ingest`` parser (:mod:`tracelab.cli.parsers.ingest`) with this module's handler."""
    parser.register(sub, common).set_defaults(func=handler)


def _options(args) -> dict:
    """The importer options the user gave (the importer warns about any that does not apply
    to an input's format, so the parser's defaults are left to the importer)."""
    o = {"json_fields": parse_mapping(args.json_fields, "--json-fields") or None, "format": args.input_format}
    if args.time != "auto":
        o["time"] = args.time
    if args.salvage:
        o["salvage"] = True
    for k in ("topics", "id_field", "distro", "preset", "columns", "time_unit", "frame_rate", "units", "delimiter", "gate", "birth_hits", "death_misses",
              "homography", "roi", "subtractor", "max_width", "nonfinite", "max_chunk_bytes", "max_id_length", "max_tracks",
              "max_decompressed_bytes"):
        v = getattr(args, k)
        if v is not None:
            o[k] = v
    return o


def handler(args, console) -> int:
    opts = _options(args)
    if args.list:
        return _list(args, console, opts)
    out = Path(args.output) if args.output else None
    if out is not None:
        if out.suffix.lower() not in (".parquet", ".pq", ".csv"):
            raise UsageError(f"--output must end in .parquet or .csv (got {out.name})")
        parent = out.parent if str(out.parent) else Path(".")
        if not parent.is_dir() or not os.access(parent, os.W_OK):
            raise UsageError(f"cannot write {out}: directory {parent} does not exist or is not writable")
    stream = ingest.iter_chunks(args.paths, **opts)
    sink = _Sink(out) if out is not None else None
    try:
        with console.progress("ingesting") as advance:
            for chunk in stream:
                if sink is not None:
                    sink.write(chunk)
                advance(len(chunk))
        if sink is not None:
            sink.close()
    except TracelabError:
        if sink is not None:
            sink.abort()
        summary = stream.summary
        if summary.get("salvage") or summary.get("messages_read"):
            _print_summary(console, summary, args, None)
        raise
    except BaseException:
        if sink is not None:
            sink.abort()
        raise
    summary = stream.summary
    if out is not None:
        summary["output"] = str(out)
    _print_summary(console, summary, args, out)
    return 0


class _Sink:
    """Streams chunks into OUT (Parquet or CSV) through the session's streaming table writer:
    a temporary next to OUT, renamed to OUT on success, removed on failure."""

    def __init__(self, out: Path):
        self.out = out
        # the canonical Arrow table (tableio's schema and metadata), built straight from the
        # object columns (no per-row string copies: memory stays flat for big chunks)
        self.schema = detections_to_arrow(Detections.empty()).schema
        fmt = "csv" if out.suffix.lower() == ".csv" else "parquet"
        self.writer = TableWriter(out, None, self.schema, fmt=fmt, compression="snappy")

    def write(self, chunk) -> None:
        cols = [
            pa.array(chunk.t, pa.float64()),
            pa.array(chunk.track_id, pa.string()),
            pa.array(chunk.x, pa.float64()),
            pa.array(chunk.y, pa.float64()),
            pa.array(chunk.source, pa.string()),
        ]
        self.writer.write(pa.Table.from_arrays(cols, schema=self.schema))

    def close(self) -> None:
        self.writer.close()

    def abort(self) -> None:
        self.writer.abort()


def _print_summary(console, s: dict, args, out) -> None:
    if args.json:
        console.json(s)
        return
    rows = []
    for src, t in s.get("topics", {}).items():
        rows.append([src, t.get("type", ""), t.get("messages", 0), t.get("detections", 0), t.get("adapter") or "-"])
    if rows and console.verbose > 0 or (rows and len(rows) <= 30):
        console.table(None, ["source", "type", "messages", "detections", "adapter"], rows)
    for w in s.get("warnings", []):
        console.warn(w)
    skipped = ", ".join(f"{k} {v}" for k, v in s.get("skipped", {}).items()) or "none"
    dropped = ", ".join(f"{k} {v}" for k, v in s.get("rows_dropped", {}).items()) or "none"
    console.info(
        f"read {s.get('messages_read', 0)} messages/rows -> {s.get('detections', 0)} detections in {s.get('tracks', 0)} tracks "
        f"(t in {s['units']['t']}, x/y in {s['units']['x']}); skipped messages: {skipped}; dropped detections: {dropped}"
        + (f"; non-monotonic times: {s['non_monotonic_times']}" if s.get("non_monotonic_times") else "")
        + (f"; ids shared across sources: {s['duplicate_ids_across_sources']}" if s.get("duplicate_ids_across_sources") else "")
    )
    if out is not None:
        console.info(f"wrote {out}")


def _list(args, console, opts) -> int:
    result = []
    for p in args.paths:
        for r in ingest.list_topics(p, **opts):
            result.append({"path": str(p), **r})
    if args.json:
        console.json(result)
        return 0
    console.table(
        None,
        ["path", "topic", "type", "messages", "adapter", "note"],
        [[Path(r["path"]).name, r["topic"], r["type"], "?" if r["messages"] is None else r["messages"], r["adapter"] or "no", r.get("note", "")] for r in result],
    )
    return 0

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
from tracelab.cli.commands import HELP
from tracelab.data.detections import Detections
from tracelab.errors import TracelabError, UsageError
from tracelab.ingest.table import parse_mapping
from tracelab.ingest.tableio import detections_to_arrow
from tracelab.session.tables import TableWriter


def register(sub, common) -> None:
    p = sub.add_parser(
        "ingest",
        parents=[common],
        help=HELP["ingest"],
        description="Read robot logs (MCAP, ROS 1 .bag, ROS 2 bag directories / .db3), track tables "
        "(CSV, Parquet, whitespace frame/id/x/y) or video into tracelab's detections table "
        "(t, track_id, x, y, source), and print what was read and skipped.",
    )
    p.add_argument("paths", nargs="+", metavar="PATH", help="input files or ROS 2 bag directories")
    p.add_argument("-o", "--output", default=None, help="write the detections to this .parquet or .csv file")
    p.add_argument("--list", action="store_true", help="list topics, types, counts and adapters; read no messages")
    p.add_argument("--json", action="store_true", help="print the summary (or --list) as JSON on stdout")
    p.add_argument("--topics", nargs="+", default=None, metavar="TOPIC", help="topic names or globs to read (default: all)")
    p.add_argument("--time", choices=["auto", "detection", "header", "log"], default="auto",
                   help="timestamps: each detection's own header stamp, the message (array) header stamp, the log time, "
                   "or auto (the detection's stamp when set, else the message's, else log time)")
    p.add_argument("--id-field", default=None, help="field path with the track id of per-object messages (e.g. header.frame_id); default: from the topic name")
    p.add_argument("--json-fields", default=None, metavar="MAP", help="field paths for JSON messages without an adapter: list=objects,id=id,x=pos.x,y=pos.y[,t=stamp]")
    p.add_argument("--distro", default=None, help="ROS distro typestore for logs without stored definitions (humble, jazzy, noetic, ...)")
    p.add_argument("--salvage", action="store_true", help="accept what can be recovered from a truncated MCAP")
    p.add_argument("--max-chunk-bytes", type=int, default=None, metavar="N",
                   help="refuse MCAP / bag chunks and Parquet column chunks larger than this once decompressed (default 128 MiB)")
    p.add_argument("--max-id-length", type=int, default=None, metavar="N", help="refuse track ids / sources longer than this (default 1024)")
    p.add_argument("--max-tracks", type=int, default=None, metavar="N", help="refuse more distinct tracks than this (default 500000)")
    p.add_argument("--format", dest="input_format", default=None, help="force the input format (mcap, bag, rosbag2, rosbag2-storage, table, parquet, video)")
    g = p.add_argument_group("tables")
    g.add_argument("--preset", choices=["canonical", "interaction", "frames", "columns"], default=None, help="table layout (default: detected from the header)")
    g.add_argument("--columns", default=None, metavar="MAP", help="column mapping t=COL,id=COL,x=COL,y=COL[,source=COL]")
    g.add_argument("--time-unit", choices=["s", "ms", "us", "ns", "frame"], default=None, help="unit of the time column")
    g.add_argument("--frame-rate", type=float, default=None, help="frames per second (frame-numbered tables)")
    g.add_argument("--units", default=None, help="position unit to record in the summary (m, px, ...)")
    g.add_argument("--nonfinite", choices=["error", "drop"], default=None,
                   help="table rows with NaN/inf t, x or y: error (default) or drop and count them")
    g.add_argument("--delimiter", default=None, help="column delimiter (default: detected; 'tab', 'space')")
    v = p.add_argument_group("video")
    v.add_argument("--homography", default=None, metavar="POINTS_OR_FILE",
                   help="pixel -> ground homography: 'u,v:x,y;...' (>= 4 correspondences) or a JSON/YAML "
                        "calibration file; without it, video tracks stay in pixels")
    v.add_argument("--roi", default=None, metavar="MASK_OR_POLYGON",
                   help="region of interest: a mask image, or a polygon 'u,v;u,v;...' in pixels")
    v.add_argument("--subtractor", choices=["mog2", "knn"], default=None, help="background subtraction (default mog2)")
    a = p.add_argument_group("association (detections without track ids)")
    a.add_argument("--gate", type=float, default=None, help="association gate radius (position units)")
    a.add_argument("--birth-hits", type=int, default=None, help="hits that confirm a track")
    a.add_argument("--death-misses", type=int, default=None, help="missed frames that end a track")
    p.set_defaults(func=run)


def _options(args) -> dict:
    o = {
        "topics": args.topics,
        "time": args.time,
        "id_field": args.id_field,
        "json_fields": parse_mapping(args.json_fields, "--json-fields") or None,
        "distro": args.distro,
        "salvage": args.salvage,
        "format": args.input_format,
    }
    for k in ("preset", "columns", "time_unit", "frame_rate", "units", "delimiter", "gate", "birth_hits", "death_misses",
              "homography", "roi", "subtractor", "nonfinite", "max_chunk_bytes", "max_id_length", "max_tracks"):
        v = getattr(args, k)
        if v is not None:
            o[k] = v
    return o


def run(args, console) -> int:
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

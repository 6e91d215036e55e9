"""The ``tracelab ingest`` parser (argparse only; the handler is :mod:`tracelab.cli.commands.ingest`)."""

from __future__ import annotations

import argparse

from tracelab.cli.commands import HELP


def register(sub, common) -> argparse.ArgumentParser:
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
    p.add_argument("--max-decompressed-bytes", type=int, default=None, metavar="N",
                   help="refuse a compressed table (.csv.gz, .bz2, .zst, .lz4) larger than this once decompressed (default 2 GiB)")
    p.add_argument("--max-tracks", type=int, default=None, metavar="N", help="refuse more distinct tracks than this (default 500000)")
    p.add_argument("--format", dest="input_format", default=None, help="force the input format (mcap, bag, rosbag2, rosbag2-storage, table, parquet, video)")
    g = p.add_argument_group("tables")
    g.add_argument("--preset", choices=["canonical", "interaction", "levelx", "frames", "columns"], default=None, help="table layout (default: detected from the header)")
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
    v.add_argument("--subtractor", choices=["mog2", "knn", "running"], default=None,
                   help="background subtraction (default mog2; running: a per-pixel running mean of our own, 2.1x the frames/s)")
    v.add_argument("--max-width", type=int, default=None, metavar="PX",
                   help="detect on frames downscaled to at most this width (default 640; 320: 640x480 at half "
                        "the resolution, 2.3-2.5x faster; coordinates stay in the original pixels)")
    a = p.add_argument_group("association (detections without track ids)")
    a.add_argument("--gate", type=float, default=None, help="association gate radius (position units)")
    a.add_argument("--birth-hits", type=int, default=None, help="hits that confirm a track")
    a.add_argument("--death-misses", type=int, default=None, help="missed frames that end a track")
    return p

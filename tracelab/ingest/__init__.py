"""Importers: robot logs, track tables and video into the core's detections table.

Facade::

    res = tracelab.ingest.open("run1.mcap")          # IngestResult
    res.detections                                    # Detections (t, track_id, x, y, source)
    res.summary                                       # dict, see below

    stream = tracelab.ingest.iter_chunks("big.bag")  # bounded-memory streaming
    for chunk in stream: ...                          # Detections chunks
    stream.summary                                    # filled in as the stream is read

    tracelab.ingest.list_topics("run1.mcap")         # [{topic, type, messages, adapter, note}]

Formats are detected from the path (suffix, directory layout) and the file's first bytes
(:func:`detect`): MCAP (``mcap.py``), ROS 1 bags and ROS 2 bags — a directory with
``metadata.yaml`` or a bare ``.db3`` storage file (``rosbag.py``), CSV / Parquet /
whitespace-separated track tables (``table.py``) and video (``tracelab.ingest.video``,
which imports OpenCV only when a video is read). A bare ``.mcap`` file is read by the MCAP
importer whether or not it was written by rosbag2 (same content, faster decoding).

Messages become detections through one small adapter per message type
(``tracelab.ingest.messages.ADAPTERS``: vision_msgs Detection2D/3D(Array) in the 4.x and
older layouts, geometry_msgs Point/Pose(WithCovariance)Stamped, nav_msgs/Odometry,
autoware TrackedObjects, plain ``x``/``y`` messages such as turtlesim/Pose, foxglove
SceneUpdate, JSON with field paths); vision_msgs 4.x Detection2DArray is read straight
from its CDR / ROS 1 bytes when the stored schema has exactly that layout. Detections
without ids are associated into tracks (``tracelab.ingest.associate``).

Options (keywords of :func:`open` / :func:`iter_chunks`):

* ``topics``: names or globs (``"/tracks"``, ``"/vehicles/*/pose"``); default all.
* ``time``: ``"auto"`` (each detection's own header stamp when set, else the message's
  header stamp, else the log time; default), ``"detection"`` (the same, warning when a
  message has no stamp), ``"header"`` (the message's / array's header stamp), ``"log"``.
* ``id_field``: field path giving the track id of per-object messages (PoseStamped,
  Odometry, ...), e.g. ``"header.frame_id"``; default: from the topic name.
* ``json_fields``: ``{"list", "id", "x", "y", "t"}`` field paths for JSON messages of
  types without an adapter.
* ``distro``: rosbags typestore for logs without stored definitions (``humble``, ``noetic``,
  ...).
* ``frame``: the coordinate frame markers and tf are read in (``"map"``, ``"world"``); default
  each topic's first object's frame. Objects in another frame are counted, never mixed in.
* ``salvage``: accept what can be recovered from a truncated or damaged MCAP instead of
  failing (damaged chunks skipped, the loss reported).
* limits (:data:`LIMITS`): ``max_chunk_bytes`` (an MCAP / ROS 1 bag chunk or a Parquet
  row group once decompressed, 128 MiB), ``max_id_length`` (1024 characters),
  ``max_tracks`` (500 000), ``max_decompressed_bytes`` (a compressed table such as
  ``log.csv.gz`` once decompressed, 2 GiB; it is streamed, never held whole); a file over
  a limit is refused with the option to raise.
* ``gate``, ``birth_hits``, ``death_misses``: association of id-less detections.
* table options: ``preset`` (``canonical``, ``interaction``, ``levelx``, ``frames``, ``columns``), ``classes``
  (levelx: the road-user classes kept, comma-separated, or ``all``; default the vehicles),
  ``columns`` (``{"t": .., "id": .., "x": .., "y": ..}``), ``time_unit`` (``s``, ``ms``,
  ``us``, ``ns``, ``frame``), ``frame_rate``, ``delimiter``, ``units``, ``nonfinite``
  (``"error"``, the default: a row with NaN/inf is refused; ``"drop"``: dropped, counted).

Every option is checked by :meth:`Options.from_kwargs` before anything is read: an unknown
key is refused with the nearest known one, rates and sizes must be positive.
* ``chunk_size``: rows per chunk (default 100 000).

The summary: ``inputs`` (path, format), ``messages_read``, ``detections``, ``tracks``,
``skipped`` (messages, by reason), ``rows_dropped`` (detections, by reason),
``non_monotonic_times``, ``duplicate_ids_across_sources``, ``topics`` (per source
``"file:topic"``: type, messages, detections, adapter, skipped), ``warnings``, ``units``
and, where it applies, ``salvage``, ``associated`` and ``duplicate_rows``. ``source`` of every detection is
``"<file name>:<topic>"`` (tables: the file name, or its own ``source`` column).
"""

from __future__ import annotations

import builtins
import difflib
import fnmatch
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from tracelab.data.detections import Detections
from tracelab.errors import FormatError, InputError, UsageError
from tracelab.ingest import mcap, rosbag, table, video
from tracelab.ingest.mcap import MAGIC as MCAP_MAGIC
from tracelab.ingest.summary import DEFAULT_CHUNK, Collector, Summary
from tracelab.ingest.tableio import MAX_DECOMPRESSED_BYTES

__all__ = ["open", "iter_chunks", "list_topics", "detect", "IngestResult", "Options", "ChunkStream", "FORMATS", "LIMITS",
           "KNOWN_OPTIONS", "TIME_MODES"]

VIDEO_SUFFIXES = {".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm"}
TABLE_SUFFIXES = {".csv", ".tsv", ".txt", ".parquet", ".pq", ".dat", ".ndjson"}
FORMATS = ("mcap", "bag", "rosbag2", "rosbag2-storage", "table", "parquet", "video")


@dataclass
class IngestResult:
    detections: Detections
    summary: dict


#: resource limits (options of the same names): far above any sane log, low enough that a
#: crafted file cannot take the machine's memory (every import stays below ~500 MB)
LIMITS = {
    "max_chunk_bytes": 128 << 20,  # uncompressed bytes of one MCAP / ROS 1 bag chunk
    "max_id_length": 1024,  # characters of a track id or a source name
    "max_tracks": 500_000,  # distinct tracks of one ingest (~300 bytes of bookkeeping each)
    "max_decompressed_bytes": MAX_DECOMPRESSED_BYTES,  # a compressed table (.csv.gz, ...) once decompressed
}

_LOG = ("topics", "time", "id_field", "json_fields", "distro", "salvage", "frame")  # robot logs (MCAP, bags) only
_CORE = _LOG + ("chunk_size", "format")
_ASSOC = ("gate", "birth_hits", "death_misses")
_TABLE = ("preset", "columns", "time_unit", "frame_rate", "delimiter", "units", "nonfinite", "classes")
_VIDEO = tuple(video.DEFAULTS) + ("roi", "homography", "fps", "chunk_frames")
KNOWN_OPTIONS = _CORE + _ASSOC + _TABLE + tuple(LIMITS) + tuple(k for k in _VIDEO if k not in _ASSOC)
TIME_MODES = ("auto", "detection", "header", "log")
#: the options a format reads besides the common ones (chunk_size, format, limits, association)
_FORMAT_OPTIONS = {"log": _LOG, "table": _TABLE, "video": _VIDEO}
_FAMILY = {"mcap": "log", "bag": "log", "rosbag2": "log", "rosbag2-storage": "log", "table": "table", "parquet": "table",
           "video": "video"}
_FAMILY_NAME = {"log": "robot logs (MCAP, bags)", "table": "track tables", "video": "video"}


def unused_options(given, fmt: str) -> list[str]:
    """The options of ``given`` (names) that an input of format ``fmt`` does not read: they
    belong to another kind of input (``frame_rate`` is a table's, ``topics`` a log's)."""
    fam = _FAMILY.get(fmt)
    if fam is None:
        return []
    other = {k for f, ks in _FORMAT_OPTIONS.items() if f != fam for k in ks} - set(_FORMAT_OPTIONS[fam]) - set(_ASSOC)
    return sorted(k for k in given if k in other)


def _positive(name: str, v, integer: bool = False):
    try:
        ok = not isinstance(v, bool) and math.isfinite(float(v)) and float(v) > 0 and (not integer or float(v) == int(v))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise UsageError(f"ingest option {name} must be a {'whole ' if integer else ''}number > 0 (got {v!r})")
    return int(v) if integer else float(v)


def _unknown(keys) -> None:
    k = sorted(keys)[0]
    near = difflib.get_close_matches(k, KNOWN_OPTIONS, n=1, cutoff=0.6)
    hint = f"did you mean '{near[0]}'?" if near else f"known: {', '.join(sorted(KNOWN_OPTIONS))}"
    raise UsageError(f"unknown ingest option '{k}' ({hint})")


@dataclass
class Options:
    topics: list[str] | None = None
    time: str = "auto"
    id_field: str | None = None
    json_fields: dict | None = None
    distro: str | None = None
    salvage: bool = False
    frame: str | None = None
    chunk_size: int = DEFAULT_CHUNK
    association: dict = field(default_factory=dict)
    table: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)  # passed to the video importer
    format: str | None = None
    labels: dict = field(default_factory=dict)  # path -> source label (see label_for)
    limits: dict = field(default_factory=lambda: dict(LIMITS))
    given: tuple = ()  # the names of the options given (see unused_options)

    @classmethod
    def from_kwargs(cls, kw: dict) -> "Options":
        """Options from keywords, every one validated (:class:`UsageError`, one line)."""
        kw = {k: v for k, v in dict(kw).items() if v is not None}
        unknown = set(kw) - set(KNOWN_OPTIONS)
        if unknown:
            _unknown(unknown)
        o = cls()
        o.given = tuple(sorted(kw))
        topics = kw.pop("topics", None)
        if isinstance(topics, str):
            topics = [topics]
        if topics is not None and not all(isinstance(x, str) and x for x in topics):
            raise UsageError(f"ingest option topics must be topic names or globs (got {topics!r})")
        o.topics = list(topics) if topics else None
        o.time = kw.pop("time", "auto") or "auto"
        if o.time not in TIME_MODES:
            raise UsageError(f"time must be one of {', '.join(repr(m) for m in TIME_MODES)}, not {o.time!r}")
        o.id_field = kw.pop("id_field", None)
        o.json_fields = kw.pop("json_fields", None)
        o.distro = kw.pop("distro", None)
        frame = kw.pop("frame", None)
        if frame is not None and not (isinstance(frame, str) and frame):
            raise UsageError(f"ingest option frame must be a frame name such as map or world (got {frame!r})")
        o.frame = frame
        salvage = kw.pop("salvage", False)
        if not isinstance(salvage, bool) and salvage not in (0, 1):
            raise UsageError(f"ingest option salvage must be true or false (got {salvage!r})")
        o.salvage = bool(salvage)
        o.chunk_size = _positive("chunk_size", kw.pop("chunk_size", DEFAULT_CHUNK), integer=True)
        o.format = kw.pop("format", None)
        if o.format is not None and o.format not in FORMATS:
            raise UsageError(f"unknown input format {o.format!r}; use one of {', '.join(FORMATS)}")
        for k in LIMITS:
            if k in kw:
                o.limits[k] = _positive(k, kw.pop(k), integer=True)
        if "chunk_frames" in kw:
            kw["chunk_frames"] = _positive("chunk_frames", kw["chunk_frames"], integer=True)
        for k in ("gate", "frame_rate", "fps"):
            if k in kw:
                kw[k] = _positive(k, kw[k])
        for k in ("birth_hits", "death_misses"):
            if k in kw:
                kw[k] = _positive(k, kw[k], integer=True)
        if kw.get("nonfinite", "error") not in ("error", "drop"):
            raise UsageError(f"ingest option nonfinite must be 'error' or 'drop' (got {kw['nonfinite']!r})")
        for k in _ASSOC:
            if k in kw:
                o.association[k] = kw.pop(k)
        for k in _TABLE:
            if k in kw:
                o.table[k] = kw.pop(k)
        o.extra = kw
        if kw:  # video options: checked here, before anything is read
            video.check_options({k: v for k, v in kw.items() if k in video.DEFAULTS})
        return o

    def label_for(self, path) -> str:
        """The file part of a source: the file name, or as much of the path as tells
        inputs with the same name apart."""
        return self.labels.get(str(Path(path)), Path(path).name)

    def topic_selected(self, topic: str) -> bool:
        if not self.topics:
            return True
        return any(topic == p or fnmatch.fnmatchcase(topic, p) for p in self.topics)


# format detection -------------------------------------------------------------------


def _head(path: Path, n: int = 64) -> bytes:
    with builtins.open(path, "rb") as f:
        return f.read(n)


def _is_video_magic(b: bytes) -> bool:
    return (
        b[4:8] in (b"ftyp", b"moov", b"mdat", b"wide", b"free")
        or (b[:4] == b"RIFF" and b[8:12] == b"AVI ")
        or b[:4] == b"\x1a\x45\xdf\xa3"
    )


def detect(path) -> str:
    """The format of ``path``: one of :data:`FORMATS`. Raises :class:`FormatError` for an
    empty or unrecognised file, :class:`InputError` for a missing or unreadable path."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    if path.is_dir():
        if (path / "metadata.yaml").exists():
            return "rosbag2"
        storage = sorted(list(path.glob("*.db3")) + list(path.glob("*.mcap")))
        if storage:
            return "rosbag2"
        raise FormatError(f"{path}: a directory without metadata.yaml or .db3/.mcap storage files is not a ROS 2 bag")
    if not os.access(path, os.R_OK):
        raise InputError(f"{path}: permission denied (cannot read the file)")
    try:
        head = _head(path)
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    if not head:
        raise FormatError(f"{path}: the file is empty")
    suffix = path.suffix.lower()
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(b"#ROSBAG V"):
        if not head.startswith(b"#ROSBAG V2.0"):
            raise FormatError(f"{path}: ROS bag version {head[9:12].decode(errors='replace')} is not supported (only 2.0)")
        return "bag"
    if head.startswith(b"SQLite format 3\x00"):
        return "rosbag2-storage"
    if head.startswith(b"PAR1"):
        return "parquet"
    if suffix in VIDEO_SUFFIXES or _is_video_magic(head):
        return "video"
    if len(path.suffixes) >= 2 and path.suffixes[-2].lower() == ".csv" and suffix in (".gz", ".bz2", ".zst", ".lz4"):
        return "table"  # compressed canonical CSV (read through tracelab.ingest.tableio)
    if suffix in (".mcap", ".bag", ".db3"):
        raise FormatError(f"{path}: not a valid {suffix[1:]} file (its first bytes are not the {suffix[1:]} magic)")
    if b"\x00" in head:
        raise FormatError(
            f"{path}: unknown format (binary, not MCAP, ROS bag, SQLite, Parquet or video); "
            "tracelab reads .mcap, .bag, ROS 2 bag directories / .db3, .csv, .parquet, whitespace tables and video"
        )
    return "table"


# the stream ---------------------------------------------------------------------------


class ChunkStream:
    """Iterator of Detections chunks over one or more inputs; ``.summary`` (a dict, filled
    as the stream is read, complete once it is exhausted)."""

    def __init__(self, paths, options: dict):
        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise UsageError("no input paths given")
        self.opts = Options.from_kwargs(options)
        self._summary = Summary()
        lim = self.opts.limits
        self._collector = Collector(self._summary, self.opts.chunk_size, self.opts.association,
                                    max_id_length=lim["max_id_length"], max_tracks=lim["max_tracks"])
        self._gen = self._run()

    @property
    def summary(self) -> dict:
        return self._summary.to_dict()

    def __iter__(self):
        return self

    def __next__(self) -> Detections:
        return next(self._gen)

    def _run(self) -> Iterator[Detections]:
        fmts = [(p, self.opts.format or detect(p)) for p in self.paths]  # fail early on any bad path
        self.opts.labels = source_labels(self.paths)
        told = set()
        for p, fmt in fmts:
            unused = unused_options(self.opts.given, fmt)
            if unused and (fmt, tuple(unused)) not in told:  # said once per format, never silently dropped
                told.add((fmt, tuple(unused)))
                owner = sorted({_FAMILY_NAME[f] for f, ks in _FORMAT_OPTIONS.items() for k in unused if k in ks})
                self._summary.warn(f"{p.name}: ingest option{'s' if len(unused) > 1 else ''} {', '.join(unused)} "
                                   f"{'apply' if len(unused) > 1 else 'applies'} to {' and '.join(owner)}, not to "
                                   f"{fmt} inputs: not used")
            entry = {"path": str(p), "format": fmt}
            if fmt in ("mcap", "bag", "rosbag2", "rosbag2-storage"):
                entry["time"] = self.opts.time
            self._summary.inputs.append(entry)
            yield from self._read_one(p, fmt)
            self._collector.finish()
            if len(self._collector):
                yield self._collector.flush()

    def _read_one(self, path: Path, fmt: str) -> Iterator[Detections]:
        s, c, o = self._summary, self._collector, self.opts
        if fmt == "mcap":
            yield from mcap.read(path, o, s, c)
        elif fmt in ("bag", "rosbag2", "rosbag2-storage"):
            yield from rosbag.read(path, fmt, o, s, c)
        elif fmt in ("table", "parquet"):
            yield from table.read(path, fmt, o, s, c)
        elif fmt == "video":
            yield from self._video(path)
        else:
            raise UsageError(f"unknown format {fmt!r}; use one of {', '.join(FORMATS)}")

    def _video(self, path: Path) -> Iterator[Detections]:
        """Tracks of a video, streamed: each chunk holds the tracks that ended in the last
        ``chunk_frames`` frames (default 500), so memory is flat in the video's length; the
        ids do not depend on the chunking (:func:`tracelab.ingest.video.iter_chunks`)."""
        vopts = dict(self.opts.extra)
        known = set(getattr(video, "DEFAULTS", {}))
        for k, v in self.opts.association.items():
            if k in known:
                vopts.setdefault(k, v)
        vopts["chunk_frames"] = vopts.get("chunk_frames") or video.CHUNK_FRAMES
        gen = video.iter_chunks(path, **vopts)
        n = 0
        entry = self._summary.topics[path.name] = {"topic": "", "type": "video", "messages": 0, "detections": 0,
                                                   "adapter": "video"}
        while True:
            try:
                det = next(gen)
            except StopIteration as stop:
                vs = dict(stop.value or {})
                break
            n += len(det)
            entry["detections"] = n
            self._summary.detections += len(det)
            self._summary.tracks += det.n_tracks()
            yield det
        self._summary.messages_read += int(vs.get("frames", 0) or 0)
        entry["messages"] = int(vs.get("frames", 0) or 0)
        for w in vs.get("warnings", []) or []:
            self._summary.warn(str(w))
        units = vs.get("units")
        if isinstance(units, str):
            self._summary.units = {"t": "s", "x": units, "y": units}
        self._summary.extra.setdefault("video", {})[str(path)] = vs


def source_labels(paths: list[Path]) -> dict[str, str]:
    """Source labels: file names, lengthened by parent folders where two inputs share one
    (``day1/run.mcap``)."""
    full = [Path(os.path.abspath(p)).parts for p in paths]
    out = {}
    for p, parts in zip(paths, full):
        k = 1
        while k < len(parts) and sum(1 for q in full if q[-k:] == parts[-k:]) > 1:
            k += 1
        out[str(p)] = "/".join(parts[-k:])
    return out


def iter_chunks(path, **options) -> ChunkStream:
    """Stream Detections chunks from ``path`` (or a list of paths); see module docstring."""
    return ChunkStream(path, options)


def open(path, **options) -> IngestResult:  # noqa: A001 - the facade's name
    """Read ``path`` (or a list of paths) whole into an :class:`IngestResult`."""
    stream = iter_chunks(path, **options)
    parts = list(stream)
    return IngestResult(Detections.concat(parts), stream.summary)


def list_topics(path, **options) -> list[dict]:
    """``[{topic, type, messages, adapter, note}]`` for a log (tables and video: one row)."""
    path = Path(path)
    opts = Options.from_kwargs(options)
    fmt = opts.format or detect(path)
    if fmt == "mcap":
        return mcap.list_topics(path, opts)
    if fmt in ("bag", "rosbag2", "rosbag2-storage"):
        return rosbag.list_topics(path, fmt, opts)
    if fmt in ("table", "parquet"):
        return table.list_topics(path, fmt, opts)
    return [{"topic": "", "type": fmt, "messages": None, "adapter": fmt, "note": ""}]

"""Output formats of ``tracelab simulate --format``.

A writer is ``write(path: Path, sim: SimResult, **opts) -> None``; it writes the simulated
detections to ``path`` (the labels sidecar is written by the caller). ``csv`` and
``parquet`` live here; other formats are contributed by optional modules, imported lazily:

* ``tracelab.synth.logwriters`` with ``LOG_WRITERS`` (robot logs: mcap, mcap-json, bag,
  rosbag2-sqlite, rosbag2-mcap);
* ``tracelab.synth.videosim`` with ``VIDEO_WRITERS`` (rendered traffic video: video).

Every writer :func:`get_writer` returns writes atomically and never through a link
(:func:`atomic_output`): into a fresh private directory of a random name next to the output
(``tempfile.mkdtemp``, mode 0700: nothing can be planted in it), then each file it made
is renamed to its final name (``os.replace``, which replaces a link at that name, never its
target). A final name only ever holds a complete file (a ROS 2 bag directory: a complete
directory); after a failure or a kill only the hidden temporary is left.

A provider module may also define ``SUFFIXES: dict[str, str]`` (e.g. ``{".mcap": "mcap"}``)
so that :func:`format_for_path` picks its formats from an output's suffix. A provider that
is absent (``ModuleNotFoundError`` for exactly that module) just contributes nothing; any
other import error is a bug and propagates.
"""

from __future__ import annotations

import functools
import importlib
import os
import shutil
import stat
import tempfile
from pathlib import Path
from typing import Callable

from tracelab.errors import UsageError
from tracelab.ingest.tableio import write_detections

__all__ = ["WRITERS", "PROVIDERS", "get_writer", "available_formats", "format_for_path", "check_output_name", "DEFAULT_FORMAT",
           "atomic_output"]

DEFAULT_FORMAT = "parquet"


def _write_csv(path: Path, sim, **opts) -> None:
    """Canonical detections CSV (see :mod:`tracelab.ingest.tableio`)."""
    write_detections(Path(path), sim.detections, fmt="csv")


def _write_parquet(path: Path, sim, **opts) -> None:
    """Canonical detections Parquet with ``tracelab.schema`` metadata."""
    write_detections(Path(path), sim.detections, fmt="parquet")


#: writers implemented here
WRITERS: dict[str, Callable] = {"csv": _write_csv, "parquet": _write_parquet}

#: optional provider modules and the name of their writer dict
PROVIDERS: tuple[tuple[str, str], ...] = (("tracelab.synth.logwriters", "LOG_WRITERS"), ("tracelab.synth.videosim", "VIDEO_WRITERS"))

_SUFFIXES = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet"}
# suffixes of the provider formats, used when a provider is present but declares none
_KNOWN_SUFFIXES = {
    ".mcap": "mcap",
    ".bag": "bag",
    ".db3": "rosbag2-sqlite",
    ".mp4": "video",
    ".avi": "video",
    ".mkv": "video",
}


def _provider(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name == module:
            return None
        raise


def _all_writers() -> dict[str, Callable]:
    out = dict(WRITERS)
    for module, attr in PROVIDERS:
        mod = _provider(module)
        if mod is not None:
            for fmt, fn in (getattr(mod, attr, None) or {}).items():
                out.setdefault(fmt, fn)
    return out


def available_formats() -> list[str]:
    """Names of every format that can be written now (built-in and provided), sorted."""
    return sorted(_all_writers())


def get_writer(fmt: str) -> Callable:
    """The writer for ``fmt`` (atomic, see :func:`atomic_output`); :class:`UsageError`
    naming the available formats otherwise."""
    writers = _all_writers()
    if fmt not in writers:
        raise UsageError(f"unknown or unavailable output format '{fmt}'; available: {', '.join(sorted(writers))}")
    return functools.partial(atomic_output, write=writers[fmt])


def _move_into_place(src: Path, dest: Path, scratch: Path) -> None:
    """Rename ``src`` to ``dest``: a file replaces whatever file or link is there; a
    directory replaces a link (removed: its target is untouched) or a directory (moved into
    ``scratch`` first, removed after)."""
    try:
        st = os.lstat(dest)
    except FileNotFoundError:
        st = None
    if src.is_dir() and st is not None:
        if stat.S_ISDIR(st.st_mode):
            old = scratch / (".old-" + dest.name)
            os.rename(dest, old)
        else:
            os.unlink(dest)  # a link or a file in the way of a directory
    os.replace(src, dest)


def atomic_output(path, *args, write: Callable, **opts):
    """``write(path, *args, **opts)`` without writing through a link or leaving a partial
    file under ``path``'s name: ``write`` writes at ``TMP/<name>`` (and any sidecar files it
    makes next to it, such as a video's truth CSV) in a new private directory ``TMP`` of a
    random name in ``path``'s directory; then each of those files is renamed to the same name
    next to ``path``, ``path`` itself last. Returns what ``write`` returns."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-{os.getpid()}-", dir=parent))
    try:
        out = write(tmp / path.name, *args, **opts)
        made = sorted((e for e in tmp.iterdir() if e.name != path.name), key=lambda e: e.name)
        for e in made + [tmp / path.name]:
            if os.path.lexists(e):
                _move_into_place(e, parent / e.name, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _suffixes() -> dict[str, str]:
    suffixes = dict(_KNOWN_SUFFIXES)
    suffixes.update(_SUFFIXES)
    for module, _ in PROVIDERS:
        mod = _provider(module)
        if mod is not None:
            suffixes.update({k.lower(): v for k, v in (getattr(mod, "SUFFIXES", None) or {}).items()})
    return suffixes


def check_output_name(path, fmt: str) -> None:
    """Refuse an output name whose suffix belongs to no format or to another one than ``fmt``
    (``out.txt`` would get Parquet bytes); names without a suffix are accepted."""
    name = Path(path).name.lower()
    suffix = ".csv" if name.endswith(".csv.gz") else Path(name).suffix
    if not suffix:
        return
    suffixes = _suffixes()
    own = sorted(s for s, f in suffixes.items() if f == fmt)
    if suffix in own or not own:
        return
    if suffix not in suffixes:
        raise UsageError(f"cannot write {fmt} to '{Path(path).name}': '{suffix}' is not an output suffix "
                         f"(use {' or '.join(own)}, or another format with --format)")
    raise UsageError(f"'{Path(path).name}' names a {suffixes[suffix]} file but the format is {fmt}: use {' or '.join(own)}")


def format_for_path(path) -> str:
    """The format implied by an output path's suffix (``.csv`` -> csv, ``.parquet`` ->
    parquet, ``.mcap`` -> mcap, ...), :data:`DEFAULT_FORMAT` when the suffix says nothing."""
    name = Path(path).name.lower()
    if name.endswith(".csv.gz"):
        return "csv"
    return _suffixes().get(Path(name).suffix, DEFAULT_FORMAT)

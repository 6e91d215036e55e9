"""Output formats of ``tracelab simulate --format``.

A writer is ``write(path: Path, sim: SimResult, **opts) -> None``; it writes the simulated
detections to ``path`` (the labels sidecar is written by the caller). ``csv`` and
``parquet`` live here; other formats are contributed by optional modules, imported lazily:

* ``tracelab.synth.logwriters`` with ``LOG_WRITERS`` (robot logs: mcap, mcap-json, bag,
  rosbag2-sqlite, rosbag2-mcap);
* ``tracelab.synth.videosim`` with ``VIDEO_WRITERS`` (rendered traffic video: video).

A provider module may also define ``SUFFIXES: dict[str, str]`` (e.g. ``{".mcap": "mcap"}``)
so that :func:`format_for_path` picks its formats from an output's suffix. A provider that
is absent (``ModuleNotFoundError`` for exactly that module) just contributes nothing; any
other import error is a bug and propagates.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable

from tracelab.errors import UsageError
from tracelab.ingest.tableio import write_detections

__all__ = ["WRITERS", "PROVIDERS", "get_writer", "available_formats", "format_for_path", "check_output_name", "DEFAULT_FORMAT"]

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
    """The writer for ``fmt``; :class:`UsageError` naming the available formats otherwise."""
    writers = _all_writers()
    if fmt not in writers:
        raise UsageError(f"unknown or unavailable output format '{fmt}'; available: {', '.join(sorted(writers))}")
    return writers[fmt]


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

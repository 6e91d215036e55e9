"""Crash-safe files and content hashes: the one atomic writer of tracelab.

A file is written to a temporary name in the target directory (``tempfile``: ``.NAME.tmp-PID-*``,
so that :class:`tracelab.session.directory.Session` can remove the leftovers of a killed
process), flushed and fsync'ed, hashed, then renamed over the final name (``os.replace`` is
atomic on POSIX) and the directory fsync'ed: a final name only ever holds a complete file. The
content hash (BLAKE2b, 256 bits, streamed in 1 MiB blocks) is returned in an
:class:`Artifact`, which the session records in its manifest; :func:`read_verified` re-hashes
the bytes on load and refuses a file whose hash differs.

:class:`AtomicFile` is the writer; any code that writes a file by path (a Parquet writer, numpy,
a Rerun recording stream) writes ``AtomicFile.tmp`` and gets the rename on success, the
temporary removed on error. :func:`atomic_write_bytes` / :func:`atomic_write_json` are the
one-call forms.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from tracelab.data.jsonsafe import dumps, json_safe
from tracelab.session.hooks import debug_hook

__all__ = ["Artifact", "AtomicFile", "hash_bytes", "hash_file", "fsync_dir", "finish", "atomic_write_bytes",
           "atomic_write_json", "read_verified"]

_BLOCK = 1 << 20
_HASH = "blake2b"


def _hasher():
    return hashlib.blake2b(digest_size=32)


def hash_bytes(data) -> str:
    h = _hasher()
    h.update(data)
    return h.hexdigest()


def hash_file(path) -> str:
    """BLAKE2b-256 of a file's content (hex), streamed: constant memory for any size. A
    directory (e.g. a ROS 2 bag) hashes every file under it in sorted order, with its
    relative path."""
    path = Path(path)
    h = _hasher()
    if path.is_dir():
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(str(f.relative_to(path)).encode() + b"\0")
            h.update(hash_file(f).encode())
        return h.hexdigest()
    with open(path, "rb", buffering=0) as f:
        buf = bytearray(_BLOCK)
        view = memoryview(buf)
        while True:
            n = f.readinto(buf)
            if not n:
                break
            h.update(view[:n])
    return h.hexdigest()


@dataclass(frozen=True)
class Artifact:
    """What the manifest records of one artifact file."""

    name: str  # file name inside the session directory
    size: int
    blake2b: str
    schema: str | None = None

    def to_dict(self) -> dict:
        d = {"path": self.name, "size": self.size, _HASH: self.blake2b}
        if self.schema:
            d["schema"] = self.schema
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Artifact":
        return cls(d["path"], int(d["size"]), d[_HASH], d.get("schema"))


def fsync_dir(path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(str(path), os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_UMASK: list[int] = []


def _file_mode() -> int:
    """The mode ``open(path, "w")`` would give (``mkstemp`` creates files 0600)."""
    if not _UMASK:
        m = os.umask(0o022)
        os.umask(m)
        _UMASK.append(m)
    return 0o666 & ~_UMASK[0]


def finish(tmp, path, schema: str | None = None) -> Artifact:
    """Hash the complete, fsync'ed temporary ``tmp`` and rename it to ``path``."""
    tmp, path = Path(tmp), Path(path)
    digest = hash_file(tmp)
    size = tmp.stat().st_size
    debug_hook("tmp_written", path.name)
    os.replace(tmp, path)
    fsync_dir(path.parent)
    debug_hook("renamed", path.name)
    return Artifact(path.name, size, digest, schema)


class AtomicFile:
    """``with AtomicFile(path, schema) as f:`` write the file at ``f.tmp`` (by path or
    ``open(f.tmp, "wb")``); on a clean exit it is fsync'ed, hashed and renamed to ``path``
    and ``f.artifact`` is its record; on an exception the temporary is removed."""

    def __init__(self, path, schema: str | None = None):
        self.path = Path(path)
        self.schema = schema
        fd, name = tempfile.mkstemp(prefix=f".{self.path.name}.tmp-{os.getpid()}-", dir=self.path.parent)
        try:
            os.fchmod(fd, _file_mode())
        finally:
            os.close(fd)
        self.tmp = Path(name)
        self.artifact: Artifact | None = None

    def __enter__(self) -> "AtomicFile":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            self.tmp.unlink(missing_ok=True)
            return False
        _fsync_file(self.tmp)
        self.artifact = finish(self.tmp, self.path, self.schema)
        return False


def atomic_write_bytes(path, data: bytes, schema: str | None = None) -> Artifact:
    with AtomicFile(path, schema) as af:
        with open(af.tmp, "wb") as f:
            f.write(data)
    return af.artifact


def atomic_write_json(path, obj, schema: str | None = None) -> Artifact:
    return atomic_write_bytes(path, (dumps(json_safe(obj), indent=1) + "\n").encode(), schema)


def read_verified(path, expect: str | None) -> bytes | None:
    """The bytes of ``path`` if its BLAKE2b equals ``expect`` (None: no check), else None."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    if expect is not None and hash_bytes(data) != expect:
        return None
    return data

"""Crash-safe files and content hashes: the one atomic writer of tracelab.

A file is written to a temporary made by ``tempfile.mkstemp`` in the target directory (a random
name ``.NAME.tmp-PID-*``, the pid so that :class:`tracelab.session.directory.Session` can remove
the leftovers of a killed process; created with ``O_EXCL | O_NOFOLLOW`` and written through its
own descriptor: a planted name or link is never written through), flushed and fsync'ed (a large file on a thread while it is hashed), hashed, then renamed over the final name (``os.replace`` is
atomic on POSIX) and the directory fsync'ed: a final name only ever holds a complete file. The
content hash (BLAKE2b, 256 bits, streamed in 1 MiB blocks) is returned in an
:class:`Artifact`, which the session records in its manifest; :func:`read_verified` re-hashes
the bytes on load and refuses a file whose hash differs.

:class:`AtomicFile` is the writer; code that writes a file object writes ``AtomicFile.open()``,
code that only takes a path (a Rerun recording stream) writes ``AtomicFile.tmp``, and gets the rename on success, the
temporary removed on error. :func:`atomic_write_bytes` / :func:`atomic_write_json` are the
one-call forms.
"""

from __future__ import annotations

import hashlib
import os
import stat
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from tracelab.data.jsonsafe import dumps, json_safe
from tracelab.errors import UsageError
from tracelab.session.hooks import debug_hook

__all__ = ["Artifact", "AtomicFile", "hash_bytes", "hash_file", "stage_intact", "fsync_dir", "fsync_started", "finish", "atomic_write_bytes",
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


_UMASK: list[int] = []


def _file_mode() -> int:
    """The mode ``open(path, "w")`` would give (``mkstemp`` creates files 0600)."""
    if not _UMASK:
        m = os.umask(0o022)
        os.umask(m)
        _UMASK.append(m)
    return 0o666 & ~_UMASK[0]


def _same_file(a: os.stat_result, b: os.stat_result) -> bool:
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _hash_fd(fd: int) -> tuple[str, int]:
    """BLAKE2b and size of the whole content of an open file (read from offset 0)."""
    h = _hasher()
    off = 0
    while True:
        b = os.pread(fd, _BLOCK, off)
        if not b:
            break
        h.update(b)
        off += len(b)
    return h.hexdigest(), off


def finish(tmp, path, schema: str | None = None, fd: int | None = None, synced=None) -> Artifact:
    """Hash the complete, fsync'ed temporary ``tmp`` and rename it to ``path``. With ``fd``
    (the temporary's own descriptor) the content is hashed through it, and ``tmp`` must
    still be that very file (not replaced, e.g. by a symbolic link) before and after the
    rename: else :class:`UsageError` and nothing is left under ``path``'s name by us.
    ``synced``: called after the hashing, before the rename (the wait for an fsync of the
    temporary that ran meanwhile: :func:`fsync_started`)."""
    tmp, path = Path(tmp), Path(path)
    if fd is None:
        digest, size = hash_file(tmp), tmp.stat().st_size
    else:
        mine = os.fstat(fd)
        try:
            now = os.lstat(tmp)
        except OSError:
            now = None
        if now is None or not stat.S_ISREG(now.st_mode) or not _same_file(now, mine):
            raise UsageError(f"{tmp} was replaced while tracelab wrote it (by a link or another file); "
                             f"{path} is left as it was")
        digest, size = _hash_fd(fd)
    if synced is not None:
        synced()
    debug_hook("tmp_written", path.name)
    os.replace(tmp, path)
    if fd is not None:
        now = os.lstat(path)
        if not stat.S_ISREG(now.st_mode) or not _same_file(now, os.fstat(fd)):  # swapped between check and rename
            path.unlink(missing_ok=True)
            raise UsageError(f"{tmp} was replaced while tracelab wrote it (by a link or another file); {path} removed")
    fsync_dir(path.parent)
    debug_hook("renamed", path.name)
    return Artifact(path.name, size, digest, schema)


#: files at least this large are fsync'ed on a thread while they are hashed (both wait on
#: the kernel or hash without the GIL: the wall time of the two overlaps)
FSYNC_THREAD_BYTES = 1 << 20


def fsync_started(fd: int):
    """``os.fsync(fd)`` started on a thread; returns the wait for it (raising its error)."""
    err: list[BaseException] = []

    def run():
        try:
            os.fsync(fd)
        except BaseException as e:  # raised by the wait
            err.append(e)

    th = threading.Thread(target=run, name="tracelab-fsync", daemon=True)
    th.start()

    def wait():
        th.join()
        if err:
            raise err[0]

    return wait


class AtomicFile:
    """``with AtomicFile(path, schema) as f:`` write the file through ``f.open()`` (a binary
    file object on the temporary's own descriptor: nothing is ever opened by name, so no
    link can redirect the write) or, for writers that only take a path, at ``f.tmp``; on a
    clean exit it is fsync'ed, hashed and renamed to ``path`` and ``f.artifact`` is its
    record; on an exception the temporary is removed.

    The temporary is made by :func:`tempfile.mkstemp` in the target's directory
    (``O_CREAT | O_EXCL | O_NOFOLLOW``, a random name ``.NAME.tmp-PID-XXXXXXXX``): a name
    planted in advance, a link or not, is never opened, only avoided. Before the rename the
    temporary is checked to still be the file made here (same inode, a regular file)."""

    def __init__(self, path, schema: str | None = None):
        self.path = Path(path)
        self.schema = schema
        fd, name = tempfile.mkstemp(prefix=f".{self.path.name}.tmp-{os.getpid()}-", dir=self.path.parent)
        try:
            os.fchmod(fd, _file_mode())
        except BaseException:
            os.close(fd)
            Path(name).unlink(missing_ok=True)
            raise
        self._fd: int | None = fd
        self.tmp = Path(name)
        self.artifact: Artifact | None = None

    def open(self):
        """A binary file object writing the temporary through its descriptor (closing it
        leaves the descriptor to this AtomicFile)."""
        if self._fd is None:
            raise ValueError("the AtomicFile is finished")
        return os.fdopen(os.dup(self._fd), "wb")

    def _close_fd(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "AtomicFile":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is not None:
            self._close_fd()
            self.tmp.unlink(missing_ok=True)
            return False
        wait = None
        try:
            if os.fstat(self._fd).st_size >= FSYNC_THREAD_BYTES:
                wait = fsync_started(self._fd)  # the kernel writes it back while it is hashed
            else:
                os.fsync(self._fd)
            self.artifact = finish(self.tmp, self.path, self.schema, fd=self._fd, synced=wait)
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise
        finally:
            if wait is not None:
                try:
                    wait()  # done (finish waited) or failing: not left running on a closed descriptor
                except OSError:
                    pass
            self._close_fd()
        return False


def atomic_write_bytes(path, data: bytes, schema: str | None = None) -> Artifact:
    with AtomicFile(path, schema) as af:
        with af.open() as f:
            f.write(data)
    return af.artifact


def atomic_write_json(path, obj, schema: str | None = None) -> Artifact:
    return atomic_write_bytes(path, (dumps(json_safe(obj), indent=1) + "\n").encode(), schema)


def stage_intact(root, rec: dict | None, key: str) -> bool:
    """Whether the stage record ``rec`` (None: no such stage) has the key ``key`` and every
    artifact it lists is under ``root`` with its recorded size and hash, each hashed as a
    stream (constant memory: a stage's artifacts can be gigabytes)."""
    if not rec or rec.get("key") != key:
        return False
    for a in rec.get("artifacts", []):
        art = Artifact.from_dict(a)
        p = Path(root) / art.name
        try:
            if not p.is_file() or p.stat().st_size != art.size or hash_file(p) != art.blake2b:
                return False
        except OSError:
            return False
    return True


def read_verified(path, expect: str | None) -> bytes | None:
    """The bytes of ``path`` if its BLAKE2b equals ``expect`` (None: no check), else None."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    if expect is not None and hash_bytes(data) != expect:
        return None
    return data

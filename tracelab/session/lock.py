"""The session lock: one run writes a session, readers read it only when no run is writing.

``SESSION/.lock`` carries an advisory ``flock`` (released by the kernel when its process ends,
even by SIGKILL):

* a **run** takes it exclusively (:meth:`SessionLock.exclusive`) and writes its pid into it;
  a second run fails at once with :class:`UsageError` naming the session and the pid. Readers
  hold it only for the seconds their reads take, so a run that finds only readers waits for
  them, up to ``READER_WAIT_S`` (then fails, saying so).
* a **reader** (``tracelab view``, ``audit``, ``classify --model SESSION``, the API's
  :class:`~tracelab.session.directory.Session` reads) takes it shared (:meth:`SessionLock.shared`)
  and *refuses* a session with a run in progress, at once, with one line naming the session and
  the pid of the run. Refusing rather than waiting: a run takes from seconds to hours and a
  reader that blocks silently for that long looks hung; the error says what to wait for.

The lock file is opened with ``O_NOFOLLOW | O_NONBLOCK`` and must be a regular file with one
link: a planted symbolic link, hard link, directory or FIFO named ``.lock`` is refused with one
line (exit 2) and never truncated, written or followed. A read-only session (no write access)
is read without a lock when it has no lock file (nothing can be writing it).
"""

from __future__ import annotations

import errno
import fcntl
import os
import stat
import time
from pathlib import Path

from tracelab.errors import UsageError

__all__ = ["LOCK", "READER_WAIT_S", "SessionLock"]

LOCK = ".lock"
READER_WAIT_S = 30.0  # how long a run waits for readers to finish before it gives up
_POLL_S = 0.05


class SessionLock:
    """The ``.lock`` of one session directory (one descriptor, one mode at a time)."""

    def __init__(self, directory):
        self.dir = Path(directory)
        self.path = self.dir / LOCK
        self.fd: int | None = None
        self.mode: str | None = None  # "exclusive" | "shared" | None
        self.depth = 0  # nested shared holds

    # ------------------------------------------------------------------ opening
    def _open(self, writable: bool) -> int | None:
        flags = os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        try:
            fd = os.open(self.path, flags | os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            if not writable and e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
                try:
                    fd = os.open(self.path, flags | os.O_RDONLY)
                except FileNotFoundError:
                    return None  # a read-only session without a lock file: nothing can be writing it
                except OSError as e2:
                    raise self._refuse(e2) from None
            else:
                raise self._refuse(e) from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            what = "a directory" if stat.S_ISDIR(st.st_mode) else (
                "a hard link to another file" if stat.S_ISREG(st.st_mode) else "not a regular file")
            raise UsageError(f"{self.path} is {what}; tracelab will not use it as the session lock: remove it")
        return fd

    def _refuse(self, e: OSError) -> UsageError:
        if e.errno == errno.ELOOP:
            return UsageError(f"{self.path} is a symbolic link; tracelab will not follow it to lock the session: remove it")
        if e.errno == errno.EISDIR:
            return UsageError(f"{self.path} is a directory; tracelab will not use it as the session lock: remove it")
        return UsageError(f"cannot open the session lock {self.path}: {e.strerror or e}")

    def holder(self, fd: int | None = None) -> str:
        """The pid written by the run holding (or that last held) the lock, or "?"."""
        try:
            return os.pread(self.fd if fd is None else fd, 32, 0).decode(errors="replace").strip() or "?"
        except OSError:
            return "?"

    # ------------------------------------------------------------------ modes
    def exclusive(self) -> None:
        """Take the session for a run (see the module docstring)."""
        if self.mode == "exclusive":
            return
        if self.mode == "shared":
            raise UsageError(f"session {self.dir} is being read by this process; finish reading before running")
        fd = self._open(writable=True)
        deadline = time.monotonic() + READER_WAIT_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                pass
            try:  # a shared lock is free unless a run holds it: then only readers are in
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                fcntl.flock(fd, fcntl.LOCK_UN)
                readers = True
            except OSError:
                readers = False
            if not readers:
                other = self.holder(fd)
                os.close(fd)
                raise UsageError(f"session {self.dir} is in use by another tracelab run (pid {other}); "
                                 "wait or use another --session")
            if time.monotonic() > deadline:
                os.close(fd)
                raise UsageError(f"session {self.dir} has been read by another tracelab process (view, audit or "
                                 f"classify) for over {READER_WAIT_S:g} s; run again when it has finished")
            time.sleep(_POLL_S)
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self.fd, self.mode = fd, "exclusive"

    def shared(self) -> None:
        """Hold the session for reading (nested calls count); refuses a run in progress."""
        if self.mode == "shared":
            self.depth += 1
            return
        if self.mode == "exclusive":
            raise ValueError("the session is held by this process's run: its reads need no shared lock")
        fd = self._open(writable=False)
        if fd is None:
            self.mode, self.depth = "shared", 1
            return
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            other = self.holder(fd)
            os.close(fd)
            raise UsageError(f"session {self.dir} has a tracelab run in progress (pid {other}); "
                             "read it when the run has finished") from None
        self.fd, self.mode, self.depth = fd, "shared", 1

    def release(self) -> None:
        """End one hold (a shared one counts down to zero)."""
        if self.mode == "shared" and self.depth > 1:
            self.depth -= 1
            return
        if self.fd is not None:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            finally:
                os.close(self.fd)
        self.fd, self.mode, self.depth = None, None, 0

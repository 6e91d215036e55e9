"""A session: a directory holding a run's configuration, every stage's artifact and a
manifest with provenance.

Layout (see ``docs/ARTIFACTS.md``)::

    SESSION/
      manifest.json            schema tracelab.session.directory/1, written last and atomically
      config.json              the parameters and inputs of the last run
      detections.parquet       ingest      (test_detections.parquet with --test,
      labels.parquet                        labels when a ground-truth sidecar exists,
      ingest.json                           per-input ingest summaries)
      tracks.parquet           preprocess  (+ preprocess.json: counts and dropped tracks)
      trajectories.parquet     reconstruct
      clusters.parquet         cluster
      model.npz                model
      classifications.parquet  classify    (+ final.parquet)
      report.json              evaluate

The manifest records, per stage, its cache key, the artifacts it wrote (name, size,
BLAKE2b), its time and counts. A stage is reused when its key is unchanged *and* every
artifact it lists is present with the recorded content hash; anything else (a missing,
truncated or foreign file, a run killed half-way) makes the stage run again. The manifest
is rewritten atomically after every stage, so a killed run leaves a consistent session
that the next run resumes from.

Readers and runs (:mod:`tracelab.session.lock`): a run holds ``.lock`` exclusively; readers
(:meth:`Session.reading`, taken by every artifact read) hold it shared and refuse, in one line
naming the pid, a session with a run in progress. A run marks the manifest ``complete: false``
before its first stage and ``true`` after its last: a manifest left incomplete (a run killed or
failed between stages, whose artifacts may come from two runs) is refused by readers until a
run finishes it.

Input files are identified by content (BLAKE2b, streamed). Hashing a 1 GB log takes about
a second, so the manifest keeps a cache ``path -> (size, mtime_ns, inode, hash)``: a file
whose size, mtime and inode are unchanged is not re-read.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
import platform
import re
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import pyarrow as pa

from tracelab.errors import UsageError
from tracelab.ingest.tableio import arrow_to_detections
from tracelab.method.model import load_model
from tracelab.session.files import Artifact, atomic_write_json, hash_file, read_verified, stage_intact
from tracelab.session.hooks import debug_hook
from tracelab.session.lock import SessionLock
from tracelab.session.tables import (
    as_read,
    clusters_from_table,
    labels_from_table,
    read_table,
    tracks_from_table,
    trajectories_from_table,
    write_table,
)
from tracelab.version import __version__

__all__ = ["Session", "write_kept", "keep_written", "drop_kept", "MANIFEST", "SESSION_SCHEMA", "SESSION_VERSION", "is_session", "dependency_versions"]

MANIFEST = "manifest.json"
#: tables the run's own Session keeps in memory after reading them (see Session.table)
TABLES_KEPT = 4
SESSION_SCHEMA = "tracelab.session"
SESSION_VERSION = 1
_DEPS = ("numpy", "scipy", "scikit-learn", "pyarrow", "rich", "rerun-sdk", "mcap", "rosbags", "opencv-python-headless")


def is_session(path) -> bool:
    return (Path(path) / MANIFEST).is_file()


def dependency_versions() -> dict[str, str | None]:
    out = {"python": platform.python_version()}
    for d in _DEPS:
        try:
            out[d] = metadata.version(d)
        except metadata.PackageNotFoundError:
            out[d] = None
    return out


class TableCache:
    """The last ``kept`` tables the run's own Session read or wrote (it holds the exclusive
    lock: nobody else writes the session), by name and the manifest's content hashes, the
    least recently used dropped first, so that the stages reading one artifact (the
    trajectories: cluster, model, predict; the tracks: reconstruct, classify, predict) read
    and verify it once, or not at all when the run wrote it (:func:`write_kept`).
    The tables are immutable; the metadata is handed out as copies."""

    def __init__(self, kept: int = TABLES_KEPT):
        self.kept = int(kept)
        self._d: dict = {}

    @staticmethod
    def key(manifest: dict, name: str, kind: str, parts: list[str]):
        """The key of table ``name`` (or its ``parts``); None when one is not in the manifest."""
        hashes = {a["path"]: a["blake2b"] for rec in manifest["stages"].values() for a in rec.get("artifacts", [])}
        got = tuple(hashes.get(q) for q in (parts or [name]))
        return None if None in got else (name, kind, got)

    def get(self, key):
        if key is None or key not in self._d:
            return None
        tbl, meta = self._d[key] = self._d.pop(key)  # now the most recently used
        return tbl, copy.deepcopy(meta)

    def drop(self, name: str) -> None:
        """Forget the tables of artifact ``name``."""
        for k in [k for k in self._d if k[0] == name]:
            del self._d[k]

    def put(self, key, tbl, meta) -> tuple:
        """Keep ``(tbl, meta)`` under ``key`` (None: not kept); returns them."""
        if key is not None:
            self._d.pop(key, None)
            self._d[key] = (tbl, copy.deepcopy(meta))
            while len(self._d) > self.kept:
                self._d.pop(next(iter(self._d)))
        return tbl, meta


def write_kept(sess: "Session", name: str, table: pa.Table, kind: str, meta: dict | None = None) -> Artifact:
    """Write artifact ``name`` of ``sess`` (:func:`tracelab.session.tables.write_table`); the
    run's own Session keeps it as :meth:`Session.table` would read it back
    (:func:`tracelab.session.tables.as_read`, under the content hash written), so that the
    next stages do not read, verify and decode it again."""
    art = write_table(sess.file(name), table, kind, meta)
    keep_written(sess, art, table, kind, meta)
    return art


def keep_written(sess: "Session", art: Artifact, table: pa.Table, kind: str, meta: dict | None = None) -> None:
    """The run's own Session keeps ``table``, just written as ``art`` (by
    :func:`write_kept`, or a :class:`tracelab.session.tables.TableWriter`), as
    :meth:`Session.table` would read it back."""
    if sess._lock.mode == "exclusive":
        sess._tables.put((art.name, kind, (art.blake2b,)), *as_read(table, kind, meta))


def drop_kept(sess: "Session", name: str) -> None:
    """The run's own Session forgets the table of artifact ``name`` (the run holds what it
    needs of it, e.g. the trajectories converted once): its memory is freed."""
    sess._tables.drop(name)


def read_parts(sess, name: str, kind: str, parts: list[str]):
    """``(table, meta)`` of artifact ``name`` of ``sess`` read and verified, or, with ``parts``
    (a distributed run's partitions), each part read, verified and concatenated (the first
    part's metadata)."""
    if not parts:
        return read_table(sess._bytes(name), kind, where=str(sess.path / name))
    tables = [read_table(sess._bytes(q), kind, where=str(sess.path / q)) for q in parts]
    first, meta = tables[0]
    return pa.concat_tables([t.replace_schema_metadata(first.schema.metadata) for t, _ in tables]), meta


class Session:
    """A session directory. ``Session(path)`` creates it if needed (``create=False``: it
    must already hold a manifest). Artifacts are addressed by file name."""

    def __init__(self, path, create: bool = True):
        self.path = Path(path)
        if self.path.exists() and not self.path.is_dir():
            raise UsageError(f"session path {self.path} exists and is not a directory")
        if not create and not is_session(self.path):
            raise UsageError(f"{self.path} is not a tracelab session (no {MANIFEST}); create one with tracelab run")
        if create:
            try:
                self.path.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise UsageError(f"cannot create the session directory {self.path}: {e.strerror or e}") from None
        self.manifest = self._load_manifest()
        self._lock = SessionLock(self.path)
        self._served = False  # an artifact was read by this Session (see reading())
        self._tables = TableCache()  # the run's own reads of tables (see table())
        self._clean_tmp()

    # ------------------------------------------------------------------ manifest
    def _load_manifest(self) -> dict:
        p = self.path / MANIFEST
        m = None
        if p.is_file():
            try:
                m = json.loads(p.read_text())
            except (OSError, ValueError):
                m = None  # unreadable (cannot happen with atomic writes; be safe): start afresh
            if m is not None and (m.get("schema") != SESSION_SCHEMA or m.get("version") != SESSION_VERSION):
                raise UsageError(
                    f"{p} is a session of another kind or version ({m.get('schema')!r} v{m.get('version')}); "
                    "use another --session directory"
                )
        if m is None:
            m = {"schema": SESSION_SCHEMA, "version": SESSION_VERSION, "created": _now(), "stages": {}, "hash_cache": {}}
        m.setdefault("stages", {})
        m.setdefault("hash_cache", {})
        return m

    def save_manifest(self) -> None:
        self.manifest["updated"] = _now()
        self.manifest["tracelab_version"] = __version__
        atomic_write_json(self.path / MANIFEST, self.manifest)

    def _clean_tmp(self) -> None:
        for p in self.path.glob(".*.tmp-*"):
            m = re.search(r"\.tmp-(\d+)", p.name)  # also ".model.npz.tmp-PID.tmp" (model.save's own temporary)
            if not m:
                continue
            pid = int(m.group(1))
            if pid != os.getpid() and not _alive(pid):
                try:
                    p.unlink(missing_ok=True)  # a link is removed, never followed
                except OSError:
                    pass  # a read-only session: leave it

    # ------------------------------------------------------------------ locking
    def lock(self) -> None:
        """Take the session for this process's run (:meth:`SessionLock.exclusive`): a second
        run on the same session fails with :class:`UsageError` instead of interleaving its
        writes; readers are waited for a little (they hold the lock for seconds)."""
        self._lock.exclusive()

    def unlock(self) -> None:
        if self._lock.mode == "exclusive":
            self._lock.release()

    @contextlib.contextmanager
    def reading(self):
        """Hold the session for a group of reads (re-entrant): a shared lock, so no run can
        start writing meanwhile; a run in progress is refused at once
        (:meth:`SessionLock.shared`). On the first hold the manifest is re-read under the
        lock and must be complete (a run killed or failed between stages leaves artifacts of
        two runs: refused, never read as one); once this Session has served an artifact, a
        manifest changed by a later run is refused too (reopen the session), so that one
        Session never mixes two runs. The run's own Session (holding the exclusive lock)
        reads without these checks."""
        if self._lock.mode == "exclusive":
            yield self
            return
        self._lock.shared()
        try:
            if self._lock.depth == 1:
                self._refresh()
            yield self
        finally:
            self._lock.release()

    def _refresh(self) -> None:
        if not (self.path / MANIFEST).is_file():
            raise UsageError(f"{self.path} is not a tracelab session (no {MANIFEST}); create one with tracelab run")
        m = self._load_manifest()
        if m.get("complete") is False:
            raise UsageError(
                f"session {self.path} is incomplete: its last run (pid {self._lock.holder()}) stopped between stages "
                "(killed or failed), so its artifacts may come from two runs; run that tracelab run again to finish it"
            )
        if self._served and m.get("stages") != self.manifest.get("stages"):
            raise UsageError(f"session {self.path} was changed by another run since it was opened here; open it again")
        self.manifest = m

    # ------------------------------------------------------------------ inputs
    def input_hash(self, path) -> str:
        """Content hash of an input file or directory, re-read only when its size, mtime or
        inode changed since the last time this session saw it."""
        path = Path(path)
        st = _stat(path)
        key = str(path.resolve())
        c = self.manifest["hash_cache"].get(key)
        if c and c.get("stat") == st:
            return c["blake2b"]
        h = hash_file(path)
        self.manifest["hash_cache"][key] = {"stat": st, "blake2b": h}
        return h

    # ------------------------------------------------------------------ stages
    def file(self, name: str) -> Path:
        return self.path / name

    def stage(self, name: str) -> dict | None:
        return self.manifest["stages"].get(name)

    def valid(self, name: str, key: str) -> dict[str, bytes] | None:
        """The verified bytes of every artifact of stage ``name`` if its recorded key is
        ``key`` and every artifact matches its recorded hash; else None."""
        rec = self.stage(name)
        if not rec or rec.get("key") != key:
            return None
        out = {}
        for a in rec.get("artifacts", []):
            art = Artifact.from_dict(a)
            p = self.path / art.name
            try:
                if p.stat().st_size != art.size:
                    return None
            except OSError:
                return None
            data = read_verified(p, art.blake2b)
            if data is None:
                return None
            out[art.name] = data
        return out

    def check(self, name: str, key: str) -> bool:
        """Like :meth:`valid` without keeping the bytes (:func:`tracelab.session.files.stage_intact`)."""
        return stage_intact(self.path, self.stage(name), key)

    def commit(self, name: str, key: str, artifacts: list[Artifact], seconds: float, counts: dict | None = None,
               extra: dict | None = None) -> dict:
        """Record a finished stage and rewrite the manifest (the artifacts are already in
        place). Returns the stage record."""
        rec = {
            "key": key,
            "artifacts": [a.to_dict() for a in artifacts],
            "seconds": round(float(seconds), 6),
            "counts": counts or {},
            "finished": _now(),
        }
        if extra:
            rec.update(extra)
        self.manifest["stages"][name] = rec
        debug_hook("before_manifest", name)
        self.save_manifest()
        debug_hook("committed", name)
        return rec

    def artifact_hashes(self, name: str) -> dict[str, str]:
        rec = self.stage(name) or {}
        return {a["path"]: a["blake2b"] for a in rec.get("artifacts", [])}

    # ------------------------------------------------------------------ readers
    def _bytes(self, name: str) -> bytes:
        """Verified content of an artifact listed in the manifest (read under :meth:`reading`)."""
        with self.reading():
            data = self._verified(name)
        self._served = True
        return data

    def _verified(self, name: str) -> bytes:
        for rec in self.manifest["stages"].values():
            for a in rec.get("artifacts", []):
                if a["path"] == name:
                    data = read_verified(self.path / name, a["blake2b"])
                    if data is None:
                        raise UsageError(f"{self.path / name} is missing or does not match the manifest; rerun tracelab run")
                    return data
        raise UsageError(f"session {self.path} has no artifact {name}; run tracelab run first")

    def has(self, name: str) -> bool:
        return any(a["path"] == name for rec in self.manifest["stages"].values() for a in rec.get("artifacts", []))

    def has_table(self, name: str) -> bool:
        """True when table ``name`` is recorded whole or partitioned (:meth:`parts`: a
        distributed run); :meth:`table` reads either form."""
        return self.has(name) or bool(self.parts(name))

    def parts(self, name: str) -> list[str]:
        """The part files of the partitioned form of table ``name`` (``trajectories.parquet``
        -> ``trajectories/part-*.parquet``, written by a distributed run), in order."""
        stem = name[: -len(".parquet")] if name.endswith(".parquet") else name
        return sorted(a["path"] for rec in self.manifest["stages"].values() for a in rec.get("artifacts", [])
                      if a["path"].startswith(f"{stem}/part-") and a["path"].endswith(".parquet"))

    def table(self, name: str, kind: str):
        """``(table, meta)`` of artifact ``name`` (or of its parts: :meth:`parts`, :func:`read_parts`);
        the run's own Session keeps the last tables it read (:class:`TableCache`)."""
        parts = [] if self.has(name) else self.parts(name)
        key = TableCache.key(self.manifest, name, kind, parts) if self._lock.mode == "exclusive" else None
        return self._tables.get(key) or self._tables.put(key, *read_parts(self, name, kind, parts))

    def json(self, name: str):
        return json.loads(self._bytes(name))

    def model(self):
        return load_model(self.path / "model.npz", data=self._bytes("model.npz"))  # the verified bytes, validated

    def detections(self, name: str = "detections.parquet"):
        tbl, _ = self.table(name, "detections")
        return arrow_to_detections(tbl, where=str(self.path / name))

    def tracks(self, split: str | None = None):
        tbl, _ = self.table("tracks.parquet", "tracks")
        tracks, sp = tracks_from_table(tbl)
        if split is None:
            return tracks, sp
        return tracks.subset(np.flatnonzero(sp == split)), sp[sp == split]

    def trajectories(self, split: str | None = None):
        tbl, meta = self.table("trajectories.parquet", "trajectories")
        return trajectories_from_table(tbl, meta, split)

    def clusters(self):
        tbl, meta = self.table("clusters.parquet", "clusters")
        return clusters_from_table(tbl, meta), tbl

    def labels(self) -> dict:
        if not self.has("labels.parquet"):
            return {}
        tbl, _ = self.table("labels.parquet", "labels")
        return labels_from_table(tbl)

    def report(self) -> dict:
        return self.json("report.json")

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r})"


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _stat(path: Path) -> list:
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.is_file())
        sts = [f.stat() for f in files]
        return ["dir", len(files), sum(s.st_size for s in sts), max((s.st_mtime_ns for s in sts), default=0)]
    st = path.stat()
    return [st.st_size, st.st_mtime_ns, st.st_ino]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

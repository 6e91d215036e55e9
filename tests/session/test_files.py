"""Crash-safe files and hashes (tracelab.session.files)."""

from __future__ import annotations

import hashlib
import os
import stat

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tracelab.session import files as F
from tracelab.session import tables as T


def test_hash_file_streams_large_files_and_matches_blake2b(tmp_path):
    data = os.urandom(3 * (1 << 20) + 12345)  # several blocks plus a tail
    f = tmp_path / "big.bin"
    f.write_bytes(data)
    assert F.hash_file(f) == hashlib.blake2b(data, digest_size=32).hexdigest()
    assert F.hash_bytes(data) == F.hash_file(f)
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "a").write_bytes(b"1")
    h1 = F.hash_file(tmp_path / "d")
    (tmp_path / "d" / "a").write_bytes(b"2")
    assert F.hash_file(tmp_path / "d") != h1


def test_atomic_write_leaves_no_temporary_and_records_hash(tmp_path):
    art = F.atomic_write_json(tmp_path / "x.json", {"a": 1})
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]
    assert art.blake2b == F.hash_file(tmp_path / "x.json")
    assert art.size == (tmp_path / "x.json").stat().st_size
    assert F.read_verified(tmp_path / "x.json", art.blake2b) is not None
    assert F.read_verified(tmp_path / "x.json", "0" * 64) is None
    assert F.read_verified(tmp_path / "missing.json", None) is None


def test_atomic_file_removes_its_temporary_on_error_and_keeps_the_old_file(tmp_path):
    target = tmp_path / "a.bin"
    F.atomic_write_bytes(target, b"old")
    with pytest.raises(RuntimeError):
        with F.AtomicFile(target) as af:
            af.tmp.write_bytes(b"half")
            assert af.tmp.parent == tmp_path and af.tmp.name.startswith(f".a.bin.tmp-{os.getpid()}-")
            raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin"] and target.read_bytes() == b"old"
    # a writer that takes a path (numpy, a Parquet writer, a Rerun stream) writes af.tmp
    with F.AtomicFile(target, "x/1") as af:
        af.tmp.write_bytes(b"new")
    assert target.read_bytes() == b"new" and af.artifact.blake2b == F.hash_bytes(b"new")
    assert af.artifact.to_dict() == {"path": "a.bin", "size": 3, "blake2b": F.hash_bytes(b"new"), "schema": "x/1"}


def test_atomic_files_get_the_mode_open_would_give(tmp_path):
    ref = tmp_path / "ref"
    ref.write_bytes(b"")
    F.atomic_write_bytes(tmp_path / "a", b"x")
    assert stat.S_IMODE((tmp_path / "a").stat().st_mode) == stat.S_IMODE(ref.stat().st_mode)


def test_table_writer_streams_csv_and_abort_leaves_nothing(tmp_path):
    schema = pa.schema([("a", pa.int64()), ("b", pa.string())])
    w = T.TableWriter(tmp_path / "t.csv", None, schema, fmt="csv")
    w.write(pa.table({"a": [1, 2], "b": ["x", "y"]}))
    w.write(pa.table({"a": [3], "b": ["z"]}))
    art = w.close()
    assert (tmp_path / "t.csv").read_text().splitlines() == ['"a","b"', '1,"x"', '2,"y"', '3,"z"']
    assert art.schema is None and art.blake2b == F.hash_file(tmp_path / "t.csv")
    w = T.TableWriter(tmp_path / "u.parquet", "labels", pa.schema([("source", pa.string())]))
    w.write(pa.table({"source": ["s"]}))
    w.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv"]


def test_table_writer_gathers_small_writes_into_row_groups(tmp_path, monkeypatch):
    """A replay writes a few rows per frame: they are gathered into row groups of at least
    ROW_GROUP_ROWS rows (one row group per write made files larger and slow to read), the
    rows unchanged and in order; an error inside the writer's block writes nothing."""
    monkeypatch.setattr(T, "ROW_GROUP_ROWS", 100)
    schema = pa.schema([("a", pa.int64()), ("b", pa.float64())])
    with T.TableWriter(tmp_path / "t.parquet", None, schema) as w:
        for i in range(90):  # 270 rows
            w.write(pa.table({"a": [3 * i, 3 * i + 1, 3 * i + 2], "b": [0.5 * i] * 3}))
    pf = pq.ParquetFile(tmp_path / "t.parquet")
    assert [pf.metadata.row_group(g).num_rows for g in range(pf.metadata.num_row_groups)] == [102, 102, 66]
    t = pf.read()
    assert t.column("a").to_pylist() == list(range(270)) and t.column("b").to_pylist()[-1] == 44.5
    with pytest.raises(RuntimeError, match="boom"):
        with T.TableWriter(tmp_path / "u.parquet", None, schema) as w:
            w.write(pa.table({"a": [1], "b": [1.0]}))
            raise RuntimeError("boom")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.parquet"]


def test_large_file_fsync_on_a_thread(tmp_path, monkeypatch):
    data = os.urandom(F.FSYNC_THREAD_BYTES + 5)
    art = F.atomic_write_bytes(tmp_path / "big.bin", data)
    assert (tmp_path / "big.bin").read_bytes() == data and art.blake2b == F.hash_bytes(data) and art.size == len(data)
    # the fsync failing on its thread: nothing under the final name, no temporary left, the error raised
    calls = []

    def bad(fd):
        calls.append(fd)
        raise OSError(5, "fsync failed")

    monkeypatch.setattr(F.os, "fsync", bad)
    with pytest.raises(OSError, match="fsync failed"):
        F.atomic_write_bytes(tmp_path / "big2.bin", data)
    assert calls and not (tmp_path / "big2.bin").exists() and not list(tmp_path.glob(".big2.bin.tmp-*"))
    with pytest.raises(OSError, match="fsync failed"):  # a small file: fsync'ed in line, the same
        F.atomic_write_bytes(tmp_path / "small.bin", b"x")
    assert not (tmp_path / "small.bin").exists()

"""Session: manifest, stage validity by key and content hash, input hash cache."""

from __future__ import annotations

import json
import os

import pytest

from tracelab.errors import UsageError
from tracelab.session import files as A
from tracelab.session.directory import MANIFEST, Session, is_session


def _stage(sess, name="s", key="k1", content=b"hello"):
    art = A.atomic_write_bytes(sess.file(f"{name}.bin"), content)
    sess.commit(name, key, [art], 0.5, {"n": 1})
    return art


def test_commit_writes_manifest_and_validates_by_key_and_hash(tmp_path):
    sess = Session(tmp_path / "S")
    art = _stage(sess)
    m = json.loads((tmp_path / "S" / MANIFEST).read_text())
    assert m["schema"] == "tracelab.session" and m["version"] == 1
    rec = m["stages"]["s"]
    assert rec["key"] == "k1" and rec["artifacts"] == [art.to_dict()] and rec["counts"] == {"n": 1}
    assert rec["artifacts"][0]["blake2b"] == A.hash_file(tmp_path / "S" / "s.bin")
    assert is_session(tmp_path / "S")
    again = Session(tmp_path / "S", create=False)
    assert again.valid("s", "k1") == {"s.bin": b"hello"}
    assert again.valid("s", "k2") is None  # another key
    assert again.valid("other", "k1") is None
    assert again.check("s", "k1") and not again.check("s", "k2") and not again.check("other", "k1")


@pytest.mark.parametrize("damage", ["truncate", "same-size-edit", "delete"])
def test_damaged_artifact_is_never_valid(tmp_path, damage):
    sess = Session(tmp_path / "S")
    _stage(sess, content=b"0123456789" * 100)
    p = sess.file("s.bin")
    if damage == "truncate":
        p.write_bytes(p.read_bytes()[:500])
    elif damage == "same-size-edit":
        st = p.stat()
        data = bytearray(p.read_bytes())
        data[10] ^= 1
        p.write_bytes(bytes(data))
        os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))  # even with the old mtime
    else:
        p.unlink()
    assert Session(tmp_path / "S").valid("s", "k1") is None
    assert not Session(tmp_path / "S").check("s", "k1")  # the streamed check too
    with pytest.raises(UsageError, match="does not match the manifest"):
        Session(tmp_path / "S")._bytes("s.bin")


def test_input_hash_cache_uses_stat_but_records_content_hash(tmp_path):
    log = tmp_path / "log.bin"
    log.write_bytes(b"a" * 1000)
    sess = Session(tmp_path / "S")
    h = sess.input_hash(log)
    assert h == A.hash_file(log)
    st = log.stat()
    # same size, same mtime, same inode: the cache answers without reading
    with open(log, "r+b") as f:
        f.write(b"b")
    os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert sess.input_hash(log) == h
    # a new mtime: re-read, new hash
    os.utime(log, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    h2 = sess.input_hash(log)
    assert h2 != h and h2 == A.hash_file(log)


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path):
    sess = Session(tmp_path / "S")
    dead = tmp_path / "S" / ".tracks.parquet.tmp-999999999"
    dead.write_bytes(b"half")
    dead2 = tmp_path / "S" / ".model.npz.tmp-999999999.tmp"
    dead2.write_bytes(b"half")
    mine = tmp_path / "S" / f".x.tmp-{os.getpid()}"
    mine.write_bytes(b"mine")
    Session(sess.path)
    assert not dead.exists() and not dead2.exists() and mine.exists()


def test_refuses_foreign_manifest_and_missing_session(tmp_path):
    (tmp_path / "S").mkdir()
    (tmp_path / "S" / MANIFEST).write_text(json.dumps({"schema": "something.else", "version": 9}))
    with pytest.raises(UsageError, match="another kind or version"):
        Session(tmp_path / "S")
    with pytest.raises(UsageError, match="not a tracelab session"):
        Session(tmp_path / "nothing", create=False)
    (tmp_path / "file").write_text("x")
    with pytest.raises(UsageError, match="not a directory"):
        Session(tmp_path / "file")


def test_a_session_is_used_by_one_run_at_a_time(tmp_path):
    import subprocess
    import sys

    a = Session(tmp_path / "S")
    a.lock()
    # another process cannot take it while this one holds it
    code = ("import sys; from tracelab.session.directory import Session\n"
            "from tracelab.errors import UsageError\n"
            "try:\n    Session(sys.argv[1]).lock()\nexcept UsageError as e:\n    print(e); sys.exit(3)\n")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "S")], capture_output=True, text=True)
    assert r.returncode == 3 and f"pid {os.getpid()}" in r.stdout
    a.unlock()
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "S")], capture_output=True, text=True)
    assert r.returncode == 0

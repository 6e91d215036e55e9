"""The run's own Session reads a table once (TableCache); a reader Session, or an artifact
whose content hash changed, reads the file again."""

import numpy as np
import pyarrow as pa

from tracelab.session.directory import Session, TableCache
from tracelab.session.tables import write_table


def _artifact(sess, values):
    tbl = pa.table({"t": pa.array(np.asarray(values, dtype=np.float64)), "track_id": pa.array(["a"] * len(values)),
                    "x": pa.array(np.zeros(len(values))), "y": pa.array(np.zeros(len(values))),
                    "source": pa.array([""] * len(values))})
    return write_table(sess.file("detections.parquet"), tbl, "detections")


def test_run_session_reads_a_table_once(tmp_path):
    sess = Session(tmp_path / "S")
    sess.lock()
    try:
        sess.commit("ingest", "k1", [_artifact(sess, [1.0, 2.0])], 0.0)
        a, meta_a = sess.table("detections.parquet", "detections")
        b, meta_b = sess.table("detections.parquet", "detections")
        assert b is a and meta_b == meta_a and meta_b is not meta_a  # the same table, a copy of its metadata
        # a new artifact under the same name: its hash differs, so it is read again
        sess.commit("ingest", "k2", [_artifact(sess, [3.0])], 0.0)
        c, _ = sess.table("detections.parquet", "detections")
        assert c is not a and c.column("t").to_pylist() == [3.0]
    finally:
        sess.unlock()
    reader = Session(tmp_path / "S", create=False)  # not the run's own: reads the file each time
    r1, _ = reader.table("detections.parquet", "detections")
    r2, _ = reader.table("detections.parquet", "detections")
    assert r1 is not r2 and r1.equals(r2)


def test_cache_keeps_the_last_tables():
    c = TableCache(kept=2)
    for i in range(3):
        c.put(("n", "k", (str(i),)), pa.table({"a": [i]}), {"i": i})
    assert c.get(("n", "k", ("0",))) is None
    assert c.get(("n", "k", ("2",)))[1] == {"i": 2}
    assert c.get(None) is None
    assert TableCache.key({"stages": {}}, "x.parquet", "detections", []) is None


def test_a_table_the_run_wrote_is_kept_as_read_back(tmp_path):
    from tracelab.session.directory import write_kept
    from tracelab.session.tables import read_table

    sess = Session(tmp_path / "S")
    sess.lock()
    try:
        tbl = pa.table({"source": pa.array(["s", "s"]), "track_id": pa.array(["a", "b"]), "x": pa.array([1.5, -0.0])})
        art = write_kept(sess, "trajectories.parquet", tbl, "trajectories", {"grid": np.array([0.0, 1.0]).tolist(), "n": 2})
        sess.commit("reconstruct", "k", [art], 0.0)
        kept, meta = sess.table("trajectories.parquet", "trajectories")
        back, meta_back = read_table((tmp_path / "S" / "trajectories.parquet").read_bytes(), "trajectories")
        assert kept.equals(back, check_metadata=True) and meta == meta_back == {"grid": [0.0, 1.0], "n": 2}
        assert sess.table("trajectories.parquet", "trajectories")[0] is kept  # not read again
    finally:
        sess.unlock()
    reader = Session(tmp_path / "S", create=False)  # a reader's Session keeps nothing: it reads the file
    assert reader.table("trajectories.parquet", "trajectories")[0].equals(kept, check_metadata=True)


def test_cache_drops_the_least_recently_used_and_on_demand():
    c = TableCache(kept=2)
    c.put(("a", "k", ("0",)), pa.table({"a": [0]}), {})
    c.put(("b", "k", ("1",)), pa.table({"a": [1]}), {})
    assert c.get(("a", "k", ("0",))) is not None  # a now the most recently used
    c.put(("c", "k", ("2",)), pa.table({"a": [2]}), {})
    assert c.get(("b", "k", ("1",))) is None and c.get(("a", "k", ("0",))) is not None
    c.drop("a")
    assert c.get(("a", "k", ("0",))) is None and c.get(("c", "k", ("2",))) is not None


def test_a_streamed_table_is_kept_whole_or_not_at_all(tmp_path):
    from tracelab.session.directory import keep_written
    from tracelab.session.tables import TableWriter, read_table

    sess = Session(tmp_path / "S")
    sess.lock()
    try:
        chunks = [pa.table({"t": pa.array([1.0, 2.0]), "track_id": pa.array(["a", "b"]), "x": pa.array([0.5, 1.5]),
                            "y": pa.array([0.0, -0.0]), "source": pa.array(["s", "s"])}) for _ in range(3)]
        with TableWriter(sess.file("detections.parquet"), "detections", chunks[0].schema, keep=6) as w:
            for c in chunks:
                w.write(c)
        keep_written(sess, w.artifact, w.kept(), "detections")
        sess.commit("ingest", "k", [w.artifact], 0.0)
        kept, meta = sess.table("detections.parquet", "detections")
        back, meta_back = read_table((tmp_path / "S" / "detections.parquet").read_bytes(), "detections")
        assert kept.equals(back, check_metadata=True) and meta == meta_back
        with TableWriter(sess.file("other.parquet"), "detections", chunks[0].schema, keep=5) as w2:
            for c in chunks:
                w2.write(c)
        assert w2.kept() is None  # more rows than it may hold
    finally:
        sess.unlock()

"""Session tables: floating-point columns are written without a dictionary (plain), the others
with one, and read back equal."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tracelab.session.encoding import dictionary_columns, statistics_columns
from tracelab.session.tables import TableWriter, write_table


def _encodings(path):
    md = pq.ParquetFile(path).metadata
    rg = md.row_group(0)
    return {rg.column(i).path_in_schema: set(rg.column(i).encodings) for i in range(rg.num_columns)}


def test_floats_plain_others_dictionary(tmp_path):
    rng = np.random.default_rng(0)
    n = 5000
    tbl = pa.table({"source": pa.array(np.array(["a", "b"], dtype=object)[rng.integers(0, 2, n)], pa.string()),
                    "i": pa.array(rng.integers(0, 60, n).astype(np.int32)), "x": pa.array(rng.standard_normal(n)),
                    "ok": pa.array(rng.random(n) < 0.5)})
    assert dictionary_columns(tbl.schema) == ["source", "i", "ok"]
    p = tmp_path / "t.parquet"
    write_table(p, tbl, "detections")
    enc = _encodings(p)
    assert not any("DICTIONARY" in e for e in enc["x"]) and any("DICTIONARY" in e for e in enc["source"])
    back = pq.read_table(p)
    assert back.select(tbl.column_names).equals(tbl)
    q = tmp_path / "w.parquet"
    with TableWriter(q, None, tbl.schema) as w:
        w.write(tbl)
    enc = _encodings(q)
    assert not any("DICTIONARY" in e for e in enc["x"]) and any("DICTIONARY" in e for e in enc["i"])
    assert pq.read_table(q).equals(tbl)


def _has_stats(path):
    rg = pq.ParquetFile(path).metadata.row_group(0)
    return {rg.column(i).path_in_schema: bool(rg.column(i).is_stats_set and rg.column(i).statistics.has_min_max)
            for i in range(rg.num_columns)}


def test_no_statistics_of_strings(tmp_path):
    tbl = pa.table({"source": pa.array(["a", "b", "a"]), "track_id": pa.array(["1", "2", "3"]),
                    "i": pa.array(np.array([3, 1, 2], dtype=np.int32)), "x": pa.array([0.5, -1.0, 2.0]),
                    "ok": pa.array([True, False, True])})
    assert statistics_columns(tbl.schema) == ["i", "x", "ok"]
    p, q = tmp_path / "t.parquet", tmp_path / "w.parquet"
    write_table(p, tbl, "detections")
    with TableWriter(q, None, tbl.schema) as w:
        w.write(tbl)
    for path in (p, q):
        assert _has_stats(path) == {"source": False, "track_id": False, "i": True, "x": True, "ok": True}
        st = pq.ParquetFile(path).metadata.row_group(0).column(3).statistics
        assert (st.min, st.max) == (-1.0, 2.0)
        assert pq.read_table(path).select(tbl.column_names).equals(tbl)


def test_streamed_row_groups_in_order_and_errors_raised(tmp_path, monkeypatch):
    import tracelab.session.tables as T

    monkeypatch.setattr(T, "ROW_GROUP_ROWS", 100)
    parts = [pa.table({"i": pa.array(np.arange(k * 70, (k + 1) * 70, dtype=np.int32))}) for k in range(9)]
    p = tmp_path / "s.parquet"
    with TableWriter(p, None, parts[0].schema) as w:
        for t in parts:
            w.write(t)
    assert pq.ParquetFile(p).metadata.num_row_groups == 5  # 140 rows each, the last 70
    assert pq.read_table(p)["i"].to_numpy().tolist() == list(range(630))
    # a row group failing on the writer's thread: raised by a later write or the close; nothing left
    for more in (2, 0):
        q = tmp_path / f"f{more}.parquet"
        raised = False
        try:
            with TableWriter(q, None, parts[0].schema) as w:
                real = w._w.write_table
                monkeypatch.setattr(w._w, "write_table", lambda t: (_ for _ in ()).throw(OSError("disk full")) if t.num_rows else real(t))
                for t in parts[:2 + more]:
                    w.write(t)  # the first row group goes to the thread at the second
        except OSError as e:
            raised = "disk full" in str(e)
        assert raised and not q.exists() and not list(tmp_path.glob(f".f{more}.parquet.tmp-*"))

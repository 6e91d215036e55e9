"""Detections read from Arrow (and the table reader's chunks) keep the columns' dictionary encoding (codes in order of first
appearance): ``track_keys`` gives what hashing the strings again gives."""

import numpy as np
import pyarrow as pa

from tracelab.data.detections import Detections
from tracelab.ingest.summary import Collector, Summary
from tracelab.ingest.tableio import arrow_to_detections, detections_to_arrow
from tracelab.pipeline.inputs import track_keys


def _first_seen(a):
    index = {v: i for i, v in enumerate(dict.fromkeys(a.tolist()))}
    return np.array([index[v] for v in a.tolist()], dtype=np.int64), list(index)


def _table(n, rng, with_source=True):
    ids = np.array(["", "a", "b", "é", "a\x00", "10", "1", "zz"], dtype=object)
    cols = {"t": pa.array(rng.random(n)), "track_id": pa.array(ids[rng.integers(0, len(ids), n)].tolist(), pa.string()),
            "x": pa.array(rng.random(n)), "y": pa.array(rng.random(n))}
    if with_source:
        src = ids[rng.integers(0, 3, n)].tolist()
        src[min(3, n - 1)] = None  # a null source: read as ""
        cols["source"] = pa.array(src, pa.string())
    return pa.table(cols)


def test_factorized_as_hashing_gives():
    rng = np.random.default_rng(0)
    for n, with_source in ((500, True), (300, False), (1, True)):
        tbl = _table(n, rng, with_source)
        det = arrow_to_detections(tbl)
        names = ["track_id", "source"] if with_source else ["track_id"]
        assert sorted(det.factorized) == sorted(names)
        for name in names:
            codes, uniq = det.factorized[name]
            c2, u2 = _first_seen(getattr(det, name))
            assert np.array_equal(codes, c2) and codes.dtype == c2.dtype and list(uniq) == list(u2)
            assert all(type(v) is str for v in uniq)
        plain = Detections(det.t, det.track_id, det.x, det.y, det.source)
        assert not plain.factorized
        assert np.array_equal(det.track_keys(), plain.track_keys())


def test_factorized_only_for_the_very_array():
    codes, uniq = np.array([0, 1, 0]), np.array(["a", "b"], dtype=object)
    arr = uniq[codes]
    det = Detections.from_arrays([0.0, 1.0, 2.0], arr, [0.0] * 3, [0.0] * 3, factorized={"track_id": (arr, codes, uniq)})
    assert det.factorized["track_id"][0] is codes
    other = Detections.from_arrays([0.0, 1.0, 2.0], arr.copy(), [0.0] * 3, [0.0] * 3, factorized={"track_id": (arr, codes, uniq)})
    assert not other.factorized  # another array: its own hashing
    assert not det.take(np.array([2, 0])).factorized


def test_track_keys_pairs_without_a_sort():
    # the (source, track_id) pairs' codes by a table (few distinct) or a sort (many): one answer
    rng = np.random.default_rng(1)
    for n_src, n_id, n in ((1, 50, 400), (3, 7, 200), (40, 300, 100)):
        src = np.array([f"s{i}" for i in rng.integers(0, n_src, n)], dtype=object)
        tid = np.array([str(i) for i in rng.integers(0, n_id, n)], dtype=object)
        det = Detections.from_arrays(np.arange(n, dtype=float), tid, np.zeros(n), np.zeros(n), src)
        key = np.char.add(np.char.add(src.astype(str), "\x1f"), tid.astype(str))
        assert np.array_equal(det.track_keys(), np.unique(key, return_inverse=True)[1])


def test_ingest_chunks_carry_their_codes():
    # the table reader's chunk: the codes it made of the ids and its source, the same as hashing
    # them; its Arrow table and track keys the same as those of the chunk without them
    rng = np.random.default_rng(2)
    n = 400
    tid = np.array([str(v) for v in rng.integers(0, 30, n)] + ["a", "a\x00", "é"], dtype=object)
    n = tid.size
    col = Collector(Summary())
    sm = col.summary
    det = col.add_arrays("cam", sm.topic("cam", "", "table:x", "x"), np.sort(rng.random(n)), tid, rng.random(n), rng.random(n))
    assert sorted(det.factorized) == ["source", "track_id"]
    for name in ("source", "track_id"):
        codes, uniq = det.factorized[name]
        c2, u2 = _first_seen(getattr(det, name))
        assert np.array_equal(codes, c2) and list(uniq) == list(u2)
    plain = Detections(det.t, det.track_id, det.x, det.y, det.source)
    assert detections_to_arrow(det).equals(detections_to_arrow(plain))
    assert track_keys(det) == track_keys(plain) and np.array_equal(det.track_keys(), plain.track_keys())

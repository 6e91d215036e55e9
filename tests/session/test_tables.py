"""Artifacts: Parquet schemas round-trip, carry their schema/version, are read by pandas,
polars and duckdb as they are; writes are atomic and hashed."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tracelab import stages
from tracelab.errors import FormatError
from tracelab.session import files as F
from tracelab.session import tables as T
from tracelab.synth.simulate import simulate


@pytest.fixture(scope="module")
def small():
    sim = simulate(n_tracks=60, seed=3)
    p = stages.Params(along="time", k=3)
    tr = stages.train(sim.detections, p)
    te = stages.test(tr.model, simulate(n_tracks=20, seed=4).detections, p)
    return sim, p, tr, te


def test_tracks_round_trip_and_schema_metadata(tmp_path, small):
    sim, p, tr, te = small
    split = np.where(np.arange(len(tr.tracks)) % 3 == 0, "test", "train").astype(object)
    art = T.write_table(tmp_path / "tracks.parquet", T.tracks_to_table(tr.tracks, split), "tracks")
    assert art.schema == "tracks/1"
    schema, _ = T.table_meta(tmp_path / "tracks.parquet")
    assert schema == "tracks/1"
    tbl, _ = T.read_table(tmp_path / "tracks.parquet", "tracks")
    back, sp = T.tracks_from_table(tbl)
    for name in ("t", "x", "y", "offsets", "t0"):
        np.testing.assert_array_equal(getattr(back, name), getattr(tr.tracks, name))
    assert back.source.tolist() == tr.tracks.source.tolist()
    assert back.track_id.tolist() == tr.tracks.track_id.tolist()
    assert sp.tolist() == split.tolist()
    with pytest.raises(FormatError, match="trajectories/1"):
        T.read_table(tmp_path / "tracks.parquet", "trajectories")


def test_trajectories_round_trip(tmp_path, small):
    sim, p, tr, te = small
    traj = tr.trajectories
    traj.extra["score"] = np.arange(len(traj), dtype=np.float64)
    traj.extra["note"] = {"a": 1}
    tbl, meta = T.trajectories_to_table(traj)
    assert tbl.num_rows == len(traj) * traj.grid.n
    T.write_table(tmp_path / "traj.parquet", tbl, "trajectories", meta)
    tbl2, meta2 = T.read_table(tmp_path / "traj.parquet", "trajectories")
    back, split = T.trajectories_from_table(tbl2, meta2)
    np.testing.assert_array_equal(back.values, traj.values)
    np.testing.assert_array_equal(back.var, traj.var)
    np.testing.assert_array_equal(back.valid, traj.valid)
    np.testing.assert_array_equal(back.theta, traj.theta)
    np.testing.assert_array_equal(back.sigma2, traj.sigma2)
    np.testing.assert_array_equal(back.grid.values, traj.grid.values)
    assert back.dims == traj.dims and back.grid.along == traj.grid.along
    np.testing.assert_array_equal(back.extra["score"], traj.extra["score"])
    assert back.extra["note"] == {"a": 1}
    assert set(split.tolist()) == {"train"}
    del traj.extra["score"], traj.extra["note"]


def test_clusters_and_classifications_round_trip(tmp_path, small):
    sim, p, tr, te = small
    tbl, meta = T.clusters_to_table(tr.trajectories.source, tr.trajectories.track_id, tr.clusters,
                                    [sim.labels[i] for i in tr.trajectories.track_id])
    T.write_table(tmp_path / "clusters.parquet", tbl, "clusters", meta)
    t2, m2 = T.read_table(tmp_path / "clusters.parquet", "clusters")
    res = T.clusters_from_table(t2, m2)
    np.testing.assert_array_equal(res.labels, tr.clusters.labels)
    np.testing.assert_allclose(res.centers, tr.clusters.centers)
    assert res.k == tr.clusters.k

    model = tr.model
    schema = T.classifications_schema(model.k, model.thr_pairs.shape[0])
    half = len(te.tracks) // 2
    with T.TableWriter(tmp_path / "cls.parquet", "classifications", schema, T.classifications_meta(model)) as w:
        for idx in (np.arange(half), np.arange(half, len(te.tracks))):
            sub = te.tracks.subset(idx)
            w.write(T.classifications_to_table(stages.classify(model, sub, p), sub))
    assert w.artifact.blake2b == F.hash_file(tmp_path / "cls.parquet")
    t3, m3 = T.read_table(tmp_path / "cls.parquet", "classifications")
    assert m3["clusters"] == {str(c): model.names[c] for c in range(model.k)}
    rp = T.replay_from_table(t3, te.tracks)
    np.testing.assert_array_equal(rp.track, te.replay.track)
    np.testing.assert_array_equal(rp.decision, te.replay.decision)
    np.testing.assert_array_equal(rp.final, te.replay.final)
    np.testing.assert_array_equal(rp.k, te.replay.k)
    np.testing.assert_allclose(rp.distances, te.replay.distances)
    np.testing.assert_allclose(rp.thresholds, te.replay.thresholds)
    np.testing.assert_array_equal(rp.final_decisions(len(te.tracks)), te.final)


def test_pandas_polars_duckdb_read_artifacts_as_they_are(tmp_path, small):
    import duckdb
    import pandas as pd
    import polars as pl

    sim, p, tr, te = small
    tbl, meta = T.trajectories_to_table(tr.trajectories)
    T.write_table(tmp_path / "trajectories.parquet", tbl, "trajectories", meta)
    model = tr.model
    T.write_table(tmp_path / "classifications.parquet", T.classifications_to_table(te.replay, te.tracks), "classifications",
                  T.classifications_meta(model))
    T.write_table(tmp_path / "final.parquet", T.final_to_table(te.tracks, te.final, model.names), "final")

    df = pd.read_parquet(tmp_path / "classifications.parquet")
    assert {"source", "track_id", "t", "decision"} <= set(df.columns)
    assert [c for c in df.columns if c.startswith("d_")] == [f"d_{c}" for c in range(model.k)]
    assert df["decision"].between(0, model.k - 1).all()
    assert len(df) == te.replay.track.size
    pdf = pl.read_parquet(tmp_path / "trajectories.parquet")
    assert pdf.height == len(tr.trajectories) * tr.trajectories.grid.n
    assert pdf.schema["x"] == pl.Float64 and pdf.schema["track_id"] == pl.String
    n = duckdb.sql(f"select count(distinct track_id) from read_parquet('{tmp_path / 'final.parquet'}')").fetchall()[0][0]
    assert n == len(te.tracks)
    # the schema version is visible to any Parquet reader
    md = pq.read_schema(tmp_path / "final.parquet").metadata
    assert md[b"tracelab.schema"] == b"final/1"


def test_foreign_or_truncated_parquet_is_refused(tmp_path):
    pq.write_table(pa.table({"a": [1, 2]}), tmp_path / "plain.parquet")
    with pytest.raises(FormatError, match="schema"):
        T.read_table(tmp_path / "plain.parquet", "tracks")
    data = (tmp_path / "plain.parquet").read_bytes()
    (tmp_path / "half.parquet").write_bytes(data[: len(data) // 2])
    with pytest.raises(FormatError, match="not a readable Parquet"):
        T.read_table(tmp_path / "half.parquet", "tracks")


def test_json_artifacts_are_strict_json(tmp_path):
    import json

    F.atomic_write_json(tmp_path / "r.json", {"a": float("nan"), "b": [np.inf, np.float32(1.5)], "c": np.arange(2),
                                              "d": np.bool_(True), 3: np.int64(4)})
    assert json.loads((tmp_path / "r.json").read_text()) == {"a": None, "b": [None, 1.5], "c": [0, 1], "d": True, "3": 4}

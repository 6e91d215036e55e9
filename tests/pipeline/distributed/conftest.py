"""A LocalCluster of 2 worker processes shared by the distributed tests, and small
simulated MCAP logs (issue 12)."""

from __future__ import annotations

import numpy as np
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest
from threadpoolctl import threadpool_limits

import tracelab.pipeline as pipeline
from tracelab.ingest.tableio import labels_path_for, write_labels
from tracelab.pipeline.distributed.engine import local_cluster
from tracelab.synth.logwriters import write_mcap
from tracelab.synth.simulate import simulate


def write_logs(folder, n_files: int, tracks: int, seed0: int = 0, **mcap_options):
    """``n_files`` MCAP logs of ``tracks`` simulated vehicles each (4 approaches), with labels
    (``mcap_options``: of :func:`tracelab.synth.logwriters.write_mcap`, e.g. ``chunk_size``)."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n_files):
        sim = simulate(n_tracks=tracks, seed=seed0 + i, approaches=4)
        p = folder / f"log{i:02d}.mcap"
        write_mcap(p, sim, **mcap_options)
        write_labels(labels_path_for(p), sim.labels)
        paths.append(p)
    return paths


def single_run(*args, **kwargs):
    """``pipeline.run`` in this process with BLAS on one thread, as every worker of the
    LocalCluster runs (``OMP_NUM_THREADS=1``): the predictor's small matrix products round
    differently on two BLAS threads (the single-process predictions themselves then differ
    in the 13th digit between ``OMP_NUM_THREADS=1`` and 2), the other artifacts do not."""
    with threadpool_limits(limits=1, user_api="blas"):
        return pipeline.run(*args, **kwargs)


@pytest.fixture(scope="session")
def dask_client():
    pytest.importorskip("distributed")
    client, close = local_cluster(2)  # the cluster --workers 2 starts
    yield client
    close()


@pytest.fixture(scope="session")
def logs4(tmp_path_factory):
    return write_logs(tmp_path_factory.mktemp("logs4"), 4, 80)


def model_close(a, b, rtol=1e-9):
    """Every array of two model files equal to ``rtol`` relative to the array's scale."""
    ma, mb = np.load(a), np.load(b)
    assert sorted(ma.files) == sorted(mb.files)
    for k in ma.files:
        x, y = ma[k], mb[k]
        assert x.shape == y.shape, k
        if x.dtype.kind == "f":
            scale = float(np.max(np.abs(x))) if x.size else 1.0
            assert np.all(np.abs(x - y) <= rtol * scale), (k, float(np.max(np.abs(x - y))) / scale)
        else:
            assert np.array_equal(x, y), k


def tables_equal(a, b) -> bool:
    """Same columns, same values (NaN equal to NaN, which arrow's ``equals`` does not do)."""
    if a.column_names != b.column_names or a.num_rows != b.num_rows:
        return False
    for c in a.column_names:
        x, y = a.column(c).to_numpy(), b.column(c).to_numpy()
        if x.dtype.kind == "f" and not np.array_equal(x, y, equal_nan=True):
            return False
        if x.dtype.kind != "f" and not np.array_equal(x, y):
            return False
    return True


def same_artifacts(single, dist, predictions: bool = True):
    assert pq.read_table(single / "clusters.parquet").equals(pq.read_table(dist / "clusters.parquet"))
    model_close(single / "model.npz", dist / "model.npz")
    for name in ("trajectories", "classifications"):
        a = pq.read_table(single / f"{name}.parquet")
        b = pads.dataset(dist / name, format="parquet").to_table()
        assert a.num_rows == b.num_rows > 0
        assert tables_equal(a.select(b.column_names), b), name
    assert tables_equal(pq.read_table(single / "final.parquet"), pq.read_table(dist / "final.parquet"))
    if predictions:
        same_predictions(single, dist)


#: the order in which the predictions of two runs are compared
PREDICTION_KEYS = ("source", "track_id", "t", "horizon_s", "mode")


def same_predictions(single, dist):
    """The single-process ``predictions.parquet`` and the distributed ``predictions/`` parts:
    the same rows (sorted by source, track_id, t, horizon_s, mode) and the same metadata."""
    order = [(k, "ascending") for k in PREDICTION_KEYS]
    a = pq.read_table(single / "predictions.parquet")
    parts = sorted((dist / "predictions").glob("part-*.parquet"))
    assert parts and not (dist / "predictions.parquet").exists()
    b = pads.dataset(dist / "predictions", format="parquet").to_table()
    assert a.num_rows == b.num_rows > 0
    assert tables_equal(a.sort_by(order), b.sort_by(order)), "predictions"
    meta = pq.read_schema(single / "predictions.parquet").metadata
    for q in parts:
        m = pq.read_schema(q).metadata
        assert m[b"tracelab.meta"] == meta[b"tracelab.meta"] and m[b"tracelab.schema"] == meta[b"tracelab.schema"]

"""A LocalCluster of 2 worker processes shared by the distributed tests, and small
simulated MCAP logs (issue 12)."""

from __future__ import annotations

import pytest

from tracelab.ingest.tableio import labels_path_for, write_labels
from tracelab.pipeline.distributed.engine import local_cluster
from tracelab.synth.logwriters import write_mcap
from tracelab.synth.simulate import simulate


def write_logs(folder, n_files: int, tracks: int, seed0: int = 0):
    """``n_files`` MCAP logs of ``tracks`` simulated vehicles each (4 approaches), with labels."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n_files):
        sim = simulate(n_tracks=tracks, seed=seed0 + i, approaches=4)
        p = folder / f"log{i:02d}.mcap"
        write_mcap(p, sim)
        write_labels(labels_path_for(p), sim.labels)
        paths.append(p)
    return paths


@pytest.fixture(scope="session")
def dask_client():
    pytest.importorskip("distributed")
    client, close = local_cluster(2)  # the cluster --workers 2 starts
    yield client
    close()


@pytest.fixture(scope="session")
def logs4(tmp_path_factory):
    return write_logs(tmp_path_factory.mktemp("logs4"), 4, 80)

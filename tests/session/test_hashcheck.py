"""A session artifact whose bytes no longer match the hash recorded in the manifest is
recomputed by the next run and refused by the readers, never read (issue 17).

The alterations keep each file's size (and its mtime), so only the content hash can tell:
``model.npz`` is rewritten as a *valid* model with one mean value changed (a reader that
trusted it would silently classify with another model), ``trajectories.parquet`` gets one
byte flipped.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

import tracelab
from tracelab.errors import UsageError
from tracelab.ingest.tableio import write_detections, write_labels
from tracelab.session.files import hash_file
from tracelab.synth.simulate import simulate

OUTPUTS = ("trajectories.parquet", "clusters.parquet", "model.npz", "classifications.parquet", "final.parquet",
           "report.json")


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    d = tmp_path_factory.mktemp("hashcheck")
    sim = simulate(n_tracks=120, seed=31)
    write_detections(d / "log.parquet", sim.detections)
    write_labels(d / "log.labels.csv", sim.labels)
    return d / "log.parquet"


def _keep_stat(path, edit):
    st = path.stat()
    edit(path)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_size == st.st_size  # the premise: only the content differs


def _tamper_model(path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["mean"] = arrays["mean"].copy()
    arrays["mean"][0, 0, 5] += 1.0
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _flip_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x20
    path.write_bytes(bytes(data))


def _run(log, S):
    return tracelab.run([log], session=S, k=3, along="time")


def test_altered_model_is_recomputed_and_refused(log, tmp_path):
    S = tmp_path / "S"
    _run(log, S)
    before = {n: hash_file(S / n) for n in OUTPUTS}
    _keep_stat(S / "model.npz", _tamper_model)
    assert hash_file(S / "model.npz") != before["model.npz"]
    # the reader refuses it
    with pytest.raises(UsageError, match="does not match the manifest"):
        tracelab.Session(S).model()
    # the next run rebuilds it (its inputs are cached), and the results are the original ones
    r = _run(log, S)
    assert r.stages["reconstruct"]["cached"] and r.stages["cluster"]["cached"]
    assert not r.stages["model"]["cached"]
    assert {n: hash_file(S / n) for n in OUTPUTS} == before
    m = tracelab.Session(S).model()
    assert m.k == 3


def test_altered_trajectories_are_recomputed(log, tmp_path):
    S = tmp_path / "S"
    _run(log, S)
    before = {n: hash_file(S / n) for n in OUTPUTS}
    _keep_stat(S / "trajectories.parquet", _flip_byte)
    r = _run(log, S)
    assert r.stages["preprocess"]["cached"]
    assert not r.stages["reconstruct"]["cached"]
    assert {n: hash_file(S / n) for n in OUTPUTS} == before

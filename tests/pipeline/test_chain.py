"""The one chain of the stages (tracelab.pipeline.chain)."""

from __future__ import annotations

import numpy as np
import pytest

from tracelab import stages
from tracelab.pipeline import chain
from tracelab.synth.simulate import simulate


def test_batches_cover_every_index_once():
    assert [b.tolist() for b in chain.batches(5, 2)] == [[0, 1], [2, 3], [4]]
    assert [b.tolist() for b in chain.batches(3, None)] == [[0, 1, 2]]
    assert list(chain.batches(0, 4)) == []


def test_batched_chain_equals_one_batch():
    sim = simulate(n_tracks=60, seed=5)
    p = stages.Params(along="time", k=3)
    tr = chain.train(sim.detections, p)
    assert set(tr.timings_s) == {"preprocess", "reconstruction", "clustering", "modeling"}
    traj = chain.reconstruct(tr.tracks, p, gate_from=tr.tracks, chunk=7)
    np.testing.assert_allclose(traj.values, tr.trajectories.values, rtol=0, atol=1e-9)
    # the model does not depend on the order of the training tracks given for the online error
    rev = tr.tracks.subset(np.arange(len(tr.tracks))[::-1])
    m = chain.build_model(tr.trajectories, tr.clusters.labels, p, tracks=rev)
    np.testing.assert_array_equal(m.cov, tr.model.cov)
    te = chain.test(tr.model, simulate(n_tracks=20, seed=6).detections, p)
    final = np.concatenate([rp.final_decisions(len(sub)) for _, sub, rp in chain.classify_batches(tr.model, te.tracks, p, 3)])
    np.testing.assert_array_equal(final, te.final)


@pytest.mark.xfail(strict=True, reason="known defect (as before the reshaping): a track first seen inside the gate "
                   "is aligned against the gated tracks of its own batch, so its arc position depends on the batch; "
                   "the alignment templates should be frozen with the gate")
def test_batched_arc_reconstruction_equals_one_batch():
    """Along arc, the gate frozen once from the training tracks should make batches independent."""
    tracks, _ = stages.preprocess(simulate(n_tracks=60, seed=5).detections, stages.Params(along="arc"))
    p = stages.Params(along="arc", k=3)
    one = chain.reconstruct(tracks, p, gate_from=tracks)
    many = chain.reconstruct(tracks, p, gate_from=tracks, chunk=7)
    np.testing.assert_array_equal(many.values, one.values)
    np.testing.assert_array_equal(many.valid, one.valid)

"""The one chain of the stages (tracelab.pipeline.chain)."""

from __future__ import annotations

import numpy as np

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


def test_batched_arc_reconstruction_equals_one_batch():
    """Along arc, the gate and the alignment templates frozen once from the training tracks
    make batches independent (the templates were each batch's own gated tracks: a track
    first seen inside the gate got another arc position in another batch)."""
    tracks, _ = stages.preprocess(simulate(n_tracks=60, seed=5).detections, stages.Params(along="arc"))
    p = stages.Params(along="arc", k=3)
    one = chain.reconstruct(tracks, p, gate_from=tracks)
    many = chain.reconstruct(tracks, p, gate_from=tracks, chunk=7)
    np.testing.assert_array_equal(many.values, one.values)
    np.testing.assert_array_equal(many.valid, one.valid)


def test_arc_batch_of_inside_starts_only_reconstructs():
    """A last batch holding only tracks first seen inside the gate (no track of it crosses the
    gate) is aligned to the frozen templates, as in one batch: it used to fail the whole run
    with "no track crosses the gate"."""
    p = stages.Params(along="arc", k=3)
    tracks, _ = stages.preprocess(simulate(n_tracks=80, seed=5, approaches=4, realistic=True).detections, p)
    one = chain.reconstruct(tracks, p, gate_from=tracks)
    ins = np.flatnonzero(one.extra["arc_inside"])
    assert ins.size >= 2
    key = {(one.source[i], one.track_id[i]) for i in ins[:2]}
    last = np.array([i for i in range(len(tracks)) if (tracks.source[i], tracks.track_id[i]) in key])
    order = np.r_[np.setdiff1d(np.arange(len(tracks)), last), last]
    many = chain.reconstruct(tracks.subset(order), p, gate_from=tracks, chunk=len(tracks) - 2)
    pos = {k: i for i, k in enumerate(zip(one.source.tolist(), one.track_id.tolist()))}
    at = np.array([pos[k] for k in zip(many.source.tolist(), many.track_id.tolist())])
    # the same alignment (start arcs and grid values; rounding of the batch of two apart)
    np.testing.assert_allclose(many.extra["arc_start"], one.extra["arc_start"][at], rtol=0, atol=1e-9)
    np.testing.assert_allclose(many.values, one.values[at], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(many.valid, one.valid[at])

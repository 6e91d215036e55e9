"""The client's task running (:mod:`tracelab.pipeline.distributed.runner`): calls launched
ahead are folded only when the stage makes the same calls, in the order of the calls; the
model's block groups (:func:`tracelab.pipeline.distributed.gathered.block_groups`)."""

from __future__ import annotations

import operator

import numpy as np
import pytest

from tracelab.method import cluster as cl
from tracelab.method import modelstats
from tracelab.pipeline.distributed.engine import Lazy
from tracelab.pipeline.distributed.gathered import block_groups, block_pieces
from tracelab.pipeline.distributed.runner import Runner
from tracelab.pipeline.run import Quiet


def runner(client) -> Runner:
    r = Runner()
    r.client, r.con = Lazy(lambda: (client, None)), Quiet()
    return r


def test_launched_calls_are_folded_in_order_only_with_the_same_token(dask_client):
    r = runner(dask_client)
    r.launch("sums", [(operator.add, (i, 100)) for i in range(6)], ("a", 1))
    assert r.map("sums", [(operator.add, (i, 100)) for i in range(6)], ahead="sums", token=("a", 1)) == \
        [100 + i for i in range(6)]
    # another token: the launched calls are dropped, the stage's own calls run
    r.launch("sums", [(operator.add, (i, 100)) for i in range(6)], ("a", 1))
    assert r.map("sums", [(operator.mul, (i, 3)) for i in range(6)], ahead="sums", token=("a", 2)) == \
        [3 * i for i in range(6)]
    assert r.launched() == {}
    r.launch("left", [(operator.neg, (1,))], None)
    r.drop_all()
    assert r.launched() == {}


def test_block_groups_cover_every_block_once_in_order(monkeypatch):
    monkeypatch.setattr(modelstats, "BLOCK", 64)
    bounds = np.concatenate([[0], np.cumsum([90, 0, 75, 130, 40, 88, 91, 12])]).astype(np.int64)
    whole = block_pieces(bounds)
    for per in (1, 2, 3, 100):
        groups = block_groups(bounds, per)
        assert [b for g in groups for b in g] == whole
        for g in groups:  # a group's blocks start in the same `per` parts
            assert len({b[2][0][0] // per for b in g}) == 1


@pytest.mark.parametrize("skip", [None, 3])
def test_cluster_with_fits_from_elsewhere_is_the_same(monkeypatch, skip):
    """The candidates' fits and silhouettes computed elsewhere (the distributed run's tasks):
    the same clusters and scores; with a candidate skipped (a cluster too small), the
    silhouettes after it are drawn again here, in the same order."""
    rng = np.random.default_rng(3)
    X = np.concatenate([rng.normal(c, 0.3, size=(150, 4)) for c in (0.0, 3.0, 7.0)])
    if skip is not None:  # K = skip gives a cluster of one track
        real = cl.kmeans

        def kmeans(X, k, **kw):
            labels, centers, inertia = real(X, k, **kw)
            if k == skip:
                labels = np.zeros_like(labels)
                labels[:2] = [1, 2]
            return labels, centers, inertia
        monkeypatch.setattr(cl, "kmeans", kmeans)
    seen = []

    def fits(ks, n_init, seed, sample):
        seen.extend(ks)
        return [cl.compact_fit(X, k, n_init, seed, i, sample) for i, k in enumerate(ks)]

    kw = {"k_range": (2, 6), "seed": 1, "silhouette_sample": 200}
    a, b = cl.cluster(X, **kw), cl.cluster(X, **kw, fits=fits)
    assert seen == [2, 3, 4, 5, 6]
    assert a.k == b.k and np.array_equal(a.labels, b.labels) and np.array_equal(a.centers, b.centers)
    assert a.silhouette == b.silhouette and sorted(a.silhouette) == [k for k in range(2, 7) if k != skip]

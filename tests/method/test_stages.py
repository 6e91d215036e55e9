import numpy as np
import pytest

import tracelab.stages as alias
from tracelab import stages
from tracelab.data.params import DEFAULT_ALONG, Params
from tracelab.data.trajectories import Trajectories
from tracelab.errors import UsageError
from tracelab.experiments.evaluate import score
from tracelab.method.cluster import cluster
from tracelab.pipeline.params import RUN_DEFAULTS, param_dict
from tracelab.synth.simulate import simulate


@pytest.fixture(scope="module")
def paper_setup():
    train = simulate(n_tracks=300, seed=10, approaches=1)
    test = simulate(n_tracks=200, seed=11, approaches=1)
    p = stages.Params(along="time", k=3)
    tr = stages.train(train.detections, p)
    te = stages.test(tr.model, test.detections, p)
    return train, test, tr, te, p


def test_paper_setup_clusters_and_classifies(paper_setup):
    train, test, tr, te, p = paper_setup
    sc = score(tr.model, tr, te, train.labels, test.labels)
    assert sc["clustering"]["purity"] == 1.0
    assert sc["final_accuracy"] >= 0.98
    # every class settles, for most tracks well before the horizon
    for cls, v in sc["classification_time_s"].items():
        assert v["median"] < 1.5, (cls, v)


def test_trajectories_and_model_shapes(paper_setup):
    _, _, tr, te, p = paper_setup
    traj = tr.trajectories
    n = len(tr.tracks)
    assert traj.values.shape == (n, 2, 60) and traj.var.shape == (n, 2, 60)
    assert np.all(traj.var > 0) and np.all(np.isfinite(traj.values))
    m = tr.model
    assert m.mean.shape == (3, 2, 60) and m.chol.shape == (3, 2, 60, 60)
    np.testing.assert_allclose(m.chol @ np.swapaxes(m.chol, -1, -2), m.cov, rtol=1e-9, atol=1e-9)
    assert np.all(np.isfinite(m.online_p0))
    # per-frame table: one row per observation within the horizon, plus a final row per track
    r = te.replay
    assert r.distances.shape[1] == 3 and r.final.sum() == len(te.tracks)
    assert np.all(np.diff(r.k[r.track == 0]) >= 0)


def test_split_and_concat_reconstruction_is_identical(paper_setup):
    # stages are pure: reconstructing two halves and concatenating equals one batch
    _, _, tr, _, p = paper_setup
    n = len(tr.tracks)
    a = stages.reconstruct(tr.tracks.subset(np.arange(n // 2)), p)
    b = stages.reconstruct(tr.tracks.subset(np.arange(n // 2, n)), p)
    both = stages.Trajectories.concat([a, b])
    np.testing.assert_allclose(both.values, tr.trajectories.values, rtol=1e-10, atol=1e-10)


def test_params_validation():

    with pytest.raises(UsageError):
        stages.Params(along="space")
    with pytest.raises(UsageError):
        stages.Params(k=0)
    with pytest.raises(UsageError):
        stages.Params.from_dict({"horizon": 3.0, "bogus": 1})
    p = stages.Params(along="time", k=4)
    assert stages.Params.from_dict(p.to_dict()) == p


def test_auto_k_skips_clusterings_with_a_singleton():

    rng = np.random.default_rng(0)
    groups = [rng.normal(c, 0.1, (30, 4)) for c in (0.0, 5.0, 10.0)]
    X = np.concatenate(groups + [[[2.5, 2.5, 2.5, 2.5]]])
    r = cluster(X, k=None, k_range=(2, 6))
    assert r.k == 3 and np.bincount(r.labels).min() >= 2
    assert 4 not in r.silhouette and 2 in r.silhouette  # K=4 isolates the odd point: skipped
    # when every K would leave a singleton, a clear user error rather than a failed model

    with pytest.raises(UsageError, match="at least 2 tracks"):
        cluster(np.concatenate([groups[0], [[50.0] * 4]]), k=None, k_range=(2, 2))


def test_params_and_trajectories_live_in_data_and_keep_their_import_paths():
    assert alias.Params is stages.Params is Params and alias.Trajectories is stages.Trajectories is Trajectories
    # one default for the grid: the dataclass, tracelab run and the parameter dict agree
    assert Params().along == RUN_DEFAULTS["along"] == param_dict()["along"] == DEFAULT_ALONG
    assert stages.Params(along="time", k=3).along == "time"  # the README's example

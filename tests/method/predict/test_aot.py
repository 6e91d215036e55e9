"""The predictor's kernels compiled ahead of time (tracelab.method.predict.aot, built at install
by setup.py) give bit for bit the results of the JIT kernels (tracelab.method.predict.kernels),
are used only while they match the source they were built from, refuse arguments of any other
type than their signatures' (a pycc function checks nothing: a wrong dtype would read garbage
or crash), and every call the predictor makes has exactly those types."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT, build_aot
from tests.method.predict.cases import replay, small_arc
from tracelab import stages
from tracelab.method.predict import Predictor, kernels
from tracelab.method.predict.gaussian import Incremental, interleave
from tracelab.synth.simulate import simulate

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba not installed")

SOURCE = kernels.source_bytes()  # kernels.py, pathkernels.py, standkernels.py and splitkernels.py
FIELDS = ("track", "movement", "weight", "mean", "cov", "status", "posterior", "standing", "decision", "slice")
HZ = (0.5, 1.0, 2.0, 3.0)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The extension built into a temporary directory by its build entry point, loaded."""
    return build_aot(tmp_path_factory.mktemp("predict_aot"), "tracelab.method.predict.aot", "predict_aot")


@pytest.fixture(scope="module")
def cases():
    """A realistic arc model (standing vehicles, inside starts) with its training result (for
    the regime components and the path predictor's members), and a time model; test tracks."""
    p = stages.Params(along="time", k=3)
    tr = stages.train(simulate(160, seed=5, approaches=1).detections, p)
    return {"arc": small_arc(), "time": (tr, stages.preprocess(simulate(30, seed=6, approaches=1).detections, p)[0])}


def _predictions(ns, cases):
    """Every kind of replay the predictor makes, with the kernels ``ns`` selected: arc (one
    component per cluster; regime components with the pace term; the per-pair kernels instead
    of the fused modes; the path method, its compiled step and its numpy one), time; and pushes into an Incremental directly."""
    kernels.select(ns)
    try:
        res = {}
        tr, tracks = cases["arc"]
        regimes = (tr.trajectories.values, tr.clusters.labels)
        members = (tr.trajectories.values, tr.clusters.labels, tr.trajectories.track_id)
        res["arc"] = replay(Predictor(tr.model, HZ, capacity=len(tracks)), tracks)
        res["regimes"] = replay(Predictor(tr.model, HZ, capacity=len(tracks), regimes=regimes), tracks)
        res["submodes"] = replay(Predictor(tr.model, HZ, capacity=len(tracks), regimes=regimes, submodes=5), tracks)  # split_modes
        res["path"] = replay(Predictor(tr.model, HZ, capacity=len(tracks), method="path", members=members), tracks.subset(range(8)))
        res["path_both"] = replay(Predictor(tr.model, HZ, capacity=len(tracks), method="path", members=members, path_weights="both"),
                                  tracks.subset(range(4)))  # (the numpy path step: the compiled projection)
        saved = kernels.modes_arc
        kernels.modes_arc = None  # the per-pair kernels (arc_moving, arc_standing)
        try:
            res["pairs"] = replay(Predictor(tr.model, HZ, capacity=len(tracks)), tracks)
        finally:
            kernels.modes_arc = saved
        tr, tracks = cases["time"]
        res["time"] = replay(Predictor(tr.model, (0.5, 1.0), capacity=len(tracks)), tracks)
        rng = np.random.default_rng(1)
        K, D, N = 2, 3, 7
        S = rng.standard_normal((K, D, N, N))
        inc = Incremental(rng.standard_normal((K, D, N)), interleave(np.linalg.cholesky(S @ S.transpose(0, 1, 3, 2) + N * np.eye(N))),
                          [0, 1], 3, block=True, cross_dim=2)
        inc.start(np.arange(3), np.zeros(3, dtype=np.int64))
        for _ in range(N):
            inc.push(np.arange(3), rng.standard_normal((3, K, D)), rng.random((3, D)) > 0.2)
        res["inc"] = (inc.cm.copy(), inc.ll.copy())
        return res
    finally:
        kernels.select(None)


@pytest.mark.slow
def test_predict_aot_kernels_equal_the_jit_kernels_bit_for_bit(built, cases):
    aot, jit = kernels.aot_namespace(built, SOURCE), kernels.jit_namespace()
    assert aot is not None and aot.kind == "aot" and jit.kind == "jit"
    a, b = _predictions(aot, cases), _predictions(jit, cases)
    assert a.keys() == b.keys()
    for key in a:
        if key == "inc":
            for x, y in zip(a[key], b[key]):
                np.testing.assert_array_equal(x, y)
            continue
        assert len(a[key]) == len(b[key]) > 0, key
        for pa, pb in zip(a[key], b[key]):
            for f in FIELDS:
                np.testing.assert_array_equal(getattr(pa, f), getattr(pb, f), err_msg=f"{key} {f}")
    # the replays reach what the kernels do: modes, standing vehicles, the end of the model
    st = np.concatenate([p.status.ravel() for p in a["regimes"]])
    assert {0, 1, 2} <= set(np.unique(st).tolist())


@pytest.mark.slow
def test_predict_aot_signatures_are_the_types_the_predictor_passes(cases):
    """Every call the predictor makes reaches the JIT kernels with exactly the types of the
    ahead-of-time signatures: one compiled signature per kernel, that one."""
    from numba.core.sigutils import normalize_signature

    from tracelab.method.predict.aot import SIGNATURES

    jit = kernels.jit_namespace()  # fresh dispatchers: no signature yet
    _predictions(jit, cases)
    for name, sig in SIGNATURES.items():
        want = tuple(normalize_signature(sig)[0])
        assert getattr(jit, name).signatures == [want], name


@pytest.mark.slow
def test_predict_aot_kernels_refuse_other_types_and_a_changed_source(built):
    aot = kernels.aot_namespace(built, SOURCE)
    assert aot is not None
    assert kernels.aot_namespace(built, SOURCE + b"\n# edited\n") is None
    p, X, u, out = np.zeros((3, 2)), np.zeros((2, 5, 2)), np.arange(5.0), np.zeros((3, 2))
    X[:, :, 0] = np.arange(5.0)
    aot.project(p, X, u, 1.0, out)  # the types of the signature: runs
    np.testing.assert_array_equal(out, 0.0)
    for bad in (p.astype(np.float32), np.zeros((2, 3)).T, p[:, :1], p.tolist()):
        with pytest.raises(TypeError, match="project: argument 0"):
            aot.project(bad, X, u, 1.0, out)
    with pytest.raises(TypeError, match="arguments"):
        aot.project(p, X, u, 1.0)


@pytest.mark.skipif(importlib.util.find_spec(kernels.AOT_MODULE) is None, reason="the ahead-of-time extension is not built in this tree")
def test_installed_predict_extension_is_chosen_unless_jit_or_numpy_is_asked_for():
    code = "import sys; from tracelab.method.predict import kernels; print(kernels.KIND, kernels.BACKEND, 'numba' in sys.modules)"
    got = {}
    for backend in ("", "jit", "numpy"):
        env = dict(os.environ, TRACELAB_GP_BACKEND=backend)
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        got[backend] = r.stdout.strip()
    assert got == {"": "aot numba False", "jit": "jit numba True", "numpy": "None numpy False"}

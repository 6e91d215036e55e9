"""The online kernels compiled ahead of time (tracelab.method.align.aot, built at install by
setup.py) give bit for bit the results of the JIT kernels (tracelab.method.align.online_kernels),
are used only while they match the source they were built from, and take exactly the types the
classifiers pass (a pycc function does not check its arguments' types)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT, build_aot
from tracelab import stages
from tracelab.method.align import arc, online
from tracelab.method.align.arc.path import count_le, follow
from tracelab.method.align.online import RuleArrays, aot_namespace, jit_kernels, replay, select
from tracelab.method.align.time import OnlineClassifier, OnlineReconstructor, online_values
from tracelab.synth.simulate import simulate

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba not installed")

SOURCE = (ROOT / "tracelab" / "method" / "align" / "online_kernels.py").read_bytes()
FIELDS = ("track", "t", "k", "decision", "final", "distances", "thresholds")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The extension built into a temporary directory by its build entry point, loaded."""
    return build_aot(tmp_path_factory.mktemp("online_aot"), "tracelab.method.align.aot", "online_aot")


@pytest.fixture(scope="module")
def cases():
    """A time model with threshold distributions (four approaches) and a realistic arc model
    (inside-gate starts, undecided rows), each with test tracks."""
    out = {}
    for along, realistic in (("time", False), ("arc", True)):
        tr, te = simulate(200, seed=3, approaches=4, realistic=realistic), simulate(120, seed=4, approaches=4, realistic=realistic)
        p = stages.Params(along=along)
        model = stages.train(tr.detections, p).model
        out[along] = (model, stages.preprocess(te.detections, p)[0])
    return out


def _replays(kernels, cases):
    """Every replay the classifiers make, with ``kernels`` selected for this process."""
    select(kernels)
    try:
        res = {}
        for rule in ("exclusion", "nearest"):
            model, tracks = cases["time"]
            clf = OnlineClassifier(model, rule=rule, capacity=len(tracks))
            assert clf.kernels is kernels
            res["time", rule] = replay(clf, tracks, float(model.grid.values[-1]), np.full(len(tracks), model.grid.values[-1]))
            res["time-state", rule] = (clf.recon.kf.m, clf.recon.kf.P, clf.prefix.w, clf.prefix.d2)
            model, tracks = cases["arc"]
            clf = arc.ArcClassifier(model, rule=rule, capacity=len(tracks), record=True)
            res["arc", rule] = replay(clf, tracks, None, tracks.durations)
            res["arc-values", rule] = (clf.values,)
        rng = np.random.default_rng(2)  # the offline arc path follower
        pos = np.cumsum(rng.normal(scale=0.3, size=(40, 90, 2)) * (rng.random((40, 90, 1)) < 0.7), axis=1)
        t = np.cumsum(rng.uniform(0.02, 0.08, size=(40, 90)), axis=1)
        ok = np.arange(90)[None, :] <= rng.integers(0, 90, size=40)[:, None]
        res["follow"] = follow(pos, t, ok, 0.2, rng.random((40, 90)) < 0.8, kernels)
        sv = np.sort(rng.uniform(0, 10, (40, 90)), axis=1)  # the path code's count of values at or below queries
        sv[::3] = sv[::3, ::-1]  # rows not sorted too
        res["count_le"] = (count_le(sv, rng.uniform(-1, 11, (40, 25)), kernels),)
        model, tracks = cases["time"]
        args = (model.grid.values, model.hyper_theta, model.hyper_sigma2, model.online_p0)
        res["values"] = (online_values(OnlineReconstructor(*args), tracks, horizon=float(model.grid.values[-1])),)
        return res
    finally:
        select(None)


@pytest.mark.slow
def test_online_aot_kernels_equal_the_jit_kernels_bit_for_bit(built, cases):
    aot, jit = aot_namespace(built, SOURCE), jit_kernels()
    assert aot is not None and jit is not None and aot.kind == "aot"
    a, b = _replays(aot, cases), _replays(jit, cases)
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], tuple):
            for x, y in zip(a[key], b[key]):
                np.testing.assert_array_equal(x, y, err_msg=str(key))
        else:
            for f in FIELDS:
                np.testing.assert_array_equal(getattr(a[key], f), getattr(b[key], f), err_msg=f"{key} {f}")
    rep = a["arc", "exclusion"]
    assert np.any(rep.decision == online.UNDECIDED) and np.all(np.isfinite(a["values"][0]))
    assert np.unique(a["time", "exclusion"].decision).size == cases["time"][0].k
    # the decision rule alone, with ties and infinities
    model = cases["time"][0]
    rng = np.random.default_rng(0)
    dist = rng.choice([1.0, 2.0, 3.0, np.inf], size=(3000, model.k))
    thr = rng.choice([0.5, 1.0, 2.0, 3.0], size=(3000, model.thr_pairs.shape[0]))
    for rule in ("exclusion", "nearest"):
        ra = RuleArrays.of(model, rule)
        np.testing.assert_array_equal(ra.decide(aot, dist, thr), ra.decide(jit, dist, thr))


@pytest.mark.slow
def test_online_aot_signatures_are_the_types_the_classifiers_pass(cases):
    """Every call the classifiers make (and the warm-up) reaches the JIT kernels with exactly
    the types of the ahead-of-time signatures: one compiled signature per kernel, that one."""
    from numba.core.sigutils import normalize_signature

    from tracelab.method.align.aot import SIGNATURES

    jit = jit_kernels()
    _replays(jit, cases)
    select(jit)
    try:
        online.warm_up("arc", background=False)
    finally:
        select(None)
    model = cases["time"][0]
    RuleArrays.of(model, "exclusion").decide(jit, np.ones((2, model.k)), np.ones((2, model.thr_pairs.shape[0])))
    for name, sig in SIGNATURES.items():
        want = tuple(normalize_signature(sig)[0])
        assert getattr(jit, name).signatures == [want], name


@pytest.mark.slow
def test_online_aot_kernels_are_refused_when_the_source_changed(built):
    assert aot_namespace(built, SOURCE) is not None
    assert aot_namespace(built, SOURCE + b"\n# edited\n") is None


@pytest.mark.skipif(importlib.util.find_spec("tracelab.method.align.online_aot") is None,
                    reason="the ahead-of-time extension is not built in this tree")
def test_installed_extension_is_chosen_unless_jit_or_numpy_is_asked_for():
    code = "from tracelab.method.align.online import compiled; k = compiled(); print(k if k is None else getattr(k, 'kind', None) or k.__name__)"
    got = {}
    for backend in ("", "jit", "numpy"):
        env = dict(os.environ, TRACELAB_GP_BACKEND=backend)
        r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        got[backend] = r.stdout.strip()
    assert got == {"": "aot", "jit": "tracelab.method.align.online_kernels", "numpy": "None"}

"""The GP kernels compiled ahead of time (tracelab.method.gp.aot, built at install by
setup.py) give bit for bit the results of the JIT kernels, and are used only while they
match the source they were built from."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from tests.conftest import ROOT, build_aot
from tracelab.method.gp import kernels
from tracelab.method.gp.batch import prepare, prior_arrays
from tracelab.method.gp.fit import fit_batch

pytestmark = pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba not installed")

SOURCE = (ROOT / "tracelab" / "method" / "gp" / "numba_kernels.py").read_bytes()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The extension built into a temporary directory by its build entry point, loaded."""
    return build_aot(tmp_path_factory.mktemp("aot"), "tracelab.method.gp.aot", "gp_aot")


def _tracks(rng, B, L):
    t = np.sort(rng.uniform(0.0, 4.0, (B, L)), axis=1) + rng.uniform(0, 50, (B, 1))
    z = np.stack([np.cumsum(rng.normal(0, 1, (B, L)), axis=1) + rng.normal(0, 0.3, (B, L)) for _ in range(2)], axis=1)
    mask = np.ones((B, L), dtype=bool)
    for b in range(B):
        mask[b, rng.integers(3, L + 1):] = False  # ragged lengths
    return t, z, mask


@pytest.mark.slow
def test_aot_kernels_equal_the_jit_kernels_bit_for_bit(built):
    aot = kernels.aot_namespace(built, SOURCE)
    jit = kernels.jit_kernels()
    assert aot is not None and jit is not None
    rng = np.random.default_rng(3)
    t, z, mask = _tracks(rng, 75, 40)  # more than two blocks of the fit kernel, a partial last one
    B = t.shape[0]
    bt = prepare(np.concatenate([t, t]), np.concatenate([z[:, 0], z[:, 1]]), np.concatenate([mask, mask]))
    fa = fit_batch(bt, 2, nk=aot)
    fj = fit_batch(bt, 2, nk=jit)
    for a, b in zip(fa, fj):
        np.testing.assert_array_equal(a, b)
    theta, sigma2 = fj[0].reshape(-1), fj[1].reshape(-1)
    m1, m2, pa, pb, pc = prior_arrays(bt, theta, sigma2, None)
    te = np.linspace(-0.5, 55.0, 37)[None, :]
    sa = kernels.smooth_series(bt, theta, sigma2, m1, m2, pa, pb, pc, te, B, nk=aot)
    sj = kernels.smooth_series(bt, theta, sigma2, m1, m2, pa, pb, pc, te, B, nk=jit)
    for a, b in zip(sa, sj):
        np.testing.assert_array_equal(a, b)
    assert np.all(np.isfinite(sa[0]))


@pytest.mark.slow
def test_aot_kernels_are_refused_when_the_source_changed(built):
    assert kernels.aot_namespace(built, SOURCE) is not None
    assert kernels.aot_namespace(built, SOURCE + b"\n# edited\n") is None


@pytest.mark.slow
def test_aot_kernels_release_the_gil_and_threads_give_the_same_bits(built, monkeypatch):
    aot = kernels.aot_namespace(built, SOURCE)
    assert aot.NOGIL is True  # built with release_gil: the batch kernels run on threads
    rng = np.random.default_rng(5)
    t, z, mask = _tracks(rng, 300, 30)  # enough blocks and series for two threads
    B = t.shape[0]
    bt = prepare(np.concatenate([t, t]), np.concatenate([z[:, 0], z[:, 1]]), np.concatenate([mask, mask]))
    runs = []
    for threads in ("1", "2"):
        monkeypatch.setenv("TRACELAB_THREADS", threads)
        f = fit_batch(bt, 2, nk=aot)
        theta, sigma2 = f[0].reshape(-1), f[1].reshape(-1)
        m1, m2, pa, pb, pc = prior_arrays(bt, theta, sigma2, None)
        te = np.linspace(-0.5, 55.0, 37)[None, :]
        runs.append(f + kernels.smooth_series(bt, theta, sigma2, m1, m2, pa, pb, pc, te, B, nk=aot))
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)

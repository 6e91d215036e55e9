"""Calls into the compiled (numba) kernels of the hot paths: the whole optimiser of
:func:`tracelab.method.gp.fit.fit` (:func:`fit_tracks`), the profiled likelihood
(:func:`profile_qld`) and the filter + RTS smoother + evaluation of
:func:`tracelab.method.gp.statespace.smooth` (:func:`smooth_series`).

The kernels live in :mod:`tracelab.method.gp.numba_kernels` (the same floating-point
operations as the numpy reference in :mod:`tracelab.method.gp.kalman` and the optimiser
in :mod:`tracelab.method.gp.fit`), compiled with ``cache=True``: once per machine, loaded
from numba's on-disk cache afterwards.  That module, and numba, are imported at the first
call, so importing the package (or the online filter, which needs only numpy) does not
pay for them.  :func:`compiled` returns ``None`` when numba is missing or
``TRACELAB_GP_BACKEND=numpy`` is set.
"""

from __future__ import annotations

import importlib.util
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from tracelab.method.gp.batch import KAPPA, LOG2PI, Batch

__all__ = ["compiled", "fit_tracks", "n_threads", "numba_available", "profile_qld", "smooth_series"]


def numba_available() -> bool:
    """True when numba is installed and not disabled by ``TRACELAB_GP_BACKEND=numpy``
    (checked without importing numba)."""
    if os.environ.get("TRACELAB_GP_BACKEND", "").lower() == "numpy":
        return False
    return importlib.util.find_spec("numba") is not None


_compiled: dict = {}


def compiled():
    """The module of compiled kernels (:mod:`tracelab.method.gp.numba_kernels`), or
    ``None`` without numba."""
    if "kernels" not in _compiled:
        _compiled["kernels"] = _load() if numba_available() else None
    return _compiled["kernels"]


def _load():
    try:
        # lazy: imports numba (heavy, optional; compiles or loads its cache)
        from tracelab.method.gp import numba_kernels
    except ImportError:  # pragma: no cover - numba is optional
        return None
    return numba_kernels


def n_threads() -> int:
    """Threads the batch kernels use: the CPUs this process may run on (at most 8), or
    ``TRACELAB_THREADS``."""
    env = os.environ.get("TRACELAB_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    return max(1, min(8, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


_pool: dict = {}
if hasattr(os, "register_at_fork"):  # a forked child has none of the parent's worker threads
    os.register_at_fork(after_in_child=_pool.clear)


def _f64(x):
    """A C-contiguous, writable float64 array (one numba signature for every call)."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    return x if x.flags.writeable else x.copy()


def _run_split(fn, n_items: int, min_items: int):
    """``fn(i0, i1)`` over ``0 .. n_items`` split in contiguous ranges, one per thread when
    there are at least ``min_items`` items per thread (the kernels release the GIL)."""
    nt = min(n_threads(), max(1, n_items // min_items))
    if nt <= 1:
        fn(0, n_items)
        return
    if _pool.get("n") != nt:
        _pool["n"], _pool["pool"] = nt, ThreadPoolExecutor(nt, thread_name_prefix="tracelab-gp")
    cuts = [n_items * i // nt for i in range(nt + 1)]
    futures = [_pool["pool"].submit(fn, cuts[i], cuts[i + 1]) for i in range(1, nt)]
    fn(cuts[0], cuts[1])
    for f in futures:
        f.result()


def profile_qld(bt: Batch, r, zr, icpt, slope):
    """``(q, logdet)`` of the profiled likelihood (``q (K, R, B)``, ``logdet (R, B)``) for
    ratios ``r (R, B)``, mean series ``zr (L, K, B)`` and lines ``(K, B)``."""
    R, B = r.shape
    K = zr.shape[1]
    q = np.empty((K, R, B))
    logdet = np.empty((R, B))
    compiled().qld(_f64(bt.dt), _f64(bt.w), _f64(zr), _f64(icpt), _f64(slope), _f64(r), _f64(bt.D), KAPPA, q, logdet)
    logdet += bt.n * np.log(bt.D**3)
    return q, logdet


def fit_tracks(bt: Batch, K: int, smin, grid, margin, n_refine, gold):
    """The optimiser of :func:`tracelab.method.gp.fit.fit` in one compiled call:
    ``(theta, sigma2, loglik)``, each ``(K * B,)``, for a batch of ``K * B`` series
    (dimension ``k`` of track ``j`` in row ``k * B + j``, all dimensions of a track sharing
    its times and mask); ``smin`` the noise floors ``(K * B,)``."""
    nk = compiled()
    KB = bt.n.shape[0]
    B = KB // K
    D3 = bt.D**3
    theta, sigma2, loglik = np.empty(KB), np.empty(KB), np.empty(KB)
    args = (int(B), _f64(bt.dt), _f64(bt.w), _f64(bt.zr), _f64(bt.line[0]), _f64(bt.line[1]), _f64(smin),
            _f64(bt.n), _f64(bt.D), _f64(D3), _f64(bt.n * np.log(D3)), _f64(grid), _f64(10.0**grid), KAPPA, LOG2PI,
            float(margin), int(n_refine), float(gold), theta, sigma2, loglik)
    _run_split(lambda b0, b1: nk.fit(*args, b0, b1), (B + nk.BLOCK - 1) // nk.BLOCK, 4)
    return theta, sigma2, loglik


def smooth_series(bt: Batch, theta, sigma2, m1, m2, pa, pb, pc, t_eval, tracks: int):
    """Posterior ``out (4, tracks, K, G)`` (mean, var, vel, vel_var) at ``t_eval``
    (``(1, G)`` or ``(N, G)``, the data's clock) of ``N = K * tracks`` series (series
    ``k * tracks + b`` at ``[:, b, k]``), and the log likelihood ``(N,)``."""
    nk = compiled()
    N = bt.n.shape[0]
    out = np.empty((4, tracks, N // tracks, t_eval.shape[1]))
    ll = np.empty(N)
    args = (_f64(bt.s), _f64(bt.w), _f64(bt.zr), _f64(bt.zref), _f64(bt.t1), _f64(theta), _f64(sigma2), _f64(m1),
            _f64(m2), _f64(pa), _f64(pb), _f64(pc), _f64(t_eval), out, ll)
    _run_split(lambda j0, j1: nk.smooth(*args, j0, j1), N, 128)
    return out, ll

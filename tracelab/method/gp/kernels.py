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

Ahead of time: when the install built the extension ``gp_aot`` (:mod:`tracelab.method.gp.aot`,
the same kernels compiled by numba's ``pycc``; bit for bit the same results) from the
present ``numba_kernels.py``, :func:`compiled` loads it instead: milliseconds, no numba
import, no compilation at the first run after an install; threads as for the JIT kernels
when it was built with the GIL released (``nogil()``), else one thread.  pycc cannot build
``parallel=True`` (prange) kernels, so both kinds share the same split over threads; the
extension is preferred (measured, 1000 tracks x 2 dims, 2 threads, machine shared: 17-18 ms
CPU, 10.4-11.3 ms on the calling thread, against 20-27 ms CPU and 12-17 ms for the JIT kernels
in a process where numba's JIT ran; one thread: 17-18 ms against 19-25 ms).
``TRACELAB_GP_BACKEND=jit`` ignores it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from tracelab.method.gp.batch import KAPPA, LOG2PI, Batch

__all__ = ["aot_kernels", "compiled", "select", "fit_tracks", "jit_kernels", "n_threads", "numba_available", "profile_qld",
           "smooth_series", "source_digest", "aot_namespace"]

_SOURCE = Path(__file__).with_name("numba_kernels.py")


def _backend() -> str:
    return os.environ.get("TRACELAB_GP_BACKEND", "").lower()


def numba_available() -> bool:
    """True when the compiled kernels can be had (the ahead-of-time extension, or numba
    installed) and are not disabled by ``TRACELAB_GP_BACKEND=numpy`` (checked without
    importing numba)."""
    if _backend() == "numpy":
        return False
    return importlib.util.find_spec("numba") is not None or aot_kernels() is not None


_compiled: dict = {}


def compiled():
    """The compiled kernels (``fit``, ``smooth``, ``qld``, ``BLOCK``, ``NOGIL``): the
    ahead-of-time extension when it matches the source, else the JIT module
    :mod:`tracelab.method.gp.numba_kernels`; ``None`` without either."""
    if "kernels" not in _compiled:
        k = None
        if numba_available():
            k = (aot_kernels() if _backend() != "jit" else None) or jit_kernels()
        _compiled["kernels"] = k
    return _compiled["kernels"]


def select(kind: str | None = None):
    """Choose the compiled kernels for this process: ``"aot"`` or ``"jit"`` (``None``: as at
    start-up, see :func:`compiled`); returns them (``None`` if that kind is unavailable)."""
    if kind not in (None, "aot", "jit"):
        raise ValueError(f"unknown kernels {kind!r}")
    _compiled.pop("kernels", None)
    if kind is not None:
        _compiled["kernels"] = aot_kernels() if kind == "aot" else jit_kernels()
    return compiled()


def aot_kernels():
    """The kernels of the ahead-of-time extension ``gp_aot`` (:mod:`tracelab.method.gp.aot`)
    when it was built from the present ``numba_kernels.py``, else ``None``."""
    if "aot" not in _compiled:
        _compiled["aot"] = _load_aot()
    return _compiled["aot"]


def _load_aot():
    if importlib.util.find_spec("tracelab.method.gp.gp_aot") is None:
        return None
    try:
        # lazy: the compiled extension (optional, built at install; loads in milliseconds)
        import tracelab.method.gp.gp_aot as gp_aot
    except ImportError:  # pragma: no cover - a broken build
        return None
    return aot_namespace(gp_aot, _SOURCE.read_bytes())


def aot_namespace(mod, source: bytes):
    """The kernels of a loaded ahead-of-time extension ``mod`` if it was built from the
    kernels' source ``source`` (the bytes of ``numba_kernels.py``), else ``None``."""
    if mod.source_digest() != source_digest(source):
        return None
    nogil = bool(mod.nogil()) if hasattr(mod, "nogil") else False  # built with the GIL released
    return SimpleNamespace(fit=mod.fit, smooth=mod.smooth, qld=mod.qld, BLOCK=int(mod.block()), NOGIL=nogil, kind="aot")


def source_digest(data: bytes) -> int:
    """The digest of the kernels' source the extension records (a positive int64)."""
    return int(hashlib.blake2b(data, digest_size=8).hexdigest()[:15], 16)


def jit_kernels():
    """The JIT kernels (:mod:`tracelab.method.gp.numba_kernels`, compiled at the first use
    on a machine, then loaded from numba's cache), or ``None`` without numba."""
    if "jit" not in _compiled:
        _compiled["jit"] = _load() if importlib.util.find_spec("numba") is not None else None
    return _compiled["jit"]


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


def _run_split(fn, n_items: int, min_items: int, nogil: bool = True):
    """``fn(i0, i1)`` over ``0 .. n_items`` split in contiguous ranges, one per thread when
    there are at least ``min_items`` items per thread (and the kernels release the GIL)."""
    nt = min(n_threads(), max(1, n_items // min_items)) if nogil else 1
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


def fit_tracks(bt: Batch, K: int, smin, grid, margin, n_refine, gold, nk=None):
    """The optimiser of :func:`tracelab.method.gp.fit.fit` in one compiled call:
    ``(theta, sigma2, loglik)``, each ``(K * B,)``, for a batch of ``K * B`` series
    (dimension ``k`` of track ``j`` in row ``k * B + j``, all dimensions of a track sharing
    its times and mask); ``smin`` the noise floors ``(K * B,)``; ``nk`` the kernels
    (default :func:`compiled`)."""
    nk = nk or compiled()
    KB = bt.n.shape[0]
    B = KB // K
    D3 = bt.D**3
    theta, sigma2, loglik = np.empty(KB), np.empty(KB), np.empty(KB)
    args = (int(B), _f64(bt.dt), _f64(bt.w), _f64(bt.zr), _f64(bt.line[0]), _f64(bt.line[1]), _f64(smin),
            _f64(bt.n), _f64(bt.D), _f64(D3), _f64(bt.n * np.log(D3)), _f64(grid), _f64(10.0**grid), KAPPA, LOG2PI,
            float(margin), int(n_refine), float(gold), theta, sigma2, loglik)
    _run_split(lambda b0, b1: nk.fit(*args, b0, b1), (B + nk.BLOCK - 1) // nk.BLOCK, 4, getattr(nk, "NOGIL", True))
    return theta, sigma2, loglik


def smooth_series(bt: Batch, theta, sigma2, m1, m2, pa, pb, pc, t_eval, tracks: int, nk=None):
    """Posterior ``out (4, tracks, K, G)`` (mean, var, vel, vel_var) at ``t_eval``
    (``(1, G)`` or ``(N, G)``, the data's clock) of ``N = K * tracks`` series (series
    ``k * tracks + b`` at ``[:, b, k]``), and the log likelihood ``(N,)``; ``nk`` the
    kernels (default :func:`compiled`)."""
    nk = nk or compiled()
    N = bt.n.shape[0]
    out = np.empty((4, tracks, N // tracks, t_eval.shape[1]))
    ll = np.empty(N)
    args = (_f64(bt.s), _f64(bt.w), _f64(bt.zr), _f64(bt.zref), _f64(bt.t1), _f64(theta), _f64(sigma2), _f64(m1),
            _f64(m2), _f64(pa), _f64(pb), _f64(pc), _f64(t_eval), out, ll)
    _run_split(lambda j0, j1: nk.smooth(*args, j0, j1), N, 128, getattr(nk, "NOGIL", True))
    return out, ll

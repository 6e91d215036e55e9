"""The alignment-neutral online pieces: incremental prefix distances, the decision rule and
the frame-by-frame replay.

* :class:`PrefixMahalanobis`: Mahalanobis distances over the observed prefix of the grid,
  updated incrementally. With L the (precomputed) lower Cholesky factor of a cluster's
  covariance, the leading k x k block of L is the Cholesky factor of the leading block of
  the covariance (docs/method.md §5, §14), so with w = L_k^-1 (v_k - m_k) the squared distance
  over the first k points is |w|^2, and one more grid point extends w by one
  forward-substitution step: w_k = (r_k - L[k, :k] . w[:k]) / L[k, k]. Cost per new point:
  O(k) per cluster and dimension, no inversion. The distance of a track to a cluster is the
  sum over the classifying dimensions (x and y) of the per-dimension distances, as in the
  paper.
* :func:`decide`: the decision rule. ``"nearest"``: the nearest cluster. ``"exclusion"``
  (the paper's straight-exclusion rule, generalised, docs/method.md §6, §15, §23): let c* be
  the nearest cluster and D the default clusters of c*'s approach group (its straightest
  movement, with co-defaults: the same movement in other lanes); a default d is excluded
  when the distance to d exceeds the distance to any threshold distribution between d and
  another (non-default) cluster of the group; the decision is the nearest default not
  excluded, else the nearest non-default member of the group. With one approach and K = 3
  this is exactly the paper's rule.
* :func:`replay_rows` / :func:`replay`: feed many tracks to an online classifier frame by
  frame, all tracks at once, and collect the per-frame table (:class:`Replay`).
* :func:`compiled`: the compiled online kernels (:mod:`tracelab.method.align.online_kernels`,
  numba; ahead of time, the extension built at install by :mod:`tracelab.method.align.aot`,
  bit for bit the same), or None: without numba, with ``TRACELAB_GP_BACKEND=numpy``, or for a classifier
  built with ``backend="numpy"`` or under ``TRACELAB_ONLINE_BACKEND=numpy``
  (:func:`kernels_for`). The numpy code of this package is the reference they are tested
  against; :class:`RuleArrays` is the decision rule in the form the kernels take;
  :func:`warm_up` loads (or, at the first run after an install, compiles) them in the background.
* :func:`error_sample` / :func:`online_error_moment`: the online-error covariance both
  alignments add to the model (docs/method.md §17), E = 1/J sum_j e_j e_j^T with e_j the online minus the offline
  reconstruction of training track j over the grid, per classifying dimension, on a seeded
  sample of at most ``max_tracks`` tracks.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.errors import UsageError
from tracelab.method.gp.kernels import numba_available, source_digest
from tracelab.method.model import TrafficModel

__all__ = ["PrefixMahalanobis", "run_starts", "dim_sum", "decide", "RULES", "UNDECIDED", "UNKNOWN", "P_UNKNOWN", "chi2_isf_even", "Replay", "Recorder", "replay_rows", "replay", "error_sample",
           "online_error_moment", "compiled", "select", "aot_kernels", "jit_kernels", "aot_namespace", "KERNELS", "kernels_for", "BACKENDS", "RuleArrays", "warm_up"]

RULES = ("exclusion", "nearest")
UNDECIDED = -1  #: decision before the first grid point
UNKNOWN = -2  #: decision when no movement is plausible (arc length: every candidate far beyond its chi-square quantile)
P_UNKNOWN = 1e-20  #: a track less likely than this under every candidate movement is "unknown" (docs/method.md §26)
BACKENDS = ("numba", "numpy")  #: the online classifiers' ``backend`` (None: numba when available)

_loaded: dict = {}
_SOURCE = Path(__file__).with_name("online_kernels.py")
KERNELS = ("kalman_fill", "push_decide", "decide_rows", "match_path", "match_paths", "follow", "count_le")  #: what :func:`compiled` holds


def _gp_backend() -> str:
    return os.environ.get("TRACELAB_GP_BACKEND", "").lower()


def compiled():
    """The compiled online kernels (:data:`KERNELS`), or ``None`` with
    ``TRACELAB_GP_BACKEND=numpy`` or without them: the ahead-of-time extension ``online_aot``
    (:mod:`tracelab.method.align.aot`, built at install; milliseconds, no numba) when it was
    built from the present ``online_kernels.py`` and ``TRACELAB_GP_BACKEND`` is not ``jit``,
    else the JIT module :mod:`tracelab.method.align.online_kernels` (numba's on-disk cache
    after the first run). Chosen at the first call."""
    if "kernels" not in _loaded:
        mod = None
        if _gp_backend() != "numpy":
            mod = (aot_kernels() if _gp_backend() != "jit" else None) or jit_kernels()
        _loaded["kernels"] = mod
    return _loaded["kernels"]


def select(kind=None):
    """Choose the compiled online kernels for this process (for classifiers built from now
    on): ``"aot"``, ``"jit"``, ``None`` (as at start-up, see :func:`compiled`) or a kernels
    object (:func:`aot_namespace`); returns them (``None`` if that kind is unavailable)."""
    if isinstance(kind, str) and kind not in ("aot", "jit"):
        raise ValueError(f"unknown kernels {kind!r}")
    _loaded.pop("kernels", None)
    if kind is not None:
        _loaded["kernels"] = aot_kernels() if kind == "aot" else jit_kernels() if kind == "jit" else kind
    return compiled()


def aot_kernels():
    """The kernels of the ahead-of-time extension ``online_aot`` when it was built from the
    present ``online_kernels.py``, else ``None``."""
    if "aot" not in _loaded:
        mod = None
        if importlib.util.find_spec("tracelab.method.align.online_aot") is not None:
            try:
                # lazy: the compiled extension (optional, built at install; loads in milliseconds)
                import tracelab.method.align.online_aot as mod
            except ImportError:  # pragma: no cover - a broken build
                mod = None
        _loaded["aot"] = None if mod is None else aot_namespace(mod, _SOURCE.read_bytes())
    return _loaded["aot"]


def aot_namespace(mod, source: bytes):
    """The kernels of a loaded ahead-of-time extension ``mod`` if it was built from the
    kernels' source ``source`` (the bytes of ``online_kernels.py``), else ``None``."""
    if mod.source_digest() != source_digest(source):
        return None
    return SimpleNamespace(kind="aot", **{name: getattr(mod, name) for name in KERNELS})


def jit_kernels():
    """The JIT kernels (:mod:`tracelab.method.align.online_kernels`), or ``None`` without numba."""
    if "jit" not in _loaded:
        mod = None
        if importlib.util.find_spec("numba") is not None:
            try:
                # lazy: imports numba (heavy, optional) and loads or compiles the kernels
                from tracelab.method.align import online_kernels as mod
            except ImportError:  # pragma: no cover - numba is optional
                mod = None
        _loaded["jit"] = mod
    return _loaded["jit"]


def warm_up(along: str = "time", background: bool = True) -> threading.Thread | None:
    """Load the compiled kernels an online classifier along ``along`` uses (compiling them at
    the first run after an install: seconds; numba's cache afterwards) by calling each on
    tiny inputs of the types the classifiers pass, in a background thread by default (so
    that a caller overlaps it with work that does not need them). A no-op without numba.
    Returns the thread (or ``None``)."""
    if not numba_available():
        return None

    def run():
        kern = compiled()
        if kern is None:
            return
        i1, f1, N = np.zeros(1, dtype=np.int64), np.zeros(1), 3
        grid = np.arange(float(N))
        kern.kalman_fill(i1, f1, f1, f1, np.zeros((1, 2, 2)), np.zeros((1, 2, 2, 2)), np.full(1, np.nan), np.ones(2),
                         np.ones(2), np.ones((2, 2)), grid, i1.copy(), np.zeros(N, dtype=np.int64),
                         np.zeros(N, dtype=np.int64), np.zeros((N, 2)))
        rule = RuleArrays(i1, np.ones(1, dtype=np.bool_), np.zeros((0, 2), dtype=np.int64), False)
        ones = np.ones((N, 2))
        kern.push_decide(i1, i1, np.zeros((1, 2)), i1, np.zeros((1, N, 2)), np.zeros((1, 2)), i1.copy(), ones,
                         np.zeros((N, N, 2)), ones, rule.groups, rule.defaults, rule.pairs, rule.nearest_only,
                         np.zeros((1, 1)), np.zeros((1, 0)), i1.copy())
        if along == "arc":
            kern.match_path(np.array([0.0, 1.0]), np.zeros((2, 2)), np.zeros(1), np.zeros((1, 2, N)), grid, 1.0, 3,
                            np.zeros(1), np.zeros(1))
            # the offline arc reconstruction's batched matching (tracelab.method.align.arc.path.match_paths)
            kern.match_paths(np.array([0, 2]), np.array([0.0, 1.0]), np.zeros((2, 2)), np.ones(1, dtype=np.int64),
                             np.zeros((1, 2, N)), grid, 1.0, 3, 5, np.zeros((1, 1)), np.zeros((1, 1)))
            # and its path follower (tracelab.method.align.arc.path.follow)
            b2 = np.ones((1, N), dtype=np.bool_)
            kern.follow(np.zeros((1, N, 2)), np.zeros((1, N)), b2, b2.copy(), 0.1, b2.copy(), np.zeros((1, N)), np.zeros((1, N)))
            kern.count_le(np.zeros((1, N)), np.zeros((1, 2)), np.zeros((1, 2), dtype=np.int64))  # path.count_le

    if not background:
        run()
        return None
    th = threading.Thread(target=run, name="tracelab-online-warm-up", daemon=True)
    th.start()
    return th


def kernels_for(backend: str | None):
    """The compiled kernels a classifier built with ``backend`` uses (None: numpy).
    ``backend=None``: ``TRACELAB_ONLINE_BACKEND`` if set, else numba when available."""
    if backend is None:
        backend = os.environ.get("TRACELAB_ONLINE_BACKEND", "").lower() or None
    if backend is not None and backend not in BACKENDS:
        raise UsageError(f"backend must be one of {', '.join(BACKENDS)}, not {backend!r}")
    return None if backend == "numpy" else compiled()


@dataclass(frozen=True)
class RuleArrays:
    """The decision rule of a model in the kernels' form (:func:`decide`)."""

    groups: np.ndarray  # (K,) int64
    defaults: np.ndarray  # (K,) bool
    pairs: np.ndarray  # (T, 2) int64
    nearest_only: bool

    @classmethod
    def of(cls, model: TrafficModel, rule: str) -> "RuleArrays":
        if rule not in RULES:
            raise UsageError(f"rule must be one of {', '.join(RULES)}, not {rule!r}")
        pairs = np.ascontiguousarray(np.asarray(model.thr_pairs, dtype=np.int64).reshape(-1, 2))
        return cls(np.ascontiguousarray(model.groups, dtype=np.int64), np.ascontiguousarray(model.defaults, dtype=np.bool_),
                   pairs, rule == "nearest")

    def decide(self, kern, dist: np.ndarray, thr: np.ndarray) -> np.ndarray:
        """:func:`decide` in one compiled call (``kern``: :func:`compiled`)."""
        dec = np.empty(dist.shape[0], dtype=np.int64)
        kern.decide_rows(np.ascontiguousarray(dist, dtype=np.float64), np.ascontiguousarray(thr, dtype=np.float64),
                         self.groups, self.defaults, self.pairs, self.nearest_only, dec)
        return dec


@functools.lru_cache(maxsize=32)
def chi2_isf_even(p: float, k_max: int) -> np.ndarray:
    """Upper ``p`` quantiles (k_max + 1,) of chi-square with 2 k degrees of freedom, k = 0..k_max
    (entry 0: that of k = 1). For even dof the survival function is a Poisson sum,
    P(chi2_2k > x) = P(Poisson(x / 2) <= k - 1), evaluated in log space and inverted by
    bisection (no scipy: scipy.special costs a quarter of a second to import); cached per
    (p, k_max), read-only."""
    ks = np.arange(1, max(int(k_max), 1) + 1)
    lp = math.log(p)
    i = np.arange(int(ks[-1]))
    lgam = np.array([math.lgamma(v + 1.0) for v in i])

    def log_sf(x: np.ndarray) -> np.ndarray:  # (m,) for each k in ks
        y = x / 2.0
        t = i[None, :] * np.log(y)[:, None] - y[:, None] - lgam[None, :]  # (m, K) log Poisson pmf
        t = np.where(i[None, :] < ks[:, None], t, -np.inf)
        mx = t.max(axis=1)
        return mx + np.log(np.exp(t - mx[:, None]).sum(axis=1))

    lo = np.zeros(ks.size)
    hi = np.full(ks.size, 2.0 * ks + 20.0)
    while True:  # the quantile lies below hi
        bad = log_sf(hi) > lp
        if not bad.any():
            break
        hi = np.where(bad, 2.0 * hi, hi)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        above = log_sf(np.maximum(mid, 1e-300)) > lp
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    q = 0.5 * (lo + hi)
    out = np.concatenate([q[:1], q])
    out.flags.writeable = False  # cached: shared by every classifier of the same grid
    return out


def run_starts(tr: np.ndarray) -> np.ndarray:
    """Whether each entry of ``tr`` (1-d, non-empty) starts a run of equal consecutive values."""
    new = np.empty(tr.shape[0], dtype=bool)
    new[0] = True
    np.not_equal(tr[1:], tr[:-1], out=new[1:])
    return new


def _rank(tr: np.ndarray) -> np.ndarray:
    """Position of each entry within its run of equal consecutive values of ``tr``."""
    new = run_starts(tr)
    return np.arange(tr.size) - np.flatnonzero(new)[np.cumsum(new) - 1]


class PrefixMahalanobis:
    """Incremental prefix Mahalanobis distances to G Gaussians over a grid, for many tracks.

    ``mean`` (G, D, N), ``chol`` (G, D, N, N) lower factors. State per track: the filled
    prefix length ``k`` and the forward-substitution vectors ``w`` (stored as
    (capacity, N, G*D) so that a prefix is a contiguous slice).
    """

    def __init__(self, mean: np.ndarray, chol: np.ndarray, capacity: int, kernels=None):
        mean = np.asarray(mean, dtype=np.float64)
        chol = np.asarray(chol, dtype=np.float64)
        self.G, self.D, self.N = mean.shape
        GD = self.G * self.D
        self.mean_t = np.ascontiguousarray(mean.reshape(GD, self.N).T)  # (N, GD)
        # rows of L: Lrows[j, n, gd] = L[g, d, j, n]
        self.Lrows = np.ascontiguousarray(chol.reshape(GD, self.N, self.N).transpose(1, 2, 0))  # (N, N, GD)
        self.diag_t = np.ascontiguousarray(np.einsum("gnn->ng", chol.reshape(GD, self.N, self.N)))  # (N, GD)
        self.w = np.zeros((capacity, self.N, GD))
        self.d2 = np.zeros((capacity, GD))
        self.k = np.zeros(capacity, dtype=np.int64)
        self.kernels = kernels if self.D == 2 else None  # the compiled push takes two dimensions

    def grow(self, capacity: int) -> None:
        old = self.w.shape[0]
        if capacity <= old:
            return
        GD = self.G * self.D
        self.w = np.concatenate([self.w, np.zeros((capacity - old, self.N, GD))])
        self.d2 = np.concatenate([self.d2, np.zeros((capacity - old, GD))])
        self.k = np.concatenate([self.k, np.zeros(capacity - old, dtype=np.int64)])

    def reset(self, idx) -> None:
        self.w[idx] = 0.0
        self.d2[idx] = 0.0
        self.k[idx] = 0

    def push(self, idx: np.ndarray, v: np.ndarray) -> None:
        """Append the value ``v`` (m, D) at each track's next grid point (tracks distinct);
        one compiled call with ``kernels`` (:func:`compiled`)."""
        idx = np.asarray(idx)
        if idx.size == 0:
            return
        j_all = self.k[idx]
        if np.any(j_all >= self.N):
            raise ValueError("grid is already full for some tracks")
        if self.kernels is not None:
            self.push_decide(self.kernels, np.ascontiguousarray(idx, dtype=np.int64), j_all,
                             np.ascontiguousarray(v, dtype=np.float64), np.zeros(0, dtype=np.int64), _NO_RULE, 0)
            return
        vt = np.tile(np.asarray(v, dtype=np.float64), (1, self.G))  # (m, G*D), g-major like mean_t
        for j in np.unique(j_all):
            sel = j_all == j
            ii = idx[sel]
            r = vt[sel] - self.mean_t[j]
            if j:
                dot = np.einsum("mng,ng->mg", self.w[ii, :j], self.Lrows[j, :j])
                r = r - dot
            wj = r / self.diag_t[j]
            self.w[ii, j] = wj
            self.d2[ii] += wj * wj
            self.k[ii] = j + 1

    def push_points(self, tr: np.ndarray, j: np.ndarray, v: np.ndarray, rank: np.ndarray | None = None) -> None:
        """Append the values ``v[i]`` (F, D) at grid point ``j[i]`` of tracks ``tr[i]``, a
        track's points consecutive and in order from its next one (one compiled call with
        ``kernels``, else one :meth:`push` per rank); ``rank``: each point's position within
        its track's run, when the caller has it (else computed)."""
        tr = np.ascontiguousarray(tr, dtype=np.int64)
        if tr.size == 0:
            return
        if self.kernels is not None:
            if np.any(j != self.k[tr] + (_rank(tr) if rank is None else rank)):
                raise ValueError("grid points must follow each track's last one")
            self.push_decide(self.kernels, tr, np.ascontiguousarray(j, dtype=np.int64), np.ascontiguousarray(v, dtype=np.float64),
                             np.zeros(0, dtype=np.int64), _NO_RULE, 0)
            return
        rank = _rank(tr)
        for r in range(int(rank.max()) + 1):
            sel = rank == r
            if np.any(j[sel] != self.k[tr[sel]]):
                raise ValueError("grid points must follow each track's last one")
            self.push(tr[sel], v[sel])

    def push_decide(self, kern, tr: np.ndarray, j: np.ndarray, v: np.ndarray, idx: np.ndarray, rule: RuleArrays, K: int):
        """The compiled :meth:`push` of the values ``v[i]`` (m, 2) at grid point ``j[i]`` (each
        track's next, in order) of tracks ``tr[i]``, then ``(distance (n, K), distance to the
        thresholds (n, G - K), decision (n,))`` of the tracks ``idx`` (two dimensions only)."""
        n = idx.shape[0]
        dist = np.empty((n, K))
        thr = np.empty((n, self.G - K))
        dec = np.empty(n, dtype=np.int64)
        if kern.push_decide(tr, j, v, idx, self.w, self.d2, self.k, self.mean_t, self.Lrows, self.diag_t,
                            rule.groups, rule.defaults, rule.pairs, rule.nearest_only, dist, thr, dec) < 0:
            raise ValueError("grid is already full for some tracks")
        return dist, thr, dec

    def d2_total(self, idx=None) -> np.ndarray:
        """(m, G): the squared prefix Mahalanobis distances summed over dimensions
        (chi-square with D k degrees of freedom under the model)."""
        d2 = self.d2 if idx is None else self.d2[idx]
        return dim_sum(d2, self.D)

    def distance(self, idx=None) -> np.ndarray:
        """(m, G): sum over dimensions of the prefix Mahalanobis distances."""
        d2 = self.d2 if idx is None else self.d2[idx]
        return dim_sum(np.sqrt(d2), self.D)

    def distance_d2(self, idx) -> tuple[np.ndarray, np.ndarray]:
        """``(distance(idx), d2_total(idx))`` from one gather of the tracks' state."""
        d2 = self.d2[idx]
        return dim_sum(np.sqrt(d2), self.D), dim_sum(d2, self.D)


def dim_sum(a: np.ndarray, D: int) -> np.ndarray:
    """(..., G * D) -> (..., G): the sums over each run of D columns, the bits of
    ``a.reshape(..., G, D).sum(axis=-1)`` (for D = 2 numpy's ``(0 + a0) + a1``, without a
    reduction over an axis of two)."""
    if D == 2:
        return np.add(a[..., 0::2], 0.0) + a[..., 1::2]
    return a.reshape(a.shape[:-1] + (a.shape[-1] // D, D)).sum(axis=-1)


_NO_RULE = RuleArrays(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.bool_), np.zeros((0, 2), dtype=np.int64), True)


def decide(model: TrafficModel, dist: np.ndarray, thr: np.ndarray, rule: str = "exclusion") -> np.ndarray:
    """Decision per row from cluster distances (m, K) and threshold distances (m, T)."""
    if rule not in RULES:
        raise UsageError(f"rule must be one of {', '.join(RULES)}, not {rule!r}")
    dist = np.asarray(dist)
    nearest = np.argmin(dist, axis=1)
    if rule == "nearest" or model.thr_pairs.shape[0] == 0:
        return nearest
    K = model.k
    pairs = model.thr_pairs
    viol = dist[:, pairs[:, 0]] > thr  # (m, T)
    excluded = np.zeros((dist.shape[0], K), dtype=bool)
    for d in np.unique(pairs[:, 0]):
        excluded[:, d] = viol[:, pairs[:, 0] == d].any(axis=1)
    rows = np.arange(dist.shape[0])
    g = model.groups[nearest]
    same_group = model.groups[None, :] == g[:, None]  # (m, K)
    is_default = same_group & model.defaults[None, :]
    has_default = is_default.any(axis=1)
    # the nearest default (co-defaults: one movement in several lanes) not excluded
    dd = np.where(is_default & ~excluded, dist, np.inf)
    best_default = np.argmin(dd, axis=1)
    keep_default = has_default & np.isfinite(dd[rows, best_default])
    # else the nearest member of the group that is not a default
    other = same_group & ~model.defaults[None, :]
    masked = np.where(other, dist, np.inf)
    alt = np.argmin(masked, axis=1)
    alt = np.where(np.isfinite(masked[rows, alt]), alt, nearest)
    return np.where(has_default, np.where(keep_default, best_default, alt), nearest)


@dataclass
class Replay:
    """Per-frame output of a replay: one row per observation (plus one final row per track
    at the horizon, ``final`` True, after extrapolation)."""

    track: np.ndarray  # (R,) index into the replayed Tracks
    t: np.ndarray  # (R,) time since the track's start [s]
    k: np.ndarray  # (R,) grid points filled
    distances: np.ndarray  # (R, K)
    thresholds: np.ndarray  # (R, T)
    decision: np.ndarray  # (R,)
    final: np.ndarray  # (R,) bool

    def final_decisions(self, n_tracks: int) -> np.ndarray:
        out = -np.ones(n_tracks, dtype=np.int64)
        out[self.track[self.final]] = self.decision[self.final]
        return out


def replay_rows(clf, tracks: Tracks, horizon: float | None = None) -> list:
    """Feed every track to an online classifier ``clf`` (``step(idx, t, x, y)`` returning
    distances, thresholds and decisions; ``filled(idx)``), frame by frame, all tracks at once
    (observations after ``horizon`` left out); one tuple of per-frame arrays per step:
    ``(track, t, k, distances, thresholds, decision, final=False)``."""
    n = len(tracks)
    t, x, y, mask = tracks.padded()
    if horizon is not None:
        mask = mask & (t <= horizon + 1e-9)
    rows = []
    for i in range(t.shape[1] if n else 0):
        idx = np.flatnonzero(mask[:, i])
        if idx.size == 0:
            continue
        d, th, dec = clf.step(idx, t[idx, i], x[idx, i], y[idx, i])
        rows.append((idx, t[idx, i], clf.filled(idx), d, th, dec, np.zeros(idx.size, dtype=bool)))
    return rows


def replay(clf, tracks: Tracks, horizon: float | None, t_end: np.ndarray) -> Replay:
    """Replay every track of ``tracks`` through ``clf`` (:func:`replay_rows`), then
    ``clf.finish`` every track; the final row of track i is at time ``t_end[i]``. Rows are
    sorted by track, time, final."""
    return _finished(clf, replay_rows(clf, tracks, horizon), t_end)


def _finished(clf, rows: list, t_end: np.ndarray) -> Replay:
    """The :class:`Replay` of the per-frame ``rows`` of :func:`replay_rows` and the final
    rows (``clf.finish`` of every track, at times ``t_end``)."""
    n = len(t_end)
    idx = np.arange(n)
    d, th, dec = clf.finish(idx)
    rows = [*rows, (idx, np.asarray(t_end), clf.filled(idx), d, th, dec, np.ones(n, dtype=bool))]
    cat = [np.concatenate([r[j] for r in rows]) for j in range(7)]
    order = np.lexsort((cat[6], cat[1], cat[0]))
    return Replay(*[c[order] for c in cat])


class Recorder:
    """The rows of :func:`replay_rows` of an online classifier driven by someone else (the
    predictor of :mod:`tracelab.method.predict` steps its own classifier): each
    ``clf.step`` is recorded as it happens (its time, wall and CPU, in ``seconds`` and
    ``cpu_seconds``), and :meth:`replay` ends the tracks and returns the :class:`Replay`
    that :func:`replay` of the same frames gives. Fed every frame of every track, no
    horizon: the same rows as a replay of its own, one classifier run instead of two."""

    def __init__(self, clf):
        self.clf, self.rows, self._step = clf, [], clf.step
        self.seconds = self.cpu_seconds = 0.0
        clf.step = self._record  # on this instance only

    def _record(self, idx, t, x, y):
        t0, c0 = time.perf_counter(), time.process_time()
        d, th, dec = self._step(idx, t, x, y)
        idx = np.asarray(idx, dtype=np.int64)
        self.rows.append((idx, np.array(t, dtype=np.float64), self.clf.filled(idx), d, th, np.array(dec),
                          np.zeros(idx.size, dtype=bool)))
        self.seconds += time.perf_counter() - t0
        self.cpu_seconds += time.process_time() - c0
        return d, th, dec

    @property
    def frames(self) -> int:
        """Observations recorded so far."""
        return sum(int(r[0].size) for r in self.rows)

    def replay(self, t_end: np.ndarray) -> Replay:
        """Finish every track (final rows at ``t_end``) and return the replay; the
        classifier's own ``step`` again."""
        t0, c0 = time.perf_counter(), time.process_time()
        del self.clf.step
        rp = _finished(self.clf, self.rows, t_end)
        self.rows = []
        self.seconds += time.perf_counter() - t0
        self.cpu_seconds += time.process_time() - c0
        return rp


def error_sample(n: int, max_tracks: int = 300, seed: int = 0) -> np.ndarray:
    """Indices (sorted) of the tracks the online error is measured on: all ``n``, or a seeded
    sample of ``max_tracks``."""
    idx = np.arange(n)
    if n > max_tracks:
        idx = np.sort(np.random.default_rng(seed).choice(n, size=max_tracks, replace=False))
    return idx


def online_error_moment(online: np.ndarray, offline: np.ndarray) -> np.ndarray:
    """Second moment (D, N, N) of ``online - offline`` ((J, D, N) each) over the J tracks."""
    err = online - offline
    return np.einsum("bdn,bdm->dnm", err, err) / err.shape[0]

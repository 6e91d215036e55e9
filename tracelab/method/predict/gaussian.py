r"""Conditional Gaussians over the model grid, incrementally (issue 16).

A cluster's model is a Gaussian over the grid values ``z`` of its dimensions. The points
are ordered *interleaved*: row ``r = j * D + d`` is dimension ``d`` at grid point ``j``, so
the prefix of the first ``k`` grid points is the leading ``k D`` rows. With ``L`` the lower
Cholesky factor of the covariance (``Sigma = L L^T``) and ``w = L_p^{-1} (z_p - mu_p)`` the
forward-substitution vector of the observed prefix:

    E[z_f | z_p]   = mu_f + L_fp w                      (because Sigma_fp = L_fp L_pp^T)
    Cov[z_f | z_p] = Sigma_ff - L_fp L_fp^T = L_ff L_ff^T

so the conditional mean of *every* point, ``cm = mu + L[:, :p] w``, is kept per track and
cluster, and one more observed row ``r`` costs ``w_r = (z_r - cm_r) / L_rr`` and
``cm += L[:, r] w_r`` (a triangular update of length R, no refactorisation; rows < r of
column r are 0, so the observed entries of ``cm`` equal the observations). The
conditional covariances do not depend on the values: ``cond_blocks`` tabulates, for every
prefix length k and future point f, the D x D block ``Cov[z_f | first k points]`` and
``cond_cross`` the covariance of dimension ``d`` at point k (the next one) with every
future point, once per model.

Independent dimensions are the block-diagonal special case (``L[jd, j'd'] = 0`` for d != d');
:func:`joint_covariance` estimates the cross-dimension blocks from the training
trajectories (shrunk towards the independent model).
"""

from __future__ import annotations

import numpy as np

from tracelab.errors import ModelError
from tracelab.method.modelstats import Moments, blocked_moments, merge
from tracelab.method.predict import kernels

__all__ = ["Incremental", "components_from_moments", "cond_blocks", "cond_cross", "interleave", "interleaved_chol", "joint_covariance",
           "regime_components", "regime_labels", "stopped_of"]


def interleave(cov_dims: np.ndarray) -> np.ndarray:
    """Per-dimension covariances (K, D, N, N) -> block-diagonal interleaved (K, N D, N D)."""
    K, D, N, _ = cov_dims.shape
    out = np.zeros((K, N, D, N, D))
    for d in range(D):
        out[:, :, d, :, d] = cov_dims[:, d]
    return out.reshape(K, N * D, N * D)


def interleaved_chol(cov: np.ndarray, what: str = "a cluster") -> np.ndarray:
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ModelError(f"the joint covariance of {what} is not positive definite; use independent dimensions") from None


def cond_blocks(L: np.ndarray, D: int) -> np.ndarray:
    """(K, N + 1, N, D, D): ``Cov[z_f | first k points]`` for k = 0..N (zero for f < k)."""
    K, R, _ = L.shape
    N = R // D
    Lf = L.reshape(K, N, D, R)
    out = np.zeros((K, N + 1, N, D, D))
    for a in range(D):
        for b in range(a, D):
            prod = Lf[:, :, a, :] * Lf[:, :, b, :]  # (K, N, R)
            rc = np.cumsum(prod[:, :, ::-1], axis=-1)[:, :, ::-1]  # sum over i >= column
            v = rc[:, :, ::D]  # (K, N, N): column k D
            v = np.concatenate([v, np.zeros((K, N, 1))], axis=-1)  # k = N: nothing left
            out[:, :, :, a, b] = v.transpose(0, 2, 1)
            out[:, :, :, b, a] = out[:, :, :, a, b]
    f = np.arange(N)
    k = np.arange(N + 1)
    out[:, f[None, :] < k[:, None]] = 0.0
    return out


def cond_cross(L: np.ndarray, D: int, d: int) -> np.ndarray:
    """(K, N, N, D): ``Cov[z_(k, d), z_f | first k points]`` for every next point k."""
    K, R, _ = L.shape
    N = R // D
    out = np.zeros((K, N, N, D))
    Lf = L.reshape(K, N, D, R)
    for k in range(N):
        r = k * D + d
        cols = slice(k * D, r + 1)  # row r of L is zero beyond column r
        out[:, k] = np.einsum("ki,kfei->kfe", L[:, r, cols], Lf[:, :, :, cols])
    return out


def joint_covariance(values: np.ndarray, labels: np.ndarray, cov_dims: np.ndarray, shrink: float = 0.5) -> np.ndarray:
    """Joint (K, N D, N D) interleaved covariance: the model's own per-dimension blocks
    ``cov_dims`` (K, D, N, N, regularised) on the diagonal, the empirical cross-dimension
    blocks of the training ``values`` (B, D, N) with cluster ``labels`` times ``shrink`` off
    it (shrinkage towards the independent model: with ~50-100 members per cluster and
    3 N dimensions the raw estimate is rank deficient). ``shrink`` is halved until the
    result is positive definite."""
    K, D, N, _ = cov_dims.shape
    out = np.empty((K, N * D, N * D))
    for c in range(K):
        v = values[labels == c]
        if v.shape[0] < 2:
            raise ModelError(f"cluster {c} has fewer than 2 training trajectories for a joint covariance")
        r = v - v.mean(axis=0)
        emp = np.einsum("jdn,jem->dnem", r, r) / (v.shape[0] - 1)  # (D, N, D, N)
        s = float(shrink)
        while True:
            C = emp * s
            for d in range(D):
                C[d, :, d, :] = cov_dims[c, d]
            full = C.transpose(1, 0, 3, 2).reshape(N * D, N * D)
            try:
                np.linalg.cholesky(full)
                break
            except np.linalg.LinAlgError:
                s *= 0.5
                if s < 1e-3:
                    full = interleave(cov_dims[c: c + 1])[0]
                    break
        out[c] = full
    return out


def _appended(pool: np.ndarray | None, block: np.ndarray, own: bool = True) -> np.ndarray:
    """``np.concatenate([pool, block])`` as the leading rows of a C-order buffer that ``pool``
    (None: empty) is the leading rows of, reallocated at twice the size when full (or when
    not ``own``: the buffer is another's)."""
    used = 0 if pool is None else pool.shape[0]
    buf = None if pool is None or not own else (pool.base if pool.base is not None and pool.base.flags.c_contiguous else pool)
    need = used + block.shape[0]
    if buf is None or buf.shape[0] < need or buf.shape[1:] != block.shape[1:]:
        grown = np.empty((max(need, 2 * used),) + block.shape[1:], dtype=np.result_type(block, *([] if pool is None else [pool])))
        if used:
            grown[:used] = pool
        buf = grown
    buf[used:need] = block
    return buf[:need]


class Incremental:
    """Conditional means ``cm`` (cap, K, D, N) of every grid point given each track's
    observed points, for K Gaussians with interleaved factors ``L`` (K, R, R), and the
    log-likelihood ``ll`` (cap, K) of the observed values of the dimensions ``like_dims``.

    A track observes the grid points from its *window* start ``j0`` on (0 for tracks that
    enter at the start of the grid): window ``j0`` uses the factor of the trailing block
    ``Sigma[j0:, j0:]``, made once when the first track needs it. All windows' columns,
    diagonals and conditional tables live in flat pools indexed per window, so that one
    update or one lookup serves every track of a batch at once.

    ``block`` True: the factors are block diagonal (independent dimensions) and each grid
    point updates its D dimensions at once (D times cheaper)."""

    def __init__(self, mean: np.ndarray, L: np.ndarray, like_dims, capacity: int, block: bool, cross_dim: int | None = None):
        self.K, self.D, self.N = mean.shape
        self.mu = np.ascontiguousarray(mean)  # (K, D, N)
        self.L = L
        self.block = block
        self.cross_dim = cross_dim
        self.like = np.zeros(self.D, dtype=bool)
        self.like[list(like_dims)] = True
        self.j0s: list[int] = []
        self.wid: dict[int, int] = {}
        self.col, self.diag, self.T, self.C = [], [], [], []
        self.base = np.zeros((0, 4), dtype=np.int64)  # per window: column, T, C, diagonal offsets
        self.cap = 0
        self.cm = np.zeros((0, self.K, self.D, self.N))
        self.ll = np.zeros((0, self.K))
        self.k = np.zeros(0, dtype=np.int64)  # next grid point (absolute)
        self.w = np.zeros(0, dtype=np.int64)  # window id, -1: none yet
        self.borrowed = False  # the pools are another's (adopt_windows) until the next window
        self.ensure(capacity)

    def ensure(self, cap: int) -> None:
        if cap <= self.cap:
            return
        new = max(cap, 2 * self.cap)
        o = self.cap
        cm = np.empty((new, self.K, self.D, self.N))
        cm[:o] = self.cm
        cm[o:] = self.mu
        self.cm = cm
        self.ll = np.concatenate([self.ll, np.zeros((new - o, self.K))])
        self.k = np.concatenate([self.k, np.zeros(new - o, dtype=np.int64)])
        self.w = np.concatenate([self.w, np.full(new - o, -1, dtype=np.int64)])
        self.cap = new

    def reset(self, idx) -> None:
        self.cm[idx] = self.mu
        self.ll[idx] = 0.0
        self.k[idx] = 0
        self.w[idx] = -1

    # -- windows -------------------------------------------------------------------
    def window(self, j0: int) -> int:
        if j0 in self.wid:
            return self.wid[j0]
        K, D, N = self.K, self.D, self.N
        R0 = j0 * D
        L = self.L
        if j0:
            S = L[:, R0:, :] @ L[:, R0:, :].transpose(0, 2, 1)
            Lw = np.linalg.cholesky(0.5 * (S + S.transpose(0, 2, 1)))
        else:
            Lw = L
        Nw = N - j0
        Rw = Nw * D
        Lr = Lw.reshape(K, Nw, D, Nw, D)
        if self.block:  # column j of dimension d, its own rows: (Nw, K, D, N) placed at j0..
            col = np.zeros((Nw, K, D, N))
            col[..., j0:] = np.einsum("kfdjd->jkdf", Lr)
        else:  # column r = j D + d, all rows: (Rw, K, D, N)
            col = np.zeros((Rw, K, D, N))
            col[..., j0:] = Lw.reshape(K, Nw, D, Rw).transpose(3, 0, 2, 1)
        diag = np.einsum("krr->rk", Lw).reshape(Nw, D, K).transpose(0, 2, 1)  # (Nw, K, D)
        T = cond_blocks(Lw, D).reshape(-1, D, D)
        C = cond_cross(Lw, D, self.cross_dim).reshape(-1, D) if self.cross_dim is not None else np.zeros((0, D))
        prev = (self.base[-1] + [self.col[-1].shape[0], self.T[-1].shape[0], self.C[-1].shape[0], self.diag[-1].shape[0]]
                if self.j0s else np.zeros(4, dtype=np.int64))
        self.base = np.vstack([self.base, prev[None]])
        self.col.append(col)
        self.diag.append(diag)
        self.T.append(T)
        self.C.append(C)
        # each pool the leading rows of a C-order buffer (what the compiled kernels take), grown
        # by doubling: a new window is copied in once, not every pool again
        own, self.borrowed = not self.borrowed, False
        self.pool_col, self.pool_diag, self.pool_T, self.pool_C = (
            _appended(getattr(self, name, None), a[-1], own) for name, a in
            (("pool_col", self.col), ("pool_diag", self.diag), ("pool_T", self.T), ("pool_C", self.C)))
        self.j0s.append(j0)
        self.j0_of = np.asarray(self.j0s, dtype=np.int64)
        self.wid[j0] = len(self.j0s) - 1
        return self.wid[j0]

    def adopt_windows(self, donor: "Incremental") -> bool:
        """Take the windows ``donor`` made instead of making them again, when it is an
        Incremental of the same Gaussians (factors and means the same to the bit, the same
        layout; else nothing changes: False), before any track starts (ValueError after).
        Its pools are shared, read only: the next window this one makes copies them first."""
        if self.k.any() or (self.w >= 0).any():
            raise ValueError("windows are adopted before any track starts")
        bits = lambda a: np.ascontiguousarray(a).view(np.uint8)  # noqa: E731
        if not (donor.L.shape == self.L.shape and donor.mu.shape == self.mu.shape and donor.block == self.block
                and donor.cross_dim == self.cross_dim and np.array_equal(bits(donor.L), bits(self.L))
                and np.array_equal(bits(donor.mu), bits(self.mu))):
            return False
        self.j0s, self.wid = list(donor.j0s), dict(donor.wid)
        self.col, self.diag, self.T, self.C = list(donor.col), list(donor.diag), list(donor.T), list(donor.C)
        self.base, self.j0_of = donor.base.copy(), donor.j0_of.copy()
        self.pool_col, self.pool_diag, self.pool_T, self.pool_C = donor.pool_col, donor.pool_diag, donor.pool_T, donor.pool_C
        self.borrowed = True
        return True

    def start(self, idx, j0) -> None:
        """Tracks ``idx`` start observing at grid point ``j0`` (m,)."""
        for q, j in zip(np.asarray(idx).tolist(), np.asarray(j0).tolist()):
            self.w[q] = self.window(int(j))
            self.k[q] = int(j)

    def nw(self, w):
        return self.N - self.j0_of[w]

    def tables(self, w, c, k, f) -> np.ndarray:
        """``Cov[z_f | observed up to (absolute) k]`` (..., D, D) for windows ``w``,
        clusters ``c``, absolute grid points ``f`` (broadcast)."""
        j0 = self.j0_of[w]
        nw = self.N - j0
        fr = np.clip(f - j0, 0, nw - 1)
        return self.pool_T[self.base[w, 1] + ((c * (nw + 1) + (k - j0)) * nw + fr)]

    def cross(self, w, c, k, f) -> np.ndarray:
        """``Cov[z_(k, cross_dim), z_f | observed up to k]`` (..., D)."""
        j0 = self.j0_of[w]
        nw = self.N - j0
        fr = np.clip(f - j0, 0, nw - 1)
        kr = np.clip(k - j0, 0, nw - 1)
        return self.pool_C[self.base[w, 2] + ((c * nw + kr) * nw + fr)]

    # -- observing -----------------------------------------------------------------
    def push(self, idx: np.ndarray, z: np.ndarray, known: np.ndarray | None = None) -> None:
        """Observe the next grid point of the (distinct, started) tracks ``idx``: values
        ``z`` (m, K, D) (per Gaussian: a dimension may be measured relative to each
        cluster's own reference), ``known`` (m, D) False where a value is unknown (taken at
        its conditional mean: ``w = 0``, no likelihood)."""
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size == 0:
            return
        j = self.k[idx]
        w = self.w[idx]
        jr = j - self.j0_of[w]
        m = idx.size
        kn = np.ones((m, self.D), dtype=bool) if known is None else np.asarray(known, dtype=bool)
        if self.block and kernels.push_block is not None:
            kernels.push_block(self.cm, self.ll, idx, j, w, np.ascontiguousarray(z, dtype=np.float64), np.ascontiguousarray(kn),
                               self.like, self.pool_col, self.pool_diag, self.base, self.j0_of)
            self.k[idx] = j + 1
            return
        cm = self.cm[idx]  # (m, K, D, N)
        rows = np.arange(m)
        like = self.like[None, None, :] & kn[:, None, :]
        if self.block:
            ci = self.base[w, 0] + jr
            dg = self.pool_diag[self.base[w, 3] + jr]  # (m, K, D)
            wv = (z - cm[rows, :, :, j]) / dg
            wv = np.where(kn[:, None, :], wv, 0.0)
            cm += self.pool_col[ci] * wv[..., None]
            self.ll[idx] += np.sum(np.where(like, -0.5 * wv * wv - np.log(dg), 0.0), axis=-1)
        else:
            for d in range(self.D):
                ci = self.base[w, 0] + jr * self.D + d
                dg = self.pool_diag[self.base[w, 3] + jr][:, :, d]  # (m, K)
                wv = (z[:, :, d] - cm[rows, :, d, j]) / dg
                wv = np.where(kn[:, d, None], wv, 0.0)
                cm += self.pool_col[ci] * wv[..., None, None]
                if self.like[d]:
                    self.ll[idx] += np.where(kn[:, d, None], -0.5 * wv * wv - np.log(dg), 0.0)
        self.cm[idx] = cm
        self.k[idx] = j + 1


def _psd(a: np.ndarray) -> np.ndarray:
    """(..., N, N) symmetric -> its nearest positive semi-definite (eigenvalues clipped at 0)."""
    lam, V = np.linalg.eigh(0.5 * (a + np.swapaxes(a, -1, -2)))
    return (V * np.maximum(lam, 0.0)[..., None, :]) @ np.swapaxes(V, -1, -2)  # V diag(lam+) V^T (BLAS)


def stopped_of(values: np.ndarray, ti: int, wait_s: float = 1.0) -> np.ndarray:
    """(B,) whether each training trajectory ``values`` (B, D, N) *stopped* on the way: one
    grid interval of its time dimension ``ti`` took more than ``wait_s`` seconds longer
    than its median interval."""
    dt = np.diff(values[:, ti], axis=1)
    return np.max(dt - np.median(dt, axis=1, keepdims=True), axis=1) > wait_s


def regime_labels(values: np.ndarray, labels: np.ndarray, ti: int, wait_s: float = 1.0) -> np.ndarray:
    """The regime group of each trajectory: ``2 c + stopped`` for cluster ``c`` (the labels
    whose :func:`tracelab.method.modelstats.moments` over ``2 K`` groups
    :func:`components_from_moments` takes)."""
    return 2 * np.asarray(labels, dtype=np.int64) + stopped_of(values, ti, wait_s).astype(np.int64)


def regime_components(mean, cov, values, labels, ti: int, min_members: int = 8, wait_s: float = 1.0):
    """Split every cluster into the tracks that stopped on the way and the ones that did
    not (*regimes*): a cluster's t(u) mixes both (waits of 1-10 s at the stop line), and
    its Gaussian conditional would add the mean wait to a vehicle driving through
    (:func:`stopped_of` says which stopped). The regimes' statistics are the moments of the
    ``2 K`` groups of :func:`regime_labels`, computed block by block of the training order
    and merged in order (:func:`tracelab.method.modelstats.blocked_moments`), as the model's
    are: a distributed run reduces the same blocks on its workers and gets the same values
    without any task holding a cluster's trajectories (issue 12). Returns
    :func:`components_from_moments`."""
    K = mean.shape[0]
    rm = blocked_moments(values, regime_labels(values, labels, ti, wait_s), 2 * K, blas=True)
    return components_from_moments(mean, cov, rm, min_members)


def components_from_moments(mean, cov, rm: Moments, min_members: int = 8):
    """The regime components of the clusters of ``mean`` (K, D, N), ``cov`` (K, D, N, N) from
    the moments ``rm`` of their ``2 K`` regime groups (:func:`regime_labels`). Each regime
    with at least ``min_members`` tracks gets its own mean and covariance: the regime's
    empirical covariance plus the cluster's regularisation (the model's ``cov`` minus the
    cluster's empirical covariance: jitter and observation term); otherwise the cluster
    stays whole. Returns ``(mean (C, D, N), cov (C, D, N, N), cluster (C,), counts (C,),
    stops (C,) bool)``."""
    K = mean.shape[0]
    if rm.k != 2 * K:
        raise ModelError(f"regime moments of {rm.k} groups for {K} clusters (need {2 * K})")
    out_m, out_c, out_k, out_n, out_s = [], [], [], [], []
    for c in range(K):
        go, st = (Moments(rm.count[j:j + 1], rm.mean[j:j + 1], rm.scatter[j:j + 1]) for j in (2 * c, 2 * c + 1))
        n_st, n_go = int(st.count[0]), int(go.count[0])
        if min(n_st, n_go) < min_members:
            out_m.append(mean[c])
            out_c.append(cov[c])
            out_k.append(c)
            out_n.append(n_st + n_go)
            out_s.append(False)
            continue
        whole = merge(st, go)  # the regularisation, needed only when the cluster is split
        reg = _psd(cov[c] - whole.scatter[0] / max(int(whole.count[0]) - 1, 1))  # the model's cov may be shrunk: its difference is not always PSD
        for part, flag in ((st, True), (go, False)):
            n = int(part.count[0])
            out_m.append(part.mean[0])
            out_c.append(part.scatter[0] / max(n - 1, 1) + reg)
            out_k.append(c)
            out_n.append(n)
            out_s.append(flag)
    return np.stack(out_m), np.stack(out_c), np.asarray(out_k, dtype=np.int64), np.asarray(out_n, dtype=np.float64), np.asarray(out_s)

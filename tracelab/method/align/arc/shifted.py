"""Prefix distances of a track first seen inside the gate, aligned to each movement on its own
(docs/method.md §26).

A track first seen inside the gate (or passing by it) has no entry: its start arc differs per
movement. A vehicle first seen at the centre of the junction is 10 m along a straight movement
from the gate but 7 m along a right turn and 15 m along a U-turn into the same exit. Aligning
it once, at the start arc of the best-matching mean path, compares it with every other
movement several metres ahead of or behind where it is on that movement's path, so the
other movements get distances that measure the offset, not the shape, and the best match
wins whatever the remaining path says.

:class:`ShiftedDistances` compares the track with each candidate movement k from that
movement's own start arc ``u0[k]`` (the projection of its first point on k's mean path,
:func:`.path.align_path`): grid point j of k against the track's position at its own arc
``grid[j] - u0[k]``, over the grid points the track has covered. Every candidate is compared
over the same number of grid points (the fewest any candidate has: a movement on which the
track started nearer the grid's end has fewer), so the distances are comparable. The squared
Mahalanobis distance over the window j0..j0+n-1 uses the window's block of the covariance
(online error included): the window's block is the leading block of the trailing block from
j0, so its Cholesky factor is the leading block of the trailing block's, and so is the inverse
of that factor: each (Gaussian, j0) is factorised and inverted once, when first needed, and a
distance over n points is then a triangular product (n^2, not a solve's n^3) with the log
determinant a running sum of the factor's log diagonal.
Threshold distributions are compared at the alignment of their default movement (they are
reported; the decision does not use them). Computed from the track's path buffer whenever the
classifier re-matches it (every grid spacing), so nothing is kept per (track, movement).

The decision for such a track is the candidate of the highest Gaussian likelihood over the
window, ``d2 + log det`` smallest, not the exclusion rule: the rule keeps an approach's
straight movement until the prefix from the entry excludes it, and an inside start has
neither an entry nor an approach. The distance alone (without the determinant) favours the
widest movement: a U-turn, whose radius varies from vehicle to vehicle, took straight
vehicles first seen at the centre of the junction. The candidates are the movements whose
mean path the track's path matches within ``CANDIDATE_SPACINGS`` (2) grid spacings RMS of the
best match (:mod:`.online`).
"""

from __future__ import annotations

import numpy as np

from tracelab.method.align.arc.path import Path

__all__ = ["ShiftedDistances", "windows"]


def windows(grid: np.ndarray, u0: np.ndarray, s_end: float) -> tuple[np.ndarray, np.ndarray]:
    """First grid index (K,) and number of grid points (K,) of each movement's window: the
    grid points u with u0[k] <= u <= u0[k] + s_end (0 points where u0 is not finite)."""
    fin = np.isfinite(u0)
    uu = np.where(fin, u0, 0.0)
    j0 = np.searchsorted(grid, uu - 1e-9, side="left")
    j1 = np.searchsorted(grid, uu + s_end + 1e-9, side="right")
    return j0, np.where(fin, np.maximum(j1 - j0, 0), 0)


class ShiftedDistances:
    """Distances of one inside start's path to each movement from its own start arc.

    ``mean`` (K, D, N), ``cov`` (K, D, N, N): the classifying dimensions of the clusters
    (online error included); ``thr_mean`` (T, D, N), ``thr_cov`` (T, D, N, N) and ``pairs``
    (T, 2) the threshold distributions (T may be 0); ``grid`` (N,)."""

    def __init__(self, mean, cov, thr_mean, thr_cov, pairs, grid):
        self.mean, self.cov = np.asarray(mean, dtype=np.float64), np.asarray(cov, dtype=np.float64)
        self.T = 0 if thr_cov is None else int(np.asarray(pairs).reshape(-1, 2).shape[0])
        self.thr_mean = None if self.T == 0 else np.asarray(thr_mean, dtype=np.float64)
        self.thr_cov = None if self.T == 0 else np.asarray(thr_cov, dtype=np.float64)
        self.pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        self.grid = np.asarray(grid, dtype=np.float64)
        self.factors: dict[tuple, tuple] = {}  # (which, Gaussian, start index) -> :meth:`_factor`

    def _factor(self, which: str, r: int, a: int):
        """Inverse Cholesky factor (D, N-a, N-a) of the trailing block from grid index ``a``
        of Gaussian ``r`` of ``which`` ("clusters" or "thresholds") and the running sums
        (D, N-a+1) of its log diagonal (the log determinant of the leading n x n block is twice
        the n-th), computed once."""
        key = (which, r, a)
        f = self.factors.get(key)
        if f is None:
            cov = self.cov if which == "clusters" else self.thr_cov
            L = np.linalg.cholesky(cov[r, :, a:, a:])
            eye = np.broadcast_to(np.eye(L.shape[-1]), L.shape)
            inv = np.linalg.solve(L, eye)  # lower triangular, as L
            logs = np.zeros((L.shape[0], L.shape[-1] + 1))
            logs[:, 1:] = np.cumsum(np.log(np.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
            f = self.factors[key] = (inv, logs)
        return f

    def _d2(self, which, mean, rows, j0, pos, n, logdet: bool = False):
        """Squared distances (R, D) of the track's positions ``pos`` (R, D, n) to the
        Gaussians ``rows`` (R,) of ``which`` over n grid points from ``j0`` (R,) (and the log
        determinants (R, D) of the blocks with ``logdet``)."""
        jj = j0[:, None] + np.arange(n)[None, :]  # (R, n)
        res = pos - mean[rows[:, None], :, jj].transpose(0, 2, 1)  # (R, D, n)
        fs = [self._factor(which, r, a) for r, a in zip(rows.tolist(), j0.tolist())]
        inv = np.stack([f[0][:, :n, :n] for f in fs])  # (R, D, n, n)
        z = np.matmul(inv, res[..., None])[..., 0]
        d2 = np.einsum("rdn,rdn->rd", z, z)
        return (d2, 2.0 * np.stack([f[1][:, n] for f in fs])) if logdet else d2

    def __call__(self, s: np.ndarray, pts: np.ndarray, u0: np.ndarray, cand: np.ndarray):
        """``s`` (M,), ``pts`` (M, 2): the track's path so far (own arc from its first point);
        ``u0`` (K,): its start arc on each movement; ``cand`` (K,) bool: the candidates.
        Returns ``(distance (K,), thresholds (T,), d2 (K,), n, score (K,))`` — the sum over
        dimensions of the distances (inf for non-candidates), the threshold distances (inf
        where the default is no candidate), the squared distances summed over dimensions, the
        number of grid points compared and the decision score, minus twice the Gaussian log
        likelihood up to a constant (``d2 + log det``, inf for non-candidates) — or None when
        no candidate has a grid point."""
        j0, cnt = windows(self.grid, u0, float(s[-1]))
        cand = np.asarray(cand, dtype=bool) & (cnt > 0)
        if not cand.any():
            return None
        n = int(cnt[cand].min())
        K = self.mean.shape[0]
        dist, d2 = np.full(K, np.inf), np.full(K, np.inf)
        rows = np.flatnonzero(cand)
        # the track read at its own arc grid - u0 on each candidate's window (R, D, n)
        u = self.grid[j0[rows][:, None] + np.arange(n)[None, :]] - u0[rows][:, None]
        pos = Path(s, pts, s, s).at(u.ravel())[0].reshape(rows.size, n, 2).transpose(0, 2, 1)
        q, ld = self._d2("clusters", self.mean, rows, j0[rows], pos, n, logdet=True)
        dist[rows] = np.sqrt(q).sum(axis=1)
        d2[rows] = q.sum(axis=1)
        score = np.full(K, np.inf)
        score[rows] = d2[rows] + ld.sum(axis=1)
        thr = np.full(self.T, np.inf)
        if self.T:
            t = np.flatnonzero(cand[self.pairs[:, 0]])
            if t.size:
                d = self.pairs[t, 0]
                at = np.searchsorted(rows, d)  # the default's row: the track read at its alignment
                thr[t] = np.sqrt(self._d2("thresholds", self.thr_mean, t, j0[d], pos[at], n)).sum(axis=1)
        return dist, thr, d2, n, score

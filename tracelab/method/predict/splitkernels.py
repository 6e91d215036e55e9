"""The sub-mode split (:func:`tracelab.method.predict.submodes.split_modes`, its numpy
reference) as one compiled loop over the tracks, in numba's subset of Python; nothing here
imports numba. Compiled and exported by :mod:`.kernels` (in the same ahead-of-time
extension, :data:`SIGNATURES` merged into its); after editing this file clear
``__pycache__`` (numba's on-disk cache of the kernel does not see it; the extension's digest
does, :func:`tracelab.method.predict.kernels.source_bytes`).

Per track: the modes ordered by weight (stable), the plan of :func:`submodes.split_plan`
(3 components while two slots are free, then 5; the most probable mode left whole when its
central part would fall below another mode's heaviest part), the split vectors of
:func:`submodes._axis` (once per mode and horizon), the sub-modes in slot order, and the slots
ordered by weight again, written over the input (a track left as it was is not touched).
"""

from __future__ import annotations

import numpy as np

from tracelab.data.status import BEYOND, STANDING

__all__ = ["HELPERS", "SIGNATURES", "SOURCES"]


def _order_desc(w, n, out):
    """``out[:n]``: the indices of ``w[:n]`` by decreasing value, ties in index order (a
    stable sort of ``-w``)."""
    for i in range(n):
        out[i] = i
    for i in range(1, n):
        j = i
        while j > 0 and w[out[j]] > w[out[j - 1]]:
            out[j], out[j - 1] = out[j - 1], out[j]
            j -= 1


def _plan(ws, split_ok, M, kmax, min_weight, A, first, size):
    """:func:`submodes.split_plan`'s ``plan(first)`` for one track (modes heaviest first)."""
    n = 0
    for i in range(M):
        size[i] = 1 if ws[i] > 0 else 0
        n += size[i]
    free = M - n
    for k in (3, 5):
        if k > kmax:
            continue
        amin = A[k, 0]
        for p in range(1, k):
            amin = min(amin, A[k, p])
        for i in range(first, M):
            if size[i] == k - 2 and split_ok[i] and free >= 2 and amin * ws[i] >= min_weight:
                size[i] = k
                free -= 2


def _axis_one(mu, C, q, i, h, H, sx, sy, vx, vy, out):
    """``out`` (2,): the split vector of mode ``i`` at horizon ``h`` of track ``q``
    (:func:`submodes._axis`)."""
    mx, my = mu[q, i, h, 0], mu[q, i, h, 1]
    if h > 0 and np.isfinite(mu[q, i, h - 1, 0]) and np.isfinite(mu[q, i, h - 1, 1]):
        px, py = mu[q, i, h - 1, 0], mu[q, i, h - 1, 1]
    else:
        px, py = sx, sy
    if h + 1 < H and np.isfinite(mu[q, i, h + 1, 0]) and np.isfinite(mu[q, i, h + 1, 1]):
        nx, ny = mu[q, i, h + 1, 0], mu[q, i, h + 1, 1]
    else:
        nx, ny = mx, my
    a, b, c = C[q, i, h, 0, 0], C[q, i, h, 0, 1], C[q, i, h, 1, 1]
    dx, dy = nx - px, ny - py
    nn = np.hypot(dx, dy)
    tr = a + c
    tr = 0.0 if not np.isfinite(tr) else tr
    tr = np.sqrt(max(tr, 0.0))
    if not nn > 1e-6 * max(tr, 1e-12):
        dx, dy = vx, vy
        nn = np.hypot(dx, dy)
        if not nn > 0:
            ang = 0.5 * np.arctan2(2.0 * b, a - c)
            dx, dy = np.cos(ang), np.sin(ang)
            nn = 1.0
    ux, uy = dx / nn, dy / nn
    cx, cy = C[q, i, h, 0, 0] * ux + C[q, i, h, 0, 1] * uy, C[q, i, h, 1, 0] * ux + C[q, i, h, 1, 1] * uy
    r = np.sqrt(max(ux * cx + uy * cy, 1e-300))
    out[0], out[1] = cx / r, cy / r


def _split_modes(w, mu, C, mv, st, start, vel, kmax, min_weight, A, Mq, Q, shrink, spread, oq):
    """:func:`submodes.split_modes` of every track, in place: ``w`` (m, M), ``mu`` (m, M, H, 2),
    ``C`` (m, M, H, 2, 2), ``mv`` (m, M), ``st`` (m, M, H) become the split modes (``M`` the
    output's modes too), ``oq`` (m, M) their slices; ``A``, ``Mq``, ``Q`` (6, 5) and ``shrink``
    (6,): :func:`submodes._table`; ``spread`` (H,) the split vectors' factor. A track whose
    modes are in order of weight and left whole is not touched."""
    m, M, H = mu.shape[0], mu.shape[1], mu.shape[2]
    order = np.empty(M, dtype=np.int64)
    ws = np.empty(M)
    ok = np.empty(M, dtype=np.bool_)
    size = np.empty(M, dtype=np.int64)
    size1 = np.empty(M, dtype=np.int64)
    src = np.empty(M, dtype=np.int64)
    pos = np.empty(M, dtype=np.int64)
    sw = np.empty(M)
    o2 = np.empty(M, dtype=np.int64)
    bv = np.empty(2)
    b = np.empty((M, H, 2))  # the split vectors of the row's modes (heaviest first)
    mu0, C0 = np.empty((M, H, 2)), np.empty((M, H, 2, 2))  # the row as it was (heaviest first)
    mv0, st0 = np.empty(M, dtype=np.int64), np.empty((M, H), dtype=np.int8)
    for q in range(m):
        _order_desc(w[q], M, order)
        same = True
        for i in range(M):
            j = order[i]
            same = same and j == i
            ws[i] = w[q, j]
            fin = False
            stand = False
            for h in range(H):
                if np.isfinite(mu[q, j, h, 0]):
                    fin = True
                if st[q, j, h] == STANDING:
                    stand = True
            ok[i] = ws[i] > 0 and fin and not stand
        _plan(ws, ok, M, kmax, min_weight, A, 0, size)
        if M > 1:
            other = 0.0
            for i in range(1, M):
                other = max(other, A[size[i], 0] * ws[i])
            if A[size[0], 0] * ws[0] < other:
                _plan(ws, ok, M, kmax, min_weight, A, 1, size1)
                for i in range(M):
                    size[i] = size1[i]
        whole = True
        for i in range(M):
            whole = whole and size[i] <= 1
        for i in range(M):
            oq[q, i] = 0
        if whole and same:
            continue
        for i in range(M):  # the row, heaviest first, and its split vectors
            j = order[i]
            mv0[i] = mv[q, j]
            for h in range(H):
                st0[i, h] = st[q, j, h]
                mu0[i, h, 0], mu0[i, h, 1] = mu[q, j, h, 0], mu[q, j, h, 1]
                for e in range(2):
                    for f in range(2):
                        C0[i, h, e, f] = C[q, j, h, e, f]
                if size[i] > 1:
                    if not (np.isfinite(mu[q, j, h, 0]) and np.isfinite(mu[q, j, h, 1])):
                        b[i, h, 0], b[i, h, 1] = np.nan, np.nan
                    else:
                        _axis_one(mu, C, q, j, h, H, start[q, 0], start[q, 1], vel[q, 0], vel[q, 1], bv)
                        b[i, h, 0], b[i, h, 1] = bv[0] * spread[h], bv[1] * spread[h]
        # the slots: mode i's components at positions 0 .. size[i] - 1 of its slot order
        s = 0
        for i in range(M):
            for p in range(size[i]):
                src[s], pos[s] = i, p
                s += 1
        used = s
        for s in range(M):
            sw[s] = ws[src[s]] * A[size[src[s]], pos[s]] if s < used else 0.0
        _order_desc(sw, M, o2)
        for s2 in range(M):
            s = o2[s2]
            if s >= used:
                w[q, s2] = 0.0
                mv[q, s2] = -1
                for h in range(H):
                    st[q, s2, h] = BEYOND
                    mu[q, s2, h, 0] = np.nan
                    mu[q, s2, h, 1] = np.nan
                    for e in range(2):
                        for f in range(2):
                            C[q, s2, h, e, f] = np.nan
                continue
            i = src[s]
            k = size[i]
            mq, sh = Mq[k, pos[s]], shrink[k]
            w[q, s2] = sw[s]
            mv[q, s2] = mv0[i]
            oq[q, s2] = Q[k, pos[s]]
            for h in range(H):
                st[q, s2, h] = st0[i, h]
                if k == 1:
                    mu[q, s2, h, 0], mu[q, s2, h, 1] = mu0[i, h, 0], mu0[i, h, 1]
                    for e in range(2):
                        for f in range(2):
                            C[q, s2, h, e, f] = C0[i, h, e, f]
                    continue
                mu[q, s2, h, 0] = mu0[i, h, 0] + mq * b[i, h, 0]
                mu[q, s2, h, 1] = mu0[i, h, 1] + mq * b[i, h, 1]
                for e in range(2):
                    for f in range(2):
                        C[q, s2, h, e, f] = C0[i, h, e, f] - sh * (b[i, h, e] * b[i, h, f])


_F1, _F2, _F4, _F5 = "f8[::1]", "f8[:, ::1]", "f8[:, :, :, ::1]", "f8[:, :, :, :, ::1]"
#: pycc signatures of the kernels here (merged into :data:`tracelab.method.predict.kernels.SIGNATURES`)
SIGNATURES = {
    "split_modes": ("void", (_F2, _F4, _F5, "i8[:, ::1]", "i1[:, :, ::1]", _F2, _F2, "i8", "f8", _F2, _F2, "i1[:, ::1]", _F1, _F1,
                             "i1[:, ::1]")),
}
SOURCES = {"split_modes": _split_modes}  #: name -> the Python function compiled as that kernel
HELPERS = ("_order_desc", "_plan", "_axis_one")  #: compiled functions the kernel calls

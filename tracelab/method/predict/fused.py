"""The predictor's steps in single compiled calls (:mod:`tracelab.method.predict.kernels`):
what :class:`tracelab.method.predict.predictor.Predictor` runs when the kernels are there
(the numpy code of the class stays the reference the tests hold these to). The fused
modes are :func:`tracelab.method.predict.modes.predict_modes`'s compiled branch."""

from __future__ import annotations

import numpy as np

from tracelab.method.predict import kernels

__all__ = ["consume_compiled", "posterior_compiled"]


def consume_compiled(P, idx, t, t_prev, sa, sb, k_new, j0) -> bool:
    """The loop of ``Predictor._consume`` over ``Predictor._push`` in one compiled call
    (``kernels.consume``): independent dimensions, with the compiled ``push_block`` it
    stands in for; along time, no time dimension. False (nothing done) otherwise."""
    clf, inc, f8 = P.clf, P.inc, np.float64
    if not (inc.block and kernels.consume is not None and kernels.push_block is not None and (P.arc or P.ti is None)):
        return False
    if P.arc:
        vals, mean_t, pw, Lrows = clf.values, np.zeros((1, 2)), np.zeros((1, 1, 2)), np.zeros((1, 1, 2))
        sa, sb = np.ascontiguousarray(sa, dtype=f8), np.ascontiguousarray(sb, dtype=f8)
    else:
        pf = clf.prefix
        vals, mean_t, pw, Lrows = np.zeros((1, 2, 1)), pf.mean_t, pf.w, pf.Lrows
        sa = sb = np.zeros(idx.size)
    kernels.consume(idx, t, np.ascontiguousarray(t_prev, dtype=f8), sa, sb, np.ascontiguousarray(k_new, dtype=np.int64),
                    np.ascontiguousarray(j0, dtype=np.int64), vals, mean_t, pw, Lrows, P.arc, P.grid, P.xy_idx,
                    -1 if P.ti is None else P.ti, P.t_prefix, inc.k, inc.w, P.t_ref, P.off, inc.cm, inc.ll,
                    inc.like, inc.pool_col, inc.pool_diag, inc.base, inc.j0_of)
    return True


def posterior_compiled(P, idx, t) -> np.ndarray:
    """:meth:`posterior` along arc in one compiled call (``kernels.posterior``)."""
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    have = P.win[idx] >= 0
    allowed = np.ones((idx.size, P.C), dtype=bool)
    if P.clf.eligible:  # inside starts: only the movements their path matches (the classifier's
        # ``allowed``: those of ``eligible``, every movement for the others)
        rows = np.flatnonzero(have)
        if rows.size:
            allowed[rows] = P.clf.allowed[idx[rows]][:, P.comp_cluster]
    pace = P.like_pace and t is not None
    if pace:
        _, _, vel, _ = P.kalman_state(idx)
        v = np.maximum(np.hypot(vel[:, 0], vel[:, 1]), 0.2 * P.speed)
        u_now = P.clf.s[idx] - P.clf.s_gate[idx]
        t = np.ascontiguousarray(t, dtype=np.float64)
    else:
        v = u_now = t = np.zeros(idx.size)
    inc = P.inc
    out = np.empty((idx.size, P.C))
    kernels.posterior(inc.ll, P.log_prior, P.temperature, idx, have, allowed, pace, inc.cm, inc.pool_T, inc.base,
                      inc.j0_of, P.grid, P.ti, inc.k, inc.w, t, P.t_ref, P.off, u_now, v, P.pace_sd, out)
    return out

"""The path predictor's step in one compiled call (``kernels.path_step``, source
:mod:`tracelab.method.predict.pathkernels`): what
:func:`tracelab.method.predict.pathmodes.predict_path_modes` runs when the kernels are there
and the options are the defaults the kernel covers (the numpy code stays the reference the
tests hold it to, and runs every other option)."""

from __future__ import annotations

import numpy as np

from tracelab.method.align.arc.path import MOVING_CHI2
from tracelab.method.predict import horizon as hz
from tracelab.method.predict import kernels
from tracelab.method.predict.modes import Prediction

__all__ = ["path_compiled", "predict_path_compiled"]


def path_compiled(P) -> bool:
    """Whether predictor ``P``'s path step is the compiled one: the kernel is there and the
    options are the ones it covers (movement evidence from the path state alone, no motion
    matching, no top-label map, no split standing modes)."""
    T = P.path
    return bool(T is not None and kernels.path_step is not None and P.path_weights == "path" and T.motion is None
                and T.recal is None and not T.split_standing)


def predict_path_compiled(P, idx: np.ndarray, t: np.ndarray, decision=None) -> Prediction:
    """:func:`tracelab.method.predict.pathmodes.predict_path_modes` in one kernel call, the
    detection noise and the covariance scale included (``Predictor.predict`` adds none)."""
    T, kf = P.path, P.clf.kf
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    m, M, H, K = idx.size, P.M, P.tau.size, T.K
    post, standing = np.empty((m, K)), np.empty(m, dtype=bool)
    movement, wts = np.empty((m, M), dtype=np.int64), np.empty((m, M))
    mean, cov, status = np.empty((m, M, H, 2)), np.empty((m, M, H, 2, 2)), np.empty((m, M, H), dtype=np.int8)
    cells, tab = T.cells.reshape(-1, T.cells.shape[-1]), T.packed.reshape(-1, 7 * H)  # (views of the tables: pathkernels' layout)
    B = T.B.reshape(T.B.shape[0] * T.B.shape[1] * T.B.shape[2] * T.B.shape[3], -1)
    kernels.path_step(idx, np.ascontiguousarray(kf.m), np.ascontiguousarray(kf.P), T.X, T.seg, T.Nrm, T.T, T.u, T.h, T.lat_var, cells, T.st_max,
                      T.dv, T.heading_sd, P.path_reach, P.temperature, P.log_prior, MOVING_CHI2, 0.1 * P.speed, P.path_standing,
                      P.min_weight, tab, B, T.anchor == "path", float(P.grid[-1]), P.tau, P.wait_rate,
                      P.accel, P.speed, 8, P.noise, P.cov_scale, post, standing, movement, wts, mean, cov, status)
    nm = np.isnan(post[:, 0]) if K else np.ones(m, dtype=bool)
    if nm.any():  # near no path: the filter's constant velocity (noise and scale as Predictor.predict adds them)
        mean[nm, 0], cvc = P.cv(idx[nm])
        cov[nm, 0] = (cvc + P.noise) * P.cov_scale[None, :, None, None]
        status[nm, 0] = hz.NO_MODEL
        wts[nm, 0] = 1.0
    dec = np.full(m, -1, dtype=np.int64) if decision is None else np.asarray(decision)
    post_k = post if K == P.model.k else post[:, : P.model.k]
    return Prediction(idx, t, P.tau, movement, wts, mean, cov, status, post_k, standing, dec)

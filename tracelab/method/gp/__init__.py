"""Gaussian-process reconstruction of tracks (Problem 1 of the paper).

* :mod:`tracelab.method.gp.statespace` — the Wiener-velocity GP in exact state-space form:
  batched Kalman filter, RTS smoother, log marginal likelihood, and the online
  primitives :func:`predict` / :func:`update`.
* :mod:`tracelab.method.gp.fit` — per-series hyperparameters by maximum marginal likelihood
  (:func:`fit`) and the reconstruction of a :class:`tracelab.data.detections.Tracks` batch
  (:func:`reconstruct`).
"""

from tracelab.method.gp.fit import Hyper, Reconstruction, fit, reconstruct
from tracelab.method.gp.statespace import (
    Posterior,
    Prior,
    default_prior,
    loglik,
    predict,
    profile_loglik,
    smooth,
    update,
)

__all__ = [
    "Hyper",
    "Reconstruction",
    "fit",
    "reconstruct",
    "Posterior",
    "Prior",
    "default_prior",
    "loglik",
    "predict",
    "profile_loglik",
    "smooth",
    "update",
]

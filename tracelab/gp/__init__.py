"""Gaussian-process reconstruction of tracks (Problem 1 of the paper).

* :mod:`tracelab.gp.statespace` — the Wiener-velocity GP in exact state-space form:
  batched Kalman filter, RTS smoother, log marginal likelihood, and the online
  primitives :func:`predict` / :func:`update`.
* :mod:`tracelab.gp.fit` — per-series hyperparameters by maximum marginal likelihood
  (:func:`fit`) and the reconstruction of a :class:`tracelab.detections.Tracks` batch
  (:func:`reconstruct`).
"""

from tracelab.gp.fit import Hyper, Reconstruction, fit, reconstruct
from tracelab.gp.statespace import Posterior, Prior, default_prior, loglik, predict, profile_loglik, smooth, update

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

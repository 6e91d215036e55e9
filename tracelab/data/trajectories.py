"""Reconstructed tracks on the model grid (:class:`Trajectories`), the artifact between
reconstruction and clustering / modelling; batches concatenate (:meth:`Trajectories.concat`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracelab.data.grid import Grid

__all__ = ["Trajectories", "online_hyper"]


@dataclass
class Trajectories:
    """Reconstructed tracks on the model grid: ``values`` (B, D, N) posterior means of the
    dimensions ``dims`` at ``grid.values``; ``var`` their posterior variances; ``valid``
    (B, N) False where a grid point has no support (e.g. an arc-length tail beyond the end
    of a track); the fitted hyperparameters per track and coordinate (x, y)."""

    grid: Grid
    dims: tuple[str, ...]
    values: np.ndarray
    var: np.ndarray
    valid: np.ndarray
    theta: np.ndarray  # (B, 2)
    sigma2: np.ndarray  # (B, 2)
    loglik: np.ndarray  # (B, 2)
    source: np.ndarray
    track_id: np.ndarray
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.values.shape[0])

    def subset(self, idx) -> "Trajectories":
        return Trajectories(
            self.grid, self.dims, self.values[idx], self.var[idx], self.valid[idx], self.theta[idx],
            self.sigma2[idx], self.loglik[idx], self.source[idx], self.track_id[idx],
            {k: v[idx] if isinstance(v, np.ndarray) and v.shape[:1] == (len(self),) else v for k, v in self.extra.items()},
        )

    @classmethod
    def concat(cls, parts: list["Trajectories"]) -> "Trajectories":
        p0 = parts[0]
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
        extra = {}
        for k, v in p0.extra.items():
            if isinstance(v, np.ndarray) and v.shape[:1] == (len(p0),):
                extra[k] = np.concatenate([p.extra[k] for p in parts])
            else:
                extra[k] = v
        return cls(p0.grid, p0.dims, cat("values"), cat("var"), cat("valid"), cat("theta"), cat("sigma2"),
                   cat("loglik"), cat("source"), cat("track_id"), extra)

    def hyper_median(self) -> tuple[np.ndarray, np.ndarray]:
        """Online reconstruction hyperparameters: the median of the training fits (docs/method.md §7, §21)."""
        return online_hyper(self.theta, self.sigma2)


def online_hyper(theta: np.ndarray, sigma2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The online filter's hyperparameters from per-track fits ``theta``, ``sigma2`` (B, 2):
    theta pooled over the axes (the median of the per-track mean, one value for both; a
    vehicle's acceleration noise does not follow the frame's axes), sigma2 the median per
    axis (docs/method.md §7, §21)."""
    theta = np.asarray(theta, dtype=np.float64)
    th = float(np.median(theta.mean(axis=1)))
    return np.full(theta.shape[1], th), np.median(np.asarray(sigma2, dtype=np.float64), axis=0)

"""The arc-length alignment's first step (docs/method.md §20.1): every track smoothed by the
Wiener-velocity GP in time (:func:`tracelab.method.gp.fit.reconstruct`, hyperparameters
fitted per track unless given) on its own uniform fine time grid, at most ``dt`` apart
(half the median observation interval, :func:`fine_step`; at most ``FINE_MAX`` points),
in chunks of ``CHUNK`` tracks of similar duration so that the padding costs little memory.
:func:`decimated` gives at most ``DECIMATE`` points per track for choosing the gate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracelab.data.detections import Tracks
from tracelab.method.gp.fit import Hyper
from tracelab.method.gp.fit import reconstruct as gp_reconstruct

__all__ = ["fine_times", "fine_step", "Chunk", "smooth", "decimated", "FINE_MAX", "CHUNK", "DECIMATE"]

FINE_MAX = 4000  #: maximum number of fine time points per track
CHUNK = 256  #: tracks smoothed at once (sorted by duration)
DECIMATE = 1024  #: points per track used to choose the gate


def fine_times(tracks: Tracks, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Per track, a uniform time grid over its own duration, at most ``dt`` apart (its own
    number of points, so that a track's grid does not depend on the other tracks of the
    batch), padded to (B, G) by repeating the last time. Returns ``(te, n)``."""
    dur = tracks.durations
    n = np.clip(np.ceil(dur / dt).astype(np.int64) + 1, 2, FINE_MAX)
    G = int(n.max())
    k = np.arange(G)[None, :]
    te = np.minimum(k, n[:, None] - 1) / (n[:, None] - 1) * dur[:, None]
    return te, n


def fine_step(tracks: Tracks) -> float:
    """Half the median observation interval."""
    dts = np.diff(tracks.t)
    same = np.diff(tracks.row_track()) == 0
    dts = dts[same & (dts > 0)]
    return 0.5 * float(np.median(dts)) if dts.size else 1.0


@dataclass
class Chunk:
    """Smoothed tracks ``idx`` on their fine time grids: ``te`` (b, G), ``pos``, ``vel``,
    ``var``, ``vel_var`` (b, G, 2); hyperparameters (b, 2)."""

    idx: np.ndarray
    te: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    var: np.ndarray
    vel_var: np.ndarray
    theta: np.ndarray
    sigma2: np.ndarray
    loglik: np.ndarray
    last: np.ndarray  # (b,) index of each track's last fine time point (after it: padding)


def smooth(tracks: Tracks, hyper=None, chunk: int = CHUNK, dt: float | None = None) -> list[Chunk]:
    """GP reconstruction of every track on a fine time grid, in chunks of tracks of similar
    duration (memory: the padding to the longest track of a chunk only)."""
    n = len(tracks)
    dt = fine_step(tracks) if dt is None else float(dt)
    if hyper is not None:
        th, s2 = (hyper.theta, hyper.sigma2) if isinstance(hyper, Hyper) else hyper
        th = np.broadcast_to(np.asarray(th, dtype=np.float64), (n, 2))
        s2 = np.broadcast_to(np.asarray(s2, dtype=np.float64), (n, 2))
    order = np.argsort(tracks.durations, kind="stable")
    out = []
    for a in range(0, n, chunk):
        idx = np.sort(order[a: a + chunk])
        sub = tracks.subset(idx)
        te, nf = fine_times(sub, dt)
        rec = gp_reconstruct(sub, te, hyper=None if hyper is None else (th[idx], s2[idx]))
        tr = lambda v: np.ascontiguousarray(v.transpose(0, 2, 1))  # noqa: E731
        out.append(Chunk(idx, te, tr(rec.mean), tr(rec.vel), tr(rec.var), tr(rec.vel_var),
                          np.asarray(rec.theta), np.asarray(rec.sigma2), np.asarray(rec.loglik), nf - 1))
    return out


def decimated(chunks: list[Chunk], n: int, m: int = DECIMATE):
    """All tracks' smoothed positions and velocities, at most ``m`` points each, padded to the
    most any track has (W <= m, at least 2; not to ``m``: most tracks have far fewer points,
    and the padding was most of the gate choice's time): (n, W, 2), (n, W, 2), valid (n, W),
    each track's points first. A sum over tracks' points padded to ``m`` points:
    :func:`tracelab.method.align.arc.gate.padded_sums`."""
    W = min(m, max([2] + [min(c.te.shape[1], m) for c in chunks]))
    pos = np.zeros((n, W, 2))
    vel = np.zeros((n, W, 2))
    ok = np.zeros((n, W), dtype=bool)
    for c in chunks:
        G = c.te.shape[1]
        j = np.unique(np.linspace(0, G - 1, min(G, m)).round().astype(np.int64))
        pos[c.idx, : j.size] = c.pos[:, j]
        vel[c.idx, : j.size] = c.vel[:, j]
        ok[c.idx, : j.size] = True
    return pos, vel, ok

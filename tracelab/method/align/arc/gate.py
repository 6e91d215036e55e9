"""Choosing the gate of the arc-length grid from the data (docs/method.md §20.3).

* :func:`scene_centre`: the point where paths of the most tracks cross at the most
  different headings. Per histogram cell of the smoothed paths the score is
  n (1 - R_ax), n the tracks through the cell and R_ax the axial mean resultant length of
  their headings (|mean of exp(2 i phi)|: 1 along a road, whatever the direction of travel,
  small where headings differ), Gaussian-smoothed; the peak is refined by the
  score-weighted centroid of the cells around it.
* :func:`auto_radius`: ``GATE_MARGIN`` x the largest per-track closest approach d_i that is
  supported by at least max(3, ``SUPPORT_FRACTION`` B) tracks in [0.9 d_i, d_i]: slightly
  above the largest closest approach, ignoring isolated outliers (a track parked at the edge
  of the picture), never a group of tracks (a side street).
* :func:`resolve_gate`: ``"auto"`` (that circle, sized on the tracks whose path is at least
  ``FRAGMENT_FRACTION`` of the median path length), ``"first"``, a gate frozen as JSON
  (:func:`tracelab.method.align.arc.offline.freeze`) or a JSON file of entry lines
  (:func:`tracelab.data.gate.load_lines`).
"""

from __future__ import annotations

import json

import numpy as np

from tracelab.data.gate import Gate, load_lines
from tracelab.errors import InputError, UsageError

__all__ = ["scene_centre", "gaussian_smooth", "used_width", "padded_sums", "path_steps", "closest_approach", "auto_radius", "resolve_gate", "GATE_MARGIN", "SUPPORT_FRACTION",
           "FRAGMENT_FRACTION"]

GATE_MARGIN = 1.1  #: auto gate radius = margin x largest supported closest approach
SUPPORT_FRACTION = 0.005  #: a closest approach needs max(3, this share) of tracks near it
FRAGMENT_FRACTION = 0.5  #: tracks shorter than this x the median path do not size the gate


def scene_centre(pos: np.ndarray, vel: np.ndarray, valid: np.ndarray, bins: int = 64) -> np.ndarray:
    """Robust scene centre from smoothed paths: ``pos``, ``vel`` (B, G, 2), ``valid`` (B, G).

    Histogram cells score (tracks through the cell) x (1 - axial mean resultant length of
    their headings): high where many tracks cross at different headings, low along a road
    (all headings on one axis). The peak of the smoothed score, refined by the
    score-weighted centroid of the cells around it.

    The histogram spans the 1st to 99th percentiles of the positions. When a few tracks lie
    far from the rest (a vehicle on a distant road, a track in other coordinates) that span
    is mostly empty and a cell can hold the whole junction: then the histogram is drawn
    again over the positions near the peak (their percentiles, while they fill less than a
    quarter of the span), up to ``ZOOMS`` times."""
    B, G, _ = pos.shape
    speed = np.hypot(vel[..., 0], vel[..., 1])
    ok = valid & np.isfinite(speed)
    if not ok.any():
        raise InputError("no usable positions to find the scene centre")
    moving = ok & (speed > 0.2 * np.median(speed[ok]))
    if moving.sum() < 10:
        moving = ok
    p = pos[moving]
    lo = np.percentile(p, 1, axis=0)
    hi = np.percentile(p, 99, axis=0)
    if not float(np.max(hi - lo)) > 0:
        return np.median(p, axis=0)
    c = _score_peak(pos, vel, moving, lo, hi, bins)
    for _ in range(ZOOMS):
        span = float(np.max(hi - lo))
        near = p[np.max(np.abs(p - c), axis=1) <= span / 4]
        if near.shape[0] < 10:
            break
        nlo, nhi = np.percentile(near, 1, axis=0), np.percentile(near, 99, axis=0)
        if not 0 < float(np.max(nhi - nlo)) < span / 4:  # the positions around the peak fill the span
            break
        lo, hi = nlo, nhi
        inside = moving & np.all((pos >= lo) & (pos <= hi), axis=-1)  # (the far ones not piled on the edges)
        c = _score_peak(pos, vel, inside, lo, hi, bins)
    return c


ZOOMS = 3  #: at most this many finer histograms around the peak (:func:`scene_centre`)


def _score_peak(pos, vel, sel, lo, hi, bins: int) -> np.ndarray:
    """The peak of the crossing score over the histogram of ``bins`` cells across the
    largest side of [lo, hi], of the positions ``sel`` (B, G) (:func:`scene_centre`)."""
    B, G, _ = pos.shape
    h = float(np.max(hi - lo)) / bins
    nx = int(np.ceil((hi[0] - lo[0]) / h)) + 1
    ny = int(np.ceil((hi[1] - lo[1]) / h)) + 1
    ix = np.clip(((pos[..., 0] - lo[0]) / h).astype(np.int64), 0, nx - 1)
    iy = np.clip(((pos[..., 1] - lo[1]) / h).astype(np.int64), 0, ny - 1)
    cell = ix * ny + iy
    ang2 = 2 * np.arctan2(vel[..., 1], vel[..., 0])
    tr = np.broadcast_to(np.arange(B)[:, None], (B, G))
    key = tr[sel] * (nx * ny) + cell[sel]
    uk, inv = np.unique(key, return_inverse=True)
    c2 = np.bincount(inv, np.cos(ang2[sel]), uk.shape[0])
    s2 = np.bincount(inv, np.sin(ang2[sel]), uk.shape[0])
    nrm = np.hypot(c2, s2)
    nrm[nrm == 0] = 1.0
    ucell = uk % (nx * ny)
    n = np.bincount(ucell, minlength=nx * ny).astype(np.float64)
    C = np.bincount(ucell, c2 / nrm, nx * ny)
    S = np.bincount(ucell, s2 / nrm, nx * ny)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_ax = np.where(n > 0, np.hypot(C, S) / n, 1.0)
    score = gaussian_smooth((n * (1.0 - r_ax)).reshape(nx, ny), 1.5)
    i, j = np.unravel_index(np.argmax(score), score.shape)
    w = 3
    sub = score[max(0, i - w): i + w + 1, max(0, j - w): j + w + 1]
    gi, gj = np.meshgrid(np.arange(max(0, i - w), max(0, i - w) + sub.shape[0]),
                         np.arange(max(0, j - w), max(0, j - w) + sub.shape[1]), indexing="ij")
    wt = np.clip(sub - 0.5 * sub.max(), 0.0, None)
    ci = float(np.sum(wt * gi) / np.sum(wt))
    cj = float(np.sum(wt * gj) / np.sum(wt))
    return np.array([lo[0] + (ci + 0.5) * h, lo[1] + (cj + 0.5) * h])


def gaussian_smooth(a: np.ndarray, sigma: float, truncate: float = 4.0) -> np.ndarray:
    """A 2-D array smoothed by a Gaussian of ``sigma`` cells (radius ``truncate`` sigma),
    edges mirrored: the operations of ``scipy.ndimage.gaussian_filter`` in their order (the
    symmetric taps summed in pairs, the first axis first), without importing scipy.ndimage
    (a third of a second or more)."""
    r = int(truncate * float(sigma) + 0.5)
    x = np.arange(-r, r + 1)
    w = np.exp(-0.5 / (sigma * sigma) * x**2)
    w = w / w.sum()
    out = np.asarray(a, dtype=np.float64)
    for axis in (0, 1):
        n = out.shape[axis]
        xp = np.moveaxis(np.pad(out, [(r, r) if k == axis else (0, 0) for k in range(2)], mode="symmetric"), axis, 0)
        acc = xp[r: r + n] * w[r]
        for j in range(r, 0, -1):
            acc = acc + (xp[r - j: r - j + n] + xp[r + j: r + j + n]) * w[r + j]
        out = np.moveaxis(acc, 0, axis)
    return np.ascontiguousarray(out)


def closest_approach(pos: np.ndarray, valid: np.ndarray, centre) -> np.ndarray:
    """(B,) smallest distance of each path (B, G, 2) from ``centre``."""
    d = np.hypot(pos[..., 0] - centre[0], pos[..., 1] - centre[1])
    return np.where(valid, d, np.inf).min(axis=1)


def auto_radius(d: np.ndarray, margin: float = GATE_MARGIN, support: float = SUPPORT_FRACTION) -> float:
    """Slightly above the largest closest approach supported by a group of tracks: the
    largest d_i with at least ``max(3, support * B)`` tracks in [0.9 d_i, d_i], times
    ``margin``."""
    d = np.sort(np.asarray(d, dtype=np.float64)[np.isfinite(d)])
    if d.size == 0:
        raise InputError("no track to choose a gate radius from")
    m = min(d.size, max(3, int(np.ceil(support * d.size))))
    lo = np.searchsorted(d, 0.9 * d, side="left")
    cnt = np.arange(1, d.size + 1) - lo
    ok = np.flatnonzero(cnt >= m)
    dmax = d[ok[-1]] if ok.size else d[-1]
    scale = max(dmax, 1e-9 * max(1.0, float(np.abs(d).max())))
    return float(margin * scale)


#: rows per block of :func:`padded_sums` (a block of the padded rows stays in cache)
SUM_BLOCK = 256


def padded_sums(a: np.ndarray, width: int) -> np.ndarray:
    """``np.sum`` of every row of ``a`` (B, w) padded with zeros to ``width`` >= w columns, to
    the bit (numpy's pairwise summation depends on the row length: the rows are summed at
    that length, a block of rows at a time, not at their own)."""
    B, w = a.shape
    if w >= width:
        return a.sum(axis=1)
    out = np.empty(B)
    buf = np.zeros((min(B, SUM_BLOCK), width))  # its padding stays zero
    for i in range(0, B, SUM_BLOCK):
        k = min(SUM_BLOCK, B - i)
        buf[:k, :w] = a[i: i + k]
        out[i: i + k] = buf[:k].sum(axis=1)
    return out


def path_steps(pos: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(B, G - 1) lengths of the steps between consecutive valid points of paths ``pos``
    (B, G, 2) (0 elsewhere)."""
    return np.where(valid[:, 1:] & valid[:, :-1], np.hypot(*np.diff(pos, axis=1).transpose(2, 0, 1)), 0.0)


def used_width(valid: np.ndarray) -> int:
    """Columns of a padded (B, G) mask up to the last True of any row (at least 1)."""
    cols = np.flatnonzero(valid.any(axis=0))
    return int(cols[-1]) + 1 if cols.size else 1


def resolve_gate(spec: str, pos, vel, valid, radius: float | None = None, width: int | None = None) -> tuple[Gate, np.ndarray | None]:
    """Gate from a spec (``"auto"``, ``"first"`` or a JSON path) and the smoothed paths.
    Returns the gate and, for the auto circle, the per-track closest approach. The auto
    radius is sized on the tracks whose path is at least ``FRAGMENT_FRACTION`` of the
    median path length: a fragment (a track lost or found half-way) says nothing about
    where the movements run. ``width``: the paths' padded width the path lengths are summed
    at (:func:`padded_sums`; default their own: :func:`.sampling.decimated`'s are narrower)."""
    if spec == "first":
        return Gate("first"), None
    if spec.lstrip().startswith("{"):  # a gate already chosen (see freeze)
        try:
            return Gate.from_dict(json.loads(spec)), None
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise UsageError(f"gate {spec[:60]!r} is not a gate description (JSON with kind, centre, radius, lines)") from None
    if spec == "auto":
        w = used_width(valid)  # the padding columns beyond every track's last point change nothing
        c = scene_centre(pos[:, :w], vel[:, :w], valid[:, :w])
        d = closest_approach(pos[:, :w], valid[:, :w], c)
        plen = padded_sums(path_steps(pos, valid), (width or pos.shape[1]) - 1)
        full = plen >= FRAGMENT_FRACTION * np.median(plen)
        # a group supports a radius only if its tracks enter the circle it makes (start
        # outside it): vehicles on a distant road, never nearer than where they start, made
        # a group far out that blew the gate up until no track crossed it
        first = np.argmax(valid[:, :w], axis=1)
        d0 = np.hypot(*(pos[np.arange(pos.shape[0]), first] - c).T)
        use = full & (d0 > GATE_MARGIN * d / 0.9)
        R = float(radius) if radius is not None else auto_radius(d[use] if use.sum() >= 3 else d[full] if full.sum() >= 3 else d)
        return Gate("circle", (float(c[0]), float(c[1])), R), d
    g = load_lines(spec)
    if radius is not None:
        g = Gate(g.kind, g.centre, float(radius), g.lines)
    return g, None

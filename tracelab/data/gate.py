"""Where the arc-length grid starts (docs/method.md §20.3): a :class:`Gate` is a circle (centre,
radius), a set of entry lines (segments; "inside" is the convex hull of their end points and
a track enters when it crosses a line moving towards their centroid) or the first detection.

Geometry only: :meth:`Gate.inside` tests points, :meth:`Gate.entry_fraction` finds where a
segment a -> b enters (for a circle the smallest root f in [0, 1] of |a - c + f (b - a)| = R;
for lines the intersection parameter of the two segments). How a gate is *chosen* from the
data is :mod:`tracelab.method.align.arc.gate`. :func:`load_lines` reads a JSON file of entry
lines (``{"lines": [[[x1, y1], [x2, y2]], ...]}``, a plain list of segments, or
``{"lines": [{"name": "S", "a": [x, y], "b": [x, y]}, ...]}``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracelab.errors import InputError, UsageError

__all__ = ["Gate", "load_lines", "in_hull", "seg_intersect"]


@dataclass(frozen=True)
class Gate:
    """Where s = 0. ``kind`` is ``"circle"`` (``centre``, ``radius``), ``"lines"``
    (``lines`` (A, 2, 2) segments, ``centre`` their centroid, ``radius`` the mean distance of
    their midpoints from it) or ``"first"`` (the first detection)."""

    kind: str
    centre: tuple[float, float] | None = None
    radius: float | None = None
    lines: tuple | None = None

    def to_dict(self) -> dict:
        return {"kind": self.kind, "centre": None if self.centre is None else list(self.centre),
                "radius": self.radius, "lines": None if self.lines is None else [list(map(list, s)) for s in self.lines]}

    @classmethod
    def from_dict(cls, d: dict) -> "Gate":
        lines = None if d.get("lines") is None else tuple(tuple(tuple(map(float, p)) for p in s) for s in d["lines"])
        c = d.get("centre")
        return cls(d["kind"], None if c is None else (float(c[0]), float(c[1])), d.get("radius"), lines)

    def inside(self, p: np.ndarray) -> np.ndarray:
        """(n, 2) points -> (n,) bool: inside the gated region (False for ``first``)."""
        p = np.asarray(p, dtype=np.float64)
        if self.kind == "circle":
            return np.hypot(p[:, 0] - self.centre[0], p[:, 1] - self.centre[1]) < self.radius
        if self.kind == "lines":
            return in_hull(p, np.asarray(self.lines).reshape(-1, 2))
        return np.zeros(p.shape[0], dtype=bool)

    def entry_fraction(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Segments a -> b (n, 2): fraction in [0, 1] where the segment enters the gate
        (NaN where it does not)."""
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        out = np.full(a.shape[0], np.nan)
        if self.kind == "circle":
            c = np.asarray(self.centre)
            da, db = a - c, b - c
            ra = np.hypot(da[:, 0], da[:, 1])
            rb = np.hypot(db[:, 0], db[:, 1])
            cross = (ra >= self.radius) & (rb < self.radius)
            # |da + f (db - da)| = R, smallest root in [0, 1]
            e = db - da
            A = e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1]  # np.sum(e * e, axis=1), faster
            B = 2 * (da[:, 0] * e[:, 0] + da[:, 1] * e[:, 1])
            C = ra**2 - self.radius**2
            disc = np.sqrt(np.maximum(B * B - 4 * A * C, 0.0))
            with np.errstate(divide="ignore", invalid="ignore"):
                f = (-B - disc) / (2 * A)
            out = np.where(cross, np.clip(f, 0.0, 1.0), np.nan)
        elif self.kind == "lines":
            L = np.asarray(self.lines, dtype=np.float64)
            cen = np.asarray(self.centre)
            best = np.full(a.shape[0], np.inf)
            for p0, p1 in L:
                f, g = seg_intersect(a, b, p0, p1)
                ok = (f >= 0) & (f <= 1) & (g >= 0) & (g <= 1)
                # moving towards the centroid: the far end is on the centroid's side of the line
                nrm = np.array([-(p1 - p0)[1], (p1 - p0)[0]])
                side_c = np.sign(np.dot(cen - p0, nrm))
                side_b = np.sign((b - p0) @ nrm)
                ok &= side_b == side_c
                best = np.where(ok & (f < best), f, best)
            out = np.where(np.isfinite(best), best, np.nan)
        return out


def seg_intersect(a, b, p0, p1):
    """Parameters (f along a->b, g along p0->p1) of the intersection of the lines."""
    d = b - a
    e = p1 - p0
    den = d[:, 0] * e[1] - d[:, 1] * e[0]
    w = p0 - a
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (w[:, 0] * e[1] - w[:, 1] * e[0]) / den
        g = (w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]) / den
    return np.where(den != 0, f, np.nan), np.where(den != 0, g, np.nan)


def in_hull(p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    c = pts.mean(axis=0)
    ang = np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0])
    h = pts[np.argsort(ang)]
    inside = np.ones(p.shape[0], dtype=bool)
    for i in range(h.shape[0]):
        q0, q1 = h[i], h[(i + 1) % h.shape[0]]
        cr = (q1[0] - q0[0]) * (p[:, 1] - q0[1]) - (q1[1] - q0[1]) * (p[:, 0] - q0[0])
        inside &= cr >= 0
    return inside


def load_lines(path) -> Gate:
    """Read a JSON file of entry lines (see the module docstring)."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"gate file not found: {path} (gate must be 'auto', 'first', a JSON file of entry lines, or an earlier session or model.npz along arc)") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path} is not valid JSON ({e.msg} at line {e.lineno})") from None
    items = d.get("lines") if isinstance(d, dict) else d
    segs = []
    try:
        for it in items:
            if isinstance(it, dict):
                it = [it["a"], it["b"]]
            seg = np.asarray(it, dtype=np.float64)
            if seg.shape != (2, 2) or not np.all(np.isfinite(seg)):
                raise ValueError
            segs.append(seg)
    except (TypeError, KeyError, ValueError):
        raise InputError(f"{path}: entry lines must be a list of [[x1, y1], [x2, y2]] segments (or {{'a': .., 'b': ..}})") from None
    if len(segs) < 1:
        raise InputError(f"{path}: no entry lines")
    L = np.stack(segs)
    cen = L.reshape(-1, 2).mean(axis=0)
    mid = L.mean(axis=1)
    rad = float(np.mean(np.hypot(mid[:, 0] - cen[0], mid[:, 1] - cen[1])))
    if not rad > 0:
        raise InputError(f"{path}: entry lines must not all meet at one point")
    return Gate("lines", (float(cen[0]), float(cen[1])), rad, tuple(tuple(tuple(p) for p in s) for s in L.tolist()))

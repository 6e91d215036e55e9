"""Where and how things are drawn: entity paths, colours, radii and the ellipse geometry.

Entity layout (K clusters, T threshold distributions; ``<c>`` a cluster name, ``<thr>`` a
threshold name such as ``thr_c1_c0``, ``<track>`` ``"<source>:<track_id>"`` escaped)
-------------------------------------------------------------------------------------------
Static (logged once, ``static=True``):

* ``/map``                             a ``Transform3D`` flipping y when units are metres (the
  2-D view draws y down, so without it a map would be mirrored and left turns would look like
  right turns); logged values are the model's own coordinates. Pixels: no flip.
* ``/map/detections/<source>``         raw detections, ``Points2D`` (one entity per source;
  more than ``MAX_SOURCE_ENTITIES`` sources share ``/map/detections/all``)
* ``/map/train/<c>/points``            training track points of cluster c, ``Points2D``
* ``/map/train/<c>/trajectories``      reconstructed training trajectories, ``LineStrips2D``
  (one strip per track)
* ``/map/test/<c>/points``             test track points by final decision, ``Points2D``
* ``/map/model/<c>/mean``              cluster mean path, one strip
* ``/map/model/<c>/band``              the edges of the band the 2-sigma ellipses sweep (two
  strips: where each ellipse reaches farthest to either side of the mean path): what the map
  shows of the spread, readable where movements overlap
* ``/map/model/<c>/ellipses``          2-sigma ellipses at the N model grid points, N closed
  strips (hidden by the default blueprint, one click to show: 60 stacked ellipses per movement
  covered the tracks drawn under them)
* ``/map/thresholds/<thr>/mean`` and ``.../ellipses``  the same for each Wasserstein threshold
  distribution (hidden by the default blueprint, one click to show)
* ``/map/labels``                      one label per cluster (``Points2D``), just past the exit of
  its mean path, moved back along the path when it would overlap another: the cluster name and
  its movement, from the training tracks' labels when given, else from geometry ("c0 S→E right")

Draw order (:data:`DRAW_ORDER`, bottom to top): detections (faint grey), training points (hidden
by default), test points, training trajectories (translucent), thresholds, model ellipses and
bands, model means, the replayed vehicle's path and marker, labels. Radii are in UI points, so the map reads
the same at any scale. The default blueprint opens the map on :func:`model_bounds`.

Temporal: ``/map/replay/<track>`` (see :mod:`tracelab.sinks.rerun.replay`) and ``/video/*``
(see :mod:`tracelab.sinks.rerun.video`).

Entity count: 6 + 5K + 2T + sources + 2 x replayed tracks (+ 2 with video).

What the ellipses show: at grid point n, the 2-sigma contour (Mahalanobis radius 2) of the
model's marginal 2-D Gaussian of the position (x(g_n), y(g_n)): centre the cluster mean, and
covariance [[Kx[n,n], Cxy[n]], [Cxy[n], Ky[n,n]]] where Kx, Ky are the (regularised) per-
dimension covariances. The model keeps x and y independent (no cross term), so Cxy = 0 and the
ellipses are axis-aligned; they are still drawn as rotated ellipses from the eigen-decomposition
(a model attribute ``cov_xy`` (K, N), if present, is used) so a cross term drops in later.
Threshold ellipses use the barycenter covariances the same way.
"""

from __future__ import annotations

import colorsys

import numpy as np
import pyarrow as pa

from tracelab.data.detections import Tracks
from tracelab.method.align.online import UNKNOWN
from tracelab.method.model import TrafficModel

DEFAULT_MAX_REPLAY = 200
CLEAR_AFTER = 1.0  # s after a replayed track's last row before its marker and path are cleared
MAX_SOURCE_ENTITIES = 32
ELLIPSE_POINTS = 33  # points per closed ellipse strip (first == last)
N_SIGMA = 2.0

#: cluster colours (RGB), cycled; tab10 without grey
PALETTE = np.array(
    [
        [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
        [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207],
    ],
    dtype=np.uint8,
)
GREY = np.array([150, 150, 150], dtype=np.uint8)
DETECTION_RGBA = np.array([128, 128, 128, 70], dtype=np.uint8)  # raw detections: faint, under everything
FAINT_ALPHA = 110  # training / test points: the cluster colour, translucent
TRAJECTORY_ALPHA = 45  # training trajectories: hundreds overlap, a haze under the model's band and mean

#: 2-D draw order, bottom to top: the model reads first, the raw data sits underneath
DRAW_ORDER = {
    "detections": -30.0, "train_points": -25.0, "test_points": -22.0, "train_trajectories": -20.0,
    "thresholds": 0.0, "ellipses": 10.0, "mean": 15.0, "replay_path": 40.0, "replay_point": 45.0, "labels": 60.0,
}
TRACK_TIMELINE = "track_time"  # the replay's per-track clock: seconds since the track's first detection


# ------------------------------------------------------------------------------ entity paths
def entity_name(s: str) -> str:
    """One escaped entity path part."""
    import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

    return rr.escape_entity_path_part(str(s) if str(s) else "_")


def replay_path(tracks: Tracks, i: int) -> str:
    """Entity path of replayed track i: ``map/replay/<source>:<track_id>`` (escaped; the
    source is left out when empty)."""
    src, tid = str(tracks.source[i]), str(tracks.track_id[i])
    return f"map/replay/{entity_name(f'{src}:{tid}' if src else tid)}"


def cluster_names(model: TrafficModel) -> list[str]:
    return list(model.names) if model.names else [f"c{c}" for c in range(model.k)]


def label_entity() -> str:
    """The one entity holding one label per cluster (at its exit)."""
    return "map/labels"


def threshold_names(model: TrafficModel) -> list[str]:
    names = model.names or [f"c{c}" for c in range(model.k)]
    return [f"thr_{names[a]}_{names[b]}" for a, b in model.thr_pairs]


# ----------------------------------------------------------------------------------- colours
def cluster_colors(k: int) -> np.ndarray:
    """(k, 3) uint8: the palette, or for more clusters than it holds, k evenly spaced hues."""
    if k <= len(PALETTE):
        return PALETTE[:k].copy()
    return np.array([[round(255 * c) for c in colorsys.hsv_to_rgb(i / k, 0.75, 0.9)] for i in range(k)], dtype=np.uint8)


def threshold_colors(model: TrafficModel) -> np.ndarray:
    """Each threshold distribution: the mean of its pair's colours, lightened."""
    cc = cluster_colors(model.k).astype(np.float64)
    if model.thr_pairs.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    mix = 0.5 * (cc[model.thr_pairs[:, 0]] + cc[model.thr_pairs[:, 1]])
    return np.clip(0.6 * mix + 0.4 * 255, 0, 255).astype(np.uint8)


def with_alpha(rgb: np.ndarray, alpha: int) -> np.ndarray:
    """(.., 3) uint8 colours -> (.., 4) with the given alpha."""
    rgb = np.asarray(rgb, dtype=np.uint8)
    return np.concatenate([rgb, np.full(rgb.shape[:-1] + (1,), alpha, np.uint8)], axis=-1)


class Style:
    """Names, colours and radii of one model's recording (shared by every writer). ``names``:
    the entity path parts (the model's cluster names); ``labels``: what a person reads (the
    cluster name and its movement when known, see :func:`movement_labels`)."""

    def __init__(self, model: TrafficModel, units: str, labels: list[str] | None = None):
        self.model = model
        self.units = units
        self.names = cluster_names(model)
        self.labels = list(labels) if labels is not None else list(self.names)
        self.colors = cluster_colors(model.k)
        self.ix, self.iy = model.dims.index("x"), model.dims.index("y")
        # radii in UI points (negative: Rerun's screen-space radii), the same on a 40 m sample,
        # a 200 m crossroad or a 4K video
        self.r_detection = -0.6
        self.r_point = -1.0  # training and test points
        self.r_track = -0.5  # training trajectories
        self.r_ellipse = -0.6
        self.r_band = -0.9  # thinner than the mean (-2): the spread reads as the edges of the path
        self.r_mean = -2.0
        self.r_threshold = -0.6
        self.r_label = -2.5
        self.r_marker = -5.0  # the replayed vehicle
        self.r_path = -1.2  # its reconstruction so far

    def decision_colors(self, dec: np.ndarray) -> np.ndarray:
        """Colour of each decision as packed 0xRRGGBBAA; -1 (no decision yet, arc models
        before the gate) and -2 (unknown): grey."""
        dec = np.asarray(dec, dtype=np.int64)
        rgb = np.where((dec >= 0)[:, None], self.colors[np.clip(dec, 0, None) % len(self.colors)], GREY).astype(np.uint32)
        return (rgb[:, 0] << 24) | (rgb[:, 1] << 16) | (rgb[:, 2] << 8) | np.uint32(255)

    def name_of(self, d) -> str:
        """The label of a decision: its cluster's, "unknown" (-2: no movement plausible) or
        "undecided" (-1)."""
        return self.labels[int(d)] if 0 <= int(d) < len(self.labels) else "unknown" if int(d) == UNKNOWN else "undecided"


# ---------------------------------------------------------------------------- movement names
_SIDES = ("E", "N", "W", "S")  # direction of angle 0, 90, 180, 270 degrees (y up)


def _side(v: np.ndarray) -> str:
    return _SIDES[int(np.round(np.arctan2(v[1], v[0]) / (0.5 * np.pi))) % 4]


def movement_from_directions(entry: np.ndarray, exit_: np.ndarray) -> str:
    """"S→E right": where the movement comes from (the side opposite its entry heading), where
    it leaves to (its exit heading), and the turn between the two headings (y up)."""
    if not (np.all(np.isfinite(entry)) and np.all(np.isfinite(exit_))) or not np.any(entry) or not np.any(exit_):
        return ""
    turn = np.degrees(np.arctan2(entry[0] * exit_[1] - entry[1] * exit_[0], entry @ exit_))
    kind = ("straight" if abs(turn) < 45 else "U-turn" if abs(turn) > 150 else "left" if turn > 0 else "right")
    return f"{_side(-entry)}→{_side(exit_)} {kind}"


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def track_directions(tracks: Tracks, y_up: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Per track, unit entry and exit headings (B, 2): over its first and last quarter of
    points (zero for tracks of fewer than 2 points)."""
    a, b = tracks.offsets[:-1], tracks.offsets[1:]
    n = b - a
    q = np.maximum(1, n // 4)
    ok = n >= 2
    i0, i1 = a, np.minimum(a + q, b - 1)
    j0, j1 = np.maximum(b - 1 - q, a), b - 1
    sy = 1.0 if y_up else -1.0
    xy = np.stack([tracks.x, sy * np.asarray(tracks.y, dtype=np.float64)], axis=1)
    entry = np.where(ok[:, None], _unit(xy[np.where(ok, i1, 0)] - xy[np.where(ok, i0, 0)]), 0.0)
    exit_ = np.where(ok[:, None], _unit(xy[np.where(ok, j1, 0)] - xy[np.where(ok, j0, 0)]), 0.0)
    return entry, exit_


def movement_labels(model: TrafficModel, *, tracks: Tracks | None = None, labels: np.ndarray | None = None,
                    movements: np.ndarray | None = None, y_up: bool = True) -> list[str]:
    """What each cluster reads as: its name and its movement, from the training tracks'
    movement labels when given (the most common label among its members), else from the
    geometry of its member tracks (or of the model's mean path without tracks), e.g.
    ``"c0 S→E right"``. A cluster with neither keeps its bare name."""
    names = cluster_names(model)
    out = list(names)
    lab = None if labels is None else np.asarray(labels, dtype=np.int64)
    if movements is not None and lab is not None:
        mv = np.asarray(movements, dtype=object).astype(str)
        for c in range(model.k):
            vals, counts = np.unique(mv[(lab == c) & (mv != "") & (mv != "None")], return_counts=True)
            if vals.size:
                out[c] = f"{names[c]} {vals[np.argmax(counts)]}"
        return out
    ix, iy = model.dims.index("x"), model.dims.index("y")
    if tracks is not None and lab is not None and len(tracks) == lab.size:
        entry, exit_ = track_directions(tracks, y_up=y_up)
        for c in range(model.k):
            mv = movement_from_directions(entry[lab == c].sum(axis=0), exit_[lab == c].sum(axis=0))
            out[c] = f"{names[c]} {mv}" if mv else names[c]
        return out
    sy = 1.0 if y_up else -1.0
    for c in range(model.k):
        p = np.stack([model.mean[c, ix], sy * model.mean[c, iy]], axis=1)
        q = max(1, p.shape[0] // 4)
        mv = movement_from_directions(p[q] - p[0], p[-1] - p[-1 - q]) if p.shape[0] >= 2 else ""
        out[c] = f"{names[c]} {mv}" if mv else names[c]
    return out


def label_positions(paths: list[np.ndarray], gap: tuple[float, float], beyond: float = 0.0) -> np.ndarray:
    """One label position per path (P_c, 2): just past its exit (``beyond`` map units further
    along its last heading, off the ellipses of the same colour), else moved back along the
    path while its box (``gap`` = (width, height) of a label, in map units) overlaps a label
    already placed; past the exit when no point of the path's last half is free."""
    gx, gy = gap
    placed: list[np.ndarray] = []
    for p in paths:
        p = np.asarray(p, dtype=np.float64)
        head = _unit(p[-1] - p[max(0, p.shape[0] - 1 - max(1, p.shape[0] // 10))]) if p.shape[0] > 1 else np.zeros(2)
        cands = np.concatenate([(p[-1] + beyond * head)[None], p[::-1][: max(1, (p.shape[0] + 1) // 2)]])
        pick = cands[0]
        for cand in cands:
            if all(abs(cand[0] - q[0]) >= gx or abs(cand[1] - q[1]) >= gy for q in placed):
                pick = cand
                break
        placed.append(pick)
    return np.array(placed, dtype=np.float64).reshape(-1, 2)


def model_bounds(model: TrafficModel, margin: float = 0.12) -> tuple[tuple[float, float], tuple[float, float]]:
    """(x_range, y_range) of the model region (cluster means and their 2-sigma ellipses), with
    ``margin`` of its size on each side; in the model's coordinates."""
    ix, iy = model.dims.index("x"), model.dims.index("y")
    centers, S = xy_cov(model.mean, model.cov, ix, iy, getattr(model, "cov_xy", None))
    r = N_SIGMA * np.sqrt(np.clip(np.stack([S[..., 0, 0], S[..., 1, 1]], axis=-1), 0.0, None))
    lo = np.nanmin((centers - r).reshape(-1, 2), axis=0)
    hi = np.nanmax((centers + r).reshape(-1, 2), axis=0)
    pad = margin * np.maximum(hi - lo, 1e-9).max()
    return (float(lo[0] - pad), float(hi[0] + pad)), (float(lo[1] - pad), float(hi[1] + pad))


# ---------------------------------------------------------------------------------- geometry
def ellipse_strips(centers: np.ndarray, covs: np.ndarray, n_sigma: float = N_SIGMA, n_points: int = ELLIPSE_POINTS) -> np.ndarray:
    """Closed ellipse polylines (M, n_points, 2) for M 2-D Gaussians: centres (M, 2), covariances
    (M, 2, 2); the contour at Mahalanobis radius ``n_sigma``, rotated by the eigenvectors."""
    centers = np.asarray(centers, dtype=np.float64)
    covs = np.asarray(covs, dtype=np.float64)
    w, V = np.linalg.eigh(covs)  # (M, 2), (M, 2, 2) columns eigenvectors
    a = np.linspace(0.0, 2.0 * np.pi, n_points)
    a[-1] = 0.0  # exactly closed
    unit = np.stack([np.cos(a), np.sin(a)], axis=-1)  # (P, 2)
    scaled = unit[None] * (n_sigma * np.sqrt(np.clip(w, 0.0, None)))[:, None, :]  # (M, P, 2)
    return centers[:, None, :] + np.einsum("mij,mpj->mpi", V, scaled)


def band_strips(centers: np.ndarray, covs: np.ndarray, n_sigma: float = N_SIGMA) -> np.ndarray:
    """The two edges (2, N, 2) of the band a path's ellipses sweep: at each of its N points,
    the points of the ``n_sigma`` ellipse farthest to the left and to the right of the path
    (``c ± n_sigma S u / sqrt(u' S u)`` for ``u`` the unit normal), i.e. where the ellipse
    touches the band's edge. The normal is that of the path through the neighbouring points;
    where the path stands still, that of the nearest point where it moves (none: x)."""
    c = np.asarray(centers, dtype=np.float64)
    S = np.asarray(covs, dtype=np.float64)
    tan = np.gradient(c, axis=0) if len(c) > 1 else np.zeros_like(c)
    norm = np.hypot(tan[:, 0], tan[:, 1])
    moves = norm > 1e-9 * max(1.0, float(np.abs(c).max(initial=0.0)))
    if not moves.any():
        tan, norm, moves = np.tile([1.0, 0.0], (len(c), 1)), np.ones(len(c)), np.ones(len(c), bool)
    idx = np.flatnonzero(moves)
    near = idx[np.clip(np.searchsorted(idx, np.arange(len(c))), 0, len(idx) - 1)]  # the next moving point (or last)
    u = tan[near] / norm[near][:, None]
    u = np.stack([-u[:, 1], u[:, 0]], axis=-1)  # the left normal
    Su = np.einsum("nij,nj->ni", S, u)
    reach = n_sigma * Su / np.sqrt(np.clip(np.einsum("ni,ni->n", u, Su), 1e-300, None))[:, None]
    return np.stack([c + reach, c - reach])


def xy_cov(mean: np.ndarray, cov: np.ndarray, ix: int, iy: int, cross: np.ndarray | None):
    """Per group g and grid point n: centres (G, N, 2) and 2x2 covariances (G, N, 2, 2)."""
    G, _, N = mean.shape
    centers = np.stack([mean[:, ix], mean[:, iy]], axis=-1)
    vx = np.einsum("gnn->gn", cov[:, ix])
    vy = np.einsum("gnn->gn", cov[:, iy])
    c = np.zeros((G, N)) if cross is None else np.asarray(cross, dtype=np.float64)
    S = np.empty((G, N, 2, 2))
    S[..., 0, 0], S[..., 1, 1], S[..., 0, 1], S[..., 1, 0] = vx, vy, c, c
    return centers, S


def strips_array(points: np.ndarray, lengths: np.ndarray):
    """``LineStrip2D`` Arrow array of len(lengths) strips, strip j the next lengths[j] rows of
    ``points`` (P, 2): built directly, the SDK's per-strip conversion is the bottleneck."""
    import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    inner = pa.FixedSizeListArray.from_arrays(pa.array(pts, type=pa.float32()), 2)
    dt = rr.components.LineStrip2DBatch._ARROW_DATATYPE
    return pa.ListArray.from_arrays(pa.array(offsets, type=pa.int32()), inner.cast(dt.value_type), type=dt)

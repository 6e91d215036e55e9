"""Synthetic traffic video with ground truth, for testing and benchmarking the video importer.

:func:`render_video` draws vehicles as oriented rectangles (with a darker windscreen) on
a textured road with lane markings, seen from above, optionally through a perspective
homography, adds per-pixel sensor noise and a global lighting flicker, and writes the
frames with :class:`cv2.VideoWriter` (``.mp4``/``.mov``/``.mkv``: ``mp4v``; ``.avi``:
``MJPG``; both read back by this OpenCV build).  It returns the ground truth
(:class:`VideoTruth`): per frame and vehicle the centre in world metres and in pixels.

Vehicle motion comes from :func:`tracelab.synth.simulate.simulate` (its noise-free
``truth``: centre, heading, per-track size) or from any table of centres (a
:class:`~tracelab.data.detections.Detections` with ``x``/``y`` in metres).  Positions are
interpolated linearly onto the video's frame clock between a track's first and last
sample, so a vehicle is drawn in every frame of its life even where the simulated
detector dropped it.

``VIDEO_WRITERS = {"video": write_video_format}`` plugs into ``tracelab simulate --format
video``: it writes the video and ``<stem>.truth.csv`` (``frame, t, track_id, x_px, y_px,
x, y, visible``) next to it.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracelab.data.detections import Detections
from tracelab.errors import UsageError

__all__ = ["render_video", "VideoTruth", "write_video_format", "VIDEO_WRITERS", "SUFFIXES", "truth_path_for",
           "perspective_homography", "top_down_homography"]

SUFFIXES = {".mp4": "video", ".avi": "video", ".mkv": "video", ".mov": "video"}

_CODECS = {".mp4": "mp4v", ".mov": "mp4v", ".mkv": "mp4v", ".avi": "MJPG"}

# vehicle colours (BGR): white, silver, red, blue, dark blue, yellow, green, beige, orange
_PALETTE = np.array([
    (235, 235, 235), (190, 190, 185), (40, 40, 200), (170, 90, 30), (120, 50, 20),
    (40, 200, 230), (60, 150, 60), (150, 190, 210), (30, 120, 240),
], dtype=np.float64)


@dataclass
class VideoTruth:
    """Ground truth of a rendered video, one row per (frame, vehicle drawn)."""

    frame: np.ndarray  # frame index
    t: np.ndarray  # frame time [s] (frame / fps)
    track_id: np.ndarray  # object array of str
    u: np.ndarray  # vehicle centre, pixels
    v: np.ndarray
    x: np.ndarray  # vehicle centre, world metres
    y: np.ndarray
    visible: np.ndarray  # centre inside the image by a quarter half-length (< ~40 % truncated)
    frames: int = 0
    fps: float = 20.0
    size: tuple[int, int] = (640, 480)
    world_to_pixel: np.ndarray = field(default_factory=lambda: np.eye(3))
    half_length_px: dict = field(default_factory=dict)  # track id -> approx. half length in px
    dropped: list = field(default_factory=list)  # ids not rendered (would overlap others)

    def __len__(self) -> int:
        return int(self.frame.size)

    def write_csv(self, path) -> None:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["frame", "t", "track_id", "x_px", "y_px", "x", "y", "visible"])
            for row in zip(self.frame.tolist(), self.t.tolist(), self.track_id.tolist(), self.u.tolist(),
                           self.v.tolist(), self.x.tolist(), self.y.tolist(), self.visible.tolist()):
                fr, t, tid, u, v, x, y, vis = row
                w.writerow([fr, f"{t:.6f}", tid, f"{u:.3f}", f"{v:.3f}", f"{x:.4f}", f"{y:.4f}", int(vis)])


def truth_path_for(path) -> Path:
    """``dir/name.mp4`` -> ``dir/name.truth.csv``."""
    p = Path(path)
    return p.with_name(p.stem + ".truth.csv")


# ----------------------------------------------------------------------------- geometry
def top_down_homography(bounds, size) -> np.ndarray:
    """World -> pixel matrix of a top-down view of ``bounds = (xmin, xmax, ymin, ymax)``
    centred in an image of ``size = (w, h)`` (square pixels, +y up in the world)."""
    xmin, xmax, ymin, ymax = map(float, bounds)
    w, h = size
    if not (xmax > xmin and ymax > ymin):
        raise UsageError(f"world bounds must have xmax > xmin and ymax > ymin (got {bounds})")
    s = min(w / (xmax - xmin), h / (ymax - ymin))
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    return np.array([[s, 0, w / 2 - s * cx], [0, -s, h / 2 + s * cy], [0, 0, 1.0]])


def perspective_homography(bounds, size, tilt: float = 0.45) -> np.ndarray:
    """World -> pixel matrix of an oblique view: the top-down view of ``bounds`` warped so
    that the far (top) edge is ``1 - tilt`` times as wide as the near one."""
    import cv2  # lazy: OpenCV is heavy and only needed to render video

    w, h = size
    W = top_down_homography(bounds, size)
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    k = tilt * w / 2
    dst = np.float32([[k, 0.12 * h], [w - k, 0.12 * h], [w, h], [0, h]])
    P = cv2.getPerspectiveTransform(src, dst)
    return P @ W


def _project(H, x, y):
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w


# ----------------------------------------------------------------------------- input
def _tracks_from(sim_or_tracks):
    """Per-track arrays (t, x, y, heading or None, half_length, half_width) sorted by time."""
    sim = sim_or_tracks
    if hasattr(sim, "detections") and hasattr(sim, "truth"):
        det = sim.detections
        tr = sim.truth
        x, y, hd = np.asarray(tr.x_true), np.asarray(tr.y_true), np.asarray(tr.heading)
        sizes = {}
        tracks_meta = getattr(sim, "tracks", {}) or {}
        if "track_id" in tracks_meta and "half_length" in tracks_meta:
            for tid, hl, hw in zip(tracks_meta["track_id"], tracks_meta["half_length"], tracks_meta["half_width"]):
                sizes[str(tid)] = (float(hl), float(hw))
        t, ids = det.t, det.track_id.astype(str)
    elif isinstance(sim, Detections):
        t, ids, x, y, hd, sizes = sim.t, sim.track_id.astype(str), sim.x, sim.y, None, {}
    else:
        raise UsageError("render_video needs a SimResult or a Detections table of vehicle centres")
    out = {}
    order = np.lexsort((t, ids))
    ids_s = ids[order]
    cuts = np.flatnonzero(ids_s[1:] != ids_s[:-1]) + 1
    for seg in np.split(order, cuts):
        if seg.size == 0:
            continue
        tid = str(ids[seg[0]])
        ts = t[seg]
        keep = np.concatenate([[True], np.diff(ts) > 0])
        seg = seg[keep]
        hl, hw = sizes.get(tid, (2.3, 0.9))
        out[tid] = (t[seg], x[seg], y[seg], None if hd is None else np.unwrap(hd[seg]), hl, hw)
    return out


# ----------------------------------------------------------------------------- rendering
def _background(size, W, rng, bounds):
    import cv2  # lazy: OpenCV is heavy and only needed to render video

    w, h = size
    low = rng.normal(0, 1, (h // 40 + 2, w // 40 + 2)).astype(np.float32)
    low = cv2.resize(low, (w, h), interpolation=cv2.INTER_CUBIC)
    grain = rng.normal(0, 1, (h, w)).astype(np.float32)
    grain = cv2.GaussianBlur(grain, (3, 3), 0)
    base = 96 + 7 * low + 5 * grain
    img = np.repeat(base[:, :, None], 3, axis=2)
    img[:, :, 0] += 3  # slightly blue-grey asphalt
    img = np.clip(img, 0, 255).astype(np.uint8)
    # lane markings of the two roads along the x and y axes: dashed centre lines, solid edges
    xmin, xmax, ymin, ymax = bounds
    span = 2.0 * max(abs(xmin), abs(xmax), abs(ymin), abs(ymax), 10.0)
    u0, v0 = _project(W, np.array([0.0, 1.0]), np.array([0.0, 0.0]))
    px_per_m = float(np.hypot(u0[1] - u0[0], v0[1] - v0[0]))
    thick = max(1, int(round(0.15 * px_per_m)))

    def polyline(xs, ys, dash_m=None):
        u, v = _project(W, xs, ys)
        ok = np.isfinite(u) & np.isfinite(v) & (np.abs(u) < 4 * w) & (np.abs(v) < 4 * h)
        pts = np.stack([u, v], 1)
        along = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(ys)))])
        for i in range(len(pts) - 1):
            if not (ok[i] and ok[i + 1]):
                continue
            if dash_m is not None and (along[i] // dash_m) % 2 == 1:
                continue
            cv2.line(img, tuple(int(c) for c in pts[i]), tuple(int(c) for c in pts[i + 1]), (200, 200, 200), thick)

    box = 7.0
    for side in (-1.0, 1.0):
        s = side * np.linspace(box, span, 300)
        z = np.zeros_like(s)
        polyline(s, z, dash_m=1.5)
        polyline(z, s, dash_m=1.5)
        for e in (-3.7, 3.7):
            polyline(s, z + e)
            polyline(z + e, s)
    return img


def _overlap(a, b, margin: float) -> np.ndarray:
    """Separating-axis test of oriented rectangles, vectorised over rows.

    ``a``, ``b``: (m, 6) arrays of centre x, y, heading cos, sin, half length, half width.
    True where the rectangles, grown by ``margin / 2`` on every side, intersect.
    """
    d = b[:, :2] - a[:, :2]
    hit = np.ones(a.shape[0], bool)
    for r in (a, b):
        for ax in (r[:, 2:4], np.column_stack([-r[:, 3], r[:, 2]])):
            def extent(q):
                return (q[:, 4] + margin / 2) * np.abs((q[:, 2:4] * ax).sum(1)) + (q[:, 5] + margin / 2) * np.abs(
                    (np.column_stack([-q[:, 3], q[:, 2]]) * ax).sum(1))
            hit &= np.abs((d * ax).sum(1)) <= extent(a) + extent(b)
    return hit


def render_video(path, sim_or_tracks, *, size=(640, 480), homography=None, bounds=None, fps: float = 20.0,
                 noise: float = 4.0, flicker: float = 0.05, seed: int = 0, codec: str | None = None,
                 start: float | None = None, duration: float | None = None, overlaps: str = "drop",
                 margin: float = 0.5) -> VideoTruth:
    """Render vehicles to a video file; returns the ground truth.

    Parameters
    ----------
    path : output file; the suffix picks the container and the default codec.
    sim_or_tracks : a :class:`tracelab.synth.simulate.SimResult` or a Detections of centres [m].
    size : (width, height) in pixels.
    homography : None (top-down), ``"perspective"`` (an oblique view), or a 3x3
        world -> pixel matrix.
    bounds : world window ``(xmin, xmax, ymin, ymax)`` [m]; default: the data extents.
    fps : frame rate; frames are at ``start + k / fps``.
    noise : sensor noise sd per pixel and channel (grey levels).
    flicker : relative amplitude of the global lighting flicker.
    seed : seed of the background texture, colours, noise and flicker.
    codec : a FourCC overriding the suffix default.
    start, duration : the time window rendered [s] (default: all the data).
    overlaps : ``"drop"`` (default): the simulator lets vehicles of crossing movements, or a
        fast one and a slow one in a lane, drive through each other; such physically
        impossible scenes are resolved by dropping, in order of appearance, every vehicle
        that would come closer than ``margin`` [m] to a vehicle already kept (their ids
        are in ``truth.dropped``).  ``"keep"`` renders them all.
    """
    import cv2  # lazy: OpenCV is heavy and only needed to render video

    path = Path(path)
    w, h = (int(size[0]), int(size[1]))
    if w < 16 or h < 16:
        raise UsageError(f"video size must be at least 16x16 (got {size})")
    if not fps > 0:
        raise UsageError(f"fps must be > 0 (got {fps})")
    tracks = _tracks_from(sim_or_tracks)
    if not tracks:
        raise UsageError("nothing to render: no tracks")
    if bounds is None:
        allx = np.concatenate([v[1] for v in tracks.values()])
        ally = np.concatenate([v[2] for v in tracks.values()])
        m = 3.0
        bounds = (allx.min() - m, allx.max() + m, ally.min() - m, ally.max() + m)
    if homography is None:
        W = top_down_homography(bounds, (w, h))
    elif isinstance(homography, str):
        if homography != "perspective":
            raise UsageError(f"homography must be None, 'perspective' or a 3x3 matrix (got '{homography}')")
        W = perspective_homography(bounds, (w, h))
    else:
        W = np.asarray(homography, dtype=np.float64)
        if W.shape != (3, 3):
            raise UsageError("homography must be a 3x3 world -> pixel matrix")
    t0 = min(v[0][0] for v in tracks.values()) if start is None else float(start)
    t1 = max(v[0][-1] for v in tracks.values())
    if duration is not None:
        t1 = min(t1, t0 + float(duration))
    n_frames = int(np.floor((t1 - t0) * fps + 1e-9)) + 1
    if n_frames < 1:
        raise UsageError("nothing to render in the requested time window")
    fourcc = codec or _CODECS.get(path.suffix.lower())
    if fourcc is None:
        raise UsageError(f"unknown video suffix '{path.suffix}' (use .mp4, .avi, .mkv or .mov)")
    rng = np.random.default_rng(seed)
    bg = _background((w, h), W, rng, bounds)
    # per-track frame samples
    frame_t = t0 + np.arange(n_frames) / fps
    per_frame: list[list] = [[] for _ in range(n_frames)]
    rows = {k: [] for k in ("frame", "t", "id", "u", "v", "x", "y", "vis")}
    hl_px = {}
    if overlaps not in ("drop", "keep"):
        raise UsageError(f"overlaps must be 'drop' or 'keep' (got '{overlaps}')")
    names = sorted(tracks, key=lambda s: (tracks[s][0][0], s))
    colours = {tid: _PALETTE[rng.integers(len(_PALETTE))] * rng.uniform(0.85, 1.0) for tid in names}
    kept: dict[str, tuple[int, np.ndarray]] = {}  # track -> (first frame, (m, 6) rect per frame)
    dropped: list[str] = []
    for tid in names:
        tt, xx, yy, hd, hl, hw = tracks[tid]
        k0 = int(np.ceil((tt[0] - t0) * fps - 1e-9))
        k1 = int(np.floor((tt[-1] - t0) * fps + 1e-9))
        k0, k1 = max(k0, 0), min(k1, n_frames - 1)
        if k1 < k0:
            continue
        ks = np.arange(k0, k1 + 1)
        ft = frame_t[ks]
        fx = np.interp(ft, tt, xx)
        fy = np.interp(ft, tt, yy)
        if hd is not None:
            fh = np.interp(ft, tt, hd)
        else:
            if tt.size > 1:
                vx, vy = np.gradient(xx, tt), np.gradient(yy, tt)
                fh = np.interp(ft, tt, np.unwrap(np.arctan2(vy, vx)))
            else:
                fh = np.zeros_like(ft)
        u, v = _project(W, fx, fy)
        c, s_ = np.cos(fh), np.sin(fh)
        rect = np.column_stack([fx, fy, c, s_, np.full(ks.size, hl), np.full(ks.size, hw)])
        if overlaps == "drop":
            clash = False
            for j0, other in kept.values():
                lo, hi = max(k0, j0), min(k1, j0 + other.shape[0] - 1)
                if lo <= hi and _overlap(rect[lo - k0:hi - k0 + 1], other[lo - j0:hi - j0 + 1], margin).any():
                    clash = True
                    break
            if clash:
                dropped.append(tid)
                continue
            kept[tid] = (k0, rect)
        for j, k in enumerate(ks):
            per_frame[k].append((tid, fx[j], fy[j], c[j], s_[j], hl, hw))
        pu, pv = _project(W, fx + hl * c, fy + hl * s_)
        hl_px[tid] = float(np.median(np.hypot(pu - u, pv - v)))
        # visible: the centre lies inside the image by a quarter of the half length, i.e.
        # the vehicle is truncated by the border by less than about 40 %
        inset = 0.25 * np.hypot(pu - u, pv - v)
        vis = (u >= inset) & (u < w - inset) & (v >= inset) & (v < h - inset)
        rows["frame"].append(ks)
        rows["t"].append(ft)
        rows["id"].append(np.full(ks.size, tid, dtype=object))
        rows["u"].append(u)
        rows["v"].append(v)
        rows["x"].append(fx)
        rows["y"].append(fy)
        rows["vis"].append(vis)

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), (w, h))
    if not writer.isOpened():
        raise UsageError(f"cannot write video '{path}' with codec {fourcc} (OpenCV/FFmpeg)")
    if fourcc == "MJPG":
        writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 90)
    noise_buf = np.empty((h, w, 3), np.int16)
    cv2.setRNGSeed(int(seed))  # cv2.randn draws from OpenCV's generator: seed it for reproducible videos
    phase = rng.uniform(0, 2 * np.pi)
    drift = 0.0
    try:
        for k in range(n_frames):
            img = bg.copy()
            for tid, x, y, c, s_, hl, hw in per_frame[k]:
                ex, ey = c, s_
                nx, ny = -s_, c
                corners = np.array([[x + hl * ex + hw * nx, y + hl * ey + hw * ny],
                                    [x + hl * ex - hw * nx, y + hl * ey - hw * ny],
                                    [x - hl * ex - hw * nx, y - hl * ey - hw * ny],
                                    [x - hl * ex + hw * nx, y - hl * ey + hw * ny]])
                pu, pv = _project(W, corners[:, 0], corners[:, 1])
                if not (np.all(np.isfinite(pu)) and np.all(np.isfinite(pv))):
                    continue
                col = colours[tid]
                cv2.fillConvexPoly(img, np.round(np.stack([pu, pv], 1)).astype(np.int32), tuple(float(v) for v in col))
                # windscreen: a dark band 25-45 % of the length from the front
                a0, a1 = hl * 0.1, hl * 0.5
                ws = np.array([[x + a1 * ex + 0.8 * hw * nx, y + a1 * ey + 0.8 * hw * ny],
                               [x + a1 * ex - 0.8 * hw * nx, y + a1 * ey - 0.8 * hw * ny],
                               [x + a0 * ex - 0.8 * hw * nx, y + a0 * ey - 0.8 * hw * ny],
                               [x + a0 * ex + 0.8 * hw * nx, y + a0 * ey + 0.8 * hw * ny]])
                qu, qv = _project(W, ws[:, 0], ws[:, 1])
                cv2.fillConvexPoly(img, np.round(np.stack([qu, qv], 1)).astype(np.int32), tuple(float(v) for v in col * 0.35))
            if flicker > 0:
                drift = 0.9 * drift + 0.1 * rng.normal()
                g = 1.0 + flicker * (0.6 * np.sin(2 * np.pi * 0.7 * frame_t[k] + phase) + 0.4 * np.clip(drift, -2.5, 2.5))
                img = cv2.convertScaleAbs(img, alpha=float(g))
            if noise > 0:
                cv2.randn(noise_buf, 0, float(noise))
                img = cv2.add(img, noise_buf, dtype=cv2.CV_8U)
            writer.write(img)
    finally:
        writer.release()

    cat = {k: np.concatenate(v) if v else np.empty(0) for k, v in rows.items()}
    order = np.lexsort((cat["id"].astype(str), cat["frame"])) if cat["frame"].size else np.empty(0, np.int64)
    return VideoTruth(
        frame=cat["frame"][order].astype(np.int64), t=cat["t"][order], track_id=cat["id"][order].astype(object),
        u=cat["u"][order], v=cat["v"][order], x=cat["x"][order], y=cat["y"][order],
        visible=cat["vis"][order].astype(bool), frames=n_frames, fps=float(fps), size=(w, h),
        world_to_pixel=W, half_length_px=hl_px, dropped=dropped,
    )


def write_video_format(path, sim, **opts) -> VideoTruth:
    """``tracelab simulate --format video``: the video at ``path`` and its truth CSV."""
    truth = render_video(path, sim, **opts)
    truth.write_csv(truth_path_for(path))
    return truth


VIDEO_WRITERS = {"video": write_video_format}

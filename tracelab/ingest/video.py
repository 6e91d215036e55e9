"""Video importer: moving blobs from a fixed camera, associated into tracks.

Pipeline, one frame at a time (frames are streamed, never held: memory is constant in
the video's length)::

    frame --exposure normalisation--> background subtraction (MOG2 | KNN)
          --> foreground (shadows out, except shadow pixels next to foreground: a
              vehicle's dark glass) --> opening + closing --> connected components
          --> blobs holding >= 2 tracked vehicles' predictions and grown beyond their
              last blobs are split by nearest prediction (queues, vehicles passing close)
          --> filters: area, aspect (min-area rectangle), fill --> centroid + box per blob
    blobs --Associator (Hungarian, CV-predicted gates, birth/death)--> tracks
    tracks --plausibility: path spans >= min_travel, seen in >= min_hit_ratio of its
             frames (the others are counted, not returned)--> output
    pixels --homography (optional)--> metres

* **Exposure**: cameras adjust their gain; every frame's per-channel 20/50/80 % quantiles
  (of a subsample, inside the ROI) are mapped affinely onto those of the first frame, so
  a global brightness change does not light up the whole frame as foreground.
* **Scale**: frames wider than ``max_width`` are downscaled for detection; all size
  parameters are fractions of the frame (area, diagonal), so the same defaults work at
  any resolution.  Coordinates are reported in the original pixels.
* **Time**: from the container (``CAP_PROP_POS_MSEC``), so variable frame rates and
  dropped frames give non-uniform sampling; a container without stamps falls back to
  ``frame_index / fps``; non-monotonic stamps are replaced by ``previous + 1/fps`` and
  counted.
* **Units**: without a homography tracks stay in pixels (``summary["units"] == "px"``),
  with one they are in metres (``"m"``).

Standing vehicles: background subtraction learns whatever stands still (with
``history=500``, ``background_ratio=0.5`` a standing car would fade after ~350 frames,
sooner early in a video).  With ``hold_standing`` (default) a confirmed track slower than
``stand_speed`` is kept out of the model: its box is fed to the subtractor from a road
image (pixels last seen free), and its detection comes from the difference between the
frame and that road image; once it moves off, the motion ends the standing state.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from tracelab.ingest.associate import Associator
from tracelab.data.detections import Detections
from tracelab.errors import FormatError, InputError, UsageError
from tracelab.ingest.homography import Homography, resolve as resolve_homography

# FFmpeg prints its own complaints ("moov atom not found", "overread") on stderr; the
# importer's one-line errors and summary say it all.  Read by OpenCV when FFmpeg is first
# used, so set at import; a user's own OPENCV_FFMPEG_LOGLEVEL is respected.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

__all__ = ["VideoResult", "FrameBlobs", "read", "iter_frames_detections", "iter_chunks", "SUFFIXES", "DEFAULTS"]

SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm")

#: Detection and tracking defaults; sizes are fractions of the frame (area or diagonal).
DEFAULTS = dict(
    subtractor="mog2",  # or "knn"
    history=500,  # frames the background model remembers
    var_threshold=None,  # MOG2 varThreshold (default 25) / KNN dist2Threshold (default 400)
    background_ratio=0.5,  # MOG2: a standing object joins the background after about
    #                        -ln(ratio) * history frames (OpenCV's 0.9: 0.1 * history)
    mixtures=3,  # MOG2 Gaussians per pixel (OpenCV: 5; 3 is ~1.5x faster and enough for a road)
    shadows=True,  # detect shadows and exclude them from the foreground
    shadow_join=True,  # ... except shadow pixels within the closing distance of foreground
    normalize_exposure=True,
    max_width=640,  # frames wider than this are downscaled for detection
    min_area=0.002,  # blob area, fraction of the frame area (lower it, e.g. to 0.0005, for wide
    #                  or oblique views whose far vehicles are only ~15 px long)
    max_area=0.25,
    max_aspect=5.0,  # long/short side of the blob's minimum-area rectangle
    min_fill=0.3,  # blob area / its minimum-area rectangle's area
    split_growth=1.3,  # a blob holding >= 2 tracks is split if it outgrew their last blobs by this
    hold_standing=True,  # keep standing vehicles out of the background model
    stand_speed=0.01,  # a tracked vehicle slower than this (diagonals per second) is standing
    max_hold=300.0,  # seconds a standing vehicle is held at most
    open_size=0.006,  # opening kernel, fraction of the frame diagonal (removes speckle)
    close_size=0.015,  # closing kernel, fraction of the diagonal (joins a vehicle's parts; larger
    #                    kernels also join vehicles that drive close together)
    anchor="centroid",  # track point: blob "centroid" or box "bottom" centre (perspective views)
    min_travel=0.05,  # tracks whose path spans less (fraction of the diagonal) are dropped:
    #                   stationary blobs are lighting artefacts, not vehicles crossing
    min_hit_ratio=0.6,  # tracks seen in fewer of the frames of their life are dropped:
    #                     flickering clutter (exposure transients at the borders), not vehicles
    # association, in fractions of the frame diagonal (per second where a rate) ...
    gate_frac=0.05,
    gate_rate_frac=0.5,
    max_speed_frac=1.0,
    # ... or in pixels (px, px/s), as for the other importers' association; these win
    gate=None,
    gate_rate=None,
    max_speed=None,
    birth_hits=3,
    death_misses=None,  # default: about 0.4 s of frames, at least 3
    tentative_misses=2,
)


@dataclass
class FrameBlobs:
    """The blobs found in one frame (pixels of the original frame)."""

    index: int
    t: float
    centroids: np.ndarray  # (n, 2) u, v
    boxes: np.ndarray  # (n, 4) u0, v0, u1, v1
    areas: np.ndarray  # (n,) px^2


@dataclass
class VideoResult:
    """Tracks read from one video."""

    detections: Detections  # x, y in metres with a homography, else pixels
    boxes: np.ndarray  # (n, 4) per detection: u0, v0, u1, v1 in pixels
    pixels: np.ndarray  # (n, 2) per detection: the tracked image point (u, v)
    frames: int
    summary: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- options
def _options(opts: dict) -> dict:
    unknown = set(opts) - set(DEFAULTS) - {"roi", "homography", "fps", "chunk_frames"}
    if unknown:
        raise UsageError(f"unknown video option(s): {', '.join(sorted(unknown))}")
    o = dict(DEFAULTS)
    o.update({k: v for k, v in opts.items() if v is not None})
    if o["subtractor"] not in ("mog2", "knn"):
        raise UsageError(f"subtractor must be 'mog2' or 'knn' (got '{o['subtractor']}')")
    if o["anchor"] not in ("centroid", "bottom"):
        raise UsageError(f"anchor must be 'centroid' or 'bottom' (got '{o['anchor']}')")
    for k in ("min_area", "max_area", "open_size", "close_size", "gate_frac", "gate_rate_frac", "max_speed_frac",
              "min_fill", "min_travel", "min_hit_ratio", "split_growth", "gate", "gate_rate", "max_speed",
              "stand_speed", "max_hold"):
        v = o[k]
        if v is None:
            continue
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise UsageError(f"video option {k} must be a number >= 0 (got {v!r})")
    if not o["min_area"] < o["max_area"] <= 1:
        raise UsageError(f"need 0 <= min_area < max_area <= 1 (fractions of the frame area; got {o['min_area']}, {o['max_area']})")
    if o["max_aspect"] < 1:
        raise UsageError(f"max_aspect must be >= 1 (got {o['max_aspect']})")
    if int(o["max_width"]) < 32:
        raise UsageError(f"max_width must be >= 32 pixels (got {o['max_width']})")
    return o


def _open_capture(path):
    import cv2

    p = Path(path)
    if not p.exists():
        raise InputError(f"video file '{p}' does not exist")
    if not p.is_file():
        raise InputError(f"'{p}' is not a video file")
    if not os.access(p, os.R_OK):
        raise InputError(f"video file '{p}' is not readable (permission denied)")
    if p.stat().st_size == 0:
        raise FormatError(f"video file '{p}' is empty")
    # FFmpeg would print its own complaints ("moov atom not found") on stderr; the one-line
    # error below says it all (a user's own OPENCV_FFMPEG_LOGLEVEL is respected)
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        cap.release()
        raise FormatError(f"cannot decode video '{p}': not a video OpenCV/FFmpeg can read, or corrupt")
    return cap


def _load_roi(roi, size: tuple[int, int]) -> np.ndarray | None:
    """ROI mask (h, w) uint8 at the original frame size, from an image path or a polygon."""
    import cv2

    if roi is None:
        return None
    w, h = size
    if isinstance(roi, np.ndarray) and roi.ndim == 2 and roi.shape == (h, w):
        return (roi > 0).astype(np.uint8) * 255
    if isinstance(roi, (str, os.PathLike)) and Path(roi).is_file():
        m = cv2.imread(os.fspath(roi), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise FormatError(f"ROI mask '{roi}' is not an image OpenCV can read")
        if m.shape != (h, w):
            m = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)
        return (m > 0).astype(np.uint8) * 255
    if isinstance(roi, str):
        try:
            pts = [tuple(float(c) for c in p.split(",")) for p in roi.replace(" ", "").split(";") if p]
        except ValueError:
            raise InputError(f"ROI '{roi}' is neither an image file nor a polygon 'u1,v1;u2,v2;u3,v3;...'") from None
    else:
        pts = roi
    try:
        poly = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("ROI polygon must be a list of (u, v) points, e.g. '0,100;640,100;640,480;0,480'") from None
    if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3 or not np.all(np.isfinite(poly)):
        raise InputError("ROI polygon needs at least 3 finite (u, v) points")
    m = np.zeros((h, w), np.uint8)
    cv2.fillPoly(m, [np.round(poly).astype(np.int32)], 255)
    if not m.any():
        raise InputError("ROI polygon covers no pixel of the frame")
    return m


class _Clock:
    """Frame times from container stamps, with fallback and monotonicity repair."""

    def __init__(self, fps: float):
        self.fps = fps
        self.source = "container"
        self.nonmonotonic = 0
        self.prev: float | None = None
        self.first_raw: float | None = None

    def __call__(self, index: int, pos_msec: float) -> float:
        raw = pos_msec / 1000.0 if math.isfinite(pos_msec) else float("nan")
        if index == 0:
            self.first_raw = raw
        elif index == 1 and self.source == "container" and not (raw > (self.first_raw or 0.0)):
            # the container gives no usable stamps (all zero / NaN): frame index / fps
            self.source = "frame_index"
        if self.source == "frame_index" or not math.isfinite(raw):
            t = index / self.fps if self.fps > 0 else float(index)
            if self.source == "container" and index > 1:
                self.nonmonotonic += 1
        else:
            t = raw
        if self.prev is not None and not t > self.prev:
            t = self.prev + 1.0 / self.fps
            if self.source == "container":
                self.nonmonotonic += 1
        self.prev = t
        return t


class _Detector:
    """Background subtraction, morphology and blob filtering for one video."""

    def __init__(self, size: tuple[int, int], o: dict, roi: np.ndarray | None):
        import cv2

        self.cv2 = cv2
        w, h = size
        self.scale = min(1.0, int(o["max_width"]) / w)
        self.pw, self.ph = max(1, round(w * self.scale)), max(1, round(h * self.scale))
        diag = math.hypot(self.pw, self.ph)
        area = self.pw * self.ph
        self.min_area = o["min_area"] * area
        self.max_area = o["max_area"] * area
        self.max_aspect = float(o["max_aspect"])
        self.min_fill = float(o["min_fill"])
        self.split_growth = float(o["split_growth"])
        self.stand_speed = float(o["stand_speed"]) * diag  # processing px / s
        self.hold = bool(o["hold_standing"])
        self.bg_img: np.ndarray | None = None
        self.shadow_join = bool(o["shadow_join"]) and bool(o["shadows"])
        # odd sizes: even kernels shift the mask (and every centroid) by half a pixel per pass
        k_open = max(1, int(round(o["open_size"] * diag))) | 1
        k_close = max(1, int(round(o["close_size"] * diag))) | 1
        self.k_open = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k_open, k_open)) if k_open > 1 else None
        # a square closing is separable (an order of magnitude faster than an ellipse)
        self.k_close = cv2.getStructuringElement(cv2.MORPH_RECT, (k_close, k_close)) if k_close > 1 else None
        if o["subtractor"] == "mog2":
            vt = 25.0 if o["var_threshold"] is None else float(o["var_threshold"])
            self.bg = cv2.createBackgroundSubtractorMOG2(int(o["history"]), vt, bool(o["shadows"]))
            self.bg.setBackgroundRatio(float(o["background_ratio"]))
            self.bg.setNMixtures(int(o["mixtures"]))
        else:
            vt = 400.0 if o["var_threshold"] is None else float(o["var_threshold"])
            self.bg = cv2.createBackgroundSubtractorKNN(int(o["history"]), vt, bool(o["shadows"]))
        self.roi = None
        if roi is not None:
            self.roi = roi if self.scale == 1.0 else cv2.resize(roi, (self.pw, self.ph), interpolation=cv2.INTER_NEAREST)
        self.normalize = bool(o["normalize_exposure"])
        step = max(1, int(round(min(self.pw, self.ph) / 60)))
        self.sub = (slice(None, None, step), slice(None, None, step))
        self.sub_roi = None if self.roi is None else self.roi[self.sub] > 0
        self.ref_q: np.ndarray | None = None
        self.ramp = np.arange(256, dtype=np.float64)[:, None]

    def _normalise(self, img: np.ndarray) -> np.ndarray:
        s = img[self.sub]
        s = s[self.sub_roi] if self.sub_roi is not None else s.reshape(-1, s.shape[-1])
        q = np.percentile(s, (20, 50, 80), axis=0)
        if self.ref_q is None:
            self.ref_q = q
            return img
        gain = (self.ref_q[2] - self.ref_q[0]) / np.maximum(q[2] - q[0], 1.0)
        gain = np.clip(gain, 0.25, 4.0)
        off = self.ref_q[1] - gain * q[1]
        lut = np.clip(self.ramp * gain[None, :] + off[None, :], 0, 255).astype(np.uint8)
        return self.cv2.LUT(img, lut.reshape(256, 1, -1))

    def _standing(self, tracks) -> list:
        """Boxes (processing px, int) and last blob areas of standing tracked vehicles."""
        if not self.hold or tracks is None or len(tracks) < 4 or len(tracks[0]) == 0:
            return []
        _, areas, boxes, speed = tracks[:4]
        out = []
        s = self.scale
        for j in np.flatnonzero(speed * s < self.stand_speed):
            x0, y0, x1, y1 = boxes[j] * s
            x0, y0 = max(int(np.floor(x0)) - 1, 0), max(int(np.floor(y0)) - 1, 0)
            x1, y1 = min(int(np.ceil(x1)) + 1, self.pw), min(int(np.ceil(y1)) + 1, self.ph)
            if x1 > x0 and y1 > y0:
                out.append(((x0, y0, x1, y1), areas[j] * s * s))
        return out

    def _held_detections(self, img, held) -> list:
        """A standing vehicle is still there if its box differs from the road image over at
        least half its last blob area; its detection is the centroid and box of those
        pixels (so that moving off shows as motion and ends the standing state)."""
        out = []
        for (x0, y0, x1, y1), a in held:
            d = self.cv2.absdiff(img[y0:y1, x0:x1], self.bg_img[y0:y1, x0:x1]).max(axis=2) > 30
            n = int(np.count_nonzero(d))
            if n >= 0.5 * a:
                vv, uu = np.nonzero(d)
                out.append((np.array([uu.mean() + x0, vv.mean() + y0]),
                            (uu.min() + x0, vv.min() + y0, uu.max() + x0 + 1, vv.max() + y0 + 1), n))
        return out

    def __call__(self, frame: np.ndarray, predictions: np.ndarray | None = None):
        """Blobs of one frame: centroids (n, 2), boxes (n, 4), areas (n,) in original pixels.

        ``predictions``: ``(positions (k, 2), last blob areas (k,))`` of tracked vehicles
        (original pixels).  A blob that contains two or more predicted positions and is
        larger than ``split_growth`` times the largest of those vehicles' last blobs is one
        that vehicles merged into (a queue, vehicles passing close): its pixels are split
        by nearest prediction.  (The growth test keeps a spurious track that sits on a
        fragment of a vehicle from cutting that vehicle in two.)
        """
        cv2 = self.cv2
        img = frame if self.scale == 1.0 else cv2.resize(frame, (self.pw, self.ph), interpolation=cv2.INTER_AREA)
        if self.normalize:
            img = self._normalise(img)
        # standing vehicles: the model must not learn them (they would fade into the
        # background); their boxes are fed from the last road image instead, and their
        # presence is checked against it below
        held = self._standing(predictions)
        if self.bg_img is None:
            self.bg_img = img.copy()
        img_in = img
        if held:
            img_in = img.copy()
            for (x0, y0, x1, y1), _ in held:
                img_in[y0:y1, x0:x1] = self.bg_img[y0:y1, x0:x1]
        m = self.bg.apply(img_in)
        _, fg = cv2.threshold(m, 254, 255, cv2.THRESH_BINARY)  # shadows (127) are not foreground
        if self.roi is not None:
            fg = cv2.bitwise_and(fg, self.roi)
        if self.k_open is not None:
            fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, self.k_open)
        if self.shadow_join and self.k_close is not None:
            # dark parts of a vehicle (windscreen, roof glass) come out as "shadow": take
            # shadow pixels next to foreground into the blob, so they do not split it
            _, sh = cv2.threshold(m, 100, 255, cv2.THRESH_BINARY)  # foreground or shadow
            near = cv2.dilate(fg, self.k_close)
            fg = cv2.bitwise_or(fg, cv2.bitwise_and(sh, near))
        if self.k_close is not None:
            fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, self.k_close)
        self.last_mask = fg  # for inspection (the array of this frame, not a copy)
        held_out = self._held_detections(img, held)
        # the road image: every pixel that is neither foreground nor under a held vehicle
        free = cv2.bitwise_not(cv2.dilate(fg, self.k_close) if self.k_close is not None else fg)
        for (x0, y0, x1, y1), _ in held:
            free[y0:y1, x0:x1] = 0
        cv2.copyTo(img, free, self.bg_img)
        n, labels, stats, cents = cv2.connectedComponentsWithStats(fg, connectivity=8)
        inside: dict[int, list] = {}
        prev_area: dict[int, float] = {}
        if predictions is not None and len(predictions[0]) >= 2 and n > 1:
            pp = np.asarray(predictions[0], dtype=np.float64) * self.scale
            pa = np.asarray(predictions[1], dtype=np.float64) * self.scale ** 2
            pi = np.round(pp).astype(np.int64)
            ok = (pi[:, 0] >= 0) & (pi[:, 0] < self.pw) & (pi[:, 1] >= 0) & (pi[:, 1] < self.ph)
            for j in np.flatnonzero(ok):
                lab = int(labels[pi[j, 1], pi[j, 0]])
                if lab:
                    inside.setdefault(lab, []).append(pp[j])
                    prev_area[lab] = max(prev_area.get(lab, 0.0), float(pa[j]))
        out_c, out_b, out_a = [], [], []
        for k in range(1, n):
            a = stats[k, cv2.CC_STAT_AREA]
            if a < self.min_area:
                continue
            x, y, w, h = stats[k, :4]
            preds = inside.get(k, [])
            if len(preds) >= 2 and a > self.split_growth * prev_area[k]:  # merged: split by nearest prediction
                pts = np.argwhere(labels[y:y + h, x:x + w] == k)[:, ::-1].astype(np.float64) + (x, y)
                pr = np.asarray(preds)
                d2 = ((pts[:, None, :] - pr[None, :, :]) ** 2).sum(-1)
                part = d2.argmin(1)
                for j in range(pr.shape[0]):
                    q = pts[part == j]
                    if q.shape[0] < self.min_area / 2:
                        continue
                    lo, hi = q.min(0), q.max(0) + 1
                    out_c.append(q.mean(0))
                    out_b.append((lo[0], lo[1], hi[0], hi[1]))
                    out_a.append(q.shape[0])
                continue
            if a > self.max_area:
                continue
            sub = (labels[y:y + h, x:x + w] == k).astype(np.uint8)
            (_, _), (rw, rh), _ = cv2.minAreaRect(cv2.findNonZero(sub))
            rw, rh = max(rw, 1.0), max(rh, 1.0)
            if max(rw, rh) / min(rw, rh) > self.max_aspect or a / (rw * rh) < self.min_fill:
                continue
            out_c.append(cents[k])
            out_b.append((x, y, x + w, y + h))
            out_a.append(a)
        for c, b, a in held_out:
            out_c.append(c)
            out_b.append(b)
            out_a.append(a)
        if not out_c:
            return np.empty((0, 2)), np.empty((0, 4)), np.empty(0)
        inv = 1.0 / self.scale
        return (np.asarray(out_c, np.float64) * inv, np.asarray(out_b, np.float64) * inv,
                np.asarray(out_a, np.float64) * inv * inv)


# ----------------------------------------------------------------------------- streaming
class _Stream:
    """Shared engine of read / iter_frames_detections / iter_chunks."""

    def __init__(self, path, opts: dict):
        import cv2

        self.o = _options(opts)
        self.path = Path(path)
        self.homography: Homography | None = resolve_homography(opts.get("homography"))
        self.cap = _open_capture(path)
        w = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = opts.get("fps") or self.cap.get(cv2.CAP_PROP_FPS)
        if not (fps and math.isfinite(fps) and fps > 0):
            fps = 25.0
            self.fps_source = "assumed"
        else:
            self.fps_source = "option" if opts.get("fps") else "container"
        self.fps = float(fps)
        self.expected = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.size = (w, h)
        self.roi_spec = opts.get("roi")
        self.detector: _Detector | None = None
        self.clock = _Clock(self.fps)
        self.frames = 0
        self.blobs = 0
        self.next_id = 1
        self.dropped_stationary = 0
        self.dropped_flicker = 0
        self.dropped_flicker_blobs = 0
        self.dropped_stationary_blobs = 0
        self.t_first = self.t_last = None

    def _init_detector(self, frame: np.ndarray) -> None:
        h, w = frame.shape[:2]
        self.size = (w, h)
        roi = _load_roi(self.roi_spec, self.size)
        self.detector = _Detector(self.size, self.o, roi)

    def frames_blobs(self, predict=None) -> Iterator[FrameBlobs]:
        """Blobs per frame; ``predict(t) -> (k, 2)`` supplies tracked positions for splitting."""
        import cv2

        cap = self.cap
        try:
            while True:
                ok, frame = cap.read()
                if not ok or frame is None:
                    break
                if self.detector is None:
                    self._init_detector(frame)
                t = self.clock(self.frames, cap.get(cv2.CAP_PROP_POS_MSEC))
                c, b, a = self.detector(frame, None if predict is None else predict(t))
                if self.t_first is None:
                    self.t_first = t
                self.t_last = t
                self.blobs += len(a)
                fb = FrameBlobs(self.frames, t, c, b, a)
                self.frames += 1
                yield fb
        finally:
            cap.release()
        if self.frames == 0:
            raise FormatError(f"video '{self.path}' has no decodable frames (empty or corrupt)")

    def associator(self) -> Associator:
        w, h = self.size
        diag = math.hypot(w, h)
        o = self.o
        dm = o["death_misses"]
        if dm is None:
            dm = max(3, int(round(0.4 * self.fps)))
        def px(name):
            return float(o[name]) if o[name] is not None else o[name + "_frac"] * diag

        return Associator(
            gate=px("gate"),
            gate_rate=px("gate_rate"),
            max_speed=px("max_speed"),
            birth_hits=int(o["birth_hits"]),
            death_misses=int(dm),
            tentative_misses=int(o["tentative_misses"]),
        )

    def anchor(self, c: np.ndarray, b: np.ndarray) -> np.ndarray:
        if self.o["anchor"] == "bottom":
            return np.column_stack([(b[:, 0] + b[:, 2]) / 2, b[:, 3]])
        return c

    def to_output(self, det: Detections, payload: np.ndarray) -> tuple[Detections, np.ndarray, np.ndarray]:
        """Drop stationary tracks, apply the homography; payload: box (4), anchor pixel (2)."""
        if len(det):
            keep = self._plausible(det.track_id, det.t, payload[:, 4:6])
            det, payload = det.take(keep), payload[keep]
        boxes = payload[:, :4]
        px = payload[:, 4:6]
        x, y = det.x, det.y
        ids = det.track_id
        if len(det):  # contiguous output ids "1", "2", ... (dropped tracks leave no gaps)
            uniq, inv = np.unique(ids.astype(str), return_inverse=True)
            order = np.argsort([int(u) for u in uniq])
            rank = np.empty(uniq.size, np.int64)
            rank[order] = np.arange(uniq.size)
            ids = np.array([str(self.next_id + r) for r in range(uniq.size)], dtype=object)[rank[inv]]
            self.next_id += uniq.size
        if self.homography is not None:
            x, y = self.homography.apply(px[:, 0], px[:, 1])
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
                raise InputError("the homography maps tracked pixels to infinity (points beyond its horizon): check the calibration")
        return Detections.from_arrays(det.t, ids, x, y, source=self.path.name), boxes, px

    def _plausible(self, ids: np.ndarray, t: np.ndarray, px: np.ndarray) -> np.ndarray:
        """Row mask of tracks that look like vehicles: the pixel path spans at least
        ``min_travel`` of the diagonal and the track was seen in at least ``min_hit_ratio``
        of the frames of its life.  The others are counted by reason."""
        _, inv = np.unique(ids.astype(str), return_inverse=True)
        k = inv.max() + 1
        lo = np.full((k, 2), np.inf)
        hi = np.full((k, 2), -np.inf)
        np.minimum.at(lo, inv, px)
        np.maximum.at(hi, inv, px)
        t0 = np.full(k, np.inf)
        t1 = np.full(k, -np.inf)
        np.minimum.at(t0, inv, t)
        np.maximum.at(t1, inv, t)
        hits = np.bincount(inv, minlength=k)
        moving = np.hypot(*(hi - lo).T) >= self.o["min_travel"] * math.hypot(*self.size)
        steady = hits >= self.o["min_hit_ratio"] * (np.round((t1 - t0) * self.fps) + 1)
        self.dropped_stationary += int((~moving).sum())
        self.dropped_stationary_blobs += int((~moving[inv]).sum())
        flick = moving & ~steady
        self.dropped_flicker += int(flick.sum())
        self.dropped_flicker_blobs += int(flick[inv].sum())
        ok = moving & steady
        return ok[inv]

    def summary(self, assoc: Associator) -> dict:
        r = assoc.report
        d = self.detector
        s = {
            "source": self.path.name,
            "frames": self.frames,
            "frames_expected": self.expected,
            "frames_missing": max(0, self.expected - self.frames),  # truncated or damaged file
            "fps": self.fps,
            "fps_source": self.fps_source,
            "duration": (self.t_last - self.t_first) if self.frames else 0.0,
            "time_source": self.clock.source,
            "timestamps_nonmonotonic": self.clock.nonmonotonic,
            "frame_size": list(self.size),
            "processing_size": [d.pw, d.ph] if d else None,
            "subtractor": self.o["subtractor"],
            "blobs": self.blobs,
            "tracks": r.tracks_confirmed - self.dropped_stationary - self.dropped_flicker,
            "tracks_dropped_unconfirmed": r.tracks_dropped_unconfirmed,
            "blobs_dropped_unconfirmed": r.points_dropped_unconfirmed,
            "tracks_dropped_stationary": self.dropped_stationary,
            "blobs_dropped_stationary": self.dropped_stationary_blobs,
            "tracks_dropped_intermittent": self.dropped_flicker,
            "blobs_dropped_intermittent": self.dropped_flicker_blobs,
            "detections": r.points_in_tracks - self.dropped_stationary_blobs - self.dropped_flicker_blobs,
            "units": "m" if self.homography is not None else "px",
        }
        if self.homography is not None:
            s["homography_rms_error"] = self.homography.rms_error
        return s


def iter_frames_detections(path, **options) -> Iterator[FrameBlobs]:
    """Yield the blobs of every frame (no association); constant memory."""
    yield from _Stream(path, options).frames_blobs()


def _run(path, options, chunk_frames: int | None):
    st = _Stream(path, options)
    assoc: Associator | None = None

    extent: dict[str, np.ndarray] = {}  # confirmed track -> (umin, vmin, umax, vmax) so far
    standing_since: dict[str, float] = {}
    min_path = st.o["min_travel"] * math.hypot(*st.size)
    max_hold = float(st.o["max_hold"])

    def predict(t):
        if assoc is None:
            return None
        pos, pay = assoc.predict(t, with_payload=True)
        if not pay.size:
            return pos, np.empty(0)
        speed = np.hypot(*assoc.velocities().T)
        # only vehicles that came from somewhere may be held, and not for ever: a blob that
        # never moved (a lighting artefact) must not be shielded from the background model
        for j, tid in enumerate(assoc.live_ids()):
            e = extent.get(tid)
            if e is None or math.hypot(e[2] - e[0], e[3] - e[1]) < min_path:
                speed[j] = np.inf
                continue
            if speed[j] * st.detector.scale < st.detector.stand_speed:
                if t - standing_since.setdefault(tid, t) > max_hold:
                    speed[j] = np.inf
            else:
                standing_since.pop(tid, None)
        return pos, pay[:, 6], pay[:, :4], speed

    for fb in st.frames_blobs(predict):
        if assoc is None:
            assoc = st.associator()
        px = st.anchor(fb.centroids, fb.boxes)
        ids = assoc.step(fb.t, px, payload=np.column_stack([fb.boxes, px, fb.areas]))
        for tid, (u, v) in zip(ids, px):
            if tid:
                e = extent.get(tid)
                if e is None:
                    extent[tid] = np.array([u, v, u, v])
                else:
                    e[0], e[1], e[2], e[3] = min(e[0], u), min(e[1], v), max(e[2], u), max(e[3], v)
        if chunk_frames and st.frames % chunk_frames == 0:
            det, pay = assoc.drain(with_payload=True)
            if len(det):
                yield st.to_output(det, pay)
    det, pay = assoc.finish(with_payload=True)
    if len(det) or not chunk_frames:
        yield st.to_output(det, pay)
    return st.summary(assoc)


def iter_chunks(path, *, chunk_frames: int = 500, **options) -> Iterator[Detections]:
    """Yield :class:`Detections` of the tracks that ended, every ``chunk_frames`` frames.

    Memory stays bounded by the live tracks.  The summary is the generator's return value
    (``StopIteration.value``) for callers that drive it by hand.
    """
    if int(chunk_frames) < 1:
        raise UsageError(f"chunk_frames must be >= 1 (got {chunk_frames})")
    gen = _run(path, options, int(chunk_frames))
    while True:
        try:
            det, _, _ = next(gen)
        except StopIteration as stop:
            return stop.value
        yield det


def read(path, *, homography=None, roi=None, subtractor: str = "mog2", **options) -> VideoResult:
    """Read a video into tracks; see the module docstring and :data:`DEFAULTS`.

    ``homography``: anything :func:`tracelab.ingest.homography.resolve` accepts (point string,
    calibration file, 3x3 matrix); ``roi``: a mask image path, a polygon ``"u,v;u,v;..."``
    or an (h, w) array.  Returns a :class:`VideoResult` (detections sorted by track, then
    time; ``source`` is the file name).
    """
    gen = _run(path, dict(options, homography=homography, roi=roi, subtractor=subtractor), None)
    parts = []
    while True:
        try:
            parts.append(next(gen))
        except StopIteration as stop:
            summary = stop.value
            break
    det, boxes, px = parts[-1]
    return VideoResult(det, boxes, px, summary["frames"], summary)

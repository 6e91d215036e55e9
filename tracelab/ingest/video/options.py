"""Video importer options, capture opening, ROI masks and the frame clock."""

from __future__ import annotations

import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from tracelab.errors import FormatError, InputError, UsageError

# FFmpeg reports decode errors ("moov atom not found", "error while decoding MB") on stderr:
# at level 16 (errors) they are captured around each decode call (FFmpegLog) and counted in
# the summary, never printed.  Read by OpenCV when FFmpeg is first used, so set at import;
# a user's own OPENCV_FFMPEG_LOGLEVEL is respected.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "16")

__all__ = ["SUFFIXES", "SUBTRACTORS", "DEFAULTS", "check_options", "open_capture", "load_roi", "Clock", "FFmpegLog"]


class FFmpegLog:
    """Captures what FFmpeg / OpenCV's log write on file descriptors 1 and 2 during
    ``with log:`` blocks (each decode call), so that decode errors are counted instead of
    printed (OpenCV logs FFmpeg's messages as ``[OPENCV:FFMPEG:16] ...``)."""

    MAX_BYTES = 1 << 20
    FDS = (1, 2)

    def __init__(self):
        self.tmp = tempfile.TemporaryFile()
        self.saved: list[int] = []

    def __enter__(self):
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (AttributeError, ValueError, OSError):
                pass
        self.saved = [os.dup(fd) for fd in self.FDS]
        for fd in self.FDS:
            os.dup2(self.tmp.fileno(), fd)
        return self

    def __exit__(self, *exc):
        for fd, saved in zip(self.FDS, self.saved):
            os.dup2(saved, fd)
            os.close(saved)
        self.saved = []
        return False

    def lines(self) -> list[str]:
        """Every line captured so far (at most :data:`MAX_BYTES` of them), then closes the file."""
        self.tmp.seek(0)
        text = self.tmp.read(self.MAX_BYTES).decode(errors="replace")
        self.tmp.close()
        return [ln.strip() for ln in text.splitlines() if ln.strip()]

#: the background subtractors (``subtractor`` option, ``--subtractor``)
SUBTRACTORS = ("mog2", "knn", "running")

SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".m4v", ".webm")

#: Detection and tracking defaults; sizes are fractions of the frame (area or diagonal).
DEFAULTS = dict(
    subtractor="mog2",  # or "knn", or "running" (ingest/video/background.py: a running mean, ~7x cheaper)
    history=500,  # frames the background model remembers
    var_threshold=None,  # MOG2 varThreshold (default 25) / KNN dist2Threshold (default 400)
    background_ratio=0.5,  # MOG2: a standing object joins the background after about
    #                        -ln(ratio) * history frames (OpenCV's 0.9: 0.1 * history)
    deviations=4.0,  # running: foreground beyond this many mean absolute deviations of the pixel ...
    noise_floor=15.0,  # ... and beyond this many grey levels (largest channel difference)
    foreground_rate=0.1,  # running: foreground pixels are learned at this fraction of 1 / history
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



def check_options(opts: dict) -> dict:
    unknown = set(opts) - set(DEFAULTS) - {"roi", "homography", "fps", "chunk_frames"}
    if unknown:
        raise UsageError(f"unknown video option(s): {', '.join(sorted(unknown))}")
    o = dict(DEFAULTS)
    o.update({k: v for k, v in opts.items() if v is not None})
    if o["subtractor"] not in SUBTRACTORS:
        raise UsageError(f"subtractor must be one of {', '.join(SUBTRACTORS)} (got '{o['subtractor']}')")
    if o["anchor"] not in ("centroid", "bottom"):
        raise UsageError(f"anchor must be 'centroid' or 'bottom' (got '{o['anchor']}')")
    for k in ("min_area", "max_area", "open_size", "close_size", "gate_frac", "gate_rate_frac", "max_speed_frac",
              "min_fill", "min_travel", "min_hit_ratio", "split_growth", "gate", "gate_rate", "max_speed",
              "stand_speed", "max_hold", "deviations", "noise_floor", "foreground_rate"):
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


def open_capture(path):
    # lazy: OpenCV is heavy and only needed for video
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
    # FFmpeg's own complaints ("moov atom not found") are captured: the one-line error
    # below says it all
    log = FFmpegLog()
    with log:
        # one decoding thread: FFmpeg then reports its errors inside the read calls, where they are captured
        cap = cv2.VideoCapture(str(p), cv2.CAP_ANY, [cv2.CAP_PROP_N_THREADS, 1])
    log.lines()
    if not cap.isOpened():
        cap.release()
        raise FormatError(f"cannot decode video '{p}': not a video OpenCV/FFmpeg can read, or corrupt")
    return cap


def load_roi(roi, size: tuple[int, int]) -> np.ndarray | None:
    """ROI mask (h, w) uint8 at the original frame size, from an image path or a polygon."""
    # lazy: OpenCV is heavy and only needed for video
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


class Clock:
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

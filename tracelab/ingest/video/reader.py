"""Video streaming engine: frames -> blobs -> associated tracks -> Detections."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from tracelab.data.detections import Detections
from tracelab.errors import FormatError, InputError, UsageError
from tracelab.ingest.associate import Associator
from tracelab.ingest.homography import Homography
from tracelab.ingest.homography import resolve as resolve_homography
from tracelab.ingest.video.detector import Detector
from tracelab.ingest.video.options import (
    Clock,
    FFmpegLog,
    check_options,
    load_roi,
    open_capture,
)

__all__ = ["VideoResult", "FrameBlobs", "Stream", "read", "iter_frames_detections", "iter_chunks", "CHUNK_FRAMES"]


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


# ----------------------------------------------------------------------------- streaming
class Stream:
    """Shared engine of read / iter_frames_detections / iter_chunks."""

    def __init__(self, path, opts: dict):
        # lazy: OpenCV is heavy and only needed for video
        import cv2

        self.o = check_options(opts)
        self.path = Path(path)
        self.homography: Homography | None = resolve_homography(opts.get("homography"))
        self.cap = open_capture(path)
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
        self.detector: Detector | None = None
        self.clock = Clock(self.fps)
        self.frames = 0
        self.blobs = 0
        self.next_id = 1
        self.dropped_stationary = 0
        self.dropped_flicker = 0
        self.dropped_flicker_blobs = 0
        self.dropped_stationary_blobs = 0
        self.t_first = self.t_last = None
        self.decoder_messages: list[str] = []

    def _init_detector(self, frame: np.ndarray) -> None:
        h, w = frame.shape[:2]
        self.size = (w, h)
        roi = load_roi(self.roi_spec, self.size)
        self.detector = Detector(self.size, self.o, roi)

    def frames_blobs(self, predict=None) -> Iterator[FrameBlobs]:
        """Blobs per frame; ``predict(t) -> (k, 2)`` supplies tracked positions for splitting."""
        # lazy: OpenCV is heavy and only needed for video
        import cv2

        cap = self.cap
        log = FFmpegLog()
        frame = None  # decoded into the same buffer every frame (the detector keeps no reference to it)
        try:
            while True:
                with log:
                    ok, frame = cap.read(frame)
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
            self.decoder_messages = log.lines()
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

    def to_output(self, det: Detections, payload: np.ndarray,
                  ended: dict[str, int] | None = None) -> tuple[Detections, np.ndarray, np.ndarray]:
        """Drop stationary tracks, apply the homography; payload: box (4), anchor pixel (2).

        Output ids are contiguous ("1", "2", ...; dropped tracks leave no gaps) and given
        in the order the tracks ended: by ``ended[id]`` (the frame at which the associator
        ended the track; absent: alive at the end of the video), then by the associator's
        id.  A track is emitted whole once it has ended, so the ids do not depend on how
        the stream is cut into chunks."""
        ended = {} if ended is None else ended
        if len(det):
            keep = self._plausible(det.track_id, det.t, payload[:, 4:6])
            det, payload = det.take(keep), payload[keep]
        boxes = payload[:, :4]
        px = payload[:, 4:6]
        x, y = det.x, det.y
        ids = det.track_id
        if len(det):
            uniq, inv = np.unique(ids.astype(str), return_inverse=True)
            order = sorted(range(uniq.size), key=lambda j: (ended.get(uniq[j], math.inf), int(uniq[j])))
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
        s["decode_errors"] = len(self.decoder_messages)
        s["warnings"] = self.warnings(s)
        return s

    def warnings(self, s: dict) -> list[str]:
        """What the human summary must show: lost frames, decode errors, repaired stamps."""
        out = []
        name = self.path.name
        if s["frames_missing"]:
            out.append(f"{name}: decoded {s['frames']} of the {s['frames_expected']} frames the container lists "
                       f"({s['frames_missing']} lost: truncated or damaged video)")
        if s["decode_errors"]:
            out.append(f"{name}: the decoder reported {s['decode_errors']} error(s) (damaged frames were concealed or "
                       f"dropped; detections near them may be wrong), first: {self.decoder_messages[0][:160]}")
        if s["timestamps_nonmonotonic"]:
            out.append(f"{name}: {s['timestamps_nonmonotonic']} frame timestamps missing or not increasing, replaced by "
                       "previous + 1/fps")
        return out


def iter_frames_detections(path, **options) -> Iterator[FrameBlobs]:
    """Yield the blobs of every frame (no association); constant memory."""
    yield from Stream(path, options).frames_blobs()


def _run(path, options, chunk_frames: int | None):
    st = Stream(path, options)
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

    live: set[str] = set()  # confirmed tracks alive after the last frame
    ended: dict[str, int] = {}  # confirmed track -> frame at which it ended (until emitted)

    def emit(det: Detections, pay: np.ndarray):
        out = st.to_output(det, pay, ended)
        for tid in np.unique(det.track_id.astype(str)) if len(det) else ():
            ended.pop(tid, None)
            extent.pop(tid, None)
            standing_since.pop(tid, None)
        return out

    for fb in st.frames_blobs(predict):
        if assoc is None:
            assoc = st.associator()
        px = st.anchor(fb.centroids, fb.boxes)
        ids = assoc.step(fb.t, px, payload=np.column_stack([fb.boxes, px, fb.areas]))
        now = set(assoc.live_ids())
        for tid in live - now:
            ended[tid] = fb.index
        live = now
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
                yield emit(det, pay)
    det, pay = assoc.finish(with_payload=True)
    if len(det) or not chunk_frames:
        yield emit(det, pay)
    return st.summary(assoc)


#: frames between two chunks of :func:`iter_chunks` (and of the facade's video stream)
CHUNK_FRAMES = 500


def iter_chunks(path, *, chunk_frames: int = CHUNK_FRAMES, **options) -> Iterator[Detections]:
    """Yield :class:`Detections` of the tracks that ended, every ``chunk_frames`` frames.

    Memory stays bounded by the live tracks.  The tracker keeps its state across chunks
    and every track is emitted whole, once it has ended, so the concatenated chunks equal
    :func:`read`'s detections (ids included) whatever ``chunk_frames`` is.  The summary is
    the generator's return value (``StopIteration.value``) for callers that drive it by hand.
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


def read(path, *, homography=None, roi=None, subtractor: str | None = None, **options) -> VideoResult:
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

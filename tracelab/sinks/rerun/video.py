"""The video overlay on the ``frame`` timeline: ``/video/frame`` (``AssetVideo`` +
``VideoFrameReference`` when Rerun decodes the codec, else JPEG ``EncodedImage`` frames) and
``/video/tracks`` (``Points2D`` centroids with track-id labels + ``Boxes2D``, one row per frame)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tracelab.errors import UsageError
from tracelab.sinks.rerun.inputs import VideoInput


def log_video(rec, video: VideoInput) -> dict:
    """Log the frames (when the file is given and ``embed``) and the per-frame detections."""
    import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

    info: dict = {"frames": "none"}
    frame = np.asarray(video.frame, dtype=np.int64)
    if video.path is not None and video.embed:
        info = _video_frames(rec, video)
    if frame.size == 0:
        return info
    order = np.argsort(frame, kind="stable")
    f_sorted = frame[order]
    frames, counts = np.unique(f_sorted, return_counts=True)
    xy = np.stack([np.asarray(video.x)[order], np.asarray(video.y)[order]], axis=1).astype(np.float32)
    labels = None if video.track_id is None else np.asarray(video.track_id).astype(str)[order].tolist()
    cols = [*rr.Points2D.columns(positions=xy, labels=labels, radii=np.full(len(xy), 3.0, np.float32)).partition(counts)]
    if video.boxes is not None:
        b = np.asarray(video.boxes, dtype=np.float64)[order]
        centers = 0.5 * (b[:, :2] + b[:, 2:])
        half = 0.5 * np.abs(b[:, 2:] - b[:, :2])
        cols += [*rr.Boxes2D.columns(centers=centers.astype(np.float32), half_sizes=half.astype(np.float32)).partition(counts)]
    rec.send_columns("video/tracks", indexes=[rr.TimeColumn("frame", sequence=frames)], columns=cols)
    return info


def _video_frames(rec, video: VideoInput) -> dict:
    import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

    path = Path(video.path)
    if not path.is_file():
        raise UsageError(f"video file not found: {path}")
    asset = rr.AssetVideo(path=str(path))
    try:
        ts = asset.read_frame_timestamps_nanos()
    except RuntimeError:  # a codec Rerun cannot decode (e.g. mp4v): store JPEG frames
        return _jpeg_frames(rec, video, path)
    rec.log("video/frame", asset, static=True)
    rec.send_columns("video/frame", indexes=[rr.TimeColumn("frame", sequence=np.arange(len(ts)))],
                     columns=rr.VideoFrameReference.columns_nanos(ts))
    return {"frames": "asset", "count": len(ts)}


def _jpeg_frames(rec, video: VideoInput, path: Path) -> dict:
    import cv2  # lazy: OpenCV is heavy and optional (video input only)
    import rerun as rr  # lazy: rerun is heavy (~0.5 s) and optional for the rest of tracelab

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise UsageError(f"cannot open video {path}")
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        step = max(1, int(video.frame_step), -(-n // max(1, int(video.max_frames))) if n > 0 else 1)
        blobs, index = [], []
        scale = 1.0
        i = 0
        while len(blobs) < video.max_frames:
            ok = cap.grab()
            if not ok:
                break
            if i % step == 0:
                ok, img = cap.retrieve()
                if not ok:
                    break
                h, w = img.shape[:2]
                scale = min(1.0, video.max_width / float(w))
                if scale < 1.0:
                    img = cv2.resize(img, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(video.jpeg_quality)])
                if ok:
                    blobs.append(buf.tobytes())
                    index.append(i)
            i += 1
    finally:
        cap.release()
    if not blobs:
        return {"frames": "none"}
    if scale < 1.0:  # show the downscaled frames over the original pixel coordinates
        rec.log("video/frame", rr.Transform3D(scale=[1.0 / scale, 1.0 / scale, 1.0]), static=True)
    rec.send_columns(
        "video/frame", indexes=[rr.TimeColumn("frame", sequence=np.asarray(index, dtype=np.int64))],
        columns=rr.EncodedImage.columns(blob=blobs, media_type=["image/jpeg"] * len(blobs)),
    )
    return {"frames": "jpeg", "count": len(blobs), "step": step, "scale": scale}

"""Video importer: moving blobs from a fixed camera, associated into tracks.

Pipeline, one frame at a time (frames are streamed, never held: memory is constant in
the video's length)::

    frame --exposure normalisation--> background subtraction (MOG2 | KNN | running mean)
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
  any resolution.  Coordinates are reported in the original pixels (a processing pixel's
  centre is mapped to the centre of the original pixels it covers).  ``max_width=320``
  processes 640x480 at half the resolution, 2.3-2.5x faster (``bench/video.py``), with
  tracks as good on the clips of ``bench/video_quality.py`` (README, "Faster video").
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

from tracelab.ingest.video.detector import Detector
from tracelab.ingest.video.options import (
           DEFAULTS,
           SUFFIXES,
           Clock,
           check_options,
           load_roi,
           open_capture,
)
from tracelab.ingest.video.reader import (
           CHUNK_FRAMES,
           FrameBlobs,
           Stream,
           VideoResult,
           iter_chunks,
           iter_frames_detections,
           read,
)

__all__ = ["CHUNK_FRAMES", "VideoResult", "FrameBlobs", "read", "iter_frames_detections", "iter_chunks", "SUFFIXES", "DEFAULTS",
           "Clock", "Detector", "Stream", "check_options", "load_roi", "open_capture"]

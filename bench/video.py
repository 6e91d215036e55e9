"""Video importer benchmark: frames per second on one core, memory against video length.

Renders 640x480 synthetic traffic videos (tracelab.synth.videosim, simulator traffic) of
``--seconds`` and of three times as long, then ingests each in a fresh process pinned to
one CPU (``os.sched_setaffinity``) with ``cv2.setNumThreads(1)``, and reports ingest
frames per second (decode + detection + tracking) and the peak RSS of each run.

Targets (issue 6): >= 60 frames/s at 640x480 on one core; peak memory constant in the
video's length (long/short ratio close to 1).  Each video is also ingested through the
importer facade (``tracelab.ingest.iter_chunks``, chunks discarded as ``tracelab ingest
--output`` does): its peak (VmHWM) must not grow with the length (issue 14), whereas
``read`` holds every detection by design.

    python bench/video.py [--seconds 30] [--fps 20] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CHILD = r"""
import json, os, resource, sys, time
os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
import cv2
cv2.setNumThreads(1)
from tracelab.ingest.video import read
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
res = read(sys.argv[1])
dt = time.perf_counter() - t0
print(json.dumps({"frames": res.frames, "seconds": dt, "fps": res.frames / dt, "tracks": res.summary["tracks"],
                  "detections": len(res.detections), "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "rss_after_import_mb": rss0 / 1024}))
"""

STREAM_CHILD = r"""
import json, os, sys, time
os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
import cv2
cv2.setNumThreads(1)
from tracelab import ingest
t0 = time.perf_counter()
n = 0
for chunk in ingest.iter_chunks(sys.argv[1]):
    n += len(chunk)
hwm = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:")).split()[1]
print(json.dumps({"seconds": time.perf_counter() - t0, "detections": n, "peak_rss_mb": int(hwm) / 1024}))
"""


def render(path: Path, seconds: float, fps: float, seed: int) -> dict:
    from tracelab.synth.simulate import simulate
    from tracelab.synth.videosim import render_video

    n = max(8, int(seconds * 0.8))  # about 0.8 vehicles entering per second over 4 approaches
    sim = simulate(n, seed=seed, approaches=4, realistic=True)
    t0 = time.perf_counter()
    truth = render_video(path, sim, size=(640, 480), bounds=(-30, 30, -22.5, 22.5), fps=fps,
                         duration=seconds, seed=seed)
    return {"frames": truth.frames, "render_s": time.perf_counter() - t0, "vehicles": len(set(truth.track_id)),
            "mb": path.stat().st_size / 1e6}


def ingest(path: Path, child: str = CHILD) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1]) + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", child, str(path)], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=30.0, help="length of the short video [s]")
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--keep", default=None, help="directory to keep the rendered videos in")
    a = p.parse_args(argv)
    tmp = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="tracelab-bench-video-"))
    tmp.mkdir(parents=True, exist_ok=True)
    rows = {}
    for name, secs in (("short", a.seconds), ("long", 3 * a.seconds)):
        path = tmp / f"{name}.mp4"
        r = render(path, secs, a.fps, seed=7)
        print(f"rendered {name}: {r['frames']} frames 640x480, {r['vehicles']} vehicles, {r['mb']:.1f} MB "
              f"in {r['render_s']:.1f} s", flush=True)
        rows[name] = {**r, **ingest(path), "stream": ingest(path, STREAM_CHILD)}
    for name, r in rows.items():
        print(f"{name:5s}: {r['frames']:5d} frames  ingest {r['fps']:6.1f} frames/s on one core  "
              f"({r['seconds']:.1f} s, {r['tracks']} tracks, {r['detections']} detections)  "
              f"peak RSS {r['peak_rss_mb']:.0f} MB (after imports {r['rss_after_import_mb']:.0f} MB)")
    s, l = rows["short"], rows["long"]
    print(f"target >= 60 frames/s: short {s['fps']:.0f} ({s['fps'] / 60:.2f}x), long {l['fps']:.0f} ({l['fps'] / 60:.2f}x)")
    print(f"peak RSS long/short = {l['peak_rss_mb'] / s['peak_rss_mb']:.3f} for {l['frames'] / s['frames']:.1f}x the frames "
          f"(growth {l['peak_rss_mb'] - s['peak_rss_mb']:+.1f} MB)")
    ss, ls = s["stream"], l["stream"]
    print(f"streamed through ingest.iter_chunks: peak RSS (VmHWM) short {ss['peak_rss_mb']:.1f} MB, long "
          f"{ls['peak_rss_mb']:.1f} MB, long/short = {ls['peak_rss_mb'] / ss['peak_rss_mb']:.3f} "
          f"(growth {ls['peak_rss_mb'] - ss['peak_rss_mb']:+.1f} MB for {ls['detections'] - ss['detections']} more detections)")
    if not a.keep:
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Video importer benchmark: frames per second on one core, per-phase profile, memory against length.

Renders 640x480 synthetic traffic videos (tracelab.synth.videosim, simulator traffic) of
``--seconds`` and of three times as long, then ingests each in a fresh process pinned to
one CPU (``os.sched_setaffinity``) with ``cv2.setNumThreads(1)`` and FFmpeg on one
thread, and reports ingest frames per second (decode + detection + tracking + table) from
the process's CPU time (``time.process_time``: what the ingest itself used, whatever else
runs on the machine) and from the wall clock, best of ``--repeat`` runs.

``--baseline TREE`` ingests the same videos with another checkout of tracelab (e.g. a
``git worktree add ../base main``) in the same run, runs of the two trees interleaved so
that both see the same load, and prints the ratio; ``--profile`` adds a per-phase profile
of one ingest per tree (cProfile: decode, exposure normalisation, background subtractor,
morphology, connected components, blob filtering, association, homography, table).
``--options JSON`` are the ``read()`` options of this tree's figure and of the baseline's
(e.g. ``'{"subtractor": "running"}'``: the running model before and after a change).
``--variant NAME=JSON`` adds this tree with ``read()`` options (e.g. ``half='{"max_width":
320}'``: detection at half the resolution), interleaved the same way.

Targets: issue 15: >= 200 frames/s at 640x480 on one core (issue 6: >= 60); peak memory
constant in the video's length (long/short ratio close to 1); streamed through the
importer facade (``tracelab.ingest.iter_chunks``, chunks discarded as ``tracelab ingest
--output`` does) the peak (VmHWM) must not grow with the length (issue 14), whereas
``read`` holds every detection by design.

    python bench/video.py [--seconds 30] [--fps 20] [--repeat 3] [--baseline TREE] [--options JSON] [--variant NAME=JSON] [--profile] [--keep DIR]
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

TARGET_FPS = 200.0

PIN = r"""
import os
os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
import cv2
cv2.setNumThreads(1)
"""

CHILD = PIN + r"""
import json, resource, sys, time
from tracelab.ingest.video import read
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0, c0 = time.perf_counter(), time.process_time()
res = read(sys.argv[1], **json.loads(sys.argv[2]))
dt, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({"frames": res.frames, "seconds": dt, "cpu": cpu, "fps": res.frames / dt, "fps_cpu": res.frames / cpu,
                  "tracks": res.summary["tracks"], "detections": len(res.detections),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "rss_after_import_mb": rss0 / 1024}))
"""

STREAM_CHILD = PIN + r"""
import json, sys, time
from tracelab import ingest
t0 = time.perf_counter()
n = 0
for chunk in ingest.iter_chunks(sys.argv[1]):
    n += len(chunk)
hwm = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:")).split()[1]
print(json.dumps({"seconds": time.perf_counter() - t0, "detections": n, "peak_rss_mb": int(hwm) / 1024}))
"""

# phases of a cProfile run: OpenCV calls by name (their own time), Python code by module
PROFILE_CHILD = PIN + r"""
import cProfile, json, pstats, sys, time
from tracelab.ingest.video import read
opts = json.loads(sys.argv[2])
read(sys.argv[1], **opts)  # warm: imports, first-use costs
pr = cProfile.Profile(time.process_time)  # CPU time: the machine may be busy
c0 = time.process_time()
pr.enable()
res = read(sys.argv[1], **opts)
pr.disable()
cpu = time.process_time() - c0
CV = {"read": "decode", "grab": "decode", "retrieve": "decode", "resize": "resize / colour",
      "cvtColor": "resize / colour", "LUT": "exposure normalisation", "apply": "background subtractor",
      "morphologyEx": "morphology", "dilate": "morphology", "erode": "morphology", "threshold": "morphology",
      "bitwise_and": "morphology", "bitwise_or": "morphology", "bitwise_not": "morphology", "copyTo": "road image",
      "connectedComponentsWithStatsWithAlgorithm": "connected components", "connectedComponentsWithStats": "connected components",
      "minAreaRect": "blob filtering", "findNonZero": "blob filtering", "absdiff": "blob filtering", "boundingRect": "connected components"}
PY = [("ingest/video/detector.py:_normalise", "exposure normalisation"),
      ("ingest/video/detector.py:normalise", "exposure normalisation"),
      ("ingest/video/background.py", "background subtractor"),
      ("ingest/video/detector.py:sample_quantiles", "exposure normalisation"),
      ("ingest/video/detector.py:_mask", "morphology"), ("ingest/video/detector.py:opened", "morphology"),
      ("ingest/video/detector.py:components", "connected components"),
      ("ingest/video/detector.py:_standing", "standing vehicles"), ("ingest/video/detector.py:_held", "standing vehicles"),
      ("ingest/video/detector.py", "blob filtering"), ("ingest/associate.py", "association"),
      ("ingest/homography.py", "homography"), ("data/", "table"), ("ingest/video/options.py", "decode"),
      ("ingest/video/reader.py", "stream / table (Python)")]
stats = pstats.Stats(pr).stats


def py_phase(fn, name):
    where = fn.replace(os.sep, "/") + ":" + name
    return next((v for k, v in PY if k in where), None)


def phase_of(key, depth=0):
    fn, line, name = key
    if fn == "~":
        cv = name.strip("<>").split("'")[1] if name.startswith("<method '") else name.strip("<>")
        if "cv2." in name or not name.startswith("<method"):
            if cv in CV:
                return CV[cv]
    else:
        p = py_phase(fn, name)
        if p:
            return p
    callers = stats[key][4]
    if not callers or depth > 12:
        return "other"
    # numpy and builtins: charged to the tracelab code that called them (the caller charged most)
    up = max(callers, key=lambda c: callers[c][2])
    return phase_of(up, depth + 1) if up in stats else "other"


phase = {}
for key, (cc, nc, tt, ct, callers) in stats.items():
    k = phase_of(key)
    phase[k] = phase.get(k, 0.0) + tt
total = sum(phase.values())
import tracelab
print(json.dumps({"tree": tracelab.__file__, "frames": res.frames, "cpu": cpu, "phases_ms": {k: 1e3 * v / res.frames for k, v in phase.items()},
                  "total_ms": 1e3 * total / res.frames}))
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


def ingest(path: Path, child: str = CHILD, tree: Path | None = None, opts: dict | None = None) -> dict:
    env = dict(os.environ)
    root = tree or Path(__file__).resolve().parents[1]
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    # run from the tree: ``python -c`` puts the working directory first on sys.path
    out = subprocess.run([sys.executable, "-c", child, str(Path(path).resolve()), json.dumps(opts or {})], capture_output=True, text=True,
                         env=env, cwd=root, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def best(path: Path, trees: dict, repeat: int) -> dict:
    """Best-of-``repeat`` ingest of ``path`` per (tree, options), the runs interleaved."""
    runs: dict[str, list] = {k: [] for k in trees}
    for _ in range(repeat):
        for k, (tree, opts) in trees.items():
            runs[k].append(ingest(path, CHILD, tree, opts))
    out = {}
    for k, rs in runs.items():
        r = dict(min(rs, key=lambda r: r["cpu"]))
        r["fps"] = max(x["fps"] for x in rs)
        r["fps_cpu_all"] = [round(x["fps_cpu"], 1) for x in rs]
        out[k] = r
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=30.0, help="length of the short video [s]")
    p.add_argument("--fps", type=float, default=20.0)
    p.add_argument("--repeat", type=int, default=3, help="ingests per video and tree (best is reported)")
    p.add_argument("--baseline", default=None, help="another tracelab checkout to measure in the same run")
    p.add_argument("--options", default="{}", metavar="JSON",
                   help='read() options of this tree\'s figure (the target line) and of the baseline\'s, e.g. '
                        '\'{"subtractor": "running"}\'')
    p.add_argument("--profile", action="store_true", help="per-phase profile (cProfile) of one ingest per tree")
    p.add_argument("--keep", default=None, help="directory to keep the rendered videos in")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=JSON",
                   help='this tree with read() options, measured in the same run, e.g. half=\'{"max_width": 320}\'')
    a = p.parse_args(argv)
    base_opts = json.loads(a.options)
    trees = {"this": (None, base_opts)}
    for v in a.variant:
        name, _, spec = v.partition("=")
        trees[name] = (None, json.loads(spec))
    if a.baseline:
        base = Path(a.baseline).resolve()
        if not (base / "tracelab" / "ingest" / "video").is_dir():
            print(f"--baseline {a.baseline}: not a tracelab checkout (no tracelab/ingest/video)", file=sys.stderr)
            return 2
        trees["baseline"] = (base, base_opts)
    tmp = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="tracelab-bench-video-"))
    tmp.mkdir(parents=True, exist_ok=True)
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs", flush=True)
    rows = {}
    for name, secs in (("short", a.seconds), ("long", 3 * a.seconds)):
        path = tmp / f"{name}.mp4"
        r = render(path, secs, a.fps, seed=7)
        print(f"rendered {name}: {r['frames']} frames 640x480, {r['vehicles']} vehicles, {r['mb']:.1f} MB "
              f"in {r['render_s']:.1f} s", flush=True)
        rows[name] = {"render": r, "runs": best(path, trees, a.repeat), "stream": ingest(path, STREAM_CHILD)}
        if a.profile and name == "short":
            rows[name]["profile"] = {k: ingest(path, PROFILE_CHILD, t, o) for k, (t, o) in trees.items()}
    for name, row in rows.items():
        for k, r in row["runs"].items():
            print(f"{name:5s} {k:8s}: {r['frames']:5d} frames  {r['fps_cpu']:6.1f} frames/s of CPU time on one core "
                  f"(runs {r['fps_cpu_all']}), {r['fps']:6.1f} by the wall clock  ({r['tracks']} tracks, "
                  f"{r['detections']} detections)  peak RSS {r['peak_rss_mb']:.0f} MB (after imports "
                  f"{r['rss_after_import_mb']:.0f} MB)")
    s, l = rows["short"]["runs"]["this"], rows["long"]["runs"]["this"]
    print(f"target >= {TARGET_FPS:.0f} frames/s (issue 15): short {s['fps_cpu']:.0f} ({s['fps_cpu'] / TARGET_FPS:.2f}x), "
          f"long {l['fps_cpu']:.0f} ({l['fps_cpu'] / TARGET_FPS:.2f}x)")
    for k in trees:
        if k in ("this", "baseline"):
            continue
        vs, vl = rows["short"]["runs"][k], rows["long"]["runs"][k]
        print(f"target >= {TARGET_FPS:.0f} frames/s, {k} {json.dumps(trees[k][1])}: short {vs['fps_cpu']:.0f} "
              f"({vs['fps_cpu'] / TARGET_FPS:.2f}x), long {vl['fps_cpu']:.0f} ({vl['fps_cpu'] / TARGET_FPS:.2f}x); "
              f"{k}/this = {vs['fps_cpu'] / s['fps_cpu']:.2f}x short, {vl['fps_cpu'] / l['fps_cpu']:.2f}x long "
              "(track quality of such settings: bench/video_quality.py)")
    if a.baseline:
        for name in rows:
            t, b = rows[name]["runs"]["this"], rows[name]["runs"]["baseline"]
            same = "same" if (t["tracks"], t["detections"]) == (b["tracks"], b["detections"]) else "DIFFERENT"
            print(f"{name:5s}: this/baseline = {t['fps_cpu'] / b['fps_cpu']:.2f}x frames/s of CPU time "
                  f"({t['fps_cpu']:.0f} vs {b['fps_cpu']:.0f}; wall {t['fps']:.0f} vs {b['fps']:.0f}); "
                  f"tracks/detections {same} ({t['tracks']}/{t['detections']} vs {b['tracks']}/{b['detections']})")
    for k, prof in rows["short"].get("profile", {}).items():
        ph = sorted(prof["phases_ms"].items(), key=lambda kv: -kv[1])
        print(f"profile {k} (short, ms per frame of CPU under cProfile, total {prof['total_ms']:.2f}): "
              + ", ".join(f"{n} {v:.2f}" for n, v in ph))
    print(f"peak RSS long/short = {l['peak_rss_mb'] / s['peak_rss_mb']:.3f} for {l['frames'] / s['frames']:.1f}x the frames "
          f"(growth {l['peak_rss_mb'] - s['peak_rss_mb']:+.1f} MB)")
    ss, ls = rows["short"]["stream"], rows["long"]["stream"]
    print(f"streamed through ingest.iter_chunks: peak RSS (VmHWM) short {ss['peak_rss_mb']:.1f} MB, long "
          f"{ls['peak_rss_mb']:.1f} MB, long/short = {ls['peak_rss_mb'] / ss['peak_rss_mb']:.3f} "
          f"(growth {ls['peak_rss_mb'] - ss['peak_rss_mb']:+.1f} MB for {ls['detections'] - ss['detections']} more detections)")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    if not a.keep:
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

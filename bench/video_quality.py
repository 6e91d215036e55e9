"""Video tracker quality of detector settings against full-resolution processing.

For each setting (``--config NAME=JSON`` of ``tracelab.ingest.video.read`` options; the
reference ``full`` is the defaults with ``max_width`` at the frame width) it ingests

* rendered simulator traffic (640x480, 20 fps, 20 s; seeds ``--seeds``), a clip where 80 %
  of the vehicles stop 5-15 s, and an oblique (perspective) clip with ``min_area=0.0005``,
  scored by CLEAR MOT against the renderer's truth (the tests' scoring: a hypothesis
  matches a vehicle within its half length), and
* the real clip ``car-detection.mp4`` (``--real``; 768x432), its tracks' number, first and
  last frame and length,

and compares every detection with the reference's in the same frame (nearest, within
10 px): median / 95 % / max distance in original pixels, and how many tracks of the
reference are covered by exactly one track of the setting (no split, no merge).

    python bench/video_quality.py [--config w320='{"max_width": 320}'] [--seeds 0 1 2 3 4]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.synth.test_videosim import clear_mot  # noqa: E402
from tracelab.ingest import video  # noqa: E402
from tracelab.synth.simulate import simulate  # noqa: E402
from tracelab.synth.videosim import render_video  # noqa: E402

REAL = Path(os.environ.get("TRACELAB_REAL_DATA", ROOT.parent / "shared" / "data" / "real")) / "car-detection.mp4"
if not REAL.exists():
    REAL = Path("/work/shared/data/real/car-detection.mp4")


def clips(tmp: Path, seeds, only=None) -> list:
    out = []
    for seed in seeds:
        out.append((f"sim{seed}", dict(n=16, seed=seed), {}, {}))
    out.append(("stops", dict(n=16, seed=0, stop_fraction=0.8, wait=(5.0, 15.0), duration=30), {}, {}))
    out.append(("persp0", dict(n=16, seed=0), {"homography": "perspective"}, {"min_area": 0.0005}))
    out.append(("bench30", dict(n=24, seed=7, duration=30), {}, {}))  # bench/video.py's short clip
    out.append(("bench90", dict(n=72, seed=7, duration=90), {}, {}))  # ... and its long one
    res = []
    for name, sim_kw, render_kw, opts in out:
        if only is not None and name not in only:
            continue
        path = tmp / f"{name}.mp4"
        kw = dict(sim_kw)
        n, seed, dur = kw.pop("n"), kw.pop("seed"), kw.pop("duration", 20)
        sim = simulate(n, seed=seed, approaches=4, realistic=True, **kw)
        truth = render_video(path, sim, size=(640, 480), bounds=(-30, 30, -22.5, 22.5), fps=20, duration=dur,
                             seed=seed, **render_kw)
        res.append((name, path, truth, opts))
    return res


def frames_of(res, fps) -> np.ndarray:
    return np.round(res.detections.t * fps).astype(int)


def compare(ref, res, fps) -> dict:
    """Detection distances to the reference (same frame, Hungarian within 10 px) and the
    tracks of the reference covered by exactly one track of ``res`` (and vice versa)."""
    fa, fb = frames_of(ref, fps), frames_of(res, fps)
    ia, ib = ref.detections.track_id.astype(str), res.detections.track_id.astype(str)
    pa, pb = ref.pixels, res.pixels
    dist, pairs, off = [], [], []
    by_b: dict[int, np.ndarray] = {}
    for j, f in enumerate(fb):
        by_b.setdefault(int(f), []).append(j)
    unmatched_ref = 0
    for f in np.unique(fa):
        a = np.flatnonzero(fa == f)
        b = np.array(by_b.get(int(f), []), int)
        if not b.size:
            unmatched_ref += a.size
            continue
        d = np.hypot(pa[a, None, 0] - pb[None, b, 0], pa[a, None, 1] - pb[None, b, 1])
        r, c = linear_sum_assignment(np.where(d <= 10, d, 1e9))
        ok = d[r, c] <= 10
        unmatched_ref += a.size - int(ok.sum())
        dist.extend(d[r, c][ok].tolist())
        off.extend((pb[b[c[ok]]] - pa[a[r[ok]]]).tolist())
        pairs.extend(zip(ia[a[r[ok]]], ib[b[c[ok]]]))
    dist = np.asarray(dist)
    # track correspondence: a reference track "kept" if one track of res holds >= 90 % of
    # its matched points and that track holds no other reference track's points
    from collections import Counter

    cnt = Counter(pairs)
    ref_tracks = sorted(set(ia))
    n_ref = Counter(ia)
    kept = 0
    for t in ref_tracks:
        mine = {b: k for (a, b), k in cnt.items() if a == t}
        if not mine:
            continue
        b, k = max(mine.items(), key=lambda kv: kv[1])
        others = sum(v for (a, bb), v in cnt.items() if bb == b and a != t)
        if k >= 0.9 * n_ref[t] and others == 0:
            kept += 1
    return dict(tracks_ref=len(ref_tracks), tracks=len(set(ib)), tracks_kept=kept, det_ref=len(fa), det=len(fb),
                det_unmatched_ref=unmatched_ref,
                px_median=float(np.median(dist)) if dist.size else None,
                px_p95=float(np.percentile(dist, 95)) if dist.size else None,
                px_max=float(dist.max()) if dist.size else None,
                px_offset=np.mean(off, axis=0).round(2).tolist() if off else None)


def mot(truth, res) -> dict:
    det = res.detections
    thr = np.array([truth.half_length_px[i] for i in truth.track_id])
    s = clear_mot(truth.frame, truth.track_id, np.column_stack([truth.u, truth.v]), truth.visible, thr,
                  frames_of(res, truth.fps), det.track_id, res.pixels)
    s["gt_tracks"] = len(set(truth.track_id[truth.visible]))
    # MOTP-like: distance of each hypothesis to the vehicle centre it matches (same frame,
    # Hungarian within the vehicle's half length), visible vehicles only
    fh = frames_of(res, truth.fps)
    d_all = []
    for f in np.unique(fh):
        g = np.flatnonzero((truth.frame == f) & truth.visible)
        h = np.flatnonzero(fh == f)
        if not g.size:
            continue
        d = np.hypot(truth.u[g, None] - res.pixels[None, h, 0], truth.v[g, None] - res.pixels[None, h, 1])
        r, c = linear_sum_assignment(np.where(d <= thr[g, None], d, 1e9))
        ok = d[r, c] <= thr[g][r]
        d_all.extend(d[r, c][ok].tolist())
    s["motp_median"] = float(np.median(d_all)) if d_all else float("nan")
    s["motp_mean"] = float(np.mean(d_all)) if d_all else float("nan")
    return s


def real_tracks(res, fps=12.5) -> list:
    det = res.detections
    f = frames_of(res, fps)
    out = []
    for tid in sorted(set(det.track_id), key=int):
        m = det.track_id == tid
        v = res.pixels[m][np.argsort(det.t[m]), 1]
        out.append((int(f[m].min()), int(f[m].max()), int(m.sum()), round(float(v[-1] - v[0]))))
    return sorted(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", action="append", default=[], help="NAME=JSON options (repeatable)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--real", default=str(REAL))
    p.add_argument("--keep", default=None)
    p.add_argument("--only", nargs="*", default=None, help="clip names to run (sim0 ... stops persp0 bench30 bench90 real)")
    a = p.parse_args(argv)
    configs = {"full": {}}
    for c in a.config:
        k, v = c.split("=", 1)
        configs[k] = json.loads(v)
    tmp = Path(a.keep or tempfile.mkdtemp(prefix="tracelab-vq-"))
    tmp.mkdir(parents=True, exist_ok=True)
    print(f"load average: {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    for name, path, truth, base in clips(tmp, a.seeds, a.only):
        ref = None
        for cname, opts in configs.items():
            o = {**base, "max_width": 640, **opts}
            c0 = time.process_time()
            res = video.read(path, **o)
            cpu = time.process_time() - c0
            s = mot(truth, res)
            line = (f"{name:7s} {cname:8s} {res.frames / cpu:6.1f} fps  MOTA {s['mota']:.4f} fn {s['fn']:4d} "
                    f"fp {s['fp']:4d} idsw {s['idsw']:2d} tracks {res.summary['tracks']:2d} (truth {s['gt_tracks']}) "
                    f"to truth px median {s['motp_median']:.2f} mean {s['motp_mean']:.2f}")
            if ref is None:
                ref = res
            else:
                cmp = compare(ref, res, truth.fps)
                line += (f" | vs full: kept {cmp['tracks_kept']}/{cmp['tracks_ref']} tracks, det {cmp['det']} vs "
                         f"{cmp['det_ref']} ({cmp['det_unmatched_ref']} unmatched), px median {cmp['px_median']:.2f} "
                         f"p95 {cmp['px_p95']:.2f} max {cmp['px_max']:.2f} mean offset {cmp['px_offset']}")
            print(line, flush=True)
    if Path(a.real).exists() and (a.only is None or "real" in a.only):
        ref = None
        for cname, opts in configs.items():
            o = {"max_width": 768} if cname == "full" else dict(opts)
            c0 = time.process_time()
            res = video.read(a.real, **o)
            cpu = time.process_time() - c0
            line = (f"real    {cname:8s} {res.frames / cpu:6.1f} fps  tracks {res.summary['tracks']} "
                    f"(first, last, n, dv px) {real_tracks(res)}")
            if ref is None:
                ref = res
            else:
                cmp = compare(ref, res, 12.5)
                line += (f" | vs full: kept {cmp['tracks_kept']}/{cmp['tracks_ref']}, det {cmp['det']} vs {cmp['det_ref']}"
                         f", px median {cmp['px_median']:.2f} p95 {cmp['px_p95']:.2f} max {cmp['px_max']:.2f}"
                         f" mean offset {cmp['px_offset']}")
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

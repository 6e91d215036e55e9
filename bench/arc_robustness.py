"""Arc model under variations of the realistic simulator: units (pixels, y down, offset),
noise, frame rate, waiting, mid-scene starts, side-street share. The same defaults
everywhere (nothing tuned per case). Train on 800 tracks (seed 11), test on 800 (seed 12).

    python bench/arc_robustness.py
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tracelab import stages  # noqa: E402
from tracelab.data.detections import Detections  # noqa: E402
from tracelab.method.cluster import majority_map  # noqa: E402
from tracelab.synth.simulate import simulate  # noqa: E402

# name: (simulator overrides, scale, flip y, offset)
CASES = {
    "default": ({}, 1.0, False, (0.0, 0.0)),
    "pixels x30, y down, offset": ({}, 30.0, True, (900.0, 500.0)),
    "noise 0.6 m": ({"noise": 0.6}, 1.0, False, (0.0, 0.0)),
    "rate 5 Hz": ({"rate": 5.0}, 1.0, False, (0.0, 0.0)),
    "rate 25 Hz": ({"rate": 25.0}, 1.0, False, (0.0, 0.0)),
    "stop 60 %, waits to 20 s": ({"stop_fraction": 0.6, "wait": (1.0, 20.0)}, 1.0, False, (0.0, 0.0)),
    "mid-scene starts 20 %": ({"mid_scene_fraction": 0.2}, 1.0, False, (0.0, 0.0)),
    "no side street": ({"side_fraction": 0.0}, 1.0, False, (0.0, 0.0)),
    "side street 2 %": ({"side_fraction": 0.02}, 1.0, False, (0.0, 0.0)),
}


def transform(det: Detections, scale: float, flip: bool, off) -> Detections:
    y = -det.y if flip else det.y
    return Detections(det.t, det.track_id, det.x * scale + off[0], y * scale + off[1], det.source)


def main() -> int:
    from sklearn.metrics import adjusted_rand_score

    for name, (kw, scale, flip, off) in CASES.items():
        kw = dict(kw)
        rate = kw.pop("rate", None)
        a = simulate(800, seed=11, approaches=4, realistic=True, rate=rate, **kw)
        b = simulate(800, seed=12, approaches=4, realistic=True, rate=rate, **kw)
        p = stages.Params(along="arc")
        t0 = time.perf_counter()
        tr = stages.train(transform(a.detections, scale, flip, off), p)
        truth = np.array([a.labels[i] for i in tr.trajectories.track_id])
        c2m = majority_map(tr.clusters.labels, truth)
        te = stages.test(tr.model, transform(b.detections, scale, flip, off), p)
        truth_t = np.array([b.labels[i] for i in te.tracks.track_id])
        pred = np.array([c2m.get(int(k), "") for k in te.final])
        g = tr.trajectories.extra["model_arc"]["gate"]
        c = tr.trajectories.extra["arc_counts"]
        print(f"{name:28s} K={tr.clusters.k:2d} ARI={adjusted_rand_score(truth, tr.clusters.labels):.3f} "
              f"accuracy={np.mean(pred == truth_t):.3f} gate radius {g['radius'] / scale:.1f} m "
              f"(gated {c['gated']}, inside {c['inside_aligned'] + c['inside_low_confidence']}, "
              f"dropped {c['dropped_never_gated'] + c['dropped_too_little_motion']}) {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

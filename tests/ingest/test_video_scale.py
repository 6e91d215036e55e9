"""Video importer at a reduced processing resolution (``max_width``) and standing vehicles
passed close by.  Every video is written by OpenCV's VideoWriter (or is the shared real
clip) and decoded by OpenCV."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from tests.ingest.test_video import REAL, REAL_FPS, _check_real_tracks, _need_real, _two_cars
from tracelab.data.detections import Detections
from tracelab.ingest import video
from tracelab.ingest.video.detector import part_at
from tracelab.synth.videosim import render_video


def _offsets(a, b, fps: float) -> np.ndarray:
    """(n, 2) position of each detection of ``b`` minus that of ``a`` it matches in the
    same frame (Hungarian, within 10 px)."""
    fa, fb = np.round(a.detections.t * fps).astype(int), np.round(b.detections.t * fps).astype(int)
    out = []
    for f in np.unique(fa):
        i, j = np.flatnonzero(fa == f), np.flatnonzero(fb == f)
        if not j.size:
            continue
        d = np.hypot(a.pixels[i, None, 0] - b.pixels[None, j, 0], a.pixels[i, None, 1] - b.pixels[None, j, 1])
        r, c = linear_sum_assignment(d)
        ok = d[r, c] < 10
        out.extend((b.pixels[j[c[ok]]] - a.pixels[i[r[ok]]]).tolist())
    return np.asarray(out)


@pytest.fixture(scope="module")
def two_cars_640(tmp_path_factory):
    path = tmp_path_factory.mktemp("v") / "two640.avi"
    truth = render_video(path, _two_cars(), size=(640, 480), bounds=(-20, 20, -15, 15), fps=20, seed=3)
    return path, truth


def test_half_resolution_centroids_are_in_original_pixel_centres(two_cars_640):
    """At max_width=320 a 640x480 frame is processed at half the resolution; the blobs'
    centroids are mapped back to the original pixels' centres, so they agree with full
    resolution without a bias (mapping by 1/scale alone put them 0.5 px up and left)."""
    path, truth = two_cars_640
    full, half = video.read(path), video.read(path, max_width=320)
    assert full.summary["processing_size"] == [640, 480] and half.summary["processing_size"] == [320, 240]
    assert full.summary["tracks"] == half.summary["tracks"] == 2
    off = _offsets(full, half, 20.0)
    assert len(off) >= 0.95 * len(full.detections)
    assert np.all(np.abs(off.mean(axis=0)) < 0.2), off.mean(axis=0)
    assert np.median(np.hypot(*off.T)) < 0.5
    # and each half-resolution track follows its vehicle within 2 px well inside the frame
    det, fr = half.detections, np.round(half.detections.t * 20).astype(int)
    for gid in ("a", "b"):
        g = truth.track_id == gid
        mid = g.sum() // 2
        k = np.flatnonzero(fr == truth.frame[g][mid])
        tid = det.track_id[k[np.argmin(np.hypot(half.pixels[k, 0] - truth.u[g][mid], half.pixels[k, 1] - truth.v[g][mid]))]]
        idx = {f: i for i, f in enumerate(truth.frame[g])}
        err = [np.hypot(half.pixels[j, 0] - truth.u[g][idx[f]], half.pixels[j, 1] - truth.v[g][idx[f]])
               for j in np.flatnonzero(det.track_id == tid) for f in [fr[j]] if f in idx and 80 < truth.u[g][idx[f]] < 560]
        assert len(err) > 15 and max(err) < 2.0


def test_real_video_at_max_width_320_same_cars():
    """The real clip (768x432) processed at 320x180: each car one track, as at the default
    resolution, starting and ending within a frame of it, positions within 1 px (median)."""
    _need_real()
    ref = video.read(REAL)
    res = video.read(REAL, max_width=320)
    assert res.summary["processing_size"] == [320, 180]
    _check_real_tracks(res, (768, 432))

    def spans(r):
        f = np.round(r.detections.t * REAL_FPS).astype(int)
        return sorted((f[r.detections.track_id == t].min(), f[r.detections.track_id == t].max())
                      for t in set(r.detections.track_id))

    for (a0, a1), (b0, b1) in zip(spans(ref), spans(res)):
        assert abs(a0 - b0) <= 1 and abs(a1 - b1) <= 1
    off = _offsets(ref, res, REAL_FPS)
    assert len(off) >= 0.97 * len(ref.detections)
    assert np.median(np.hypot(*off.T)) < 1.0


def _passing(path):
    """Vehicle "a" drives in along the diagonal, stands 6 s (creeping, so that it is drawn
    with the same heading), and leaves; "b" drives by in the next lane, 1.6 m from it,
    through the corner of a's bounding box, while a stands."""
    fps = 20.0
    t = np.arange(0, 14, 1 / fps)
    r2 = np.sqrt(0.5)
    s_a = np.where(t < 2.5, -20 + 8 * t, np.where(t < 8.5, 0.02 * (t - 2.5), 0.12 + 8 * (t - 8.5)))
    s_b = -30 + 8 * (t - 2.0)
    d = 3.4  # lane offset [m]: half widths 0.9 + 0.9 and 1.6 m between them
    xb, yb = (s_b + d) * r2, (s_b - d) * r2
    keep = np.abs(xb) < 25
    det = Detections.from_arrays(np.concatenate([t, t[keep]]), ["a"] * t.size + ["b"] * int(keep.sum()),
                                 np.concatenate([s_a * r2, xb[keep]]), np.concatenate([s_a * r2, yb[keep]]))
    return render_video(path, det, size=(640, 480), bounds=(-20, 20, -15, 15), fps=fps, seed=4, overlaps="keep")


@pytest.mark.parametrize("max_width", [640, 320])
def test_vehicle_passing_a_standing_one_does_not_pull_it(tmp_path, max_width):
    """While "a" stands it is held out of the background model and detected from the
    difference to the road image inside its box; "b" passing through the box's corner
    must not be taken into that detection (it pulled a's centroid by 4 px)."""
    path = tmp_path / "pass.avi"
    _passing(path)
    res = video.read(path, max_width=max_width)
    det = res.detections
    # the track standing at the picture's centre from driving in to driving off
    stand = (det.t > 4.0) & (det.t < 8.0) & (np.hypot(res.pixels[:, 0] - 320, res.pixels[:, 1] - 240) < 20)
    ids = set(det.track_id[stand])
    assert len(ids) == 1
    m = det.track_id == ids.pop()
    assert det.t[m].min() < 1.0 and det.t[m].max() > 10.0
    w = m & (det.t > 4.0) & (det.t < 8.0)
    assert w.sum() >= 0.95 * 80
    px = res.pixels[w]
    dev = np.hypot(*(px - np.median(px, axis=0)).T)
    assert dev.max() < 2.0, dev.max()
    # b is one track of its own through the passage
    b = [t for t in set(det.track_id) if det.t[det.track_id == t].min() < 5.0 and det.t[det.track_id == t].max() > 6.5
         and t not in set(det.track_id[m])]
    assert len(b) == 1


def test_part_at_keeps_the_part_at_the_point():
    d = np.zeros((40, 60), bool)
    d[5:20, 5:25] = True  # the standing vehicle
    d[8:12, 27:29] = True  # a piece of it, 2 px off: joined by a 5 px closing
    d[30:40, 45:60] = True  # a vehicle passing through the box's corner
    k = np.ones((5, 5), np.uint8)
    got = part_at(d, (15, 12), k)
    want = d.copy()
    want[30:, 45:] = False
    assert np.array_equal(got, want)
    # a point on no part: the nearest part
    assert np.array_equal(part_at(d, (58, 25), k), d & ~want)
    # a single part: unchanged
    assert np.array_equal(part_at(want, (0, 0), k), want)


def test_cli_max_width(capsys):
    """``tracelab ingest --max-width 320``: the real clip is processed at 320x180 and gives
    its four cars."""
    import json

    from tracelab.cli.app import main

    _need_real()
    assert main(["ingest", str(REAL), "--max-width", "320", "--json", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    s = next(iter(out["video"].values()))
    assert s["processing_size"] == [320, 180] and s["frame_size"] == [768, 432]
    assert out["tracks"] == s["tracks"] == 4
    assert main(["ingest", str(REAL), "--max-width", "16"]) == 2  # below the 32 px floor: a usage error

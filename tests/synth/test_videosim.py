"""Synthetic video with ground truth, and CLEAR MOT scoring of the video tracker against it.

The videos are rendered by :mod:`tracelab.synth.videosim` from :func:`tracelab.synth.simulate.simulate`
traffic, written with OpenCV's VideoWriter and read back by the importer (OpenCV decode).
"""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from tracelab.data.detections import Detections
from tracelab.errors import UsageError
from tracelab.ingest import video
from tracelab.synth.simulate import simulate
from tracelab.synth.videosim import VIDEO_WRITERS, render_video, truth_path_for


# ----------------------------------------------------------------------------- CLEAR MOT
def clear_mot(gt_frame, gt_id, gt_xy, gt_care, gt_thr, hyp_frame, hyp_id, hyp_xy) -> dict:
    """CLEAR MOT (Bernardin & Stiefelhagen 2008) with "don't care" ground truth.

    Per frame: correspondences of the previous frame are kept while within the distance
    threshold (``gt_thr`` per ground-truth row); the rest is a Hungarian assignment on the
    distance among pairs within the threshold.  An identity switch is counted when a
    ground-truth object is matched to a different hypothesis than at its last match.
    Ground truth with ``gt_care`` False (e.g. centre outside the image) absorbs
    hypotheses matched to it without counting them, and is never a miss.
    """
    gt_by: dict[int, list] = {}
    for i, f in enumerate(gt_frame):
        gt_by.setdefault(int(f), []).append(i)
    hy_by: dict[int, list] = {}
    for j, f in enumerate(hyp_frame):
        hy_by.setdefault(int(f), []).append(j)
    last: dict = {}
    prev: dict = {}
    n_gt = fn = fp = sw = tp = 0
    for f in sorted(set(gt_by) | set(hy_by)):
        gi = np.array(gt_by.get(f, []), dtype=int)
        hj = np.array(hy_by.get(f, []), dtype=int)
        matched: dict[int, int] = {}
        if gi.size and hj.size:
            d = np.hypot(gt_xy[gi][:, None, 0] - hyp_xy[hj][None, :, 0], gt_xy[gi][:, None, 1] - hyp_xy[hj][None, :, 1])
            ok = d <= gt_thr[gi][:, None]
            pos = {hyp_id[j]: k for k, j in enumerate(hj)}
            used = set()
            for a, g in enumerate(gi):
                h = prev.get(gt_id[g])
                if h is not None and h in pos and ok[a, pos[h]] and pos[h] not in used:
                    matched[a] = pos[h]
                    used.add(pos[h])
            ra = [a for a in range(gi.size) if a not in matched]
            rb = [b for b in range(hj.size) if b not in used]
            if ra and rb:
                sok = ok[np.ix_(ra, rb)]
                r, c = linear_sum_assignment(np.where(sok, d[np.ix_(ra, rb)], 1e9))
                for x, y in zip(r, c):
                    if sok[x, y]:
                        matched[ra[x]] = rb[y]
        new_prev = {}
        for a, g in enumerate(gi):
            if a in matched:
                h = hyp_id[hj[matched[a]]]
                new_prev[gt_id[g]] = h
                if gt_care[g]:
                    n_gt += 1
                    tp += 1
                    if gt_id[g] in last and last[gt_id[g]] != h:
                        sw += 1
                    last[gt_id[g]] = h
            elif gt_care[g]:
                n_gt += 1
                fn += 1
        fp += hj.size - len(matched)
        prev = new_prev
    return dict(mota=1.0 - (fn + fp + sw) / max(n_gt, 1), gt=n_gt, tp=tp, fn=fn, fp=fp, idsw=sw)


def test_clear_mot_counts_known_cases():
    # two objects over 4 frames; hypotheses: a miss, a false positive and one swap
    gf = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    gid = np.array(["a", "b"] * 4, dtype=object)
    gxy = np.array([[0, 0], [10, 0]] * 4, float)
    thr = np.full(8, 1.0)
    care = np.ones(8, bool)
    hf = np.array([0, 0, 1, 2, 2, 2, 3, 3])
    hid = np.array(["1", "2", "1", "2", "1", "9", "2", "1"], dtype=object)
    hxy = np.array([[0, 0], [10, 0], [0.2, 0], [0, 0.5], [10, 0], [50, 50], [0, 0], [10, 0]], float)
    r = clear_mot(gf, gid, gxy, care, thr, hf, hid, hxy)
    # frame 1: b missed; frame 2: a<-2 and b<-1 (2 switches), "9" is a false positive
    assert (r["gt"], r["fn"], r["fp"], r["idsw"], r["tp"]) == (8, 1, 1, 2, 7)
    assert r["mota"] == pytest.approx(1 - 4 / 8)
    # a don't-care object absorbs its hypothesis and is never a miss
    care2 = care.copy()
    care2[1::2] = False
    r2 = clear_mot(gf, gid, gxy, care2, thr, hf, hid, hxy)
    assert (r2["gt"], r2["fn"], r2["fp"]) == (4, 0, 1)


# ----------------------------------------------------------------------------- scoring
def _score(tmp_path, seed, n_tracks=16, **render):
    sim = simulate(n_tracks, seed=seed, approaches=4, realistic=True)
    path = tmp_path / f"sim{seed}.mp4"
    truth = render_video(path, sim, size=(640, 480), bounds=(-30, 30, -22.5, 22.5), fps=20, duration=20,
                         seed=seed, **render.pop("render", {}))
    res = video.read(path, **render)
    det = res.detections
    frame = np.round(det.t * truth.fps).astype(int)
    # a hypothesis matches a vehicle if within its half length (in pixels) of its centre
    thr = np.array([truth.half_length_px[i] for i in truth.track_id])
    score = clear_mot(truth.frame, truth.track_id, np.column_stack([truth.u, truth.v]), truth.visible, thr,
                      frame, det.track_id, res.pixels)
    score["tracks"] = len(set(truth.track_id[truth.visible]))
    return score, truth, res


def test_tracker_clear_mot_on_rendered_traffic(tmp_path):
    """Two 20 s clips (640x480, 20 fps) of four-approach traffic with stops and queues."""
    total = dict(gt=0, fn=0, fp=0, idsw=0, tracks=0)
    for seed in (0, 1):
        s, truth, res = _score(tmp_path, seed)
        assert truth.frames == 401 and res.frames == 401
        assert s["tracks"] >= 8, "scene too empty to be a test"
        assert s["mota"] >= 0.9, s
        for k in total:
            total[k] += s[k]
    mota = 1 - (total["fn"] + total["fp"] + total["idsw"]) / total["gt"]
    assert mota >= 0.9
    assert total["idsw"] <= 0.01 * total["tracks"], total


def test_tracker_clear_mot_with_many_long_stops(tmp_path):
    """30 s of traffic where 80 % of the vehicles stop for 5-15 s (queues at every arm)."""
    sim = simulate(16, seed=0, approaches=4, realistic=True, stop_fraction=0.8, wait=(5.0, 15.0))
    path = tmp_path / "stops.mp4"
    truth = render_video(path, sim, size=(640, 480), bounds=(-30, 30, -22.5, 22.5), fps=20, duration=30, seed=0)
    res = video.read(path)
    det = res.detections
    thr = np.array([truth.half_length_px[i] for i in truth.track_id])
    s = clear_mot(truth.frame, truth.track_id, np.column_stack([truth.u, truth.v]), truth.visible, thr,
                  np.round(det.t * truth.fps).astype(int), det.track_id, res.pixels)
    tracks = len(set(truth.track_id[truth.visible]))
    assert tracks >= 8
    assert s["mota"] >= 0.9, s
    assert s["idsw"] <= 0.01 * tracks, s


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 3, 4])
def test_tracker_clear_mot_more_seeds(tmp_path, seed):
    s, _, _ = _score(tmp_path, seed)
    assert s["mota"] >= 0.9, s
    assert s["idsw"] <= 0.01 * s["tracks"], s


@pytest.mark.slow
def test_tracker_clear_mot_perspective_view(tmp_path):
    """Oblique view: far vehicles are about a third of the size of near ones (~15 x 8 px),
    below the default blob area threshold (0.2 % of the frame, chosen so the wet-road clip
    gives no clutter tracks); the threshold is a scene parameter and is lowered here."""
    total = dict(gt=0, fn=0, fp=0, idsw=0, tracks=0)
    for seed in (0, 2):
        s, truth, _ = _score(tmp_path, seed, render={"homography": "perspective"}, min_area=0.0005)
        assert s["mota"] >= 0.9, s
        for k in total:
            total[k] += s[k]
    assert total["idsw"] <= 0.01 * total["tracks"], total


# ----------------------------------------------------------------------------- renderer
def _straight(n=40, fps=20.0):
    t = np.arange(n) / fps
    return Detections.from_arrays(t, ["v1"] * n, -10 + 8 * t, np.zeros(n))


def test_render_truth_is_consistent_and_video_reads_back(tmp_path):
    path = tmp_path / "one.avi"
    truth = render_video(path, _straight(), size=(200, 100), bounds=(-12, 12, -6, 6), fps=20, seed=1)
    assert truth.frames == 40 and len(truth) == 40
    # pixels are the world -> pixel map of the world truth
    W = truth.world_to_pixel
    q = np.column_stack([truth.x, truth.y, np.ones(len(truth))]) @ W.T
    np.testing.assert_allclose(truth.u, q[:, 0] / q[:, 2])
    np.testing.assert_allclose(truth.v, q[:, 1] / q[:, 2])
    cap = cv2.VideoCapture(str(path))
    n, shape = 0, None
    while True:
        ok, f = cap.read()
        if not ok:
            break
        n, shape = n + 1, f.shape
    assert n == 40 and shape == (100, 200, 3)
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(20.0)


def test_rendered_vehicle_is_where_the_truth_says(tmp_path):
    """The brightest-difference blob of a frame sits at the truth pixel (no noise)."""
    path = tmp_path / "one.mp4"
    tracks = _straight()
    truth = render_video(path, tracks, size=(200, 100), bounds=(-12, 12, -6, 6), noise=0, flicker=0, seed=1)
    empty = tmp_path / "empty.mp4"
    far = Detections.from_arrays([0.0, 1.95], ["z", "z"], [500.0, 500.0], [0.0, 0.0])
    render_video(empty, far, size=(200, 100), bounds=(-12, 12, -6, 6), noise=0, flicker=0, seed=1)
    a, b = cv2.VideoCapture(str(path)), cv2.VideoCapture(str(empty))
    for k in range(20):
        fa, fb = a.read()[1], b.read()[1]
    diff = cv2.absdiff(fa, fb).max(axis=2) > 40
    vv, uu = np.nonzero(diff)
    k = truth.frame == 19
    assert abs(uu.mean() - truth.u[k][0]) < 1.5 and abs(vv.mean() - truth.v[k][0]) < 1.5


def test_overlapping_vehicles_are_dropped(tmp_path):
    t = np.arange(20) / 20.0
    two = Detections.from_arrays(np.concatenate([t, t]), ["a"] * 20 + ["b"] * 20,
                                 np.concatenate([-5 + 5 * t, -5 + 5 * t + 1.0]), np.zeros(40))
    kept = render_video(tmp_path / "o.avi", two, size=(160, 120), bounds=(-8, 8, -6, 6))
    assert kept.dropped == ["b"] and set(kept.track_id) == {"a"}
    both = render_video(tmp_path / "k.avi", two, size=(160, 120), bounds=(-8, 8, -6, 6), overlaps="keep")
    assert both.dropped == [] and set(both.track_id) == {"a", "b"}


def test_video_writer_format_writes_video_and_truth_csv(tmp_path):
    sim = simulate(4, seed=5)
    out = tmp_path / "sim.avi"
    truth = VIDEO_WRITERS["video"](out, sim, size=(320, 240), duration=3.0)
    assert out.exists() and truth_path_for(out).name == "sim.truth.csv"
    with open(truth_path_for(out)) as f:
        rows = list(csv.DictReader(f))
    assert rows and set(rows[0]) == {"frame", "t", "track_id", "x_px", "y_px", "x", "y", "visible"}
    assert len(rows) == len(truth)
    assert {r["track_id"] for r in rows} <= set(sim.labels)
    res = video.read(out)
    assert res.frames == truth.frames


def test_render_bad_arguments(tmp_path):
    with pytest.raises(UsageError, match="suffix"):
        render_video(tmp_path / "x.gif", _straight())
    with pytest.raises(UsageError, match="size"):
        render_video(tmp_path / "x.avi", _straight(), size=(8, 8))
    with pytest.raises(UsageError, match="SimResult"):
        render_video(tmp_path / "x.avi", {"t": [0]})
    with pytest.raises(UsageError, match="homography"):
        render_video(tmp_path / "x.avi", _straight(), homography="fisheye")

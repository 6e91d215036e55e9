"""Video importer: the real top-down clip, synthetic clips, homography, bad input.

Every video here is real: written by OpenCV's VideoWriter (or the shared recording) and
decoded by OpenCV.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from tests.conftest import real_path
from tracelab.data.detections import Detections
from tracelab.errors import FormatError, InputError, TracelabError, UsageError
from tracelab.ingest import video
from tracelab.ingest.homography import (
    Homography,
    from_correspondences,
    load,
    parse_points,
    resolve,
)
from tracelab.ingest.video import Clock
from tracelab.ingest.video.detector import components, sample_quantiles
from tracelab.synth.videosim import render_video

REAL = real_path("car-detection.mp4")  # found from a git worktree too (tests/conftest.py)

# The cars in car-detection.mp4 (768x432, 12.5 fps, 377 frames), counted by eye from the
# frames written as PNG: contact sheets of every 10th frame, then every 4th / 2nd frame
# around each car, then single frames cropped to the top and bottom edges to find the
# first and last frame in which any part of the car is visible.  The camera looks straight
# down on a wet road; the exposure changes strongly around frames 65-100 and 335-360.
#   car 1: white hatchback, northbound (enters bottom, leaves top), frames 55-108
#   car 2: silver hatchback, southbound (enters top, leaves bottom), frames 181-228
#   car 3: red sedan, northbound, frames 187-238 (passes car 2 around frame 205-215)
#   car 4: white coupe, southbound, frames 315-347
# Nothing else crosses: the dark shapes at the top edge are outside the road and static.
REAL_CARS = [  # (first visible frame, last visible frame, direction of travel in image v)
    (55, 108, "up"),
    (181, 228, "down"),
    (187, 238, "up"),
    (315, 347, "down"),
]
N_REAL_CARS = 4
REAL_FPS = 12.5


def _need_real():
    if not REAL.exists():
        pytest.skip(f"real video not available at {REAL.resolve()} (shared data not checked out)")


@pytest.fixture(scope="module")
def real_result():
    _need_real()
    return video.read(REAL)


def _check_real_tracks(res, size):
    """Each counted car is exactly one track spanning its crossing; nothing else."""
    w, h = size
    det = res.detections
    ids = np.unique(det.track_id)
    assert len(ids) == N_REAL_CARS, f"expected {N_REAL_CARS} tracks, got {len(ids)}: {res.summary}"
    frames = np.round(det.t * REAL_FPS).astype(int)
    spans = {}
    for tid in ids:
        m = det.track_id == tid
        spans[tid] = (frames[m].min(), frames[m].max(), res.pixels[m][np.argsort(det.t[m])])
    used = set()
    for first, last, direction in REAL_CARS:
        # the track overlapping this car's visible interval the most
        best = max(ids, key=lambda i: min(last, spans[i][1]) - max(first, spans[i][0]))
        assert best not in used, "one track covers two cars"
        used.add(best)
        f0, f1, px = spans[best]
        # spans its crossing: starts within 3 frames of the car's entry, ends within 3 of
        # its exit (blobs of a car that is only a sliver at the edge are below min_area)
        assert first - 1 <= f0 <= first + 3, (first, f0)
        assert last - 3 <= f1 <= last + 2, (last, f1)
        # one track per car (no splits): it is seen in almost every frame of its crossing
        m = det.track_id == best
        assert m.sum() >= 0.9 * (last - first + 1)
        # crosses the picture: from one edge to the other, in the right direction
        v0, v1 = px[0, 1], px[-1, 1]
        assert abs(v1 - v0) > 0.85 * h
        assert (v1 < v0) == (direction == "up")
    assert res.summary["tracks"] == N_REAL_CARS


def test_real_video_each_car_one_track(real_result):
    res = real_result
    s = res.summary
    assert s["frames"] == 377 and s["frames_expected"] == 377
    assert s["units"] == "px" and s["time_source"] == "container"
    assert s["fps"] == pytest.approx(REAL_FPS)
    assert s["duration"] == pytest.approx(376 / REAL_FPS, abs=1e-6)
    assert s["timestamps_nonmonotonic"] == 0
    _check_real_tracks(res, (768, 432))
    assert set(res.detections.source) == {"car-detection.mp4"}
    assert res.boxes.shape == (len(res.detections), 4) and res.frames == 377
    # boxes hold the tracked point and lie in the frame
    b = res.boxes
    assert np.all((b[:, 0] <= res.pixels[:, 0]) & (res.pixels[:, 0] <= b[:, 2]))
    assert np.all((b[:, 1] <= res.pixels[:, 1]) & (res.pixels[:, 1] <= b[:, 3]))
    assert b.min() >= 0 and b[:, 2].max() <= 768 and b[:, 3].max() <= 432


def test_real_video_timestamps_from_container(real_result):
    det = real_result.detections
    k = det.t * REAL_FPS
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)  # 80 ms frame clock of the file


@pytest.mark.parametrize("size", [(384, 216), pytest.param((1152, 648), marks=pytest.mark.slow)])
def test_real_video_other_resolutions(tmp_path, size):
    """The same defaults find the same cars at half and 1.5x the resolution (re-encoded)."""
    _need_real()
    out = tmp_path / "resized.mp4"
    cap = cv2.VideoCapture(str(REAL))
    vw = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), REAL_FPS, size)
    assert vw.isOpened()
    while True:
        ok, f = cap.read()
        if not ok:
            break
        vw.write(cv2.resize(f, size, interpolation=cv2.INTER_AREA))
    vw.release()
    res = video.read(out)
    assert res.summary["frame_size"] == list(size)
    _check_real_tracks(res, size)


@pytest.mark.slow
def test_real_video_knn_subtractor():
    _need_real()
    res = video.read(REAL, subtractor="knn")
    assert res.summary["subtractor"] == "knn"
    _check_real_tracks(res, (768, 432))


# ----------------------------------------------------------------------------- synthetic
def _two_cars(n=80, fps=20.0):
    """Two vehicles driving into a 40 x 30 m window from either side (world metres)."""
    t = np.arange(n) / fps
    a = np.column_stack([-24 + 14 * t, np.full(n, -3.0)])  # leaves the window at frame ~65
    b = np.column_stack([24 - 9 * t, np.full(n, 4.0)])
    return Detections.from_arrays(np.concatenate([t, t]), ["a"] * n + ["b"] * n,
                                  np.concatenate([a[:, 0], b[:, 0]]), np.concatenate([a[:, 1], b[:, 1]]))


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    path = tmp_path_factory.mktemp("v") / "two.avi"
    truth = render_video(path, _two_cars(), size=(320, 240), bounds=(-20, 20, -15, 15), fps=20, seed=3)
    return path, truth


def test_synthetic_two_tracks_in_pixels(synth):
    path, truth = synth
    res = video.read(path)
    assert res.summary["tracks"] == 2 and res.summary["units"] == "px"
    assert res.summary["time_source"] == "container"
    det = res.detections
    for gid in ("a", "b"):
        g = truth.track_id == gid
        # the estimated track closest to this vehicle at its middle frame
        mid = truth.frame[g][g.sum() // 2]
        fr = np.round(det.t * 20).astype(int)
        k = np.flatnonzero(fr == mid)
        gu, gv = truth.u[g][g.sum() // 2], truth.v[g][g.sum() // 2]
        tid = det.track_id[k[np.argmin(np.hypot(res.pixels[k, 0] - gu, res.pixels[k, 1] - gv))]]
        m = det.track_id == tid
        # positions follow the truth within 2 px at every frame the vehicle is well inside
        # (a vehicle length, 37 px, from the left and right edges)
        idx = {f: i for i, f in enumerate(truth.frame[g])}
        err = [np.hypot(res.pixels[j, 0] - truth.u[g][idx[f]], res.pixels[j, 1] - truth.v[g][idx[f]])
               for j, f in zip(np.flatnonzero(m), fr[m]) if f in idx and 40 < truth.u[g][idx[f]] < 280]
        assert len(err) > 15 and max(err) < 2.0


def test_homography_gives_metres(synth):
    path, truth = synth
    W = truth.world_to_pixel
    world = np.array([[-15.0, -10.0], [15.0, -10.0], [15.0, 10.0], [-15.0, 10.0], [0.0, 5.0]])
    wh = np.column_stack([world, np.ones(5)]) @ W.T
    img = wh[:, :2] / wh[:, 2:]
    spec = ";".join(f"{u:.4f},{v:.4f}:{x},{y}" for (u, v), (x, y) in zip(img, world))
    res = video.read(path, homography=spec)
    assert res.summary["units"] == "m" and res.summary["homography_rms_error"] < 1e-3
    det = res.detections
    fr = np.round(det.t * 20).astype(int)
    # every output point maps back to its pixel and lies on a true vehicle's path (y = -3 or 4 m)
    near = np.minimum(np.abs(det.y + 3.0), np.abs(det.y - 4.0))
    inside = (res.pixels[:, 0] > 40) & (res.pixels[:, 0] < 280)
    assert np.all(near[inside] < 0.3)
    for tid in np.unique(det.track_id):
        m = (det.track_id == tid) & inside
        speed = np.abs(np.diff(det.x[m]) / np.diff(det.t[m]))
        assert np.median(speed) == pytest.approx(14.0 if det.y[m].mean() < 0 else 9.0, rel=0.05)
    assert fr.min() >= 0


def test_iter_chunks_and_frames_match_read(synth):
    path, _ = synth
    res = video.read(path)
    chunks = list(video.iter_chunks(path, chunk_frames=7))
    cat = Detections.concat(chunks)
    assert len(chunks) >= 2
    assert len(cat) == len(res.detections)
    np.testing.assert_allclose(np.sort(cat.t), np.sort(res.detections.t))
    frames = list(video.iter_frames_detections(path))
    assert len(frames) == res.frames == res.summary["frames"]
    assert all(isinstance(f, video.FrameBlobs) for f in frames)
    assert sum(len(f.areas) for f in frames) == res.summary["blobs"]
    assert [f.index for f in frames] == list(range(len(frames)))


def test_roi_polygon_masks_half_the_frame(synth):
    path, truth = synth
    # only the lower half (v > 120): vehicle "a" (y = -3 m, lower in the image)
    res = video.read(path, roi="0,125;320,125;320,240;0,240")
    assert res.summary["tracks"] == 1
    assert np.all(res.pixels[:, 1] > 125)
    mask = np.zeros((240, 320), np.uint8)
    mask[125:] = 255
    mpath = path.with_name("roi.png")
    cv2.imwrite(str(mpath), mask)
    res2 = video.read(path, roi=mpath)
    assert res2.summary["tracks"] == 1 and len(res2.detections) == len(res.detections)


def test_anchor_bottom_uses_box_bottom(synth):
    path, _ = synth
    res = video.read(path, anchor="bottom")
    np.testing.assert_allclose(res.pixels[:, 1], res.boxes[:, 3])
    np.testing.assert_allclose(res.pixels[:, 0], (res.boxes[:, 0] + res.boxes[:, 2]) / 2)


def test_clock_container_stamps_fallback_and_repair():
    c = Clock(25.0)
    # variable frame rate / dropped frames: container stamps are kept as they are
    ts = [c(i, ms) for i, ms in enumerate([0.0, 40.0, 80.0, 200.0, 240.0])]
    assert ts == [0.0, 0.04, 0.08, 0.2, 0.24] and c.source == "container" and c.nonmonotonic == 0
    # a stamp going backwards is replaced by previous + 1/fps and counted
    c = Clock(25.0)
    ts = [c(i, ms) for i, ms in enumerate([0.0, 40.0, 80.0, 60.0, 160.0])]
    assert ts[3] == pytest.approx(0.12) and ts[4] == pytest.approx(0.16) and c.nonmonotonic == 1
    # no stamps at all (0 for every frame): frame index / fps
    c = Clock(10.0)
    ts = [c(i, 0.0) for i in range(4)]
    assert ts == pytest.approx([0.0, 0.1, 0.2, 0.3]) and c.source == "frame_index"


# ----------------------------------------------------------------------------- homography
def test_homography_from_points_string_and_files(tmp_path):
    img = [[0, 0], [100, 0], [100, 50], [0, 50]]
    wld = [[0, 0], [10, 0], [10, 5], [0, 5]]
    H = from_correspondences(img, wld)
    x, y = H.apply(np.array([50.0, 100.0]), np.array([25.0, 50.0]))
    np.testing.assert_allclose(x, [5, 10], atol=1e-9)
    np.testing.assert_allclose(y, [2.5, 5], atol=1e-9)
    u, v = H.inverse(x, y)
    np.testing.assert_allclose(u, [50, 100], atol=1e-9)
    s = "0,0:0,0; 100,0:10,0; 100,50:10,5; 0,50:0,5"
    np.testing.assert_allclose(resolve(s).H, H.H, atol=1e-9)
    i2, w2 = parse_points(s)
    assert i2.shape == (4, 2) and w2[2].tolist() == [10, 5]
    j = tmp_path / "cal.json"
    j.write_text(json.dumps({"image_points": img, "world_points": wld}))
    np.testing.assert_allclose(load(j).H, H.H, atol=1e-9)
    y_ = tmp_path / "cal.yaml"
    y_.write_text("image_points: [[0, 0], [100, 0], [100, 50], [0, 50]]\nworld_points: [[0, 0], [10, 0], [10, 5], [0, 5]]\n")
    np.testing.assert_allclose(resolve(y_).H, H.H, atol=1e-9)
    m = tmp_path / "m.json"
    m.write_text(json.dumps({"homography": H.H.tolist()}))
    assert isinstance(resolve(m), Homography)
    # a perspective view: more than 4 points, least squares
    P = np.array([[0.9, 0.1, 3.0], [0.05, 1.2, -2.0], [1e-4, 2e-3, 1.0]])
    pts = np.array([[10, 10], [300, 20], [310, 200], [20, 220], [150, 100], [80, 160]], float)
    q = np.column_stack([pts, np.ones(6)]) @ P.T
    Hp = from_correspondences(pts, q[:, :2] / q[:, 2:])
    np.testing.assert_allclose(Hp.H / Hp.H[2, 2], P, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize(
    "img, wld, match",
    [
        ([[0, 0], [10, 10], [20, 20], [30, 30]], [[0, 0], [1, 0], [1, 1], [0, 1]], "collinear"),
        ([[0, 0], [10, 0], [20, 0], [0, 10]], [[0, 0], [1, 0], [2, 1], [0, 1]], "collinear"),
        ([[0, 0], [10, 0], [10, 10]], [[0, 0], [1, 0], [1, 1]], "at least 4"),
        ([[0, 0], [10, 0], [10, 10], [0, 10]], [[0, 0], [1, 0], [1, 1]], "as many"),
        ([[0, 0], [10, 0], [10, 10], [0, 10], [0, 0]], [[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], "duplicates"),
        ([[0, 0], [10, 0], [10, np.nan], [0, 10]], [[0, 0], [1, 0], [1, 1], [0, 1]], "finite"),
    ],
)
def test_degenerate_homographies_are_one_line_errors(img, wld, match):
    with pytest.raises(InputError, match=match) as e:
        from_correspondences(img, wld)
    assert "\n" not in str(e.value)


def test_singular_matrix_and_bad_files(tmp_path):
    with pytest.raises(InputError, match="singular"):
        resolve(np.zeros((3, 3)))
    with pytest.raises(InputError, match="singular"):
        resolve([[1, 2, 3], [2, 4, 6], [0, 0, 1]])
    with pytest.raises(InputError, match="u,v:x,y"):
        resolve("1,2:3;4,5:6,7")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(FormatError, match="not valid JSON"):
        load(bad)
    lack = tmp_path / "lack.json"
    lack.write_text(json.dumps({"image_points": [[0, 0]]}))
    with pytest.raises(FormatError, match="world_points"):
        load(lack)
    with pytest.raises(InputError, match="cannot read"):
        load(tmp_path / "missing.json")


def test_video_with_singular_homography_fails_before_reading(synth):
    path, _ = synth
    with pytest.raises(InputError, match="collinear"):
        video.read(path, homography="0,0:0,0;10,10:1,0;20,20:1,1;30,30:0,1")


# ----------------------------------------------------------------------------- bad input
def _one_line(e: TracelabError) -> None:
    assert isinstance(e, TracelabError) and e.exit_code == 2
    assert "\n" not in str(e) and str(e)


def test_missing_directory_empty_and_corrupt_files(tmp_path):
    with pytest.raises(InputError, match="does not exist") as e:
        video.read(tmp_path / "nope.mp4")
    _one_line(e.value)
    with pytest.raises(InputError, match="not a video file") as e:
        video.read(tmp_path)
    _one_line(e.value)
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(FormatError, match="empty") as e:
        video.read(empty)
    _one_line(e.value)
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(np.random.default_rng(0).bytes(50_000))
    with pytest.raises(FormatError, match="cannot decode") as e:
        video.read(corrupt)
    _one_line(e.value)


def test_zero_frame_video(tmp_path):
    p = tmp_path / "zero.avi"
    vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 20, (64, 48))
    assert vw.isOpened()
    vw.release()  # a valid container without a single frame
    assert p.stat().st_size > 0
    with pytest.raises(FormatError, match="no decodable frames") as e:
        video.read(p)
    _one_line(e.value)


def test_truncated_video_reads_what_is_there(tmp_path, synth):
    path, _ = synth
    data = path.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    res = video.read(cut)  # MJPG frames before the cut decode; the rest is reported missing
    assert 0 < res.frames < 80
    assert res.summary["frames_expected"] == 80  # from the AVI header
    assert res.summary["frames_missing"] == 80 - res.frames


def test_bad_options(synth):
    path, _ = synth
    with pytest.raises(UsageError, match="subtractor"):
        video.read(path, subtractor="gmg")
    with pytest.raises(UsageError, match="unknown video option"):
        video.read(path, min_aera=0.1)
    with pytest.raises(UsageError, match="min_area"):
        video.read(path, min_area=0.5, max_area=0.1)
    with pytest.raises(InputError, match="ROI"):
        video.read(path, roi="1,2;3")


def _waiting_car(path, wait: float):
    fps = 20.0
    t = np.arange(0, 6 + wait, 1 / fps)
    x = np.where(t < 2.5, -20 + 8 * t, np.where(t < 2.5 + wait, 0.0, 8 * (t - 2.5 - wait)))  # in, wait, off
    render_video(path, Detections.from_arrays(t, ["w"] * t.size, x, np.zeros(t.size)), size=(320, 240),
                 bounds=(-20, 20, -15, 15), fps=fps, seed=4)


@pytest.mark.parametrize("wait", [10.0, 30.0])
def test_vehicle_waiting_stays_one_track(tmp_path, wait):
    """A standing vehicle is kept out of the background model (hold_standing)."""
    path = tmp_path / "wait.avi"
    _waiting_car(path, wait)
    res = video.read(path)
    assert res.summary["tracks"] == 1, res.summary
    det = res.detections
    assert det.t.min() < 1.0 and det.t.max() > 3.5 + wait  # from driving in to driving off
    standing = (det.t > 3.0) & (det.t < 2.5 + wait)
    n_frames = int(round((wait - 0.5) * 20))  # frames in that window
    assert standing.sum() >= 0.95 * n_frames  # detected in (almost) every frame of the wait


def test_without_hold_a_long_wait_splits_the_track(tmp_path):
    """The same 10 s wait with hold_standing=False: the car fades into the background."""
    path = tmp_path / "wait.avi"
    _waiting_car(path, 10.0)
    assert video.read(path, hold_standing=False).summary["tracks"] == 2


def test_cli_homography_maps_real_video_to_metres_and_rejects_degenerate_points(tmp_path, capsys):
    from tracelab.cli.app import main
    from tracelab.ingest.tableio import read_detections

    _need_real()
    out = tmp_path / "cars.parquet"
    # the picture's corners onto a 20 m x 12 m rectangle
    H = "0,0:0,0;768,0:20,0;768,432:20,12;0,432:0,12"
    assert main(["ingest", str(REAL), "--homography", H, "-o", str(out), "-q"]) == 0
    det = read_detections(out)
    assert det.n_tracks() == N_REAL_CARS
    assert det.x.min() >= -0.5 and det.x.max() <= 20.5 and det.y.min() >= -0.5 and det.y.max() <= 12.5
    capsys.readouterr()
    assert main(["ingest", str(REAL), "--homography", "0,0:0,0;1,1:1,1;2,2:2,2;3,3:3,3"]) == 2
    err = capsys.readouterr().err
    assert "collinear" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_lost_frames_are_warned_in_the_human_summary(tmp_path, synth, capsys):
    """A cut video: the lost frames are a warning of the summary, on stderr, not only a
    count in the JSON (issue 14)."""
    from tracelab.cli.app import main

    path, _ = synth
    data = path.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) // 2])
    res = video.read(cut)
    assert any("lost: truncated or damaged video" in w for w in res.summary["warnings"])
    assert main(["ingest", str(cut)]) == 0
    err = capsys.readouterr().err
    assert f"of the 80 frames the container lists ({80 - res.frames} lost" in err


def test_decode_errors_are_counted_not_printed(tmp_path, synth, capfd):
    """Damaged frame data in the middle of the file: FFmpeg's complaints are captured and
    counted (decode_errors, a warning), never printed on the terminal."""
    path, _ = synth
    data = bytearray(path.read_bytes())
    n = len(data)
    for k in range(3):  # zero three runs inside the MJPG frames
        i = n * (k + 2) // 6
        data[i : i + 2000] = bytes(2000)
    bad = tmp_path / "bad.avi"
    bad.write_bytes(bytes(data))
    capfd.readouterr()
    res = video.read(bad)
    out, err = capfd.readouterr()
    s = res.summary
    assert s["decode_errors"] > 0 or s["frames_missing"] > 0
    assert s["warnings"] and err == ""  # nothing leaked from FFmpeg
    if s["decode_errors"]:
        assert any("decoder reported" in w for w in s["warnings"])


def _by_track(det: Detections) -> tuple:
    """Rows in (track, time) order, as comparable arrays."""
    o = np.lexsort((det.t, det.track_id.astype(str)))
    return det.track_id[o].astype(str), det.t[o], det.x[o], det.y[o], det.source[o].astype(str)


def _assert_same(a: Detections, b: Detections) -> None:
    ra, rb = _by_track(a), _by_track(b)
    assert len(a) == len(b)
    np.testing.assert_array_equal(ra[0], rb[0])  # ids included
    for u, v in zip(ra[1:], rb[1:]):
        np.testing.assert_array_equal(u, v)


def _chunked_equals_whole(path, sizes):
    whole = video.read(path)
    assert whole.summary["tracks"] >= 2
    for n in sizes:
        gen = video.iter_chunks(path, chunk_frames=n)
        parts = []
        while True:
            try:
                parts.append(next(gen))
            except StopIteration as stop:
                summary = stop.value
                break
        assert len(parts) >= 2, n
        # a track is emitted once, whole: no id in two chunks
        ids = [set(p.track_id.astype(str)) for p in parts]
        assert sum(map(len, ids)) == len(set().union(*ids))
        _assert_same(Detections.concat(parts), whole.detections)
        assert {k: v for k, v in summary.items()} == whole.summary
    return whole


def test_chunked_video_equals_whole_synthetic(tmp_path):
    """Streaming keeps the tracker's state across chunks: the ids (and every row) are the
    same whatever the chunk size (issue 14: an earlier attempt renumbered ids per chunk)."""
    from tracelab.synth.simulate import simulate

    path = tmp_path / "traffic.avi"
    sim = simulate(12, seed=5, approaches=4, realistic=True)
    render_video(path, sim, size=(320, 240), bounds=(-30, 30, -22.5, 22.5), fps=20, duration=25, seed=5)
    whole = _chunked_equals_whole(path, (1, 7, 60))
    assert whole.summary["tracks"] >= 5
    assert sorted(set(whole.detections.track_id), key=int) == [str(i) for i in range(1, whole.summary["tracks"] + 1)]


def test_chunked_video_equals_whole_real(real_file):
    _chunked_equals_whole(real_file("car-detection.mp4"), (5, 50))


def test_facade_streams_video_in_chunks(synth):
    """The importer facade yields a video's tracks in chunks as they end (chunk_frames),
    equal to the whole read, with the summary and warnings counted once."""
    from tracelab import ingest

    path, _ = synth
    whole = video.read(path)
    stream = ingest.iter_chunks(path, chunk_frames=5)
    parts = list(stream)
    assert len(parts) >= 2
    _assert_same(Detections.concat(parts), whole.detections)
    s = stream.summary
    assert s["detections"] == len(whole.detections) and s["tracks"] == whole.summary["tracks"]
    assert s["messages_read"] == whole.frames
    with pytest.raises(UsageError, match="chunk_frames"):
        list(ingest.iter_chunks(path, chunk_frames=0))


# ----------------------------------------------------------------------------- detector internals
def _detector(size=(640, 480), roi=None):
    return video.Detector(size, video.check_options({}), roi)


def test_exposure_quantiles_equal_numpy_percentile():
    """The histogram quantiles are np.percentile's, bit for bit, with and without an ROI."""
    rng = np.random.default_rng(5)
    w, h = 320, 240  # subsampled every 4th pixel: 4800 samples per channel
    roi = video.load_roi("20,15;300,30;250,235;10,200", (w, h))
    for d in (_detector((w, h)), _detector((w, h), roi=roi)):
        for k in range(18):
            kind = k % 3
            if kind == 0:
                img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
            elif kind == 1:  # narrow: many ties, interpolation between equal order statistics
                img = np.clip(rng.normal(rng.uniform(0, 255), rng.uniform(0.2, 20), (h, w, 3)), 0, 255).astype(np.uint8)
            else:  # a few grey levels with gaps: interpolation across a gap
                img = (rng.integers(0, 3, (h, w, 3)) * 100 + rng.integers(0, 2, (h, w, 3)) * 55).astype(np.uint8)
            s = img[d.sub]
            s = s[d.roi[d.sub] > 0] if d.roi is not None else s.reshape(-1, 3)
            assert np.array_equal(sample_quantiles(img[d.sub], d.sub_mask), np.percentile(s, (20, 50, 80), axis=0))
    # an ROI that holds no pixel of the subsample grid: no normalisation (was an IndexError)
    tiny = np.zeros((h, w), np.uint8)
    tiny[1:3, 1:3] = 255
    d = _detector((w, h), roi=tiny)
    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    assert sample_quantiles(img[d.sub], d.sub_mask) is None and d._normalise(img) is img


def test_components_on_the_foreground_box_equal_the_whole_frame():
    """Labelling the foreground's bounding box gives the whole frame's labels (same order),
    stats and centroids bit for bit, for boxes at odd and even offsets and touching edges."""
    rng = np.random.default_rng(6)
    w, h = 320, 240
    for k in range(100):
        fg = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(1, 9))):
            x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
            if rng.random() < 0.5:
                cv2.circle(fg, (x, y), int(rng.integers(1, 15)), 255, -1)
            else:
                cv2.rectangle(fg, (x, y), (x + int(rng.integers(1, 30)), y + int(rng.integers(1, 20))), 255, -1)
        fg[rng.integers(0, h, 30), rng.integers(0, w, 30)] = 255  # specks: many tiny components
        n0, lab0, st0, c0 = cv2.connectedComponentsWithStatsWithAlgorithm(fg, 8, cv2.CV_32S, cv2.CCL_GRANA)
        n, lab, (x0, y0), st, c = components(fg)
        assert n == n0 and x0 % 2 == 0 and y0 % 2 == 0
        assert np.array_equal(st[1:], st0[1:]) and np.array_equal(c[1:], c0[1:])
        hh, ww = lab.shape
        assert np.array_equal(lab, lab0[y0:y0 + hh, x0:x0 + ww])
        outside = np.ones((h, w), bool)
        outside[y0:y0 + hh, x0:x0 + ww] = False
        assert not lab0[outside].any()
    n, lab, _, _, _ = components(np.zeros((h, w), np.uint8))
    assert n == 1 and lab.size == 0


def test_masks_on_the_foreground_box_equal_the_whole_frame():
    """The opening (around the subtractor's non-zero pixels), shadow join, closing and
    road-image mask (around the opened foreground) equal the same operations on the whole
    frame, bit for bit (blobs at the edges too, with and without an ROI)."""
    rng = np.random.default_rng(7)
    w, h = 320, 240
    roi = np.zeros((h, w), np.uint8)
    cv2.fillPoly(roi, [np.array([[0, 30], [300, 0], [320, 240], [20, 200]], np.int32)], 255)
    for shadow_join, mask in ((True, None), (False, None), (True, roi)):
        d = video.Detector((w, h), video.check_options({"shadow_join": shadow_join}), mask)
        for k in range(40):
            m = np.zeros((h, w), np.uint8)
            # every other frame all in a window (at the edges too): the boxes, not the whole frame
            u0, v0, uw, vh = (0, 0, w, h) if k % 2 else (int(rng.integers(-40, w - 40)), int(rng.integers(-30, h - 30)), 120, 90)
            for _ in range(int(rng.integers(0, 6))):
                x, y = int(rng.integers(u0 - 10, u0 + uw)), int(rng.integers(v0 - 10, v0 + vh))
                val = 255 if rng.random() < 0.7 else 127  # foreground or shadow
                cv2.rectangle(m, (x, y), (x + int(rng.integers(2, 40)), y + int(rng.integers(2, 30))), val, -1)
            su = np.clip(rng.integers(u0, u0 + uw, 40), 0, w - 1)
            sv = np.clip(rng.integers(v0, v0 + vh, 40), 0, h - 1)
            m[sv, su] = 255  # speckle for the opening
            # the whole-frame reference
            _, fg = cv2.threshold(m, 254, 255, cv2.THRESH_BINARY)
            if mask is not None:
                fg = cv2.bitwise_and(fg, mask)
            fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, d.k_open)
            if shadow_join:
                _, sh = cv2.threshold(m, 100, 255, cv2.THRESH_BINARY)
                fg = cv2.bitwise_or(fg, cv2.bitwise_and(sh, cv2.dilate(fg, d.k_close)))
            fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, d.k_close)
            free = cv2.bitwise_not(cv2.dilate(fg, d.k_close))
            got_fg, got_free = d._mask(m)
            assert np.array_equal(got_fg, fg) and np.array_equal(got_free, free)

"""The running-mean background model (``subtractor="running"``): the model on synthetic
frames, and the importer with it on rendered clips and the real clip."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import real_path
from tests.ingest.test_video import _check_real_tracks
from tracelab.cli import main
from tracelab.data.detections import Detections
from tracelab.errors import UsageError
from tracelab.ingest import video
from tracelab.ingest.video.background import RunningBackground
from tracelab.ingest.video.detector import Exposure, sample_quantiles
from tracelab.synth.videosim import render_video

cv2 = pytest.importorskip("cv2")

REAL = real_path("car-detection.mp4")


def _road(rng, h=120, w=160, noise=4.0):
    """A textured road and a function giving it with fresh sensor noise (sd ``noise``)."""
    base = np.zeros((h, w, 3), np.float64)
    base[:] = (96.0, 104.0, 110.0)
    base += rng.normal(0, 12, (h, w, 1))  # texture, fixed
    frames = np.clip(base + rng.normal(0, noise, (61, h, w, 3)), 0, 255).astype(np.uint8)  # 61: prime
    k = iter(range(10 ** 9))
    return base, lambda: frames[next(k) % 61].copy()


def test_still_noisy_scene_is_background():
    rng = np.random.default_rng(0)
    _, frame = _road(rng)
    bg = RunningBackground()
    masks = [bg.apply(frame()) for _ in range(200)]
    late = np.array(masks[50:])
    assert (late == 255).mean() < 1e-3  # noise of sd 4 per channel stays under the threshold


def test_object_is_foreground_shadow_is_marked_and_a_wait_is_not_learned_at_once():
    rng = np.random.default_rng(1)
    base, frame = _road(rng)
    bg = RunningBackground()
    for _ in range(600):  # past the start-up (the rate 1 / n until it reaches 1 / history)
        bg.apply(frame())
    for k in range(1000):  # a red box stands for 1000 frames (50 s at 20 fps), a shadow beside it
        f = frame()
        f[40:70, 30:80] = (40, 40, 200)
        f[40:70, 90:130] = np.clip(base[40:70, 90:130] * 0.6, 0, 255).astype(np.uint8)
        m = bg.apply(f)
        if k in (0, 999):
            assert (m[42:68, 32:78] == 255).mean() > 0.99, k  # the box: foreground, still at the end
            assert (m[42:68, 92:128] == 127).mean() > 0.9, k  # the darkened road: shadow
            assert (m[80:, :] != 0).mean() < 1e-2, k
    # with the foreground learned at the background's rate the box fades within that time
    bg = RunningBackground(foreground_rate=1.0)
    for _ in range(600):
        bg.apply(frame())
    for k in range(1000):
        f = frame()
        f[40:70, 30:80] = (40, 40, 200)
        m = bg.apply(f)
        if k == 299:
            assert (m[42:68, 32:78] == 255).mean() > 0.99  # not at once
    assert (m[42:68, 32:78] == 255).mean() < 0.5


def _two_cars(n=80, fps=20.0):
    t = np.arange(n) / fps
    a = np.column_stack([-24 + 14 * t, np.full(n, -3.0)])
    b = np.column_stack([24 - 9 * t, np.full(n, 4.0)])
    return Detections.from_arrays(np.concatenate([t, t]), ["a"] * n + ["b"] * n,
                                  np.concatenate([a[:, 0], b[:, 0]]), np.concatenate([a[:, 1], b[:, 1]]))


def test_synthetic_cars_are_tracked_where_they_are(tmp_path):
    path = tmp_path / "two.avi"
    truth = render_video(path, _two_cars(), size=(320, 240), bounds=(-20, 20, -15, 15), fps=20, seed=3)
    res = video.read(path, subtractor="running")
    assert res.summary["subtractor"] == "running"
    assert res.summary["tracks"] == 2, res.summary
    det = res.detections
    f = np.round(det.t * 20).astype(int)
    for tid in np.unique(det.track_id):
        m = det.track_id == tid
        # the truth vehicle nearest to this track's first point, compared frame by frame
        k = np.flatnonzero(truth.frame == f[m][0])
        g = truth.track_id[k[np.argmin(np.hypot(truth.u[k] - res.pixels[m][0, 0], truth.v[k] - res.pixels[m][0, 1]))]]
        err = []
        for fr, (u, v) in zip(f[m], res.pixels[m]):
            j = np.flatnonzero((truth.frame == fr) & (truth.track_id == g) & truth.visible)
            if j.size:
                err.append(np.hypot(truth.u[j[0]] - u, truth.v[j[0]] - v))
        assert len(err) >= 30 and np.median(err) < 1.5, (tid, len(err), np.median(err) if err else None)


def test_still_scene_gives_no_tracks(tmp_path):
    path = tmp_path / "still.avi"
    t = np.arange(0, 10, 0.05)
    far = Detections.from_arrays(t, ["x"] * t.size, np.full(t.size, 500.0), np.zeros(t.size))  # never in view
    render_video(path, far, size=(320, 240), bounds=(-20, 20, -15, 15), fps=20, seed=5)
    res = video.read(path, subtractor="running")
    assert res.frames == 200
    assert res.summary["tracks"] == 0 and res.summary["blobs"] == 0, res.summary


def _waiting_car(path, wait: float):
    fps = 20.0
    t = np.arange(0, 6 + wait, 1 / fps)
    x = np.where(t < 2.5, -20 + 8 * t, np.where(t < 2.5 + wait, 0.0, 8 * (t - 2.5 - wait)))
    render_video(path, Detections.from_arrays(t, ["w"] * t.size, x, np.zeros(t.size)), size=(320, 240),
                 bounds=(-20, 20, -15, 15), fps=fps, seed=4)


@pytest.mark.parametrize("hold", [True, False])
def test_car_waiting_ten_seconds_is_not_lost(tmp_path, hold):
    """Without the detector's hold, the model itself keeps a car waiting 10 s in the
    foreground (learned at a tenth of the rate); at the full rate it fades and the track splits."""
    path = tmp_path / "wait.avi"
    _waiting_car(path, 10.0)
    res = video.read(path, subtractor="running", hold_standing=hold)
    assert res.summary["tracks"] == 1, res.summary
    det = res.detections
    assert det.t.min() < 1.0 and det.t.max() > 13.5
    standing = (det.t > 3.0) & (det.t < 12.5)
    assert standing.sum() >= 0.95 * 190
    if not hold:
        fast = video.read(path, subtractor="running", hold_standing=False, foreground_rate=1.0)
        assert fast.summary["tracks"] != 1, fast.summary


def test_bad_subtractor_names_the_choices(tmp_path):
    path = tmp_path / "two.avi"
    render_video(path, _two_cars(20), size=(320, 240), bounds=(-20, 20, -15, 15), fps=20, seed=3)
    with pytest.raises(UsageError, match="mog2, knn, running"):
        video.read(path, subtractor="gmg")
    with pytest.raises(UsageError, match="foreground_rate"):
        video.read(path, subtractor="running", foreground_rate=-1)


def test_cli_bad_subtractor_is_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        main(["ingest", "x.mp4", "--subtractor", "gmg"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("tracelab ingest: error:")
    assert "(choose from " + ", ".join(f"'{s}'" for s in video.options.SUBTRACTORS) + ")" in err[-1]
    assert not any("Traceback" in ln for ln in err)


def _spans(res):
    det = res.detections
    f = np.round(det.t * 12.5).astype(int)
    out = []
    for tid in np.unique(det.track_id):
        m = det.track_id == tid
        v = res.pixels[m][np.argsort(det.t[m]), 1]
        out.append((int(f[m].min()), int(f[m].max()), int(m.sum()), float(v[-1] - v[0])))
    return sorted(out)


@pytest.mark.slow
def test_real_video_same_cars_as_mog2():
    """car-detection.mp4: the same four tracks as the default (MOG2) finds, each within a
    frame of MOG2's at either end, as many detections within two, the same crossing."""
    if not REAL.exists():
        pytest.skip(f"real video not available at {REAL}")
    ours, ref = _spans(video.read(REAL, subtractor="running")), _spans(video.read(REAL))
    assert len(ours) == len(ref) == 4, (ours, ref)
    for (f0, f1, n, dv), (g0, g1, m, dw) in zip(ours, ref):
        assert abs(f0 - g0) <= 1 and abs(f1 - g1) <= 1 and abs(n - m) <= 2, (ours, ref)
        assert abs(dv - dw) <= 15 and abs(dv) > 0.85 * 432, (ours, ref)


def test_real_video_by_eye_counts():
    """car-detection.mp4 against the cars counted by eye (tests/ingest/test_video.py)."""
    if not REAL.exists():
        pytest.skip(f"real video not available at {REAL}")
    _check_real_tracks(video.read(REAL, subtractor="running"), (768, 432))


def test_ghost_of_an_object_in_the_first_frames_is_repaired():
    """A box in the first three frames only: the model starts as the first frame, so without
    the start-up sample its ghost stays foreground (learned at the slow rate); with it the
    ghost is gone within a few frames.  A box driving in slowly over the same frames stays
    foreground (a blob of which at most half looks like a ghost)."""
    rng = np.random.default_rng(2)
    _, frame = _road(rng)
    for boot, gone in ((64, True), (0, False)):
        bg = RunningBackground(bootstrap=boot)
        for k in range(60):
            f = frame()
            if k < 3:
                f[40:70, 30:80] = (40, 40, 200)
            m = bg.apply(f)
            if k == 12:
                assert ((m[42:68, 32:78] == 255).mean() < 0.01) == gone, (boot, k)
        assert ((m[42:68, 32:78] == 255).mean() < 0.01) == gone, boot
        assert (bg.repaired > 0) == gone
    bg = RunningBackground()
    for k in range(70):
        f = frame()
        x1 = min(1 + k, 80)  # drives in from the left edge, 1 px a frame: 50 px long at frame 49
        f[40:70, max(0, x1 - 50):x1] = (40, 40, 200)
        m = bg.apply(f)
        if k >= 10:
            x0 = max(0, x1 - 50)
            assert (m[42:68, x0 + 2:x1 - 2] == 255).mean() > 0.99, k
    assert bg.samples is None  # dropped after the start-up


def _leaving_car(path):
    """A car in view from the first frame, driving off after 0.2 s."""
    fps = 20.0
    t = np.arange(0, 5, 1 / fps)
    x = -10 + 6 * np.maximum(t - 0.2, 0)
    return render_video(path, Detections.from_arrays(t, ["a"] * t.size, x, np.zeros(t.size)), size=(320, 240),
                        bounds=(-20, 20, -15, 15), fps=fps, seed=4)


def test_car_in_the_first_frame_leaves_no_ghost(tmp_path):
    """Written and decoded by OpenCV: no blob stays where the car stood in the first frame
    (without the start-up sample one stays there to the end), nor a tracked point without
    the standing-vehicle hold.  (With it, MOG2 and this model alike keep a ghost whose track
    began as the car's held as a standing vehicle: the detector's road image is the first frame.)"""
    path = tmp_path / "leave.avi"
    truth = _leaving_car(path)
    k = np.flatnonzero((truth.track_id == "a") & (truth.frame == 0))[0]
    u0, v0 = truth.u[k], truth.v[k]
    late = 0
    for fb in video.iter_frames_detections(path, subtractor="running"):
        if fb.t > 2.5 and len(fb.areas):
            late += int((np.hypot(fb.centroids[:, 0] - u0, fb.centroids[:, 1] - v0) < 8).sum())
    assert late == 0
    res = video.read(path, subtractor="running", hold_standing=False)
    near = np.hypot(res.pixels[:, 0] - u0, res.pixels[:, 1] - v0) < 8
    assert not (near & (res.detections.t > 2.5)).any()


def test_exposure_map_equals_per_plane_add_weighted():
    """The running model's exposure normalisation (one diagonal cv2.transform) gives the
    values of the per-plane cv2.addWeighted it replaced, for gains and offsets of any size."""
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    ref = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    sub = (slice(None, None, 2), slice(None, None, 2))
    for _ in range(20):
        ex = Exposure(sub, None, (64, 48), True)
        ex.normalise(ref)
        frame = np.clip(img * rng.uniform(0.3, 3.0) + rng.uniform(-60, 60), 0, 255).astype(np.uint8)
        got = ex.normalise(frame).copy()
        q = ex.ref_q
        f = sample_quantiles(frame[sub], None)
        gain = np.clip((q[2] - q[0]) / np.maximum(f[2] - f[0], 1.0), 0.25, 4.0)
        off = q[1] - gain * f[1]
        planes = list(cv2.split(frame))
        for k, p in enumerate(planes):
            cv2.addWeighted(p, float(gain[k]), p, 0.0, float(off[k]), p)
        assert np.array_equal(got, cv2.merge(planes))

"""Rerun recordings: written by tracelab.sinks.rerun.write_recording, read back headless with rerun.chunk.RrdReader."""

from __future__ import annotations

import shutil
import subprocess
from collections import defaultdict

import numpy as np
import pytest
from rerun.chunk import RrdReader

from tracelab import stages
from tracelab.errors import UsageError
from tracelab.method.align.arc import ArcAlignment
from tracelab.sinks.rerun import layout
from tracelab.sinks.rerun.inputs import TestInput, TrainInput, VideoInput
from tracelab.sinks.rerun.layout import ELLIPSE_POINTS
from tracelab.sinks.rerun.writer import write_recording
from tracelab.synth.simulate import simulate

NS = 1e9


@pytest.fixture(scope="module")
def run():
    """A small real evaluation: simulate, train (reconstruct, cluster K=3, model), classify."""
    p = stages.Params(along="time", k=3)
    train_sim = simulate(n_tracks=150, seed=0)
    tr = stages.train(train_sim.detections, p)
    test_sim = simulate(n_tracks=30, seed=1)
    te = stages.test(tr.model, test_sim.detections, p)
    return train_sim, tr, te


def _write(path, run, **kw):
    train_sim, tr, te = run
    kw.setdefault("recording_id", "test-session")
    return write_recording(
        path, model=tr.model, train=TrainInput(tr.tracks, tr.clusters.labels, tr.trajectories),
        test=TestInput(te.tracks, te.replay), detections=train_sim.detections, **kw,
    )


def _read(path):
    """entity path -> list of (is_static, timelines, record batch)."""
    reader = RrdReader(path)
    out = defaultdict(list)
    for ch in reader.stream():
        out[ch.entity_path].append((ch.is_static, set(ch.timeline_names), ch.to_record_batch()))
    return reader, out


def _col(batches, name):
    """All values of one component column over an entity's chunks, in row order by time."""
    rows = []
    for static, _, rb in batches:
        if name in rb.schema.names:
            t = rb.column("time").cast("int64").to_numpy() if "time" in rb.schema.names else np.zeros(rb.num_rows, np.int64)
            for ti, v in zip(t, rb.column(name).to_pylist()):
                rows.append((ti, v))
    rows.sort(key=lambda r: r[0])
    return [r[0] for r in rows], [r[1] for r in rows]


def _replay_path(te, i):
    return "/map/replay/" + layout.entity_name(te.tracks.track_id[i] if not te.tracks.source[i] else f"{te.tracks.source[i]}:{te.tracks.track_id[i]}")


def test_layout_static_geometry_and_ellipses(tmp_path, run):
    _, tr, te = run
    m = tr.model
    path = _write(tmp_path / "a.rrd", run)
    reader, ents = _read(path)
    (store,) = reader.recordings()
    assert store.recording_id == "test-session" and store.application_id == "tracelab"
    names = m.names
    for c in names:
        for leaf in ("model/{}/mean", "model/{}/ellipses", "model/{}/band", "train/{}/points", "train/{}/trajectories"):
            e = "/map/" + leaf.format(c)
            assert e in ents, e
            assert all(static for static, _, _ in ents[e]), f"{e} must be static"
    # one entity per cluster holds all its trajectories: as many strips as member tracks
    for c in range(m.k):
        _, (strips,) = _col(ents[f"/map/train/{names[c]}/trajectories"], "LineStrips2D:strips")
        assert len(strips) == int(np.sum(tr.clusters.labels == c))
        assert len(strips[0]) == m.grid.n
    # ellipses: clusters x model times, closed, 2 sd wide along each (uncorrelated) axis
    ix, iy = m.dims.index("x"), m.dims.index("y")
    total = 0
    for c in range(m.k):
        _, (strips,) = _col(ents[f"/map/model/{names[c]}/ellipses"], "LineStrips2D:strips")
        total += len(strips)
        for n in (0, m.grid.n // 2, m.grid.n - 1):
            e = np.asarray(strips[n])
            assert e.shape == (ELLIPSE_POINTS, 2)
            np.testing.assert_allclose(e[0], e[-1], atol=1e-5)
            sx = np.sqrt(m.cov[c, ix, n, n])
            sy = np.sqrt(m.cov[c, iy, n, n])
            np.testing.assert_allclose(e[:, 0].max() - m.mean[c, ix, n], 2 * sx, rtol=1e-3, atol=1e-4)
            np.testing.assert_allclose(m.mean[c, iy, n] - e[:, 1].min(), 2 * sy, rtol=1e-3, atol=1e-4)
        _, (mean,) = _col(ents[f"/map/model/{names[c]}/mean"], "LineStrips2D:strips")
        np.testing.assert_allclose(np.asarray(mean[0])[:, 0], m.mean[c, ix], rtol=1e-5, atol=1e-4)
        # the band: at each grid point, the two points of its 2-sd ellipse farthest to either
        # side of the mean path (on the ellipse, and no point of it reaches farther)
        _, (band,) = _col(ents[f"/map/model/{names[c]}/band"], "LineStrips2D:strips")
        assert len(band) == 2 and all(len(b) == m.grid.n for b in band)
        mu = np.stack([m.mean[c, ix], m.mean[c, iy]], axis=-1)
        tan = np.gradient(mu, axis=0)
        for n in range(1, m.grid.n - 1):
            if np.hypot(*tan[n]) < 1e-6:
                continue
            u = np.array([-tan[n, 1], tan[n, 0]]) / np.hypot(*tan[n])
            S = np.diag([m.cov[c, ix, n, n], m.cov[c, iy, n, n]])
            reach = 2 * np.sqrt(u @ S @ u)  # how far the ellipse reaches along the normal
            for side, b in zip((1, -1), band):
                d = np.asarray(b[n], np.float64) - mu[n]
                np.testing.assert_allclose(d @ np.linalg.solve(S, d), 4.0, rtol=2e-3)  # on the 2-sd ellipse
                np.testing.assert_allclose(side * d @ u, reach, rtol=2e-3, atol=1e-4)
    assert total == m.k * m.grid.n
    # threshold distributions, same layout
    thr = layout.threshold_names(m)
    assert len(thr) == m.thr_pairs.shape[0] > 0
    for i, name in enumerate(thr):
        _, (strips,) = _col(ents[f"/map/thresholds/{layout.entity_name(name)}/ellipses"], "LineStrips2D:strips")
        assert len(strips) == m.grid.n
    # map flip for metres; no other timelines than time/frame/track_time anywhere (no log_time/log_tick)
    assert "/map" in ents
    for e, batches in ents.items():
        for static, tl, _ in batches:
            assert tl <= {"time", "frame", "track_time"}, (e, tl)
    # entity count bounded: static + two per replayed track (the track, its decisions)
    n_static = 1 + 5 * m.k + 2 * len(thr) + 1 + m.k + 1  # map, model+train, thresholds, detections, test points, labels
    assert len(ents) <= n_static + 2 * len(te.tracks)
    # draw order: raw data under the model, the labels on top
    def order(e):
        rb = ents[e][0][2]
        return next(rb.column(n).to_pylist()[0][0] for n in rb.schema.names if n.endswith(":draw_order"))
    det = next(e for e in ents if e.startswith("/map/detections/"))
    c0 = names[0]
    assert order(det) < order(f"/map/train/{c0}/trajectories") < order(f"/map/model/{c0}/ellipses") \
        < order(f"/map/model/{c0}/mean") < order("/map/labels")


def test_replay_series_equal_classifier_output(tmp_path, run):
    _, tr, te = run
    m, rp, tracks = tr.model, te.replay, te.tracks
    path = _write(tmp_path / "b.rrd", run)
    _, ents = _read(path)
    replay_ents = [e for e in ents if e.startswith("/map/replay/") and not e.endswith("/decision")]
    assert len(replay_ents) == len(tracks)
    for i in (0, len(tracks) // 2, len(tracks) - 1):
        e = _replay_path(te, i)
        rows = np.flatnonzero(rp.track == i)
        rows = rows[np.lexsort((rp.final[rows], rp.t[rows]))]
        t_ns, scal = _col(ents[e], "Scalars:scalars")
        assert len(scal) == rows.size + 1 and scal[-1] == []
        np.testing.assert_allclose(np.asarray(scal[:-1]), np.concatenate([rp.distances[rows], rp.thresholds[rows]], axis=1))
        np.testing.assert_allclose(np.asarray(t_ns[:-1]) / NS, rp.t[rows] + tracks.t0[i], atol=1e-6)
        # series names and colours match the map's labels
        _, names = _col(ents[e], "SeriesLines:names")
        _, map_labels = _col(ents["/map/labels"], "Points2D:labels")
        assert names[0] == map_labels[0] + layout.threshold_names(m)
        assert all(lab.startswith(f"{m.names[c]} ") for c, lab in enumerate(map_labels[0]))
        # the per-track clock: seconds since the track's first detection, so tracks overlay from 0
        (rb,) = [rb for static, _, rb in ents[e] if not static]  # one chunk per replayed track
        ts, xs, ys = tracks.track(i)
        np.testing.assert_allclose(rb.column("track_time").cast("int64").to_numpy()[: rows.size] / NS, rp.t[rows] - ts[0], atol=1e-6)
        # position rows and the reconstruction so far (k grid points at each row), then the
        # empty row that takes them off the map
        _, pos = _col(ents[e], "Points2D:positions")
        assert len(pos) == rows.size + 1 and pos[-1] == []
        np.testing.assert_allclose(pos[0][0], [xs[0], ys[0]], atol=1e-4)
        _, strips = _col(ents[e], "LineStrips2D:strips")
        assert [len(s[0]) for s in strips[:-1]] == rp.k[rows].tolist() and strips[-1] == []
        # one text log entry per decision change (the first decision included)
        t_dec, texts = _col(ents[e + "/decision"], "TextLog:text")
        dec = rp.decision[rows]
        changes = np.flatnonzero(np.concatenate([[True], dec[1:] != dec[:-1]]))
        assert len(texts) == changes.size
        assert texts[-1][0].split(": ")[1].startswith(m.names[dec[-1]])
        # the decision marker: on the decided cluster's curve where the decision took its final value
        _, marks = _col(ents[e + "/decision"], "Scalars:scalars")
        assert [len(v) for v in marks[:-1]] == [0] * (changes.size - 1)
        np.testing.assert_allclose(marks[-1], [rp.distances[rows[changes[-1]], dec[-1]]])
        np.testing.assert_allclose(np.asarray(t_dec) / NS, rp.t[rows[changes]] + tracks.t0[i], atol=1e-6)


def test_blueprint_embedded(tmp_path, run):
    path = _write(tmp_path / "c.rrd", run)
    reader = RrdReader(path)
    (bp,) = reader.blueprints()
    kinds = set()
    for ch in reader.stream(store=bp):
        rb = ch.to_record_batch()
        assert set(ch.timeline_names) == {"blueprint"}  # no wall-clock log_time
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            kinds.update(v for row in rb.column("ViewBlueprint:class_identifier").to_pylist() for v in row)
    assert {"2D", "TimeSeries", "TextLog"} <= kinds


def test_replay_cap(tmp_path, run):
    _, _, te = run
    path = _write(tmp_path / "d.rrd", run, max_replay=7)
    _, ents = _read(path)
    replay = [e for e in ents if e.startswith("/map/replay/") and not e.endswith("/decision")]
    assert len(replay) == 7
    path = _write(tmp_path / "e.rrd", run, max_replay=0)
    _, ents = _read(path)
    assert not [e for e in ents if e.startswith("/map/replay/")]
    # test tracks beyond the cap still appear, as points by final decision
    assert any(e.startswith("/map/test/") for e in ents)


@pytest.mark.skipif(shutil.which("rerun") is None, reason="rerun CLI not on PATH")
def test_deterministic_rrd_compare(tmp_path, run):
    a = _write(tmp_path / "a.rrd", run)
    b = _write(tmp_path / "b.rrd", run)
    r = subprocess.run(["rerun", "rrd", "compare", str(a), str(b)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    # and the comparison can fail: another replay cap changes the data
    c = _write(tmp_path / "c.rrd", run, max_replay=5)
    r = subprocess.run(["rerun", "rrd", "compare", str(a), str(c)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0


def test_pixels_and_video_overlays(tmp_path, run):
    _, tr, te = run
    rng = np.random.default_rng(0)
    frame = np.repeat(np.arange(10), 3)
    x, y = rng.uniform(0, 640, frame.size), rng.uniform(0, 480, frame.size)
    boxes = np.stack([x - 10, y - 5, x + 10, y + 5], axis=1)
    video = VideoInput(frame=frame, x=x, y=y, track_id=np.tile(["a", "b", "c"], 10), boxes=boxes)
    path = write_recording(tmp_path / "v.rrd", model=tr.model, video=video, units="px", recording_id="v")
    _, ents = _read(path)
    assert "/map" not in ents  # no y flip for pixels
    batches = ents["/video/tracks"]
    assert all(tl == {"frame"} for _, tl, _ in batches)
    rb = batches[0][2]
    assert rb.num_rows == 10
    assert rb.column("frame").to_pylist() == list(range(10))
    pts = rb.column("Points2D:positions").to_pylist()
    assert [len(p) for p in pts] == [3] * 10
    np.testing.assert_allclose(np.asarray(rb.column("Boxes2D:half_sizes").to_pylist()[0]), [[10, 5]] * 3, atol=1e-4)
    # with video the recording opens on the frame timeline, where the frames are
    (tl,) = [c["TimePanelBlueprint:timeline"] for c in _blueprint_values(RrdReader(path)).values() if "TimePanelBlueprint:timeline" in c]
    assert tl == ["frame"]
    with pytest.raises(UsageError, match="units"):
        write_recording(tmp_path / "bad.rrd", model=tr.model, units="furlongs")


def test_view_command_from_model(tmp_path, run):
    from tracelab.cli.app import main
    from tracelab.ingest.tableio import write_detections

    _, tr, _ = run
    model_path = tr.model.save(tmp_path / "model.npz")
    det = simulate(n_tracks=12, seed=3).detections
    det_path = write_detections(tmp_path / "det.csv", det)
    out = tmp_path / "view.rrd"
    assert main(["view", str(model_path), "--detections", str(det_path), "--rrd", str(out), "-q"]) == 0
    reader, ents = _read(out)
    assert reader.recordings()[0].recording_id == "model:model.npz:det.csv"
    assert len([e for e in ents if e.startswith("/map/replay/") and not e.endswith("/decision")]) == 12
    assert main(["view", str(tmp_path / "missing"), "-q"]) == 2


def test_view_session_matches_run_rrd(tmp_path):
    """``tracelab run --rrd`` and ``tracelab view SESSION`` give the same recording."""
    import tracelab.pipeline.recording  # noqa: F401
    from tracelab.cli.app import main
    from tracelab.ingest.tableio import write_detections

    det_path = write_detections(tmp_path / "sim.csv", simulate(n_tracks=120, seed=2).detections)
    sess = tmp_path / "session"
    run_rrd = tmp_path / "run.rrd"
    assert main(["run", str(det_path), "--session", str(sess), "--rrd", str(run_rrd), "--k", "3", "-q"]) == 0
    assert main(["view", str(sess), "-q"]) == 0
    view_rrd = sess / "recording.rrd"
    reader, ents = _read(view_rrd)
    assert reader.recordings()[0].recording_id.startswith("tracelab-")
    assert any(e.startswith("/map/replay/") for e in ents)
    assert any(e.startswith("/map/train/") and e.endswith("/trajectories") for e in ents)
    assert shutil.which("rerun"), "the rerun CLI (installed with rerun-sdk, a hard dependency) is not on PATH"
    r = subprocess.run(["rerun", "rrd", "compare", str(run_rrd), str(view_rrd)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    # not a session
    (tmp_path / "empty").mkdir()
    assert main(["view", str(tmp_path / "empty"), "-q"]) == 2


def test_video_file_frames(tmp_path, run):
    """A real video through the importer: frames stored (mp4v is not decodable by Rerun, so
    JPEG frames), centroids and boxes per frame on the frame timeline."""
    import cv2  # noqa: F401

    from tracelab.ingest import video as iv
    from tracelab.synth.videosim import render_video

    _, tr, _ = run
    vpath = tmp_path / "v.mp4"
    render_video(vpath, simulate(n_tracks=4, seed=0), size=(320, 240), fps=20.0)
    res = iv.read(vpath)
    vi = VideoInput.from_result(res, path=vpath)
    path = write_recording(tmp_path / "v.rrd", model=tr.model, video=vi, units="px", recording_id="v")
    _, ents = _read(path)
    frames = sum(rb.num_rows for _, _, rb in ents["/video/frame"])
    assert frames == res.frames
    rb = ents["/video/frame"][0][2]
    assert rb.column("EncodedImage:media_type").to_pylist()[0] == ["image/jpeg"]
    n_pts = sum(len(p) for _, _, rb in ents["/video/tracks"] for p in rb.column("Points2D:positions").to_pylist())
    assert n_pts == len(res.detections)


def test_arc_model_undecided_rows(tmp_path):
    """Arc-length models: rows before the gate have decision -1 (drawn grey, logged as
    'undecided'); the reconstruction so far is the observed path."""
    p = stages.Params(k=3, along="arc")
    tr = stages.train(simulate(n_tracks=100, seed=0).detections, p)
    te = stages.test(tr.model, simulate(n_tracks=10, seed=1).detections, p)
    rp = te.replay
    i = int(rp.track[np.flatnonzero(rp.decision < 0)[0]])
    path = write_recording(tmp_path / "arc.rrd", model=tr.model, train=tr, test=te, recording_id="arc")
    _, ents = _read(path)
    e = _replay_path(te, i)
    rows = np.flatnonzero(rp.track == i)
    rows = rows[np.lexsort((rp.final[rows], rp.t[rows]))]
    _, texts = _col(ents[e + "/decision"], "TextLog:text")
    # the undecided start is not logged as a decision: the first entry is the first cluster
    # decided (no "was undecided"), unless the track never decides
    dec = rp.decision[rows]
    if np.any(dec >= 0):
        assert "undecided" not in texts[0][0] and texts[0][0].startswith(f"{te.tracks.track_id[i]}: ")
    else:
        assert len(texts) == 1 and "undecided" in texts[0][0]
    _, cols = _col(ents[e], "Points2D:colors")
    grey = int.from_bytes(bytes([*layout.GREY, 255]), "big")
    assert cols[0][0] == grey
    _, scal = _col(ents[e], "Scalars:scalars")
    np.testing.assert_allclose(np.asarray(scal[:-1]), np.concatenate([rp.distances[rows], rp.thresholds[rows]], axis=1))
    _, strips = _col(ents[e], "LineStrips2D:strips")
    strips = strips[:-1]  # the last row is the empty one after the track ended
    ts, _, _ = te.tracks.track(i)
    assert len(strips[0][0]) == 1 and len(strips[-1][0]) <= len(ts)


def test_clear_after_and_example_tabs(tmp_path, run):
    _, tr, te = run
    path = _write(tmp_path / "f.rrd", run, clear_after=2.0)
    reader, ents = _read(path)
    i = 0
    e = _replay_path(te, i)
    t_ns, pos = _col(ents[e], "Points2D:positions")
    rows = np.flatnonzero(te.replay.track == i)
    t_end = te.replay.t[rows].max() + te.tracks.t0[i]
    # the marker and path leave the map clear_after seconds after the last row: an empty row
    assert pos[-1] == [] and all(len(p) == 1 for p in pos[:-1]) and abs(t_ns[-1] / NS - (t_end + 2.0)) < 1e-6
    # the blueprint's first distances tab holds one example track per final decision
    queries = []
    for ch in reader.stream(store=reader.blueprints()[0]):
        rb = ch.to_record_batch()
        if "ViewContents:query" in rb.schema.names:
            queries.extend(q for row in rb.column("ViewContents:query").to_pylist() for q in row)
    n_moves = np.unique(te.final).size
    # the same examples on the map, in the first distances tab and in the decisions log
    ex = [q for q in queries if q.startswith("+ /map/replay/")]
    assert len(set(ex)) == n_moves and len(ex) == 3 * n_moves
    assert "- /map/replay/**" in queries
    path = _write(tmp_path / "g.rrd", run, clear_after=None)
    _, ents = _read(path)
    _, pos = _col(ents[e], "Points2D:positions")
    assert all(len(p) == 1 for p in pos)


@pytest.mark.slow
def test_view_video_session(tmp_path):
    """An uncalibrated video through ``tracelab run``: ``view`` shows the map in pixels and the
    video frames with the tracked centroids on the frame timeline."""
    import tracelab.pipeline.recording  # noqa: F401
    from tracelab.cli.app import main
    from tracelab.synth.videosim import render_video

    vpath = tmp_path / "cam.mp4"
    render_video(vpath, simulate(n_tracks=40, seed=0), size=(320, 240), fps=20.0)
    sess = tmp_path / "session"
    assert main(["run", str(vpath), "--session", str(sess), "--k", "3", "-q"]) == 0
    assert main(["view", str(sess), "-q"]) == 0
    _, ents = _read(sess / "recording.rrd")
    assert "/map" not in ents  # pixels: no y flip
    assert sum(rb.num_rows for _, _, rb in ents["/video/frame"]) > 0
    from tracelab.session.directory import Session

    det = Session(sess, create=False).detections()
    n_pts = sum(len(p) for _, _, rb in ents["/video/tracks"] for p in rb.column("Points2D:positions").to_pylist())
    assert n_pts == len(det)


def _blueprint_values(reader):
    """blueprint entity path -> {column: first value}."""
    out = defaultdict(dict)
    for ch in reader.stream(store=reader.blueprints()[0]):
        rb = ch.to_record_batch()
        for n in rb.schema.names:
            if ":" in n:
                out[ch.entity_path][n] = rb.column(n).to_pylist()[0]
    return out


def test_blueprint_opens_on_the_model(tmp_path, run):
    _, tr, _ = run
    m = tr.model
    reader = RrdReader(_write(tmp_path / "bp.rrd", run))
    bp = _blueprint_values(reader)
    # thresholds, training points and the stacked model ellipses present but hidden on the map
    hidden = {e.split("/overrides")[1].removesuffix("/visualizers") for e, cols in bp.items()
              if cols.get("EntityBehavior:visible") == [False]}
    assert hidden == {"/map/thresholds", *(f"/map/train/{c}/points" for c in m.names),
                      *(f"/map/model/{c}/ellipses" for c in m.names)}
    # the map opens on the model region (y flipped: the map's metres are drawn y up)
    (bounds,) = [c["VisualBounds2D:range"][0] for c in bp.values() if "VisualBounds2D:range" in c]
    (x0, x1), (y0, y1) = layout.model_bounds(m)
    np.testing.assert_allclose(bounds["x_range"], [x0, x1])
    np.testing.assert_allclose(bounds["y_range"], [-y1, -y0])
    # the per-track clock first; the decision log shows its body only; no legend over the curves
    (tl,) = [c["TimePanelBlueprint:timeline"] for c in bp.values() if "TimePanelBlueprint:timeline" in c]
    assert tl == ["track_time"]
    (cols,) = [c["TextLogColumns:text_log_columns"] for c in bp.values() if "TextLogColumns:text_log_columns" in c]
    assert [c["kind"] for c in cols if c["visible"]] == [3]  # Body
    legends = [c["PlotLegend:visible"] for c in bp.values() if "PlotLegend:visible" in c]
    assert legends and all(v == [False] for v in legends)


@pytest.mark.skipif(shutil.which("rerun") is None, reason="rerun CLI not on PATH")
def test_rrd_stats_one_chunk_per_entity(tmp_path, run):
    path = _write(tmp_path / "s.rrd", run)
    r = subprocess.run(["rerun", "rrd", "stats", str(path)], capture_output=True, text=True, timeout=120, check=True)
    out = r.stdout + r.stderr
    assert "Optimization check" in out
    assert "unoptimized" not in out, out[-1500:]
    assert "excess:                    0 chunks" in out or "excess: 0 chunks" in " ".join(out.split())


def test_movement_labels_name_clusters_everywhere(tmp_path, run):
    """Ground-truth movement labels name each cluster on the map, in the plot and in the log."""
    train_sim, tr, te = run
    truth = np.array([train_sim.labels[str(t)] for t in tr.tracks.track_id], dtype=object)
    path = write_recording(tmp_path / "mv.rrd", model=tr.model, recording_id="mv", detections=train_sim.detections,
                           train=TrainInput(tr.tracks, tr.clusters.labels, tr.trajectories, movements=truth),
                           test=TestInput(te.tracks, te.replay))
    _, ents = _read(path)
    _, (labels,) = _col(ents["/map/labels"], "Points2D:labels")
    want = layout.movement_labels(tr.model, labels=tr.clusters.labels, movements=truth)
    assert labels == want and all(lab.split(" ", 1)[1] in set(truth) for lab in labels)
    e = _replay_path(te, 0)
    _, names = _col(ents[e], "SeriesLines:names")
    assert names[0][: tr.model.k] == want
    _, texts = _col(ents[e + "/decision"], "TextLog:text")
    final = int(te.replay.final_decisions(len(te.tracks))[0])
    assert want[final] in texts[-1][0]
    with pytest.raises(UsageError, match="movement label"):
        write_recording(tmp_path / "bad.rrd", model=tr.model, train=TrainInput(tr.tracks, tr.clusters.labels, movements=truth[:3]))


def test_arc_replay_draws_the_classifiers_filtered_path(tmp_path):
    """Along arc the replayed path so far is the classifier's filtered position after each
    observation (``online_path``), not the raw detections; the marker stays on the raw one."""
    p = stages.Params(along="arc", k=3)
    train_sim = simulate(n_tracks=150, seed=0)
    tr = stages.train(train_sim.detections, p)
    te = stages.test(tr.model, simulate(n_tracks=12, seed=1).detections, p)
    path = write_recording(tmp_path / "arc.rrd", model=tr.model, train=TrainInput(tr.tracks, tr.clusters.labels, tr.trajectories),
                           test=TestInput(te.tracks, te.replay), detections=train_sim.detections, recording_id="arc")
    _, ents = _read(path)
    online = ArcAlignment().online_path(tr.model, te.tracks)
    for i in (0, len(te.tracks) - 1):
        ts, xs, ys = te.tracks.track(i)
        mine = online[te.tracks.offsets[i]: te.tracks.offsets[i + 1]]
        _, strips = _col(ents[_replay_path(te, i)], "LineStrips2D:strips")
        _, pos = _col(ents[_replay_path(te, i)], "Points2D:positions")
        last = np.asarray(strips[-2][0])  # the final row: the whole path so far
        np.testing.assert_allclose(last, mine[: len(last)], atol=1e-4)
        assert not np.allclose(last, np.stack([xs, ys], axis=1)[: len(last)], atol=1e-3)  # not the raw detections
        np.testing.assert_allclose(pos[0][0], [xs[0], ys[0]], atol=1e-4)

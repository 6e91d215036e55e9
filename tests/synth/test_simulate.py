"""Tests of the intersection simulator (tracelab.synth.simulate) and `tracelab simulate`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tracelab.cli.app import main
from tracelab.data.detections import prepare, to_tracks, validate
from tracelab.errors import UsageError
from tracelab.ingest.tableio import labels_path_for, read_detections, read_labels
from tracelab.synth.simulate import BOX, movement_names, simulate


@pytest.fixture(scope="module")
def paper():
    return simulate(1000, seed=3)


@pytest.fixture(scope="module")
def real():
    return simulate(1000, seed=5, approaches=4, realistic=True)


def _tracks(sim):
    clean, rep = validate(sim.detections)
    return clean, rep, to_tracks(clean)


def _same(a, b):
    da, db = a.detections, b.detections
    return (
        len(da) == len(db)
        and np.array_equal(da.t, db.t)
        and np.array_equal(da.x, db.x)
        and np.array_equal(da.y, db.y)
        and np.array_equal(da.track_id, db.track_id)
        and a.labels == b.labels
    )


def test_deterministic_for_a_seed_and_seeds_differ():
    a, b, c = simulate(200, seed=11), simulate(200, seed=11), simulate(200, seed=12)
    assert _same(a, b)
    assert not _same(a, c)
    ra, rb = simulate(100, seed=1, realistic=True), simulate(100, seed=1, realistic=True)
    assert _same(ra, rb)
    assert np.array_equal(ra.truth.x_true, rb.truth.x_true)


def test_movements_and_labels():
    assert movement_names(1) == ["S_left", "S_straight", "S_right"]
    assert len(movement_names(4)) == 12 and len(set(movement_names(4))) == 12
    s1 = simulate(600, seed=0)
    assert s1.movements == movement_names(1)
    assert set(s1.labels.values()) == set(s1.movements)
    counts = np.array([list(s1.labels.values()).count(m) for m in s1.movements])
    assert counts.min() > 0.2 * 600  # roughly balanced
    s4 = simulate(1200, seed=0, approaches=4)
    assert len(s4.movements) == 12 and set(s4.labels.values()) == set(s4.movements)
    # every track has a label, ids look like veh0000
    assert set(s4.labels) == set(np.unique(s4.detections.track_id))
    assert sorted(s4.labels)[0] == "veh0000"
    assert s4.detections.source.tolist()[:3] == ["", "", ""]


def test_passes_validation(paper, real):
    for sim in (paper, real):
        clean, rep, tracks = _tracks(sim)
        assert len(tracks) == len(sim.labels)
        assert "dropped_too_few_points" not in rep.counts
        assert "rows_duplicate_merged" not in rep.counts
        assert np.all(np.isfinite(sim.detections.x)) and np.all(np.isfinite(sim.detections.y))


def test_paper_durations_fit_the_horizon(paper):
    _, _, tracks = _tracks(paper)
    dur = tracks.durations
    assert dur.max() <= 3.6
    assert np.mean((dur >= 2.9) & (dur <= 3.55)) > 0.75  # most cover ~3-3.5 s
    assert np.mean(dur < 2.9) > 0.03  # some a bit shorter
    assert dur.min() > 1.8  # short tracks that lost their last frames
    # the preprocessing keeps them all (truncated or extrapolated to 3 s)
    kept, rep = prepare(paper.detections, horizon=3.0, min_duration=1.0)
    assert len(kept) == len(tracks)


def test_paper_tracks_start_at_the_stop_line_and_complete_the_movement(paper):
    _, _, tracks = _tracks(paper)
    lab = np.array([paper.labels[i] for i in tracks.track_id])
    x0 = tracks.x[tracks.offsets[:-1]]
    y0 = tracks.y[tracks.offsets[:-1]]
    xe = tracks.x[tracks.offsets[1:] - 1]
    ye = tracks.y[tracks.offsets[1:] - 1]
    # first detection near the south stop line (y = -7), within noise + offset + drops
    # (0-2.5 m before it; lost first frames move a few tracks further in)
    assert abs(np.median(y0) + BOX + 1.6) < 0.6  # 1.25 m + the detector offset toward the camera
    assert np.mean((y0 > -BOX - 3.5) & (y0 < -BOX + 1.5)) > 0.95
    assert np.all((y0 > -BOX - 4.0) & (y0 < -BOX + 8.0))
    assert np.all(np.abs(x0 - 1.75) < 2.5)
    # by the end, left turns are west of the box, right turns east, straight north
    # (a few slow left turners on the shorter tracks are still finishing the turn)
    assert np.mean(xe[lab == "S_left"] < -BOX) > 0.9 and np.all(xe[lab == "S_left"] < -1.0)
    assert np.mean(xe[lab == "S_right"] > BOX) > 0.95 and np.all(xe[lab == "S_right"] > BOX - 2)
    assert np.mean(ye[lab == "S_straight"] > BOX) > 0.95 and np.all(ye[lab == "S_straight"] > BOX - 3)


def test_right_turns_slower_than_left(paper):
    tr = paper.truth
    lab = np.array([paper.labels[i] for i in paper.detections.track_id])
    inside = (np.abs(tr.x_true) < BOX) & (np.abs(tr.y_true) < BOX)
    v_left = np.median(tr.speed[inside & (lab == "S_left")])
    v_right = np.median(tr.speed[inside & (lab == "S_right")])
    v_straight = np.median(tr.speed[inside & (lab == "S_straight")])
    assert v_right < v_left < v_straight


def test_non_uniform_sampling_and_drops(paper):
    _, _, tracks = _tracks(paper)
    dt = np.diff(tracks.t)
    dt = dt[np.diff(tracks.row_track()) == 0]
    period = 1 / 20
    # jitter: intervals of single frames are not all the same
    single = dt[dt < 1.5 * period]
    assert single.std() > 0.1 * period
    assert np.all(dt > 0)
    # drops: roughly 10-20 % random plus bursts and freezes
    frames = np.round(dt / period)
    missing = (frames - 1).clip(0).sum() / frames.sum()
    assert 0.10 < missing < 0.30
    assert frames.max() >= 4  # a burst somewhere
    # nominal rate: median interval is one frame
    assert abs(np.median(dt) - period) < 0.2 * period


def test_noise_level_matches_truth(paper):
    d, tr = paper.detections, paper.truth
    ex = d.x - tr.x_true - tr.offset_x
    ey = d.y - tr.y_true - tr.offset_y
    assert abs(ex.std() - 0.25) < 0.01 and abs(ey.std() - 0.25) < 0.01
    assert abs(ex.mean()) < 0.01
    # the orientation-dependent detector offset is 0.3-1 m and changes with the heading
    off = np.hypot(tr.offset_x, tr.offset_y)
    assert 0.3 < np.median(off) < 1.0 and off.max() <= 1.05
    # without noise the detections are truth + offset exactly
    clean = simulate(50, seed=2, noise=0.0)
    assert np.allclose(clean.detections.x, clean.truth.x_true + clean.truth.offset_x)
    noisy = simulate(2000, seed=2, noise=0.4)
    assert abs(np.std(noisy.detections.x - noisy.truth.x_true - noisy.truth.offset_x) - 0.4) < 0.01


def test_starts_are_staggered_and_vehicles_overlap(paper):
    t0 = np.sort(paper.tracks["t_start"])
    gaps = np.diff(t0)
    assert 0.8 <= gaps.min() and gaps.max() <= 2.2
    # with ~3.2 s tracks and ~1.5 s headway, several vehicles are visible at once
    d = paper.detections
    frame_counts = np.unique(np.round(d.t, 6), return_counts=True)[1]
    assert frame_counts.max() >= 2


def test_realistic_mode(real):
    tr = real.tracks
    n = len(real.labels)
    assert len(real.movements) == 14 and {"X_to_E", "E_to_X"} <= set(real.movements)
    assert all("_to_" in m for m in real.movements)
    assert real.meta["rate"] == 10.0
    # share of vehicles stopping at the stop line (on their own: waits 1-10 s; queued behind
    # a waiting vehicle: from 0.5 s, moving off after the one ahead)
    assert 0.30 <= tr["stopped"].mean() <= 0.45
    own = tr["stopped"] & ~tr["queued"]
    assert np.all((tr["wait"][own] >= 1) & (tr["wait"][own] <= 10))
    assert tr["queued"].sum() > 0.05 * n and not np.any(tr["queued"] & ~tr["stopped"])
    assert np.all((tr["wait"][tr["queued"]] >= 0.5) & (tr["wait"][tr["queued"]] <= 25))
    assert 2 < np.median(tr["wait"][tr["stopped"]]) < 7
    assert np.all(tr["wait"][~tr["stopped"]] == 0)
    # stopped vehicles stand still: consecutive true positions barely move for seconds
    sp = real.truth.speed
    assert np.mean(sp < 0.05) > 0.05
    # first seen 20-40 m before the stop line (drops move it a bit); some mid-scene starts
    fd = tr["first_distance"]
    main = ~np.isin(tr["movement"], ["X_to_E", "E_to_X"])
    normal = main & ~tr["mid_scene"]
    assert np.percentile(fd[normal], 5) > 17 and fd[normal].max() <= 40.5
    assert 0.03 < tr["mid_scene"].mean() < 0.12
    assert np.all(fd[tr["mid_scene"]] < 0)  # past the stop line
    # mid-scene tracks really start inside the junction box
    d = real.detections
    first = {}
    for i in range(len(d) - 1, -1, -1):
        first[d.track_id[i]] = i
    mids = [first[t] for t in tr["track_id"][tr["mid_scene"]]]
    # (within ~1 s of frames lost after entering the box)
    xm, ym = real.truth.x_true[mids], real.truth.y_true[mids]
    assert np.mean((np.abs(xm) < BOX) & (np.abs(ym) < BOX)) > 0.9
    assert np.all((np.abs(xm) < BOX + 3) & (np.abs(ym) < BOX + 3))
    # tracks are long (continue 20-40 m past the junction) and durations vary widely
    _, _, tracks = _tracks(real)
    assert np.median(tracks.durations) > 6 and tracks.durations.max() > 15
    # side-street movements stay away from the centre
    lab = np.array([real.labels[i] for i in d.track_id])
    side = np.isin(lab, ["X_to_E", "E_to_X"])
    assert side.sum() > 0
    assert np.hypot(real.truth.x_true[side], real.truth.y_true[side]).min() > 15
    assert n == len(tracks)


def test_bad_values():
    with pytest.raises(UsageError):
        simulate(0)
    with pytest.raises(UsageError):
        simulate(10, approaches=2)
    with pytest.raises(UsageError):
        simulate(10, rate=-1)
    with pytest.raises(UsageError, match="unknown simulation parameter"):
        simulate(10, nosie=0.3)
    for bad in (dict(noise=-1), dict(drop_rate=0.1), dict(drop_rate=(0.3, 0.1)), dict(cruise=(0, 5)),
                dict(stop_fraction=1.5), dict(noise="x"), dict(wait=(1, float("nan")))):
        with pytest.raises(UsageError):
            simulate(10, realistic=True, **bad)




# ---- CLI ---------------------------------------------------------------------------------


def test_cli_writes_table_and_labels(tmp_path, capsys):
    out = tmp_path / "sim.parquet"
    assert main(["simulate", str(out), "--tracks", "40", "--seed", "4"]) == 0
    line = capsys.readouterr().out.strip()
    assert len(line.splitlines()) == 1 and "40 tracks" in line
    det = read_detections(out)
    labels = read_labels(labels_path_for(out))
    assert (tmp_path / "sim.labels.csv").is_file()
    sim = simulate(40, seed=4)
    assert np.array_equal(det.x, sim.detections.x) and labels == sim.labels

    out_csv = tmp_path / "sub" / "s.csv"
    assert main(["simulate", str(out_csv), "--tracks", "30", "--approaches", "4", "--realistic", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["tracks"] == 30 and doc["format"] == "csv" and doc["rate"] == 10.0
    assert doc["files"] == [str(out_csv), str(tmp_path / "sub" / "s.labels.csv")]
    assert sum(doc["movements"].values()) == 30 and len(doc["movements"]) == 14
    assert len(read_detections(out_csv)) == doc["detections"]

    # parameter overrides reach the simulator
    out_q = tmp_path / "quiet.csv"
    assert main(["simulate", str(out_q), "--tracks", "10", "--param", "noise=0", "--param", "drop_rate=0,0", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["params"] == {"noise": 0, "drop_rate": [0, 0]}
    ref = simulate(10, noise=0, drop_rate=(0, 0))
    assert np.array_equal(read_detections(out_q).x, ref.detections.x)

    # no suffix: parquet by default
    out_plain = tmp_path / "plain"
    assert main(["simulate", str(out_plain), "--tracks", "5", "--format", "parquet", "--rate", "15"]) == 0
    capsys.readouterr()
    assert len(read_detections(out_plain, fmt="parquet")) > 0


@pytest.mark.parametrize(
    "argv",
    [
        ["--tracks", "0"],
        ["--tracks", "-3"],
        ["--approaches", "3"],
        ["--format", "nosuchformat"],
        ["--rate", "0"],
        ["--param", "nosie=0.3"],
        ["--param", "noise"],
        ["--param", "noise=abc"],
    ],
)
def test_cli_bad_args(tmp_path, capsys, argv):
    assert main(["simulate", str(tmp_path / "x.csv"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:")
    assert not (tmp_path / "x.csv").exists()


def test_cli_unwritable_path(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    assert main(["simulate", str(blocker / "x.csv"), "--tracks", "5"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:")


def test_camera_frames_are_shared_by_vehicles(paper):
    ft, fr = paper.frame_times, paper.truth.frame
    assert np.all(np.diff(ft) > 0)
    assert np.array_equal(ft[fr], paper.detections.t)
    # every vehicle appears at most once per frame, and some frames have no detection at all
    key = fr.astype(np.int64) * 10_000 + np.array([int(i[3:]) for i in paper.detections.track_id])
    assert np.unique(key).shape[0] == key.shape[0]
    assert np.setdiff1d(np.arange(ft.shape[0]), fr).shape[0] > 0
    # per-frame jitter around the nominal period
    assert 0.1 / 20 < np.std(np.diff(ft)) < 0.4 / 20
    json_meta = __import__("json").dumps(paper.meta)
    assert "noise" in json_meta

"""Track tables: presets, column mapping, units, streaming."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import tracelab.ingest as ingest
from tracelab.errors import FormatError, InputError, UsageError
from tracelab.pipeline.steps import ingest_warnings


def test_interaction_preset(tmp_path):
    p = tmp_path / "vehicle_tracks_000.csv"
    p.write_text(
        "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n"
        "1,1,100,car,1000.5,980.1,1,0,0,4,2\n"
        "1,2,200,car,1000.6,980.2,1,0,0,4,2\n"
        "2,1,100,car,990.0,970.0,0,1,0,4,2\n"
    )
    res = ingest.open(p)
    det = res.detections
    assert res.summary["inputs"][0]["preset"] == "interaction"
    assert det.track_id.tolist() == ["1", "1", "2"]
    np.testing.assert_allclose(det.t, [0.1, 0.2, 0.1])
    assert set(det.source) == {"vehicle_tracks_000.csv"}


def test_canonical_with_source_column_keeps_sources(tmp_path):
    p = tmp_path / "c.csv"
    p.write_text("t,track_id,x,y,source\n0,1,0,0,camA\n0.1,1,1,0,camA\n0,1,5,5,camB\n")
    res = ingest.open(p)
    assert res.detections.n_tracks() == 2
    assert res.summary["duplicate_ids_across_sources"] == 1


def test_whitespace_frames_with_frame_rate(tmp_path):
    p = tmp_path / "eth.txt"
    p.write_text("0   1   1.5   2.5\n10  1   1.6   2.6\n10  2   -1.0  0.0\n20  1   1.7   2.7\n")
    res = ingest.open(p, frame_rate=25, units="m")
    det = res.detections
    np.testing.assert_allclose(det.t, [0.0, 0.4, 0.4, 0.8])
    assert det.track_id.tolist() == ["1", "1", "2", "1"]
    assert res.summary["units"] == {"t": "s", "x": "m", "y": "m"}


def test_general_mapping_with_time_unit_on_parquet(tmp_path):
    p = tmp_path / "m.parquet"
    pq.write_table(pa.table({"stamp_us": [0, 500_000, 1_000_000], "obj": ["a", "a", "a"], "e": [0.0, 1.0, 2.0], "n": [1.0, 1.0, 1.0]}), p)
    with pytest.raises(InputError, match="columns found: stamp_us, obj, e, n"):
        ingest.open(p)
    res = ingest.open(p, columns="t=stamp_us,id=obj,x=e,y=n", time_unit="us")
    np.testing.assert_allclose(res.detections.t, [0.0, 0.5, 1.0])
    assert res.summary["inputs"][0]["format"] == "parquet"


def test_mapping_errors_are_usage_errors(tmp_path):
    p = tmp_path / "m.csv"
    p.write_text("a,b,c,d\n0,1,2,3\n")
    with pytest.raises(UsageError, match="missing y"):
        ingest.open(p, columns={"t": "a", "id": "b", "x": "c"})
    with pytest.raises(InputError, match="column 'zz'"):
        ingest.open(p, columns={"t": "a", "id": "b", "x": "c", "y": "zz"})
    with pytest.raises(UsageError, match="time unit"):
        ingest.open(p, columns={"t": "a", "id": "b", "x": "c", "y": "d"}, time_unit="fortnight")


def test_table_streams_in_chunks(tmp_path):
    n = 25_000
    p = tmp_path / "big.csv"
    rng = np.random.default_rng(0)
    with p.open("w") as f:
        f.write("t,track_id,x,y\n")
        for i in range(n):
            f.write(f"{i * 0.01},{i % 50},{rng.normal()},{rng.normal()}\n")
    stream = ingest.iter_chunks(p, chunk_size=4096)
    chunks = list(stream)
    assert sum(len(c) for c in chunks) == n and len(chunks) >= 2
    assert stream.summary["tracks"] == 50


def test_ragged_text_row_is_one_line_error(tmp_path):
    p = tmp_path / "bad.txt"
    p.write_text("0 1 2 3\n1 1 2\n")
    with pytest.raises(InputError, match="a row has 3 fields"):
        ingest.open(p)


def test_cli_table_json(tmp_path, capsys):
    from tracelab.cli.app import main

    p = tmp_path / "eth.txt"
    p.write_text("0 1 1.5 2.5\n10 1 1.6 2.6\n")
    rc = main(["ingest", str(p), "--frame-rate", "25", "--json"])
    out = capsys.readouterr().out
    assert rc == 0
    s = json.loads(out)
    assert s["detections"] == 2 and s["units"]["x"] == "px"


def test_frames_preset_from_header_names(tmp_path):
    p = tmp_path / "peds.csv"
    p.write_text("frame,agent_id,x,y,extra\n0,3,1.0,2.0,a\n1,3,1.5,2.5,b\n")
    res = ingest.open(p, frame_rate=10)
    assert res.summary["inputs"][0]["preset"] == "frames"
    np.testing.assert_allclose(res.detections.t, [0.0, 0.1])
    assert res.detections.track_id.tolist() == ["3", "3"]


def test_parquet_schema_version_checked(tmp_path):
    from tracelab.errors import FormatError

    p = tmp_path / "future.parquet"
    tbl = pa.table({"t": [0.0], "track_id": ["a"], "x": [1.0], "y": [2.0]}).replace_schema_metadata({"tracelab.schema": "detections/9"})
    pq.write_table(tbl, p)
    with pytest.raises(FormatError, match="detections/9"):
        ingest.open(p)


# honest tables (issue 14) ------------------------------------------------------------------


def test_csv_cut_inside_a_number_drops_and_reports_the_partial_row(tmp_path):
    from tracelab.ingest import open as ingest_open

    p = tmp_path / "cut.csv"
    p.write_text("t,track_id,x,y\n0,a,1,2\n0.1,a,3,2\n0.2,a,12.3,4")  # cut from '...,4.25\n'
    res = ingest_open(p)
    assert len(res.detections) == 2 and res.summary["rows_dropped"] == {"partial_final_row": 1}
    assert any("ends inside its last row" in w for w in res.summary["warnings"])
    whole = tmp_path / "whole.csv"
    whole.write_text("t,track_id,x,y\n0,a,1,2\n0.1,a,3,2\n0.2,a,12.3,4\n")
    assert len(ingest_open(whole).detections) == 3 and ingest_open(whole).summary["rows_dropped"] == {}


def test_malformed_line_is_a_one_line_error(tmp_path, capsys):
    from tracelab.cli.app import main

    p = tmp_path / "bad.csv"
    p.write_text("t,track_id,x,y\n0,a,1,2\n0.1,a,3\n0.2,a,4,5\n")
    assert main(["ingest", str(p)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len([ln for ln in err.splitlines() if ln.startswith("error:")]) == 1


def test_duplicate_rows_are_counted(tmp_path):
    from tracelab.ingest import open as ingest_open

    p = tmp_path / "dup.csv"
    p.write_text("t,track_id,x,y\n0,a,1,2\n0.1,a,3,2\n0.2,a,4,5\n0.1,a,3,2\n0.1,b,3,2\n")
    res = ingest_open(p)
    assert res.summary["duplicate_rows"] == 1 and len(res.detections) == 5  # b's row is not a duplicate
    assert any("duplicate_rows" in w for w in res.summary["warnings"])
    clean = tmp_path / "clean.csv"
    clean.write_text("t,track_id,x,y\n0,a,1,2\n0.1,a,3,2\n")
    assert "duplicate_rows" not in ingest_open(clean).summary


def test_nonfinite_default_is_error_for_tables(tmp_path, capsys):
    from tracelab.cli.app import main

    p = tmp_path / "nan.csv"
    p.write_text("t,track_id,x,y\n0,a,1,2\n0.1,a,nan,2\n0.3,a,4,5\n")
    assert main(["ingest", str(p)]) == 2
    assert "--nonfinite drop" in capsys.readouterr().err
    assert main(["ingest", str(p), "--nonfinite", "drop", "--json"]) == 0
    assert '"nonfinite_position": 1' in capsys.readouterr().out


def test_whitespace_table_line_without_end_is_refused(tmp_path):
    """A whitespace table whose line never ends would be read whole as one line: refused past 1 MiB."""
    from tracelab.errors import FormatError
    from tracelab.ingest import open as ingest_open

    p = tmp_path / "long.txt"
    p.write_text("0 1 1.0 2.0\n1 1 2.0 2.0\n2 1 " + "3" * (2 << 20) + " 2.0\n")
    with pytest.raises(FormatError, match="a line longer than"):
        ingest_open(p, frame_rate=10)


def _compress(data: bytes, path, codec: str) -> None:
    with pa.CompressedOutputStream(str(path), codec) as out:
        out.write(data)


@pytest.mark.parametrize("suffix,codec", [(".gz", "gzip"), (".bz2", "bz2"), (".zst", "zstd"), (".lz4", "lz4")])
def test_compressed_csv_is_streamed_like_the_plain_one(tmp_path, suffix, codec):
    """A compressed CSV goes through the same streaming reader as a plain one (any preset,
    chunked), decompressed as it is read; its decompressed size is reported."""
    rows = "".join(f"{k},{k % 7},{k * 0.5},{-k * 0.25}\n" for k in range(30_000))
    data = ("t,track_id,x,y\n" + rows).encode()
    plain = tmp_path / "d.csv"
    plain.write_bytes(data)
    comp = tmp_path / f"d.csv{suffix}"
    _compress(data, comp, codec)
    assert comp.stat().st_size < len(data)
    stream = ingest.iter_chunks(comp, chunk_size=1024)
    parts = list(stream)
    assert len(parts) >= 2  # streamed in chunks, not read whole
    got = ingest.open(comp, chunk_size=1024).detections
    want = ingest.open(plain).detections
    for col in ("t", "x", "y"):
        np.testing.assert_array_equal(getattr(got, col), getattr(want, col))
    assert got.track_id.tolist() == want.track_id.tolist()
    assert stream.summary["inputs"][0]["decompressed_bytes"] == len(data)
    # an interaction table, compressed, is read with its preset too
    inter = tmp_path / f"i.csv{suffix}"
    _compress(b"track_id,frame_id,timestamp_ms,x,y\n1,1,100,0,0\n1,2,200,1,0\n", inter, codec)
    res = ingest.open(inter)
    assert res.summary["inputs"][0]["preset"] == "interaction"
    np.testing.assert_allclose(res.detections.t, [0.1, 0.2])


def test_compressed_csv_cut_or_damaged_or_over_the_limit(tmp_path):
    data = ("t,track_id,x,y\n" + "".join(f"{k},a,0,{k}.25\n" for k in range(5000))).encode()
    # the compressed stream is whole but the CSV inside ends in the middle of a number
    cut = tmp_path / "cut.csv.gz"
    _compress(data[:-2], cut, "gzip")  # ...,4999.2
    res = ingest.open(cut)
    assert res.summary["rows_dropped"] == {"partial_final_row": 1}
    assert len(res.detections) == 4999
    # the compressed file itself cut: a one-line error, never a partial read passed as whole
    whole = tmp_path / "w.csv.gz"
    _compress(data, whole, "gzip")
    trunc = tmp_path / "trunc.csv.gz"
    trunc.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    with pytest.raises(FormatError, match="decompress"):
        ingest.open(trunc)
    # over the decompressed-size limit: refused, naming the option
    with pytest.raises(InputError, match="max_decompressed_bytes=10000"):
        ingest.open(whole, max_decompressed_bytes=10_000)
    assert len(ingest.open(whole, max_decompressed_bytes=len(data)).detections) == 5000
    with pytest.raises(UsageError, match="max_decompressed_bytes"):
        ingest.open(whole, max_decompressed_bytes=0)


def _levelx(folder, with_meta: bool = True, location: int = 1, rec: str = "00"):
    """A recording in the layout of the inD / rounD drone datasets: NN_tracks.csv, and (with
    ``with_meta``) its NN_tracksMeta.csv (classes) and NN_recordingMeta.csv (frame rate)."""
    rows = ["recordingId,trackId,frame,trackLifetime,xCenter,yCenter,heading,width,length,xVelocity,yVelocity"]
    for tid, (x0, y0) in enumerate([(10.0, -5.0), (20.0, -8.0), (30.0, -2.0)]):
        for f in range(50):
            rows.append(f"0,{tid},{f + 10 * tid},{f},{x0 + 0.4 * f:.2f},{y0:.2f},0,2,4,10,0")
    (folder / f"{rec}_tracks.csv").write_text("\n".join(rows) + "\n")
    if with_meta:
        (folder / f"{rec}_tracksMeta.csv").write_text(
            "recordingId,trackId,initialFrame,finalFrame,numFrames,width,length,class\n"
            "0,0,0,49,50,2,4,car\n0,1,10,59,50,2,12,truck_bus\n0,2,20,69,50,0.5,0.5,pedestrian\n")
        (folder / f"{rec}_recordingMeta.csv").write_text(
            f"recordingId,locationId,frameRate,speedLimit,weekday,startTime,duration\n0,{location},25,13.89,Tuesday,8,2.8\n")
    return folder / f"{rec}_tracks.csv"


def test_levelx_preset_frame_rate_and_vehicle_classes_from_the_recording_meta(tmp_path):
    res = ingest.open(_levelx(tmp_path))
    det = res.detections
    s = res.summary
    assert s["inputs"][0]["preset"] == "levelx" and s["units"] == {"t": "s", "x": "m", "y": "m"}
    assert s["inputs"][0]["frame_rate"] == {"hz": 25.0, "from": "00_recordingMeta.csv"} and s["inputs"][0]["location"] == "1"
    assert sorted(set(det.track_id)) == ["0", "1"]  # the pedestrian skipped, counted and warned
    assert s["skipped"] == {"class_pedestrian": 50}
    assert any("classes=all" in w and "00_tracksMeta.csv" in w for w in s["warnings"])
    t1 = np.sort(det.t[det.track_id == "1"])
    np.testing.assert_allclose(t1[:2], [10 / 25, 11 / 25])
    assert det.x[det.track_id == "0"].min() == 10.0
    assert sorted(set(ingest.open(tmp_path / "00_tracks.csv", classes="all").detections.track_id)) == ["0", "1", "2"]
    assert sorted(set(ingest.open(tmp_path / "00_tracks.csv", classes="pedestrian").detections.track_id)) == ["2"]


def test_levelx_without_its_meta_keeps_every_track_in_frames(tmp_path):
    res = ingest.open(_levelx(tmp_path, with_meta=False))
    assert len(set(res.detections.track_id)) == 3 and res.summary["units"]["t"] == "frame"
    assert any("--frame-rate" in w for w in res.summary["warnings"])
    res = ingest.open(tmp_path / "00_tracks.csv", frame_rate=25.0)
    assert res.summary["units"]["t"] == "s"


def test_recordings_of_two_locations_in_one_run_are_warned(tmp_path):
    a, b = _levelx(tmp_path, location=1, rec="00"), _levelx(tmp_path, location=4, rec="01")
    items = [{"summary": ingest.open(p).summary} for p in (a, b)]
    said = [w for w in ingest_warnings({"inputs": items}) if "locations" in w]
    assert said == ["the inputs come from 2 locations (locationId 1, 4 of their recording meta): one model of one junction "
                    "needs one run per location"]
    assert not [w for w in ingest_warnings({"inputs": items[:1] * 2}) if "locations" in w]

"""Time-range partitions of large MCAP files (issue 12): planned from the chunk index, each
task reading a bounded window, every track in exactly one range, whole; a distributed run
over them has the artifacts of the single-process run."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

import tracelab.pipeline as pipeline
from tests.pipeline.distributed.conftest import same_artifacts, single_run, write_logs
from tracelab import ingest
from tracelab.ingest.partition import RangeError, bag_ranges, mcap_ranges, owned, plan_ranges, write_window
from tracelab.method import modelstats
from tracelab.pipeline.distributed import driver
from tracelab.synth.logwriters import write_bag
from tracelab.synth.simulate import simulate

CHUNK = 16 << 10  # bytes of an MCAP chunk: a 200-track log has about 20 of them
RANGE_BYTES = 60 << 10  # bytes of chunks per time range: 5 ranges of such a log


def _keys(det):
    return np.char.add(np.char.add(det.source.astype(str), "\x1f"), det.track_id.astype(str))


@pytest.fixture(scope="module")
def big_logs(tmp_path_factory):
    return write_logs(tmp_path_factory.mktemp("big"), 2, 200, seed0=11, chunk_size=CHUNK)


@pytest.fixture(scope="module")
def big_bag(tmp_path_factory):
    p = tmp_path_factory.mktemp("bag") / "big.bag"
    write_bag(p, simulate(n_tracks=300, seed=5, approaches=4))  # 1 MiB chunks: 2 of them
    return p


def test_mcap_ranges_own_every_track_once_and_whole(big_logs, tmp_path):
    ranges = mcap_ranges(big_logs[0], RANGE_BYTES, 10.0)
    assert ranges is not None and len(ranges) >= 4 and all(r.fmt == "mcap" for r in ranges)
    assert plan_ranges(big_logs[0], RANGE_BYTES, 10.0) == ranges
    _own_every_track_once_and_whole(big_logs[0], ranges, tmp_path)


def test_bag_ranges_own_every_track_once_and_whole(big_bag, tmp_path):
    ranges = bag_ranges(big_bag, 1 << 20, 10.0)
    assert ranges is not None and len(ranges) == 2 and all(r.fmt == "bag" for r in ranges)
    assert plan_ranges(big_bag, 1 << 20, 10.0) == ranges
    _own_every_track_once_and_whole(big_bag, ranges, tmp_path)


def _own_every_track_once_and_whole(path, ranges, tmp_path):
    assert [r.index for r in ranges] == list(range(len(ranges))) and ranges[-1].stop is None
    assert all(a.stop == b.start for a, b in zip(ranges, ranges[1:]))
    res = ingest.open(path)
    whole, messages = res.detections, res.summary["messages_read"]
    wk = _keys(whole)
    got_rows, got_tracks = 0, []
    for r in ranges:
        sub = tmp_path / f"r{r.index}" / path.name
        sub.parent.mkdir()
        copied = write_window(path, sub, r, 1 << 30)
        assert 0 < copied < messages * (1 / len(ranges) + 0.25)  # a bounded slice, not the whole file
        det = ingest.open(sub).detections
        mine = owned(np.asarray(det.t, dtype=np.float64), _keys(det), r, path.name)
        keys = _keys(det)[mine]
        for k in np.unique(keys):  # an owned track is whole: every detection of the file's track
            assert np.array_equal(np.sort(det.t[mine][keys == k]), np.sort(whole.t[wk == k])), k
        got_rows += int(mine.sum())
        got_tracks.extend(np.unique(keys).tolist())
    assert sorted(got_tracks) == sorted(np.unique(wk).tolist())  # each track in one range
    assert got_rows == whole.t.size


def test_small_or_unindexed_files_are_not_cut(big_logs, tmp_path):
    assert mcap_ranges(big_logs[0], big_logs[0].stat().st_size, 10.0) is None  # not larger than the budget
    one_chunk = write_logs(tmp_path / "one", 1, 20)[0]  # default 1 MiB chunks: a single chunk
    assert mcap_ranges(one_chunk, 1000, 10.0) is None
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(big_logs[0].read_bytes()[:-200])  # no footer: no index to plan from
    assert mcap_ranges(cut, RANGE_BYTES, 10.0) is None


def test_a_track_longer_than_the_margin_is_refused(big_logs, tmp_path):
    # the simulated tracks last about 3 s: a margin of 2 s cannot give them whole
    r = mcap_ranges(big_logs[0], RANGE_BYTES, 2.0)[1]
    sub = tmp_path / big_logs[0].name
    write_window(big_logs[0], sub, r, 1 << 30)
    det = ingest.open(sub).detections
    with pytest.raises(RangeError, match="half the margin"):
        owned(np.asarray(det.t, dtype=np.float64), _keys(det), r, "x")


def test_run_on_time_ranges_equals_single_process(big_logs, dask_client, tmp_path, monkeypatch):
    monkeypatch.setitem(pipeline.RUN_DEFAULTS, "chunk", 100)
    monkeypatch.setattr(modelstats, "BLOCK", 64)
    monkeypatch.setitem(driver.PARTITIONING, "max_bytes", RANGE_BYTES)
    monkeypatch.setitem(driver.PARTITIONING, "margin_s", 10.0)
    single = single_run(big_logs, session=tmp_path / "single")
    dist = pipeline.run(big_logs, session=tmp_path / "dist", client=dask_client)
    parts = dist.session.manifest["stages"]["preprocess"]["partitions"]
    n_ranges = [len(mcap_ranges(p, RANGE_BYTES, 10.0)) for p in big_logs]
    assert len(parts) == sum(n_ranges) >= 8 and all("time_range" in q for q in parts)
    assert len(list((tmp_path / "dist" / "detections").glob("part-*.parquet"))) == sum(n_ranges)
    assert not list((tmp_path / "dist" / "partitions").glob("window-*"))  # the scratch windows are gone
    det = pq.ParquetDataset(tmp_path / "dist" / "detections").read()
    assert det.num_rows == pq.read_table(tmp_path / "single" / "detections.parquet").num_rows
    same_artifacts(tmp_path / "single", tmp_path / "dist")
    assert dist.report["accuracy"] == single.report["accuracy"]
    assert dist.summary["stages"]["reconstruct"]["counts"]["tracks"] == single.summary["stages"]["reconstruct"]["counts"]["tracks"]

"""``tracelab run --workers/--scheduler`` (issue 12): the artifacts of the single-process
run, on a LocalCluster of 2 worker processes."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest

import tracelab.api as api
import tracelab.pipeline as pipeline
from tests.conftest import ROOT, tracelab_cli
from tests.pipeline.distributed.conftest import same_artifacts, same_predictions, single_run, tables_equal, write_logs
from tracelab.method import modelstats
from tracelab.pipeline.distributed import gathered
from tracelab.pipeline.distributed.tasks import KILL_ONCE_ENV
from tracelab.pipeline.run import Quiet
from tracelab.session.files import read_verified

CHUNK = 100  # several reconstruction and classification batches on 320 tracks


@pytest.fixture(scope="module")
def runs(logs4, dask_client, tmp_path_factory, request):
    mp = pytest.MonkeyPatch()
    mp.setitem(pipeline.RUN_DEFAULTS, "chunk", CHUNK)
    mp.setattr(modelstats, "BLOCK", 64)  # the model's moments in 5 blocks of training tracks
    mp.setattr(gathered, "GROUP_PARTS", 2)  # and in 2 tasks (a block across them)
    root = tmp_path_factory.mktemp("runs")
    single = single_run(logs4, session=root / "single")
    dist = pipeline.run(logs4, session=root / "dist", client=dask_client)
    request.addfinalizer(mp.undo)
    return root, single, dist


def test_artifacts_equal_single_process(runs):
    root, single, dist = runs
    assert dist.summary["stages"]["reconstruct"]["counts"]["tracks"] == 320
    assert len(list((root / "dist" / "trajectories").glob("part-*.parquet"))) == 4  # 320 tracks, batches of 100
    assert len(list((root / "dist" / "detections").glob("part-*.parquet"))) == 4  # one per input file
    same_artifacts(root / "single", root / "dist")
    # the classify and predict stages in one replay of each test batch, as the single process
    assert dist.session.manifest["stages"]["predict"]["replay"] == "shared"
    assert single.session.manifest["stages"]["predict"]["replay"] == "shared"
    assert dist.report["accuracy"] == single.report["accuracy"]
    assert dist.report["purity"] == single.report["purity"]


def test_partitioned_tables_are_one_dataset(runs):
    root, _, _ = runs
    pd = pytest.importorskip("pandas")
    pl = pytest.importorskip("polars")
    duckdb = pytest.importorskip("duckdb")
    d = root / "dist" / "trajectories"
    n = pads.dataset(d, format="parquet").count_rows()
    assert len(pd.read_parquet(d)) == n
    assert pl.read_parquet(str(d / "*.parquet")).height == n
    assert duckdb.sql(f"select count(*) from read_parquet('{d}/*.parquet')").fetchall()[0][0] == n
    det = pads.dataset(root / "dist" / "detections", format="parquet").count_rows()
    assert det == pq.read_table(root / "single" / "detections.parquet").num_rows
    pred = pd.read_parquet(root / "dist" / "predictions")
    assert len(pred) == pq.read_table(root / "single" / "predictions.parquet").num_rows > 0


def test_manifest_lists_every_partition_with_its_hash(runs):
    root, _, dist = runs
    man = dist.session.manifest
    listed = {a["path"]: a["blake2b"] for r in man["stages"].values() for a in r.get("artifacts", [])}
    for folder in ("detections", "tracks", "trajectories", "classifications", "predictions"):
        files = sorted((root / "dist" / folder).glob("part-*"))
        assert files
        for f in files:
            rel = f"{folder}/{f.name}"
            assert rel in listed, rel
            assert read_verified(f, listed[rel]) is not None
    parts = man["stages"]["preprocess"]["partitions"]
    assert [q["index"] for q in parts] == [0, 1, 2, 3] and all(q["key"] for q in parts)
    pred = man["stages"]["predict"]["partitions"]
    assert pred and [q["index"] for q in pred] == list(range(len(pred))) and all(q["key"] and q["summary"] for q in pred)


def test_changing_one_input_recomputes_only_its_partition(tmp_path, dask_client):
    logs = write_logs(tmp_path / "logs", 3, 30)
    pipeline.run(logs, session=tmp_path / "s", client=dask_client)
    os.utime(logs[0], (time.time() + 5, time.time() + 5))  # touched: same content
    again = pipeline.run(logs, session=tmp_path / "s", client=dask_client)
    assert all(v["cached"] for v in again.summary["stages"].values()), again.summary["stages"]
    write_logs(tmp_path / "other", 1, 30, seed0=7)[0].replace(logs[1])  # new content for input 1
    third = pipeline.run(logs, session=tmp_path / "s", client=dask_client)
    assert third.summary["stages"]["preprocess"]["counts"]["partitions_reused"] == 2
    assert third.session.manifest["stages"]["predict"]["calibration_reused"] is False  # a training input changed
    assert not third.summary["stages"]["model"]["cached"]
    single = single_run(logs, session=tmp_path / "single")
    same_artifacts(tmp_path / "single", tmp_path / "s")
    assert third.report["accuracy"] == single.report["accuracy"]


def test_a_corrupt_file_among_20_is_reported_and_the_others_complete(tmp_path, dask_client):
    logs = write_logs(tmp_path / "logs", 20, 8)
    data = logs[7].read_bytes()
    logs[7].write_bytes(data[: len(data) // 2] + b"\x00garbage" * 64)
    warnings = []

    class Console(Quiet):
        def warn(self, msg):
            warnings.append(msg)

    res = pipeline.run(logs, session=tmp_path / "s", client=dask_client, console=Console())
    ing = res.summary["stages"]["ingest"]["counts"]
    assert ing["failed_inputs"] == 1 and ing["inputs"] == 20
    assert len(list((tmp_path / "s" / "detections").glob("part-*.parquet"))) == 19
    assert any(str(logs[7]) in w for w in warnings), warnings
    assert res.report["kept"] == 19 * 8
    warnings.clear()
    again = pipeline.run(logs, session=tmp_path / "s", client=dask_client, console=Console())
    assert all(v["cached"] for v in again.summary["stages"].values())
    assert any(str(logs[7]) in w for w in warnings), warnings  # still reported when nothing reruns


def test_unreachable_scheduler_one_line_exit_2(tmp_path, logs4):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    addr = f"tcp://127.0.0.1:{port}"
    t0 = time.perf_counter()
    r = tracelab_cli("run", logs4[0], "--session", tmp_path / "s", "--scheduler", addr, timeout=120)
    dt = time.perf_counter() - t0
    assert r.returncode == 2, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and addr in lines[0] and "Traceback" not in r.stderr, r.stderr
    # the connect timeout is 4 s; the rest is starting an interpreter that imports tracelab and
    # Dask, measured now beside it (a shared machine can make that alone take 10 s or more)
    t1 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import tracelab.pipeline, distributed"], check=True, timeout=120)
    start = time.perf_counter() - t1
    assert dt < 2 * start + 10, (dt, start)


def test_a_killed_worker_is_retried_and_the_artifacts_are_equal(runs, logs4, tmp_path, monkeypatch):
    root, _, _ = runs
    marker = tmp_path / "killed"
    monkeypatch.setenv(KILL_ONCE_ENV, str(marker))  # inherited by the worker processes started below
    monkeypatch.setitem(pipeline.RUN_DEFAULTS, "chunk", CHUNK)
    pipeline.run(logs4, session=tmp_path / "s", workers=2)
    assert marker.exists()  # a worker did die
    same_artifacts(root / "single", tmp_path / "s")


def test_a_plain_run_does_not_import_dask(tmp_path, logs4):
    code = ("import sys, tracelab.pipeline as p; p.run([sys.argv[1]], session=sys.argv[2]); "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')]; "
            "print('DASK', bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code, str(logs4[0]), str(tmp_path / "s")], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert r.returncode == 0, (r.stdout[-500:], r.stderr[-2000:])



def test_classify_distributed_equals_single_process(runs, logs4, dask_client, tmp_path, monkeypatch):
    root, _, _ = runs
    monkeypatch.setitem(pipeline.RUN_DEFAULTS, "chunk", 30)  # 80 tracks: 3 tasks
    one = pipeline.classify_log(logs4[2], root / "single", out=tmp_path / "one")
    dist = pipeline.classify_log(logs4[2], root / "single", out=tmp_path / "dist", client=dask_client)
    assert len(list((tmp_path / "dist" / "classifications").glob("part-*.parquet"))) == 3
    a = pq.read_table(tmp_path / "one" / "classifications.parquet")
    b = pads.dataset(tmp_path / "dist" / "classifications", format="parquet").to_table()
    assert tables_equal(a, b)
    assert tables_equal(pq.read_table(one.final), pq.read_table(dist.final))
    assert dist.summary["accuracy"] == one.summary["accuracy"] and dist.summary["final"] == one.summary["final"]


def test_audit_of_a_distributed_session_equals_the_single_process_one(runs):
    root, _, _ = runs
    a = api.audit(root / "single")["sessions"][0]
    b = api.audit(root / "dist")["sessions"][0]
    for key in ("files", "preprocess", "clusters", "outliers", "calibration"):
        assert a[key] == b[key], key


def test_a_killed_client_resumes_from_the_finished_partitions(tmp_path, logs4):
    s = tmp_path / "s"
    # the client dies after every reconstruction task finished, before the manifest records them
    r = tracelab_cli("run", *logs4, "--session", s, "--workers", "2", "-q",
                     env={"TRACELAB_DEBUG_HOOK": "kill=before_manifest:reconstruct"}, timeout=300)
    assert r.returncode == -9, (r.returncode, r.stderr[-2000:])
    assert "reconstruct" not in json.loads((s / "manifest.json").read_text())["stages"]
    r = tracelab_cli("run", *logs4, "--session", s, "--workers", "2", "--json", check=0, timeout=300)
    assert "dashboard http://" in r.stderr  # the LocalCluster's dashboard address, printed
    st = json.loads(r.stdout)["stages"]
    assert st["preprocess"]["counts"]["partitions_reused"] == 4
    assert st["reconstruct"]["counts"]["partitions_reused"] == st["reconstruct"]["counts"]["partitions"] == 1
    c = st["reconstruct"]["counts"]
    assert pads.dataset(s / "trajectories", format="parquet").count_rows() == c["tracks"] * c["grid_points"] == 320 * 60
    assert json.loads((s / "manifest.json").read_text())["complete"] is True


def test_time_alignment_artifacts_equal_single_process(tmp_path, dask_client, monkeypatch):
    logs = write_logs(tmp_path / "logs", 2, 40)
    monkeypatch.setitem(pipeline.RUN_DEFAULTS, "chunk", 30)
    single_run(logs, session=tmp_path / "single", along="time")
    pipeline.run(logs, session=tmp_path / "dist", along="time", client=dask_client)
    same_artifacts(tmp_path / "single", tmp_path / "dist")


def test_rrd_of_a_distributed_run_equals_the_single_process_one(runs, logs4, dask_client, tmp_path):
    """``--rrd`` with ``--workers``: the recording is written from the partitioned session and
    equals the single-process run's (before, only the model was recorded)."""
    import shutil

    from tracelab.pipeline.recording import write_session_recording
    from tracelab.session.directory import Session

    root, _, _ = runs
    dist_rrd = tmp_path / "dist.rrd"
    res = pipeline.run(logs4, session=root / "dist", client=dask_client, rrd=dist_rrd)
    assert res.summary["stages"]["record"]["counts"]["rrd"] == str(dist_rrd)
    one_rrd = write_session_recording(Session(root / "single", create=False), tmp_path / "single.rrd")
    assert dist_rrd.stat().st_size > 10 * 2**10 and abs(dist_rrd.stat().st_size - one_rrd.stat().st_size) < 2**10
    assert shutil.which("rerun"), "the rerun CLI (installed with rerun-sdk) is not on PATH"
    r = subprocess.run(["rerun", "rrd", "compare", str(one_rrd), str(dist_rrd)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]


def _without_partitions(counts: dict) -> dict:
    return {k: v for k, v in counts.items() if k not in ("partitions", "partitions_reused", "ms_per_step")}


def test_predictions_per_test_batch_and_only_the_changed_batches_recomputed(tmp_path, dask_client, monkeypatch):
    """The predict stage on the workers: one part per batch of test tracks, the rows and counts
    of the single-process run; a test log replaced: only the batches of its tracks predicted
    again (the model is the same)."""
    monkeypatch.setitem(pipeline.RUN_DEFAULTS, "chunk", 10)
    train = write_logs(tmp_path / "train", 2, 40)
    test = write_logs(tmp_path / "test", 3, 16, seed0=20)
    dist = pipeline.run(train, test, session=tmp_path / "s", client=dask_client)
    single = single_run(train, test, session=tmp_path / "single")
    same_predictions(tmp_path / "single", tmp_path / "s")
    c = dist.summary["stages"]["predict"]["counts"]
    assert c["partitions"] == len(list((tmp_path / "s" / "predictions").glob("part-*.parquet"))) >= 4
    assert c["partitions_reused"] == 0 and c["components"] == "regimes"
    assert _without_partitions(c) == _without_partitions(single.summary["stages"]["predict"]["counts"])
    rec = dist.session.manifest["stages"]["predict"]
    assert rec["calibration_key"] and rec["calibration_reused"] is False
    cal = (tmp_path / "s" / "calibration.json").read_bytes()
    # the last test log replaced: the batches of the tracks before it are reused, and the
    # calibration (training tracks only) is not fitted again
    final = pq.read_table(tmp_path / "s" / "final.parquet")
    before = sum(1 for src in final.column("source").to_pylist() if not src.startswith(test[-1].name))
    write_logs(tmp_path / "other", 1, 16, seed0=40)[0].replace(test[-1])
    again = pipeline.run(train, test, session=tmp_path / "s", client=dask_client)
    c2 = again.summary["stages"]["predict"]["counts"]
    assert c2["partitions_reused"] == before // 10 > 0 and c2["partitions"] > c2["partitions_reused"]
    rec2 = again.session.manifest["stages"]["predict"]
    assert rec2["calibration_reused"] is True and rec2["calibration_key"] == rec["calibration_key"]
    assert (tmp_path / "s" / "calibration.json").read_bytes() == cal and c2["calibration"] == c["calibration"]
    single_run(train, test, session=tmp_path / "single")
    same_predictions(tmp_path / "single", tmp_path / "s")
    # the reused batches classified alone, the others in one replay with their predictions
    assert tables_equal(pq.read_table(tmp_path / "single" / "final.parquet"), pq.read_table(tmp_path / "s" / "final.parquet"))
    a = pq.read_table(tmp_path / "single" / "classifications.parquet")
    b = pads.dataset(tmp_path / "s" / "classifications", format="parquet").to_table()
    assert tables_equal(a.select(b.column_names), b)
    # predictions off: the parts leave the session
    pipeline.run(train, test, session=tmp_path / "s", client=dask_client, predictions=False)
    assert not list((tmp_path / "s" / "predictions").glob("part-*.parquet"))


def test_a_cached_distributed_run_repeats_the_stages_warnings(tmp_path, dask_client):
    """A track far from the junction is dropped by the reconstruction with a warning; a rerun
    whose every stage is cached says it again (and the summary holds it)."""
    from tracelab.data.detections import Detections
    from tracelab.ingest.tableio import write_detections
    from tracelab.synth.simulate import simulate

    logs = write_logs(tmp_path / "logs", 2, 40)
    det = simulate(n_tracks=1, seed=3).detections
    far = tmp_path / "logs" / "far.parquet"
    write_detections(far, Detections.from_arrays(det.t, ["far-away"] * len(det), det.x + 5000.0, det.y))
    S = tmp_path / "s"
    r1 = pipeline.run([*logs, far], session=S, client=dask_client, predictions=False)
    said = [w for w in r1.summary["warnings"] if "'far-away'" in w]
    assert len(said) == 1 and "never_crosses_gate" in said[0]
    r2 = pipeline.run([*logs, far], session=S, client=dask_client, predictions=False)
    assert all(v["cached"] for v in r2.stages.values())
    assert said[0] in r2.summary["warnings"]
    assert sorted(r2.summary["warnings"]) == sorted(r1.summary["warnings"])


def test_with_an_earlier_sessions_gate_a_changed_input_reconstructs_only_its_batches(tmp_path, dask_client, monkeypatch):
    """``gate=`` an earlier session: nothing of the gate is chosen from the data, so new
    content in one input leaves every other reconstruction batch cached; the artifacts still
    equal the single-process run's with the same gate. (With ``auto`` the same change moves
    the gate chosen from a sample of every input, and every batch is reconstructed again.)"""
    monkeypatch.setitem(pipeline.RUN_DEFAULTS, "chunk", 30)
    logs = write_logs(tmp_path / "logs", 3, 30)
    ref = single_run(logs, session=tmp_path / "ref", predictions=False)
    frozen = json.loads(ref.session.model().arc.gate_spec)
    first = pipeline.run(logs, session=tmp_path / "s", client=dask_client, predictions=False, gate=str(tmp_path / "ref"))
    assert json.loads(first.session.model().arc.gate_spec) == frozen
    # the reference's alignment templates, kept in this session for a run frozen to it
    kept = (tmp_path / "s" / "partitions" / "alignment-templates.npy").read_bytes()
    assert kept == (tmp_path / "ref" / "alignment-templates.npy").read_bytes()
    rec = first.summary["stages"]["reconstruct"]["counts"]
    write_logs(tmp_path / "other", 1, 30, seed0=7)[0].replace(logs[2])  # new content for the last input
    again = pipeline.run(logs, session=tmp_path / "s", client=dask_client, predictions=False, gate=str(tmp_path / "ref"))
    c = again.summary["stages"]["reconstruct"]["counts"]
    assert c["partitions"] == rec["partitions"] >= 3
    assert c["partitions_reused"] == c["partitions"] - 1  # the last input's 30 tracks: one batch of 30
    single_run(logs, session=tmp_path / "single", predictions=False, gate=str(tmp_path / "ref"))
    same_artifacts(tmp_path / "single", tmp_path / "s", predictions=False)

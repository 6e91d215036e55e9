"""The run pipeline: stages, caching by content, partial reruns, holdout, test logs."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

import tracelab.pipeline as pipeline
from tracelab import stages
from tracelab.cli.app import main
from tracelab.data.detections import Detections
from tracelab.errors import InputError, UsageError
from tracelab.ingest.tableio import write_detections, write_labels
from tracelab.pipeline.params import NO_REFERENCE_TEMPLATES
from tracelab.pipeline.report import FEW_TRACKS
from tracelab.session.directory import Session
from tracelab.synth.logwriters import write_mcap
from tracelab.synth.simulate import simulate


def _write_log(path, n, seed):
    sim = simulate(n_tracks=n, seed=seed)
    write_detections(path, sim.detections)
    write_labels(path.with_name(path.name.split(".")[0] + ".labels.csv"), sim.labels)
    return sim


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    _write_log(d / "train.parquet", 200, 11)
    _write_log(d / "test.parquet", 60, 12)
    return d


def _ran(res):
    return {k for k, v in res.stages.items() if not v["cached"]}


def _stat(sess):
    return {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in sess.path.iterdir() if p.name not in ("manifest.json", ".lock")}


def test_first_run_then_cached_then_partial_reruns(logs, tmp_path):
    S = tmp_path / "S"
    log = logs / "train.parquet"
    r1 = pipeline.run([log], session=S, k=3, along="time")
    assert _ran(r1) == set(pipeline.STAGES) | {"predict"}
    assert set(r1.summary["artifacts"]) >= {
        "detections.parquet", "tracks.parquet", "trajectories.parquet", "clusters.parquet", "model.npz",
        "classifications.parquet", "final.parquet", "report.json", "labels.parquet", "predictions.parquet",
    }
    s = r1.summary
    assert s["tracks_in"] == 200 and s["kept"] == s["train_tracks"] + s["test_tracks"]
    assert s["clusters"] == 3 and s["accuracy"] >= 0.9 and s["purity"] >= 0.95
    before = _stat(r1.session)

    r2 = pipeline.run([log], session=S, k=3, along="time")
    # the cached rerun recomputes nothing and rewrites nothing (its speed, >= 5x, is a
    # benchmark target: bench/run.py, not a timed unit test on a shared machine)
    assert _ran(r2) == set()
    assert _stat(r2.session) == before  # nothing rewritten
    for key in ("accuracy", "purity", "clusters", "cluster_sizes", "kept"):
        assert r2.summary[key] == s[key]

    # a classification parameter: classify and evaluate only
    r3 = pipeline.run([log], session=S, k=3, along="time", rule="nearest")
    assert _ran(r3) == {"classify", "predict", "evaluate"}
    # a clustering parameter: cluster onwards
    r4 = pipeline.run([log], session=S, k=2, along="time")
    assert _ran(r4) == {"cluster", "model", "classify", "predict", "evaluate"}
    assert r4.summary["clusters"] == 2
    # a preprocessing parameter that changes nothing (no track is that short): preprocess
    # reruns, writes identical tracks, and everything downstream is reused (keys are content)
    r5 = pipeline.run([log], session=S, k=2, along="time", min_duration=1.5)
    assert _ran(r5) == {"preprocess"}
    # one that drops tracks: everything after ingest
    r5 = pipeline.run([log], session=S, k=2, along="time", min_duration=3.0)
    assert _ran(r5) == (set(pipeline.STAGES) | {"predict"}) - {"ingest"}
    assert r5.summary["kept"] < s["kept"]
    # back to earlier parameters: recomputed (one artifact per stage), equal results
    r6 = pipeline.run([log], session=S, k=3, along="time")
    assert r6.summary["accuracy"] == s["accuracy"] and r6.summary["cluster_sizes"] == s["cluster_sizes"]
    # --force reruns everything
    r7 = pipeline.run([log], session=S, k=3, along="time", force=True)
    assert _ran(r7) == set(pipeline.STAGES) | {"predict"}
    # the manifest records provenance
    m = Session(S).manifest
    assert m["complete"] is True
    assert m["inputs"][0]["blake2b"] and m["inputs"][0]["size"] == log.stat().st_size
    assert m["params"]["k"] == 3 and m["dependencies"]["numpy"]
    for st in pipeline.STAGES:
        assert m["stages"][st]["artifacts"] and "seconds" in m["stages"][st]


def test_changed_input_content_reruns_ingest(logs, tmp_path):
    log = tmp_path / "train.parquet"
    log.write_bytes((logs / "train.parquet").read_bytes())
    r1 = pipeline.run([log], session=tmp_path / "S", k=3, along="time")
    sim = _write_log(log, 120, 99)  # new content, same path
    r2 = pipeline.run([log], session=tmp_path / "S", k=3, along="time")
    assert "ingest" in _ran(r2) and r2.summary["tracks_in"] == 120 != r1.summary["tracks_in"]
    assert len(sim.labels) == 120


def test_pipeline_equals_stages_and_chunking_does_not_change_results(logs, tmp_path, monkeypatch):
    log = logs / "train.parquet"
    r = pipeline.run([log], session=tmp_path / "A", k=3, along="time")
    monkeypatch.setitem(pipeline.RUN_DEFAULTS, "chunk", 37)
    rc = pipeline.run([log], session=tmp_path / "B", k=3, along="time")
    a, b = Session(tmp_path / "A"), Session(tmp_path / "B")
    ta, _ = a.trajectories()
    tb, _ = b.trajectories()
    np.testing.assert_allclose(tb.values, ta.values, rtol=0, atol=1e-9)
    assert pd.read_parquet(a.file("final.parquet")).equals(pd.read_parquet(b.file("final.parquet")))
    assert r.summary["accuracy"] == rc.summary["accuracy"]

    # the pipeline's model is the stages' model on the session's training tracks
    p = stages.Params(k=3, along="time")
    tracks, _ = a.tracks("train")
    traj = stages.reconstruct(tracks, p)
    cl = stages.cluster_tracks(traj, p)
    model = stages.build_model(traj, cl.labels, p, tracks=tracks)
    m = a.model()
    np.testing.assert_allclose(m.mean, model.mean, atol=1e-9)
    np.testing.assert_allclose(m.cov, model.cov, atol=1e-9)
    np.testing.assert_array_equal(a.clusters()[0].labels, cl.labels)


def test_holdout_is_deterministic_by_track(logs, tmp_path):
    src = np.array(["a"] * 500, dtype=object)
    tid = np.array([f"t{i}" for i in range(500)], dtype=object)
    m = pipeline.holdout_mask(src, tid, 0.2)
    perm = np.random.default_rng(0).permutation(500)
    np.testing.assert_array_equal(pipeline.holdout_mask(src[perm], tid[perm], 0.2), m[perm])
    assert 0.13 < m.mean() < 0.27
    assert not pipeline.holdout_mask(src, tid, 0.0).any()
    # other tracks do not move a track between train and test
    np.testing.assert_array_equal(pipeline.holdout_mask(src[:100], tid[:100], 0.2), m[:100])

    r = pipeline.run([logs / "train.parquet"], session=tmp_path / "S", k=3, along="time", holdout=0)
    assert r.summary["test_tracks"] == 0 and r.summary["accuracy"] is None
    with pytest.raises(UsageError, match="holdout"):
        pipeline.run([logs / "train.parquet"], session=tmp_path / "S", holdout=1.5)


def test_test_logs_are_classified_and_scored(logs, tmp_path):
    r = pipeline.run([logs / "train.parquet"], [logs / "test.parquet"], session=tmp_path / "S", k=3, along="time")
    s = r.summary
    assert s["train_tracks"] == 200 and s["test_tracks"] == 60 and s["tracks_in"] == 260
    fin = pd.read_parquet(r.session.file("final.parquet"))
    assert set(fin["source"]) == {"test.parquet"} and len(fin) == 60
    assert fin["correct"].mean() == pytest.approx(s["accuracy"])
    assert s["accuracy"] >= 0.9
    cls = pd.read_parquet(r.session.file("classifications.parquet"))
    assert set(cls["track_id"]) == set(fin["track_id"])
    # the final row of each track carries the final decision
    last = cls[cls["final"]].set_index("track_id")["decision"]
    assert (fin.set_index("track_id")["decision"] == last.loc[fin["track_id"]].values).all()
    clusters = pd.read_parquet(r.session.file("clusters.parquet"))
    assert len(clusters) == 200 and clusters["movement"].str.startswith("S_").all()


def test_bad_inputs_are_user_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        pipeline.run([tmp_path / "missing.parquet"], session=tmp_path / "S")
    with pytest.raises(UsageError, match="unknown parameters"):
        pipeline.run([tmp_path], session=tmp_path / "S", bogus=1)
    log = tmp_path / "tiny.parquet"
    write_detections(log, simulate(n_tracks=1, seed=0).detections)
    with pytest.raises(UsageError, match="need at least 2"):
        pipeline.run([log], session=tmp_path / "S2")


def test_param_fields_match_the_dataclass():
    import dataclasses

    fields = pipeline.param_fields()
    assert [(n, d) for n, _, d in fields] == [(f.name, f.default) for f in dataclasses.fields(stages.Params)]
    # the annotations are the text the CLI turns into option types (tracelab.cli.commands.run)
    ann = {n: a for n, a, _ in fields}
    assert ann["max_duration"] == "float | None" and ann["k"] == "int | None" and ann["rule"] == "str"
    d = pipeline.param_dict()
    assert d["along"] == pipeline.RUN_DEFAULTS["along"]  # the run default, not the dataclass's
    assert pipeline.resolve_params().to_dict() == d


def test_api_docstring_example_runs(tmp_path, monkeypatch, capsys):
    import textwrap

    import tracelab.api as api

    code = api.__doc__.split("Example (runnable; it simulates its own data)::\n")[1].split("\nEvery function")[0]
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(textwrap.dedent(code), "tracelab/api.py example", "exec"), ns)
    printed = capsys.readouterr().out.split()
    assert printed[0] == "3" and float(printed[1]) >= 0.9  # clusters, accuracy
    assert 0.8 <= float(printed[2]) <= 1.0  # calibration
    assert len(ns["frames"]) > 0 and ns["out"].summary["tracks"] > 0


def test_rrd_recording_is_written_from_the_session(logs, tmp_path):
    import rerun  # noqa: F401
    r = pipeline.run([logs / "train.parquet"], session=tmp_path / "S", k=3, along="time", rrd=tmp_path / "run.rrd")
    assert (tmp_path / "run.rrd").stat().st_size > 1000
    assert r.stages["record"]["counts"]["rrd"] == str(tmp_path / "run.rrd")
    # a cached run still writes the recording (rebuilt from the artifacts)
    (tmp_path / "run.rrd").unlink()
    r2 = pipeline.run([logs / "train.parquet"], session=tmp_path / "S", k=3, along="time", rrd=tmp_path / "run.rrd")
    assert all(v["cached"] for k, v in r2.stages.items() if k != "record")
    assert (tmp_path / "run.rrd").stat().st_size > 1000


def test_several_logs_same_names_and_chunked_ingest(logs, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for d, seed in (("a", 31), ("b", 32)):
        _write_log(tmp_path / d / "log.parquet", 80, seed)
    ins = [tmp_path / "a" / "log.parquet", tmp_path / "b" / "log.parquet"]
    r = pipeline.run(ins, session=tmp_path / "S", k=3, along="time")
    det = pd.read_parquet(r.session.file("detections.parquet"))
    assert det["source"].nunique() == 2  # same file name, two inputs, two sources
    assert r.summary["tracks_in"] == 160 and len(pd.read_parquet(r.session.file("labels.parquet"))) == 160
    # ingest in chunks of 1000 rows: the same table
    r2 = pipeline.run(ins, session=tmp_path / "S2", k=3, along="time", ingest_options={"chunk_size": 1000})
    det2 = pd.read_parquet(r2.session.file("detections.parquet"))
    pd.testing.assert_frame_equal(det.sort_values(["source", "track_id", "t"]).reset_index(drop=True),
                                  det2.sort_values(["source", "track_id", "t"]).reset_index(drop=True))
    assert r2.summary["accuracy"] == r.summary["accuracy"]


def test_arc_grid_batches_share_one_gate(logs, tmp_path, monkeypatch):
    import tracelab.method.align.arc  # noqa: F401
    log = logs / "train.parquet"
    pipeline.run([log], session=tmp_path / "A", k=3, along="arc")
    monkeypatch.setitem(pipeline.RUN_DEFAULTS, "chunk", 45)
    pipeline.run([log], session=tmp_path / "B", k=3, along="arc")
    ta, sa = Session(tmp_path / "A").trajectories()
    tb, sb = Session(tmp_path / "B").trajectories()
    assert ta.grid.along == "arc" and len(ta) == len(tb) > 150
    np.testing.assert_array_equal(ta.grid.values, tb.grid.values)  # one gate, one grid (arc.freeze)
    assert sa.tolist() == sb.tolist() and ta.track_id.tolist() == tb.track_id.tolist()
    # the arc reconstruction is not bit-for-bit independent of the batch (tracks that start
    # inside the gate are aligned using the batch's crossing tracks); it agrees to < 5 mm
    assert np.max(np.abs(tb.values - ta.values)) < 5e-3


def test_other_test_logs_do_not_retrain(logs, tmp_path):
    other = tmp_path / "other.parquet"
    _write_log(other, 50, 77)
    S = tmp_path / "S"
    r1 = pipeline.run([logs / "train.parquet"], [logs / "test.parquet"], session=S, k=3, along="time")
    model_hash = r1.session.artifact_hashes("model")
    r2 = pipeline.run([logs / "train.parquet"], [other], session=S, k=3, along="time")
    assert _ran(r2) == {"ingest", "preprocess", "reconstruct", "classify", "predict", "evaluate"}  # not cluster, model
    assert r2.session.artifact_hashes("model") == model_hash
    assert r2.summary["test_tracks"] == 50 and r2.summary["accuracy"] >= 0.9
    fin = pd.read_parquet(S / "final.parquet")
    assert set(fin["source"]) == {"other.parquet"}


def test_a_cached_stage_repeats_its_warnings_and_the_summary_carries_them(tmp_path):
    # a vehicle driving past far from the junction never crosses the arc gate: the
    # reconstruct stage drops it and warns; a rerun finds the stage cached and must say it
    # again, and the API's summary (its console is silent) must hold the line
    sim = simulate(n_tracks=120, seed=5)
    det = sim.detections
    one = det.track_id == det.track_id[0]
    far = Detections.from_arrays(det.t[one], np.full(int(one.sum()), "far-away"), det.x[one] + 5000.0, det.y[one])
    log = tmp_path / "log.parquet"
    write_detections(log, Detections.concat([det, far]))
    S = tmp_path / "S"
    r1 = pipeline.run([log], session=S, k=3, along="arc", predictions=False)
    said = [w for w in r1.summary["warnings"] if "'far-away'" in w]
    assert len(said) == 1 and "not reconstructed" in said[0] and "never_crosses_gate" in said[0]
    assert Session(S).stage("reconstruct")["warnings"] == said

    class Loud:  # a console that keeps what it is told (the CLI's prints it)
        def __init__(self):
            self.warned = []

        def info(self, msg): ...

        def debug(self, msg): ...

        def warn(self, msg):
            self.warned.append(msg)

        def progress(self, description, total=None):
            return pipeline.Quiet().progress(description, total)

    con = Loud()
    r2 = pipeline.run([log], session=S, k=3, along="arc", predictions=False, console=con)
    assert _ran(r2) == set()
    assert said[0] in con.warned and said[0] in r2.summary["warnings"]
    assert con.warned == r2.summary["warnings"]


def test_the_gate_of_an_earlier_session_gives_its_grid_and_the_same_model_on_the_same_data(logs, tmp_path, capsys):
    log = logs / "train.parquet"
    a = pipeline.run([log], session=tmp_path / "A", k=3, along="arc", predictions=False)
    other = logs / "test.parquet"  # other data, the reference's gate and grid
    b = pipeline.run([log], session=tmp_path / "B", k=3, along="arc", predictions=False, gate=str(tmp_path / "A"))
    c = pipeline.run([other], session=tmp_path / "C", k=3, along="arc", predictions=False, gate=str(tmp_path / "A" / "model.npz"))
    ma, mb, mc = a.session.model(), b.session.model(), c.session.model()
    assert ma.arc.gate_spec == mb.arc.gate_spec == mc.arc.gate_spec and ma.arc.gate_spec.startswith("{")
    np.testing.assert_array_equal(ma.grid.values, mc.grid.values)
    for f in ("mean", "cov", "chol"):
        np.testing.assert_array_equal(getattr(ma, f), getattr(mb, f))  # nothing chosen differently
    # the gate itself is the parameter (cache key), with the reference's templates by content
    g = json.loads(b.session.manifest["params"]["gate"])
    assert g.pop("templates")["blake2b"] == a.session.artifact_hashes("reconstruct")["alignment-templates.npy"]
    assert json.dumps(g) == ma.arc.gate_spec
    bad = [(str(tmp_path), "a directory but not a tracelab session"), (str(tmp_path / "no.npz"), "--gate"),
           (str(tmp_path / "nothing"), "or an earlier session or model.npz along arc")]
    pipeline.run([log], session=tmp_path / "T", k=3, along="time", predictions=False)
    bad.append((str(tmp_path / "T"), "along time, it has no gate"))
    for spec, want in bad:
        assert main(["run", str(log), "--session", str(tmp_path / "X"), "--gate", spec, "--no-predictions"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and want in err[0] and "Traceback" not in err[0], err


def test_a_gate_frozen_to_an_earlier_session_aligns_inside_starts_to_its_templates(tmp_path, monkeypatch):
    """``gate=`` an earlier session takes its alignment templates too: tracks first seen
    inside the gate are aligned to the reference's gated training tracks whatever batch
    they fall in (they were aligned to their own batch's gated tracks: the result depended
    on the batching, and a batch with no gated track failed the run)."""
    import shutil

    sim = simulate(n_tracks=120, seed=5, approaches=4, realistic=True)
    log = tmp_path / "log.parquet"
    write_detections(log, sim.detections)
    A = tmp_path / "A"
    pipeline.run([log], session=A, k=4, along="arc", predictions=False)
    ta, _ = Session(A).trajectories()
    assert int(np.sum(ta.extra["arc_inside"])) >= 3  # the case at stake
    ref = (A / "alignment-templates.npy").read_bytes()
    monkeypatch.setitem(pipeline.RUN_DEFAULTS, "chunk", 25)  # five batches here, one in A
    b = pipeline.run([log], session=tmp_path / "B", k=4, along="arc", predictions=False, gate=str(A))
    assert (tmp_path / "B" / "alignment-templates.npy").read_bytes() == ref  # kept for a run frozen to B
    tb, _ = Session(tmp_path / "B").trajectories()
    assert tb.track_id.tolist() == ta.track_id.tolist()
    # inside starts too: the same templates (the batches' own GP rounding apart)
    np.testing.assert_allclose(tb.values, ta.values, rtol=0, atol=1e-9)
    np.testing.assert_allclose(tb.extra["arc_start"], ta.extra["arc_start"], rtol=0, atol=1e-9)
    assert b.session.model().arc.gate_spec == Session(A).model().arc.gate_spec  # the reference stays out of the model
    assert not any(w.startswith("--gate") for w in b.summary["warnings"])
    # SESSION/model.npz names the same templates; a model file outside its session has none: said
    c = pipeline.run([log], session=tmp_path / "C", k=4, along="arc", predictions=False, gate=str(A / "model.npz"))
    assert not any(w.startswith("--gate") for w in c.summary["warnings"])
    assert (tmp_path / "C" / "alignment-templates.npy").read_bytes() == ref
    np.testing.assert_allclose(Session(tmp_path / "C").trajectories()[0].values, ta.values, rtol=0, atol=1e-9)
    shutil.copy(A / "model.npz", tmp_path / "bare.npz")
    d = pipeline.run([log], session=tmp_path / "D", k=4, along="arc", predictions=False, gate=str(tmp_path / "bare.npz"))
    assert [w for w in d.summary["warnings"] if w.startswith("--gate")] == [NO_REFERENCE_TEMPLATES]
    assert not (tmp_path / "D" / "alignment-templates.npy").exists()


def test_a_run_resting_on_too_little_says_so(tmp_path):
    """No test track left by the holdout, and clusters of fewer than FEW_TRACKS members:
    warnings in the summary (and said again by a cached run), not just zeros in a table."""
    log = tmp_path / "few.parquet"
    _write_log(log, 12, 3)
    res = pipeline.run([log], session=tmp_path / "s", k=2, along="time", predictions=False, holdout=0.01)
    w = res.summary["warnings"]
    assert res.summary["stages"]["preprocess"]["counts"]["test"] == 0
    assert any(x.startswith("no test tracks: holding out 1% of 12 tracks") for x in w), w
    assert any(x.startswith("2 of 2 clusters rest on fewer than 10 training tracks") for x in w), w
    again = pipeline.run([log], session=tmp_path / "s", k=2, along="time", predictions=False, holdout=0.01)
    assert all(v["cached"] for v in again.summary["stages"].values()) and again.summary["warnings"] == w
    big = tmp_path / "big.parquet"
    _write_log(big, 200, 4)
    res = pipeline.run([big], session=tmp_path / "b", k=3, along="time", predictions=False)
    sizes = res.summary["stages"]["cluster"]["counts"]["sizes"]
    assert min(sizes) >= FEW_TRACKS and not any("rest on fewer" in x or "no test tracks" in x for x in res.summary["warnings"])


def test_too_few_training_tracks_names_what_was_dropped(tmp_path):
    # one whole track and one of two detections (dropped by preprocessing): the error says
    # which drop left too few, not the preprocessing's other counts (rows reordered)
    t = np.arange(0.0, 5.0, 0.1)
    det = Detections.from_arrays(np.concatenate([t[::-1], [0.0, 0.1]]), np.array(["a"] * t.size + ["b", "b"]),
                                 np.concatenate([t[::-1], [1.0, 2.0]]), np.zeros(t.size + 2))
    log = tmp_path / "two.parquet"
    write_detections(log, det)
    with pytest.raises(UsageError, match=r"only 1 usable training tracks after preprocessing; need at least 2 \(dropped: ") as e:
        pipeline.run([log], session=tmp_path / "S", holdout=0.0)
    assert "reordered" not in str(e.value)


def test_no_detections_says_what_the_importers_skipped(tmp_path):
    log = tmp_path / "log.mcap"
    write_mcap(log, simulate(n_tracks=5, seed=1))
    with pytest.raises(InputError, match=r"the training logs hold no detections \(messages skipped: topic_not_selected \d+\)"):
        pipeline.run([log], session=tmp_path / "S", ingest_options={"topics": ["/no/such/topic"]})

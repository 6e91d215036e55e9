"""``tracelab run`` / ``classify`` / ``audit`` as a user runs them: real subprocesses, real
files. Crash safety: a real run is SIGKILLed at several points and the next run resumes
from the session and produces the same results."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tests.conftest import tracelab_cli
from tracelab.ingest.tableio import write_detections, write_labels
from tracelab.method.model import load_model
from tracelab.session.files import hash_file
from tracelab.synth.simulate import simulate

ROOT = Path(__file__).resolve().parents[2]
DETERMINISTIC = ("detections.parquet", "tracks.parquet", "trajectories.parquet", "clusters.parquet",
                 "classifications.parquet", "final.parquet", "labels.parquet", "report.json", "predictions.parquet")


tl = tracelab_cli


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    sim = simulate(n_tracks=200, seed=21)
    write_detections(d / "log.parquet", sim.detections)
    write_labels(d / "log.labels.csv", sim.labels)
    return d / "log.parquet"


@pytest.fixture(scope="module")
def reference(log, tmp_path_factory):
    """A clean, uninterrupted run: the results every resumed run must reproduce."""
    S = tmp_path_factory.mktemp("ref") / "S"
    r = tl("run", log, "--session", S, "--k", "3", "--along", "time", "--json", check=0)
    return S, json.loads(r.stdout)


def _same_results(S: Path, ref: Path) -> None:
    for name in DETERMINISTIC:
        assert hash_file(S / name) == hash_file(ref / name), name
    a, b = load_model(S / "model.npz"), load_model(ref / "model.npz")
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.chol, b.chol)
    m = json.loads((S / "manifest.json").read_text())
    for st in m["stages"].values():  # the manifest describes what is on disk
        for art in st["artifacts"]:
            assert hash_file(S / art["path"]) == art["blake2b"], art["path"]
    assert not list(S.glob(".*.tmp-*"))


def test_json_summary_and_artifacts(reference):
    S, s = reference
    assert s["tracks_in"] == 200 and s["clusters"] == 3 and s["accuracy"] >= 0.9
    assert set(s["stages"]) == {"ingest", "preprocess", "reconstruct", "cluster", "model", "classify", "predict", "evaluate"}
    assert all(not v["cached"] for v in s["stages"].values())
    for name in DETERMINISTIC + ("model.npz", "manifest.json", "config.json", "ingest.json", "preprocess.json"):
        assert (S / name).is_file(), name


def test_kill_at_hook_points_then_resume(log, reference, tmp_path):
    """SIGKILL inside a real run: after a temporary is written (before its rename), after an
    artifact's rename but before the manifest records it, half-way through rewriting the
    manifest; each next run resumes from what was committed."""
    ref, _ = reference
    S = tmp_path / "S"
    base = ["run", log, "--session", S, "--k", "3", "--along", "time", "--json"]
    # 1. killed with the trajectories written to a temporary name
    r = tl(*base, env={"TRACELAB_DEBUG_HOOK": "kill=tmp_written:trajectories.parquet"})
    assert r.returncode == -signal.SIGKILL
    assert not (S / "trajectories.parquet").exists() and list(S.glob(".trajectories.parquet.tmp-*"))
    # 2. resumes (ingest and preprocess committed); killed after the model's rename,
    #    before the manifest records it
    r = tl(*base, env={"TRACELAB_DEBUG_HOOK": "kill=before_manifest:model"})
    assert r.returncode == -signal.SIGKILL
    m = json.loads((S / "manifest.json").read_text())
    assert {"ingest", "preprocess", "reconstruct", "cluster"} <= set(m["stages"]) and "model" not in m["stages"]
    assert (S / "model.npz").is_file()  # on disk but not committed: must not be trusted
    # 3. killed while writing the manifest after classification (its 3rd write this run:
    #    start, model, classify)
    r = tl(*base, env={"TRACELAB_DEBUG_HOOK": "kill=tmp_written:manifest.json:3"})
    assert r.returncode == -signal.SIGKILL
    json.loads((S / "manifest.json").read_text())  # the old manifest is intact
    # 4. a clean run finishes, reusing what was committed, and equals the reference
    r = tl(*base, check=0)
    s = json.loads(r.stdout)
    assert s["stages"]["ingest"]["cached"] and s["stages"]["reconstruct"]["cached"] and s["stages"]["cluster"]["cached"]
    _same_results(S, ref)
    # 5. everything is cached now
    s = json.loads(tl(*base, check=0).stdout)
    assert all(v["cached"] for v in s["stages"].values())


def _kill_after(args, ms, env=None):
    e = dict(os.environ)
    e.update(env or {})
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    p = subprocess.Popen([sys.executable, "-m", "tracelab", *map(str, args)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, env=e)
    time.sleep(ms / 1000)
    p.send_signal(signal.SIGKILL)
    return p.wait()


def test_kill_after_some_milliseconds_then_resume(log, reference, tmp_path):
    ref, _ = reference
    S = tmp_path / "S"
    base = ["run", log, "--session", S, "--k", "3", "--along", "time", "-q"]
    # pause 0.4 s after every committed stage so that the kills land at different stages
    # (8 stages x 0.4 s of pauses: a kill before 2.8 s always lands inside the run)
    for ms in (1500, 2600):
        assert _kill_after(base, ms, env={"TRACELAB_DEBUG_HOOK": "sleep=0.4"}) == -signal.SIGKILL
    tl(*base, check=0)
    m = json.loads((S / "manifest.json").read_text())
    assert m["complete"] and m["last_run"]["stages"].keys() == {"ingest", "preprocess", "reconstruct", "cluster", "model",
                                                                "classify", "predict", "evaluate"}
    _same_results(S, ref)


@pytest.mark.slow
def test_kill_at_many_times_then_resume(log, reference, tmp_path):
    ref, _ = reference
    for i, ms in enumerate((400, 1100, 1800, 2500, 3200)):
        S = tmp_path / f"S{i}"
        base = ["run", log, "--session", S, "--k", "3", "--along", "time", "-q"]
        # 7 x 0.5 s of pauses: every kill before 3.5 s lands inside the run
        assert _kill_after(base, ms, env={"TRACELAB_DEBUG_HOOK": "sleep=0.5"}) == -signal.SIGKILL
        assert _kill_after(base, ms / 2, env={"TRACELAB_DEBUG_HOOK": "sleep=0.5"}) == -signal.SIGKILL
        tl(*base, check=0)
        _same_results(S, ref)


def test_corrupted_artifact_is_recomputed(log, tmp_path):
    import tracelab.pipeline as pipeline

    S = tmp_path / "S"
    pipeline.run([log], session=S, k=3)
    before = {name: hash_file(S / name) for name in DETERMINISTIC}
    p = S / "trajectories.parquet"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])  # half-written by someone else
    r = pipeline.run([log], session=S, k=3)
    assert not r.stages["reconstruct"]["cached"] and r.stages["preprocess"]["cached"]
    assert {name: hash_file(S / name) for name in DETERMINISTIC} == before


def main(args, capsys):
    """The CLI in this process (fast); returns (exit code, stdout, stderr)."""
    from tracelab.cli.app import main as cli_main

    try:
        rc = cli_main([str(a) for a in args])
    except SystemExit as e:  # argparse: --help, bad usage
        rc = e.code
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_user_error_in_a_real_process_is_one_line_exit_2(tmp_path):
    r = tl("run", tmp_path / "missing.parquet", "--session", tmp_path / "S")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [f"error: {tmp_path / 'missing.parquet'}: no such file or directory"]


def test_user_errors_exit_2_with_one_line(log, tmp_path, capsys):
    for args in (["run", log, "--session", tmp_path / "S", "--k", "0"],
                 ["run", log, "--session", tmp_path / "S", "--holdout", "2"],
                 ["run", log, "--session", tmp_path / "S", "--along", "sideways"],
                 ["run", "--bogus-option"],
                 ["classify", log, "--model", tmp_path / "nope.npz"],
                 ["classify", log, "--model", tmp_path],
                 ["audit", tmp_path / "missing.mcap"],
                 ["audit", log, "--outlier-p", "3"]):
        rc, out, err = main(args, capsys)
        assert rc == 2, (args, err)
        assert "Traceback" not in err
        lines = err.strip().splitlines()
        assert lines[-1].startswith(("error:", "tracelab")), err
        assert len([ln for ln in lines if "error:" in ln]) == 1


@pytest.mark.parametrize("cmd", ["run", "classify", "audit"])
def test_help(cmd, capsys):
    rc, out, _ = main([cmd, "--help"], capsys)
    assert rc == 0 and "usage: tracelab " + cmd in out and "--json" in out


COLOUR = re.compile(r"\x1b\[[0-9;]*(?:3[0-7]|9[0-7]|38;[25];[0-9;]+)m")


def test_quiet_no_color_and_default_session(log, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc, out, err = main(["run", log, "-q"], capsys)
    assert rc == 0 and out == ""
    assert (tmp_path / "tracelab-session" / "manifest.json").is_file()
    rc, out, err = main(["run", log], capsys)
    assert rc == 0 and "tracks in" in out and "tracelab-session" in out
    monkeypatch.setenv("FORCE_COLOR", "1")
    monkeypatch.setenv("TERM", "xterm-256color")
    rc, out, err = main(["run", "missing.parquet"], capsys)
    assert rc == 2 and COLOUR.search(err)  # colour when the terminal is forced...
    monkeypatch.setenv("NO_COLOR", "1")
    rc, out, err = main(["run", "missing.parquet"], capsys)
    assert rc == 2 and "error:" in err and not COLOUR.search(err)  # ...and none with NO_COLOR
    rc, out, err = main(["run", log], capsys)
    assert rc == 0 and not COLOUR.search(out)


def test_classify_and_audit_commands(log, reference, tmp_path, capsys):
    S, _ = reference
    other = tmp_path / "other.parquet"
    sim = simulate(n_tracks=40, seed=33)
    write_detections(other, sim.detections)
    write_labels(tmp_path / "other.labels.csv", sim.labels)
    out = tmp_path / "out"
    rc, so, _ = main(["classify", other, "--model", S, "--out", out, "--json"], capsys)
    s = json.loads(so)
    assert rc == 0 and s["tracks"] == 40 and s["accuracy"] >= 0.9 and len(s["final"]) == 40
    frames = pd.read_parquet(out / "classifications.parquet")
    assert {"t", "decision", "d_0", "d_1", "d_2"} <= set(frames.columns) and frames["track_id"].nunique() == 40
    fin = pd.read_parquet(out / "final.parquet")
    assert len(fin) == 40 and fin["correct"].mean() == pytest.approx(s["accuracy"])
    # the bare model file works too (no session: no movement names, so no accuracy)
    rc, so, _ = main(["classify", other, "--model", S / "model.npz", "--out", tmp_path / "o2", "--json"], capsys)
    s2 = json.loads(so)
    assert [r["decision"] for r in s2["final"]] == [r["decision"] for r in s["final"]] and s2["accuracy"] is None
    rc, so, _ = main(["classify", other, "--model", S, "--out", tmp_path / "o3"], capsys)
    assert rc == 0 and f"40 of 40 tracks replayed: {sum(s['decisions'].values())} decided (" in so

    rc, so, _ = main(["audit", S, "--json"], capsys)
    sess = json.loads(so)["sessions"][0]
    assert sess["files"][0]["sources"][0]["tracks"] == 200
    assert sess["clusters"]["k"] == 3 and 0.85 <= sess["calibration"]["inside"] <= 1.0
    rc, so, _ = main(["audit", S], capsys)
    assert rc == 0 and "calibration" in so and "clusters" in so


@pytest.mark.slow
def test_classify_of_a_log_that_never_reaches_the_model_says_so(log, tmp_path, capsys):
    # another scene's coordinates (5 km away) against an arc model: no track enters its
    # gate, every one stays undecided, and the CLI says why
    S = tmp_path / "S"
    assert main(["run", log, "--session", S, "--along", "arc", "--k", "3", "--no-predictions", "-q"], capsys)[0] == 0
    det = simulate(n_tracks=10, seed=34).detections
    far = tmp_path / "far.parquet"
    write_detections(far, type(det).from_arrays(det.t, det.track_id, det.x + 5000.0, det.y))
    rc, so, se = main(["classify", far, "--model", S, "--out", tmp_path / "o"], capsys)
    assert rc == 0 and "10 of 10 tracks replayed: 0 decided (none), undecided 10" in so
    assert "no track reached the model's grid" in so + se


def test_no_log_runs_the_bundled_sample(tmp_path):
    r = tl("run", "--json", cwd=tmp_path, check=0)
    s = json.loads(r.stdout)
    assert s["tracks_in"] >= 1000 and s["clusters"] >= 3
    assert "bundled sample" in r.stderr or "simulating" in r.stderr
